"""The projection adaptation law keeps ‖w‖ ≤ μ at every sample (doc/method.md)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rbf_controller.core.estimator import RBFEstimator

DT = 0.002


def _estimator(kernel="gaussian", eta=10.0, mu=100.0, neurons=6, s_scale=1.0):
    return RBFEstimator([kernel], [neurons], [1.0], [eta], [mu], [s_scale])


def _run(estimator, s_sequence):
    weights = estimator.initial_weights()
    norms = []
    for s in s_sequence:
        s_vector = np.array([s])
        phi = estimator.features(s_vector)
        weights, reported_norm = estimator.adapt(weights, s_vector, phi, DT)
        norms.append((np.linalg.norm(weights), reported_norm[0]))
    return weights, np.array(norms)


@settings(max_examples=60, deadline=None)
@given(
    kernel=st.sampled_from(["gaussian", "laplacian", "imq"]),
    mu=st.floats(0.01, 500.0),
    eta=st.floats(0.0, 1e4),
    s_sequence=st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=400),
)
def test_norm_never_exceeds_mu_for_random_sequences(kernel, mu, eta, s_sequence):
    _, norms = _run(_estimator(kernel, eta=eta, mu=mu), s_sequence)
    assert (norms[:, 0] <= mu).all()
    np.testing.assert_allclose(norms[:, 1], norms[:, 0], rtol=1e-12, atol=1e-300)


@settings(max_examples=30, deadline=None)
@given(
    kernel=st.sampled_from(["gaussian", "laplacian", "imq"]),
    magnitude=st.floats(1.0, 1e6),
    period=st.integers(1, 50),
    steps=st.integers(500, 3000),
)
def test_norm_never_exceeds_mu_for_adversarial_sequences(kernel, magnitude, period, steps):
    # Drive the weights hard against the bound, then switch the direction of s repeatedly so the
    # raw law keeps pointing out of the ball from ever-different places on the sphere.
    sign = np.where((np.arange(steps) // period) % 2 == 0, 1.0, -1.0)
    s_sequence = magnitude * sign * np.linspace(0.2, 1.5, steps)
    _, norms = _run(_estimator(kernel, eta=1e3, mu=50.0), s_sequence)
    assert (norms[:, 0] <= 50.0).all()
    assert norms[:, 0].max() > 49.0  # the sequence really did reach the boundary


def test_inside_the_ball_the_raw_law_is_applied_exactly():
    estimator = _estimator(eta=10.0, mu=100.0)
    weights = estimator.initial_weights()
    s = np.array([0.3])
    phi = estimator.features(s)
    updated, _ = estimator.adapt(weights, s, phi, DT)
    np.testing.assert_allclose(updated, weights + DT * 10.0 * 0.3 * phi, rtol=1e-15)


def test_on_the_boundary_an_outward_update_only_moves_along_the_sphere():
    estimator = _estimator(eta=10.0, mu=1.0)
    s = np.array([0.5])
    phi = estimator.features(s)
    on_sphere = phi / np.linalg.norm(phi) * (1.0 - 1e-12)  # pointing the same way as the raw law
    tilted = on_sphere + 0.3 * np.roll(on_sphere, 1)
    tilted *= (1.0 - 1e-12) / np.linalg.norm(tilted)
    updated, norm = estimator.adapt(tilted, s, phi, DT)
    assert norm[0] <= 1.0 and np.linalg.norm(updated) <= 1.0
    assert not np.allclose(updated, tilted)  # the tangential part still adapts
    # Only the O(step²) radial pull-back onto the sphere remains along w, and it points inward.
    step, w = (updated - tilted).ravel(), tilted.ravel()
    assert -(step @ step) <= step @ w <= 0.0


def test_on_the_boundary_an_inward_update_is_applied_as_is():
    estimator = _estimator(eta=10.0, mu=1.0)
    s = np.array([-0.5])  # raw law = η s φ points against w below
    phi = estimator.features(s)
    weights = phi / np.linalg.norm(phi) * (1.0 - 1e-12)
    updated, _ = estimator.adapt(weights, s, phi, DT)
    np.testing.assert_allclose(updated, weights + DT * 10.0 * -0.5 * phi, rtol=1e-14)
    assert np.linalg.norm(updated) < np.linalg.norm(weights)
