"""Kernels and the RBF network structure (doc/method.md)."""

import math

import numpy as np
import pytest

from rbf_controller.core.estimator import RBFEstimator, centres_and_width
from rbf_controller.core.kernels import KERNEL_NAMES, kernel


@pytest.mark.parametrize(
    "name, rho, expected",
    [
        ("gaussian", 0.0, 1.0), ("gaussian", 1.0, math.exp(-1.0)), ("gaussian", -2.0, math.exp(-4.0)),
        ("laplacian", 0.0, 1.0), ("laplacian", 1.0, math.exp(-1.0)), ("laplacian", -2.0, math.exp(-2.0)),
        ("imq", 0.0, 1.0), ("imq", 1.0, 1.0 / math.sqrt(2.0)), ("imq", -3.0, 1.0 / math.sqrt(10.0)),
        ("none", 0.0, 0.0), ("none", 1.5, 0.0),
    ],
)
def test_kernel_values_at_known_points(name, rho, expected):
    assert kernel(name)(np.array([rho]))[0] == pytest.approx(expected, rel=1e-15)


def test_imq_has_global_support_and_the_others_do_not():
    far = np.array([10.0])
    assert kernel("imq")(far)[0] > 0.09
    assert kernel("gaussian")(far)[0] < 1e-40
    assert kernel("laplacian")(far)[0] < 1e-4


def test_unknown_kernel_is_refused_with_the_valid_names():
    with pytest.raises(ValueError) as refusal:
        kernel("cauchy")
    message = str(refusal.value)
    assert "cauchy" in message
    for name in KERNEL_NAMES:
        assert name in message


def test_centres_are_uniform_on_the_unit_interval_and_width_follows_gamma():
    centres, width = centres_and_width(6, gamma=1.5)
    np.testing.assert_allclose(centres, [-1.0, -0.6, -0.2, 0.2, 0.6, 1.0], atol=1e-15)
    assert width == pytest.approx(1.5 * 0.4)


def _estimator(kernels, neurons=6, gamma=1.0, eta=10.0, mu=100.0, s_scale=1.0):
    n = len(kernels)
    return RBFEstimator(kernels, [neurons] * n if isinstance(neurons, int) else neurons,
                        [gamma] * n, [eta] * n, [mu] * n, [s_scale] * n)


def test_features_have_one_row_per_joint_and_one_column_per_neuron():
    estimator = _estimator(["gaussian", "imq", "laplacian"])
    phi = estimator.features(np.array([0.1, -0.5, 2.0]))
    assert phi.shape == (3, 6)
    # gaussian at s̄ = 0.1: neuron j sees rho = (0.1 - c_j) / 0.4
    centres, width = centres_and_width(6, 1.0)
    np.testing.assert_allclose(phi[0], np.exp(-(((0.1 - centres) / width) ** 2)))
    # s = 2 is normalised to s̄ = 1: the last neuron fires fully
    assert phi[2, -1] == pytest.approx(1.0)


def test_none_gives_zero_estimate_and_frozen_weights():
    estimator = _estimator(["none"])
    weights = estimator.initial_weights()
    for s in np.linspace(-3, 3, 50):
        phi = estimator.features(np.array([s]))
        assert estimator.estimate(weights, phi)[0] == 0.0
        weights, _ = estimator.adapt(weights, np.array([s]), phi, 0.002)
    assert not weights.any()


def test_joints_with_different_neuron_counts_keep_padded_neurons_silent():
    estimator = _estimator(["gaussian", "gaussian"], neurons=[3, 7])
    weights = estimator.initial_weights()
    assert weights.shape == (2, 7)
    for s in np.linspace(-1, 1, 200):
        s_pair = np.array([s, s])
        phi = estimator.features(s_pair)
        weights, _ = estimator.adapt(weights, s_pair, phi, 0.002)
    assert not weights[0, 3:].any()
    assert weights[0, :3].any() and weights[1].all()


@pytest.mark.parametrize("kernels", [
    ["imq", "none", "gaussian", "none", "laplacian", "gaussian"],
    ["none", "none", "gaussian", "gaussian"],  # one real kernel beside `none` must not leak into it
])
def test_a_bank_of_mixed_kernels_computes_each_joint_as_if_alone(kernels):
    bank = _estimator(kernels)
    s = np.linspace(-1.2, 0.9, len(kernels))
    phi_bank = bank.features(s)
    for i, name in enumerate(kernels):
        np.testing.assert_array_equal(phi_bank[i], _estimator([name]).features(s[i:i + 1])[0])
