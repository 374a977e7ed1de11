"""The estimator computes exactly what its formulas say, bit for bit, for any input.

`RBFEstimator` is written for speed (prepared same-shape operands, in-place kernels, the rare
cases behind one test each). `ReferenceEstimator` below is the same law written the plain way, as
the estimator was before that work (kernels included): the offline study's numbers, the lock-step
runs and the controller node all rest on those values, so the two must agree exactly: the same
bits in φ, d^, the weights and their norms (NaN in the same places), the same floating-point
warnings, the same exceptions, over sequences of steps, for 1, 4 and 12 joints and every kernel.
For inputs of other shapes and types `adapt` runs the formulas broadcast, the very lines of
`ReferenceEstimator.adapt`, so there the adaptation is checked against the projection law's
properties instead (`assert_the_projection_law`).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rbf_controller.core.estimator import RBFEstimator, centres_and_width
from rbf_controller.core.kernels import KERNEL_NAMES, kernel

from helpers import assert_same_bits

# --- the reference: the formulas written plainly ------------------------------------------------

REFERENCE_KERNELS = {
    "gaussian": lambda rho: np.exp(-np.square(rho)),
    "laplacian": lambda rho: np.exp(-np.abs(rho)),
    "imq": lambda rho: 1.0 / np.sqrt(1.0 + np.square(rho)),
    "none": lambda rho: np.zeros_like(rho, dtype=float),
}


class ReferenceEstimator:
    """doc/method.md's estimator, vectorised over joints with broadcasting and nothing else."""

    def __init__(self, kernels, neurons, gamma, eta, mu, s_scale) -> None:
        n_joints, self.max_neurons = len(kernels), max(neurons)
        self.centres = np.zeros((n_joints, self.max_neurons))
        self.active = np.zeros((n_joints, self.max_neurons), dtype=bool)
        widths = np.empty(n_joints)
        for i, (count, g) in enumerate(zip(neurons, gamma)):
            self.centres[i, :count], widths[i] = centres_and_width(count, g)
            self.active[i, :count] = True
        self._inverse_width = (1.0 / widths)[:, None]
        self._inverse_s_scale = 1.0 / np.asarray(s_scale, dtype=float)
        self.eta = np.asarray(eta, dtype=float)
        self._ball_radius = np.asarray(mu, dtype=float) * (1.0 - 1e-12)
        self._boundary_sq = np.square(np.asarray(mu, dtype=float) * (1.0 - 1e-9))
        self._padded = not self.active.all()
        self._single_kernel = len(set(kernels)) == 1
        self._kernel_groups = []
        for name in dict.fromkeys(kernels):
            rows = np.flatnonzero([k == name for k in kernels])
            index = slice(rows[0], rows[-1] + 1) if rows[-1] - rows[0] + 1 == len(rows) else rows
            self._kernel_groups.append((None if name == "none" and not self._single_kernel else
                                        REFERENCE_KERNELS[name], index))

    def normalise(self, s):
        return np.fmin(np.fmax(s * self._inverse_s_scale, -1.0), 1.0)

    def features(self, s):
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
    def estimate(weights, phi):
        return np.vecdot(weights, phi)

    def adapt(self, weights, s, phi, dt):
        increment = (dt * self.eta * s)[:, None] * phi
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


# --- comparing the two ---------------------------------------------------------------------------

