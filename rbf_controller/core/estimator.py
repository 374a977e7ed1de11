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

The weights are explicit state: `RBFEstimator` holds only the fixed structure, and its methods
take the weight matrix W (shape (n_joints, max_neurons)) and return a new one.

Finite by construction: s̄ maps NaN to an end of [-1, 1] (fmin/fmax), so φ is finite and |φ_j| ≤ 1
for every kernel; `ControllerCore` adapts only on a bounded s and dt, and μ is validated far
inside the float64 range, so w + Δw cannot overflow. Should a weight row nevertheless come out
non-finite (weights handed in that were not), it is reset to zero: the defined reset.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rbf_controller.core.kernels import kernel

# The discrete projection keeps ‖w‖ strictly below μ by this relative margin, so that rounding
# in a later norm computation can never report a value above μ.
_BALL_MARGIN = 1e-12
# A weight vector this close to the sphere counts as "on the boundary" for the tangential rule.
_BOUNDARY_TOLERANCE = 1e-9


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
        self.centres = np.zeros((n_joints, self.max_neurons))
        self.active = np.zeros((n_joints, self.max_neurons), dtype=bool)
        widths = np.empty(n_joints)
        for i, (count, g) in enumerate(zip(neurons, gamma)):
            self.centres[i, :count], widths[i] = centres_and_width(count, g)
            self.active[i, :count] = True
        self._inverse_width = (1.0 / widths)[:, None]
        self._inverse_s_scale = 1.0 / np.asarray(s_scale, dtype=float)
        self.eta = np.asarray(eta, dtype=float)
        self.mu = np.asarray(mu, dtype=float)
        self._ball_radius = self.mu * (1.0 - _BALL_MARGIN)
        self._boundary_sq = np.square(self.mu * (1.0 - _BOUNDARY_TOLERANCE))
        self._padded = not self.active.all()
        # Joints sharing a kernel are evaluated in one call on a contiguous block where possible;
        # with a single kernel (every node) there is exactly one call and no indexing.
        self._kernel_groups = []
        self._single_kernel = len(set(kernels)) == 1
        for name in dict.fromkeys(kernels):
            rows = np.flatnonzero([k == name for k in kernels])
            is_block = rows[-1] - rows[0] + 1 == len(rows)
            index = slice(rows[0], rows[-1] + 1) if is_block else rows
            # Rows of `none` get a constant 0, not a kernel call that would build zeros each sample.
            self._kernel_groups.append((None if name == "none" and not self._single_kernel else kernel(name), index))

    def initial_weights(self) -> np.ndarray:
        """W(0) = 0, shape (n_joints, max_neurons): inside every ball, as the law requires."""
        return np.zeros((self.n_joints, self.max_neurons))

    def normalise(self, s: np.ndarray) -> np.ndarray:
        """s̄ = clip(s / s_scale, -1, 1), shape (n_joints,); NaN gives -1 (fmax ignores NaN), so φ
        stays finite whatever s is (the step that carries a NaN s commands nothing anyway)."""
        return np.fmin(np.fmax(s * self._inverse_s_scale, -1.0), 1.0)

    def features(self, s: np.ndarray) -> np.ndarray:
        """Activations φ, shape (n_joints, max_neurons), for combined errors s [rad/s], shape (n_joints,)."""
        rho = self.normalise(s)[:, None] - self.centres
        rho *= self._inverse_width
        if self._single_kernel:
            phi = self._kernel_groups[0][0](rho)
        else:
            phi = np.empty_like(rho)
            for kappa, rows in self._kernel_groups:
                phi[rows] = 0.0 if kappa is None else kappa(rho[rows])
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
        increment = (dt * self.eta * s)[:, None] * phi
        norm_sq = np.vecdot(weights, weights)
        # np.count_nonzero is the cheapest "any" on small arrays; this runs at every sample.
        if np.count_nonzero(norm_sq >= self._boundary_sq):
            radial = np.vecdot(weights, increment)
            outward = (norm_sq >= self._boundary_sq) & (radial > 0.0)
            coefficient = np.where(outward, radial / np.where(outward, norm_sq, 1.0), 0.0)
            increment -= coefficient[:, None] * weights
        updated = weights + increment
        updated_norm = np.sqrt(np.vecdot(updated, updated))
        finite = np.isfinite(updated_norm)
        if np.count_nonzero(finite) != len(finite):  # a last line, unreachable from a bounded s and dt
            broken = ~finite
            updated[broken] = 0.0
            updated_norm = np.where(broken, 0.0, updated_norm)
        outside = updated_norm > self._ball_radius
        if np.count_nonzero(outside):
            scale = np.where(outside, self._ball_radius / np.where(outside, updated_norm, 1.0), 1.0)
            updated *= scale[:, None]
            updated_norm = np.where(outside, self._ball_radius, updated_norm)
        return updated, updated_norm
