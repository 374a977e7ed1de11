"""The RBF estimator of the model error d: one small network per joint, adapted online.

For joint i with n_i neurons (doc/method.md, "The RBF estimator"):

    s̄_i  = clip(s_i / s_scale_i, -1, 1)          normalised combined error, dimensionless
    c_ij = -1 + 2 (j - 1) / (n_i - 1)             centres, uniform on [-1, 1]
    σ_i  = γ_i · 2 / (n_i - 1)                    one width for all neurons of the joint
    φ_ij = κ((s̄_i - c_ij) / σ_i)                  activations
    d^_i = w_i · φ_i                              estimate [rad/s²]

and the weights follow the projection law w_i' = Proj(η_i s_i φ_i) that keeps ‖w_i‖ ≤ μ_i.

Joints may have different neuron counts: arrays are padded to the largest count and the padded
activations are held at zero, so padded weights never move and never contribute. Everything is
vectorised over joints because the offline study runs its twelve independent trials as twelve
"joints" of one bank, which is what makes 372,000 control steps take seconds, not minutes.

The weights are explicit state: `RBFEstimator` holds only the fixed structure (and dt·η of the
last dt, a pure function of it), and its methods take the weight matrix W (shape
(n_joints, max_neurons)) and return a new one; φ and W are new arrays at every call.

Finite by construction: s̄ maps NaN to an end of [-1, 1] (fmin/fmax), so φ is finite and |φ_j| ≤ 1
for every kernel; `ControllerCore` adapts only on a bounded s and dt, and μ is validated far
inside the float64 range, so w + Δw cannot overflow. Should a weight row nevertheless come out
non-finite (weights handed in that were not), it is reset to zero: the defined reset.

Cost. The arrays are tiny (a node: 1 to 4 joints of 6 neurons), so a step costs what its numpy
calls cost, about 0.5 µs each on the development machine whatever they compute; a call that
broadcasts a column (n, 1) over (n, m) costs 2.5 times a same-shape one, a Python float operand
1.5 times. So the operands are prepared arrays of the result's shape: a per-joint value x is
spread over its row by a gather, x[lane_index] (0.2 µs), instead of x[:, None]; the bounds are
arrays; the kernel runs in place; dt·η is reused while dt repeats; and each branch (a row on the
sphere; a row out of the ball or not finite) costs one comparison and a count when not taken. The
values are those of the formulas above, by the same operations in the same order element by
element, bit for bit: inputs that are not float64 of the documented shapes take the formulas as
written, broadcast, and test/test_estimator_equivalence.py checks both against a plain version
over random and extreme sequences. Measured by benchmarks/arm_controller.py, the plain formulas →
this (p50, the arm's inputs): features 8.7 → 5.8 µs, adapt 11.5 → 8.7 µs (about 1 µs more when dt
changes at every call), the whole 4-joint step 49.5 → 38.8 µs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from rbf_controller.core.kernels import kernel

# The discrete projection keeps ‖w‖ strictly below μ by this relative margin, so that rounding
# in a later norm computation can never report a value above μ.
_BALL_MARGIN = 1e-12
# A weight vector this close to the sphere counts as "on the boundary" for the tangential rule.
_BOUNDARY_TOLERANCE = 1e-9
_FLOAT64, _NDARRAY = np.dtype(np.float64), np.ndarray
_TINY, _HUGE = float(np.finfo(np.float64).tiny), float(np.finfo(np.float64).max)


class EstimatorArrays(NamedTuple):
    """`RBFEstimator.arrays()`: the fixed structure as the estimator computes with it, copies, n =
    n_joints, m = max_neurons; for code that computes the same law elementwise elsewhere
    (`study.compiled_loop`, which must give the same bits, so it needs these values, not the
    parameters they are derived from).

    kernel_names     the kernel of each joint, n names
    centres          c_ij, shape (n, m), 0 in the padding
    active           bool (n, m): the joint's real neurons (padding False, its φ held at 0)
    inverse_width    1/σ_i, shape (n,) [-]
    inverse_s_scale  1/s_scale_i, shape (n,) [s/rad]: s̄ = clip(s · inverse_s_scale, -1, 1)
    eta              η_i, shape (n,)
    ball_radius      μ_i (1 - 1e-12), shape (n,) [rad/s²]: the discrete projection keeps ‖w_i‖ ≤ it
    boundary_sq      (μ_i (1 - 1e-9))², shape (n,) [(rad/s²)²]: from ‖w_i‖² ≥ it the tangential rule applies
    same_shape       whether `adapt` takes its prepared path for float64 (n, m) inputs (every
                     bound positive and finite); when False it takes the formulas broadcast
    """

    kernel_names: tuple[str, ...]
    centres: np.ndarray
    active: np.ndarray
    inverse_width: np.ndarray
    inverse_s_scale: np.ndarray
    eta: np.ndarray
    ball_radius: np.ndarray
    boundary_sq: np.ndarray
    same_shape: bool


def centres_and_width(neurons: int, gamma: float) -> tuple[np.ndarray, float]:
    """Centres c_j (shape (neurons,), on [-1, 1]) and the common width σ = γ · 2 / (neurons - 1)."""
    if neurons < 2:
        raise ValueError(f"neurons = {neurons} is out of range; allowed: integers >= 2")
    spacing = 2.0 / (neurons - 1)
    return -1.0 + spacing * np.arange(neurons), gamma * spacing


class RBFEstimator:
    """Fixed structure of the per-joint networks: kernels, centres, widths, gains and bounds.

    Parameters (each a sequence with one entry per joint):
        kernels: kernel names, see `kernels.KERNEL_NAMES`
        neurons: n_i >= 2
        gamma:   width factor γ_i > 0 [-]
        eta:     adaptation gain η_i >= 0 [1/(rad/s)·(rad/s²)/s]; 0 freezes the weights
        mu:      weight-norm bound μ_i > 0 [rad/s²]
        s_scale: normalisation of s, s̄ = clip(s / s_scale, -1, 1) [rad/s]
    """

    def __init__(
        self,
        kernels: Sequence[str],
        neurons: Sequence[int],
        gamma: Sequence[float],
        eta: Sequence[float],
        mu: Sequence[float],
        s_scale: Sequence[float],
    ) -> None:
        n_joints = len(kernels)
        if not all(len(p) == n_joints for p in (neurons, gamma, eta, mu, s_scale)):
            raise ValueError("every estimator parameter needs one entry per joint")
        self.n_joints = n_joints
        self.max_neurons = max(neurons)
        self.kernel_names = tuple(kernels)
        shape = (n_joints, self.max_neurons)
        self.centres = np.zeros(shape)
        self.active = np.zeros(shape, dtype=bool)
        widths = np.empty(n_joints)
        for i, (count, g) in enumerate(zip(neurons, gamma)):
            self.centres[i, :count], widths[i] = centres_and_width(count, g)
            self.active[i, :count] = True
        inverse_width = self._inverse_width = 1.0 / widths
        self._inverse_s_scale = 1.0 / np.asarray(s_scale, dtype=float)
        # Read-only copies: the bounds below and the reused dt·η are derived from them once.
        self.eta = np.array(eta, dtype=float)
        self.mu = np.array(mu, dtype=float)
        self.eta.flags.writeable = self.mu.flags.writeable = False
        self._ball_radius = self.mu * (1.0 - _BALL_MARGIN)
        self._boundary_sq = np.square(self.mu * (1.0 - _BOUNDARY_TOLERANCE))
        self._padded = not self.active.all()
        self._active_float = self.active.astype(float)
        self._minus_one, self._one, self._zero = np.full(n_joints, -1.0), np.full(n_joints, 1.0), np.zeros(n_joints)
        # x[self._lane_index] (shape `shape`) holds x[i] across row i: x[:, None] as a same-shape operand.
        self._lane_index = np.repeat(np.arange(n_joints), self.max_neurons).reshape(shape)
        # ρ is computed with its rows sorted by kernel, so that each kernel runs once, in place, on
        # one contiguous block (the study's bank interleaves its four kernels); with one kernel
        # (every node) the order is the identity and there is one call on the whole array.
        groups = {name: [i for i, k in enumerate(kernels) if k == name] for name in dict.fromkeys(kernels)}
        order = np.array([i for rows in groups.values() for i in rows], dtype=np.intp)
        self._sorted_lane_index = self._lane_index[order]
        self._sorted_centres = self.centres[order]
        self._sorted_inverse_width = inverse_width[order][self._lane_index]
        self._unsort = None if (order == np.arange(n_joints)).all() else np.argsort(order)
        self._kernel_blocks, start = [], 0
        for name, rows in groups.items():
            self._kernel_blocks.append((kernel(name), slice(start, start + len(rows))))
            start += len(rows)
        self._single_kernel = kernel(kernels[0]) if len(groups) == 1 else None
        # The rescale onto the ball below uses min/max against the radius, equal to the
        # formula's selection for a positive finite radius (what the configs validate).
        usable = np.all((self._ball_radius > 0.0) & np.isfinite(self._ball_radius) & (self._boundary_sq > 0.0))
        self._fast_shape = shape if usable else None
        # dt·η of the last dt [1/(rad/s)·(rad/s²)]: dt is the same at every sample of a timer, a
        # study or a replay, and a Python float times an array costs half again as much as two arrays.
        self._last_dt_eta = (None, None)
        # dt is reused only where every nonzero dt·η_i is a normal float: no overflow, no underflow.
        self._cached_dt_range = (np.inf, 0.0)  # empty: a non-finite η is never cached
        if np.isfinite(self.eta).all():
            low, high, gains = 1e-300, 1e300, np.abs(self.eta[self.eta != 0.0])
            if gains.size:
                low = max(low, 4.0 * _TINY / float(gains.min()))
                high = min(high, 0.25 * _HUGE / max(float(gains.max()), 1.0))
            self._cached_dt_range = (low, high)
        # For inputs of other shapes only: the per-joint forms, broadcast.
        self._inverse_width_column = inverse_width[:, None]
        self._kernel_rows = []
        for name, rows in groups.items():
            is_block = rows[-1] - rows[0] + 1 == len(rows)
            self._kernel_rows.append((kernel(name), slice(rows[0], rows[-1] + 1) if is_block else np.array(rows)))

    def arrays(self) -> EstimatorArrays:
        """The prepared arrays of the fixed structure (copies; see `EstimatorArrays`)."""
        return EstimatorArrays(self.kernel_names, self.centres.copy(), self.active.copy(), self._inverse_width.copy(),
                               self._inverse_s_scale.copy(), self.eta.copy(), self._ball_radius.copy(),
                               self._boundary_sq.copy(), self._fast_shape is not None)

    def initial_weights(self) -> np.ndarray:
        """W(0) = 0, shape (n_joints, max_neurons): inside every ball, as the law requires."""
        return np.zeros((self.n_joints, self.max_neurons))

    def normalise(self, s: np.ndarray) -> np.ndarray:
        """s̄ = clip(s / s_scale, -1, 1), shape (n_joints,); NaN gives -1 (fmax ignores NaN), so φ
        stays finite whatever s is (the step that carries a NaN s commands nothing anyway)."""
        # Not in place: on arrays of one element (one joint) numpy's in-place call costs twice as much.
        return np.fmin(np.fmax(s * self._inverse_s_scale, self._minus_one), self._one)

    def features(self, s: np.ndarray) -> np.ndarray:
        """Activations φ, shape (n_joints, max_neurons), for combined errors s [rad/s], shape (n_joints,)."""
        s_bar = self.normalise(s)
        if s_bar.ndim != 1 or s_bar.dtype is not _FLOAT64:  # s̄ = s · (1/s_scale) is (n_joints,) or more
            return self._features_of_any_shape(s_bar)
        rho = s_bar[self._sorted_lane_index]
        np.subtract(rho, self._sorted_centres, rho)
        np.multiply(rho, self._sorted_inverse_width, rho)
        if self._single_kernel is not None:
            phi = self._single_kernel(rho, rho)
        else:
            for kappa, block in self._kernel_blocks:
                rows = rho[block]
                kappa(rows, rows)
            phi = rho if self._unsort is None else rho[self._unsort]
        if self._padded:
            phi *= self._active_float  # 1.0 or 0.0: the products of the bool mask, without its cast
        return phi

    def _features_of_any_shape(self, s_bar: np.ndarray) -> np.ndarray:
        """`features` for an s̄ that is not float64 of shape (n_joints,): the formulas broadcast as numpy does."""
        rho = s_bar[:, None] - self.centres
        rho *= self._inverse_width_column
        if self._single_kernel is not None:
            phi = self._single_kernel(rho)
        else:
            phi = np.empty_like(rho)
            for kappa, rows in self._kernel_rows:
                phi[rows] = kappa(rho[rows])
        if self._padded:
            phi *= self.active
        return phi

    @staticmethod
    def estimate(weights: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """d^ = w_i · φ_i per joint [rad/s²], shape (n_joints,)."""
        return np.vecdot(weights, phi)

    def adapt(self, weights: np.ndarray, s: np.ndarray, phi: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One step of the projection law over dt [s]: (W(k+1), ‖w_i(k+1)‖), with ‖w_i‖ ≤ μ_i.

        The continuous law is applied as doc/method.md states it (raw η s φ inside the ball or
        pointing inward, its tangential part on the boundary pointing outward). An Euler step along
        a tangent still leaves the ball by O(dt²), so the result is then pulled back radially onto
        the ball: the two together keep the bound at every sample, not only in the limit dt → 0.
        A row that comes out non-finite is reset to zero (see the module docstring).
        """
        last_dt, dt_eta = self._last_dt_eta  # one read: a consistent pair whoever wrote it last
        if type(dt) is not float or dt != last_dt:
            dt_eta = dt * self.eta
            # Equal positive floats have equal bits (±0 and NaN do not), and in this range dt·η
            # raises no floating-point warning that reusing it would drop.
            if type(dt) is float and self._cached_dt_range[0] <= dt <= self._cached_dt_range[1]:
                self._last_dt_eta = dt, dt_eta
        gain = dt_eta * s
        if not (type(weights) is type(phi) is _NDARRAY and weights.shape == phi.shape == self._fast_shape
                and gain.ndim == 1 and weights.dtype is phi.dtype is gain.dtype is _FLOAT64):
            return self._adapt_any_shape(weights, gain, phi)
        lane_index = self._lane_index
        increment = gain[lane_index]
        np.multiply(increment, phi, increment)
        norm_sq = np.vecdot(weights, weights)
        on_sphere = norm_sq >= self._boundary_sq
        # np.count_nonzero is the cheapest "any" on small arrays; this runs at every sample.
        if np.count_nonzero(on_sphere):
            radial = np.vecdot(weights, increment)
            outward = np.logical_and(on_sphere, radial > self._zero)
            # radial / ‖w‖² on the outward rows, 0 elsewhere (no division there, so no warning).
            coefficient = np.divide(radial, norm_sq, out=self._zero.copy(), where=outward)
            increment -= coefficient[lane_index] * weights
        updated = weights + increment
        updated_norm = np.sqrt(np.vecdot(updated, updated))
        # Every row inside the ball (so finite, too): the common case, one comparison and a count.
        if np.count_nonzero(updated_norm <= self._ball_radius) != len(updated_norm):
            finite = np.isfinite(updated_norm)
            if np.count_nonzero(finite) != len(finite):  # a last line, unreachable from a bounded s and dt
                broken = ~finite
                updated[broken] = 0.0
                updated_norm = np.where(broken, 0.0, updated_norm)
            # Rows outside are scaled back onto the radius; the others by radius / radius = 1.
            radius = self._ball_radius
            updated *= (radius / np.maximum(updated_norm, radius))[lane_index]
            updated_norm = np.minimum(updated_norm, radius)
        return updated, updated_norm

    def _adapt_any_shape(self, weights, gain, phi) -> tuple[np.ndarray, np.ndarray]:
        """`adapt` for inputs that are not float64 arrays of the documented shapes (or a bound that
        is not positive and finite), with `gain` = dt η s: the formulas broadcast as numpy does."""
        increment = gain[:, None] * phi
        norm_sq = np.vecdot(weights, weights)
        if np.count_nonzero(norm_sq >= self._boundary_sq):
            radial = np.vecdot(weights, increment)
            outward = (norm_sq >= self._boundary_sq) & (radial > 0.0)
            coefficient = np.where(outward, radial / np.where(outward, norm_sq, 1.0), 0.0)
            increment -= coefficient[:, None] * weights
        updated = weights + increment
        updated_norm = np.sqrt(np.vecdot(updated, updated))
        finite = np.isfinite(updated_norm)
        if np.count_nonzero(finite) != len(finite):
            broken = ~finite
            updated[broken] = 0.0
            updated_norm = np.where(broken, 0.0, updated_norm)
        outside = updated_norm > self._ball_radius
        if np.count_nonzero(outside):
            scale = np.where(outside, self._ball_radius / np.where(outside, updated_norm, 1.0), 1.0)
            updated *= scale[:, None]
            updated_norm = np.where(outside, self._ball_radius, updated_norm)
        return updated, updated_norm