def outcome(call, *arguments):
    """(result, floating-point warnings, exception type) of one call."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result, error = call(*arguments), None
        except Exception as exception:  # both sides must fail alike
            result, error = None, type(exception)
    return result, [(w.category, str(w.message)) for w in caught], error


def compare(new_call, reference_call, arguments_new, arguments_reference, what):
    result, warned, error = outcome(new_call, *arguments_new)
    expected, expected_warned, expected_error = outcome(reference_call, *arguments_reference)
    assert error == expected_error, what
    assert warned == expected_warned, what
    if error is None:
        if isinstance(expected, tuple):
            for part, (a, e) in enumerate(zip(result, expected)):
                assert_same_bits(a, e, f"{what}[{part}]")
        else:
            assert_same_bits(result, expected, what)
    return result, expected


def run_both(parameters, steps):
    """Each step (s, dt, weights or None: keep the adapted ones, φ or None: the features') through
    both estimators, asserting every output equal; returns the weight norms, shape (steps, n)."""
    estimator, reference = RBFEstimator(*parameters), ReferenceEstimator(*parameters)
    weights, norms = estimator.initial_weights(), []
    assert_same_bits(weights, np.zeros((len(parameters[0]), reference.max_neurons)), "W(0)")
    for k, (s, dt, handed_weights, handed_phi) in enumerate(steps):
        if handed_weights is not None:
            weights = handed_weights
        phi, _ = compare(estimator.features, reference.features, (s.copy(),), (s.copy(),), f"phi at {k}")
        if handed_phi is not None:  # adapt's own law on any φ, NaN and infinities included
            phi = handed_phi
        compare(estimator.estimate, reference.estimate, (weights, phi), (weights.copy(), phi.copy()), f"d^ at {k}")
        (weights, norm), _ = compare(estimator.adapt, reference.adapt, (weights, s.copy(), phi, dt),
                                     (weights.copy(), s.copy(), phi.copy(), dt), f"adapt at {k}")
        norms.append(norm)
    return np.array(norms)


# --- the configurations --------------------------------------------------------------------------

def bank(kernels, neurons=6, gamma=1.0, eta=10.0, mu=1.0, s_scale=1.0):
    n = len(kernels)
    spread = (lambda v: list(v) if isinstance(v, (list, tuple)) else [v] * n)
    return (list(kernels), spread(neurons), spread(gamma), spread(eta), spread(mu), spread(s_scale))


STUDY_ORDER = [k for _ in range(3) for k in ("none", "gaussian", "laplacian", "imq")]  # reference-major
LANE_SETS = (
    [[k] for k in KERNEL_NAMES]                       # the single link
    + [[k] * 4 for k in KERNEL_NAMES]                 # the arm's node
    + [[k] * 12 for k in KERNEL_NAMES]                # a bank of one kernel
    + [STUDY_ORDER,                                   # the offline study's bank
       ["imq", "none", "gaussian", "none"],           # mixed, interleaved
       ["none", "none", "gaussian", "gaussian"]]      # mixed, in blocks
)
LANE_IDS = [f"{len(k)}x{k[0]}" if len(set(k)) == 1 else f"{len(k)}-mixed-{i}" for i, k in enumerate(LANE_SETS)]

any_float = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True, width=64)
EXTREMES = [0.0, -0.0, 5e-324, -5e-324, 1e-310, 1e-300, 1e300, -1e300, 1.7976931348623157e308,
            -1.7976931348623157e308, math.inf, -math.inf, math.nan, -math.nan, 1.0, -1.0]
s_value = st.one_of(st.floats(-3.0, 3.0), st.floats(-1e4, 1e4), st.sampled_from(EXTREMES), any_float)
dt_value = st.one_of(st.sampled_from([0.002, 0.0, -0.0, 0.05, 1e-9, 1e3, math.inf, math.nan]),
                     st.floats(0.0, 0.1))


@st.composite
def weight_matrix(draw, n, m, mu):
    """Weights handed in: on the sphere, just outside or inside it, huge, or with extremes."""
    kind = draw(st.sampled_from(["sphere", "outside", "random", "extreme", "zero"]))
    values = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).uniform(-1.0, 1.0, (n, m))
    if kind in ("sphere", "outside"):
        norms = np.linalg.norm(values, axis=1, keepdims=True)
        values = np.where(norms > 0, values / np.where(norms > 0, norms, 1.0), 1.0 / math.sqrt(m))
        values *= np.asarray(mu)[:, None] * (1.0 - 1e-12 if kind == "sphere" else 1.0 + 1e-6)
    elif kind == "extreme":
        picks = draw(st.lists(st.tuples(st.integers(0, n * m - 1), st.sampled_from(EXTREMES + [1e155, -1e160])),
                              min_size=1, max_size=4))
        values = values.ravel()
        for index, value in picks:
            values[index] = value
        values = values.reshape(n, m)
    elif kind == "zero":
        values = np.zeros((n, m))
    return values


@st.composite
def parameters_and_steps(draw, lanes):
    n = len(lanes)
    parameters = bank(
        lanes,
        neurons=draw(st.one_of(st.just(6), st.lists(st.integers(2, 9), min_size=n, max_size=n))),
        gamma=draw(st.one_of(st.just(1.0),
                             st.lists(st.sampled_from([1e-3, 0.5, 1.0, 3.0, 1e3]), min_size=n, max_size=n))),
        eta=draw(st.lists(st.sampled_from([0.0, 1.0, 10.0, 1e3, 1e6]), min_size=n, max_size=n)),
        mu=draw(st.lists(st.sampled_from([1e-6, 0.01, 1.0, 100.0, 1e6]), min_size=n, max_size=n)),
        s_scale=draw(st.lists(st.sampled_from([1e-6, 0.1, 1.0, 1e6]), min_size=n, max_size=n)),
    )
    m = max(parameters[1])
    steps = []
    for _ in range(draw(st.integers(1, 40))):
        s = np.array(draw(st.lists(s_value, min_size=n, max_size=n)))
        handed = draw(st.one_of(st.none(), st.none(), st.none(), weight_matrix(n, m, parameters[4])))
        handed_phi = draw(st.one_of(*[st.none()] * 5, weight_matrix(n, m, [1.0] * n)))
        steps.append((s, draw(dt_value), handed, handed_phi))
    return parameters, steps


@pytest.mark.parametrize("name", KERNEL_NAMES)
@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.one_of(any_float, st.sampled_from(EXTREMES)), min_size=1, max_size=30),
       integers=st.lists(st.integers(-2**40, 2**40), min_size=1, max_size=5))
def test_kernels_give_the_formulas_bits_in_place_or_not(name, values, integers):
    rho = np.array(values)
    with np.errstate(all="ignore"):
        single = rho.astype(np.float32)
    for argument in (rho, single, np.array(integers), rho.reshape(1, -1)):
        before = argument.copy()
        compare(kernel(name), REFERENCE_KERNELS[name], (argument,), (argument.copy(),), f"{name} of {argument!r}")
        assert_same_bits(argument, before, "rho is left alone")
    compare(lambda r: kernel(name)(r, r), REFERENCE_KERNELS[name], (rho.copy(),), (rho.copy(),), f"{name} in place")
    compare(lambda r: kernel(name)(r, np.empty_like(r)), REFERENCE_KERNELS[name], (rho,), (rho,), f"{name} into out")


@pytest.mark.parametrize("lanes", LANE_SETS, ids=LANE_IDS)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_random_and_extreme_sequences_give_the_same_bits(lanes, data):
    parameters, steps = data.draw(parameters_and_steps(lanes))
    run_both(parameters, steps)


@pytest.mark.parametrize("lanes", LANE_SETS, ids=LANE_IDS)
def test_long_runs_on_the_weight_sphere_give_the_same_bits(lanes):
    # A bounded s that switches sign drives the weights onto the sphere and keeps the projection
    # and the pull-back busy, as on the arm's wrist (71 % of its samples) and in the study.
    n = len(lanes)
    rng = np.random.default_rng(len(lanes) * 31 + sum(map(len, lanes)))
    parameters = bank(lanes, eta=list(rng.choice([1e3, 1e4], n)), mu=list(rng.choice([0.05, 1.0, 5.0], n)),
                      s_scale=list(rng.choice([0.1, 1.0], n)))
    time = np.arange(3000) * 0.002
    s_sequence = (np.sin(2 * np.pi * 0.7 * time)[:, None] * rng.uniform(0.1, 3.0, n)
                  + 0.2 * rng.standard_normal((len(time), n)))
    norms = run_both(parameters, [(s, 0.002, None, None) for s in s_sequence])
    if "none" not in lanes:  # the projection and the pull-back were exercised, on every joint
        assert (norms >= np.asarray(parameters[4]) * (1 - 1e-9)).any(axis=0).all()


def assert_the_projection_law(estimator, weights, s, phi, dt, updated, norm) -> None:
    """doc/method.md's projection law checked on its own terms, not against a copy of its code, row
    by row (a row: one joint's neurons; leading axes broadcast as numpy does): ‖w‖ ≤ μ, the reported
    norm is the result's; a row strictly inside the ball whose raw step stays inside gets the raw
    step w + dt η s φ exactly; a row on or outside the sphere does not grow outward, (w⁺ - w)·w ≤ 0;
    a row that is not finite is reset to zero. Rows whose bound is not positive and finite (which
    the configurations refuse) are not checked."""
    weights = np.asarray(weights)
    raw = weights + (dt * estimator.eta * s)[..., None] * phi  # the raw law, w + dt η s φ
    assert updated.shape == raw.shape and np.shape(norm) == raw.shape[:-1]
    neurons = raw.shape[-1]
    bounds = np.broadcast_to(estimator.mu, np.shape(norm)).ravel()
    rows = zip(np.broadcast_to(weights, raw.shape).reshape(-1, neurons), raw.reshape(-1, neurons),
               updated.reshape(-1, neurons), np.ravel(norm), bounds)
    for row, (w, raw_step, result, reported, mu) in enumerate(rows):
        if not 0.0 < mu < math.inf:
            continue
        assert reported <= mu and abs(reported - np.linalg.norm(result)) <= 1e-12 * mu, row
        if not np.isfinite(w).all():
            assert not result.any() and reported == 0.0, row
        elif np.linalg.norm(w) < mu * (1.0 - 1e-9) and np.linalg.norm(raw_step) < mu * (1.0 - 1e-12):
            assert_same_bits(result, raw_step, f"row {row}: the raw law inside the ball")
        elif np.linalg.norm(w) >= mu * (1.0 - 1e-9):
            assert (result - w) @ w <= 0.0, row


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_inputs_of_other_shapes_and_types_follow_the_estimator_law(kernel):
    # Not what the law passes, but what the methods accept: a scalar s, an s of one entry for every
    # joint, float32 and list weights, a 2-D s for one joint, a bound that is not positive. φ is
    # compared with the plain formulas; the adaptation is checked against the projection law's
    # properties (its broadcast code and ReferenceEstimator.adapt are the same lines).
    for parameters, s, weights, phi_dtype in [
        (bank([kernel] * 3), 0.4, None, None),
        (bank([kernel] * 3), np.array([-0.7]), None, None),
        (bank([kernel] * 3, mu=1e-3), np.array([0.3, -2.0, 0.9]), np.full((3, 6), 0.2, dtype=np.float32), None),
        (bank([kernel] * 2, mu=1e-3), np.array([0.3, -2.0]), [[0.1] * 6, [-0.3] * 6], None),
        (bank([kernel] * 2), np.array([0.3, 0.5]), None, np.float32),
        (bank([kernel]), np.array([[0.3], [-0.1]]), None, None),
        (bank([kernel, "imq", kernel], neurons=[3, 2, 3]), np.array([[0.3, 0.2, -0.4], [-0.1, 5.0, 0.0]]), None, None),
        (bank([kernel] * 2), np.array([0.3, -0.5], dtype=np.float32), None, None),
        (bank([kernel] * 2), np.array([0.3, -0.5], dtype=np.longdouble), None, None),
        (bank([kernel] * 2), np.array([0.3 + 0.1j, -0.5]), None, None),
        (bank([kernel] * 2, mu=1e-3), np.array([0.3, -0.5]),
         np.array([[np.inf] + [0.1] * 5, [-0.1] * 6], dtype=np.float32), None),
        (bank([kernel] * 2, mu=[0.0, 1.0]), np.array([0.3, -0.5]), np.full((2, 6), 0.1), None),
        (bank([kernel] * 2, mu=[math.nan, -1.0]), np.array([0.3, -0.5]), np.full((2, 6), 0.1), None),
    ]:
        estimator, reference = RBFEstimator(*parameters), ReferenceEstimator(*parameters)
        phi, _ = compare(estimator.features, reference.features, (s,), (s,), f"phi for {s!r}")
        if phi is None:
            continue
        if phi_dtype is not None:
            phi = phi.astype(phi_dtype)
        if weights is None:
            weights = np.full(phi.shape, 0.05)
        for _ in range(3):
            with np.errstate(invalid="ignore"):  # the non-finite row: inf·0 on the way to its reset
                updated, norm = estimator.adapt(weights, s, phi, 0.002)
            # The law is real and per joint: a complex s is carried through, and a 2-D s of several
            # joints pairs its gains with the neurons (gain[:, None] · φ), as before: neither is the law.
            if not np.iscomplexobj(updated) and (np.ndim(s) < 2 or estimator.n_joints == 1):
                assert_the_projection_law(estimator, weights, s, phi, 0.002, updated, norm)
            weights = updated


def test_features_are_new_arrays_and_inputs_are_left_alone():
    # The law keeps φ and W of a step while the next one is computed (the benchmarks keep many).
    estimator = RBFEstimator(*bank(STUDY_ORDER))
    s = np.linspace(-1.5, 1.5, 12)
    s_before = s.copy()
    phi = estimator.features(s)
    phi_before = phi.copy()
    assert estimator.features(-s) is not phi
    np.testing.assert_array_equal(phi, phi_before)
    weights = np.full((12, 6), 0.4)
    updated, norms = estimator.adapt(weights, s, phi, 0.002)
    updated_again, _ = estimator.adapt(weights, s, phi, 0.002)
    assert updated is not updated_again and updated is not weights
    np.testing.assert_array_equal(weights, np.full((12, 6), 0.4))
    np.testing.assert_array_equal(s, s_before)
    np.testing.assert_array_equal(phi, phi_before)


def test_the_arrays_handed_over_are_those_the_estimator_computes_with():
    # study.compiled_loop computes the law elementwise from them: they must be the formulas' values.
    parameters = bank(["gaussian", "imq", "none"], neurons=[3, 6, 4], gamma=[0.5, 1.0, 3.0], mu=[0.5, 1.0, 2.0],
                      s_scale=[0.1, 1.0, 2.0], eta=[1.0, 10.0, 0.0])
    estimator, reference = RBFEstimator(*parameters), ReferenceEstimator(*parameters)
    arrays = estimator.arrays()
    assert arrays.kernel_names == ("gaussian", "imq", "none") and arrays.same_shape
    for name, expected in (("centres", reference.centres), ("active", reference.active),
                           ("inverse_width", reference._inverse_width[:, 0]),
                           ("inverse_s_scale", reference._inverse_s_scale), ("eta", reference.eta),
                           ("ball_radius", reference._ball_radius), ("boundary_sq", reference._boundary_sq)):
        assert_same_bits(getattr(arrays, name), expected, name)
    for values in arrays[1:-1]:
        values[...] = 0  # copies: the estimator is left as it was
    s = np.array([0.03, -0.4, 1.5])
    assert_same_bits(estimator.features(s), reference.features(s), "features after the copies were changed")
    assert not RBFEstimator(*bank(["gaussian"] * 2, mu=[0.0, 1.0])).arrays().same_shape
