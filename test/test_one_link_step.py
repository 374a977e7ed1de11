"""The controller of one independent link (every single-joint node) computes in Python floats
what the vectorised law computes, bit for bit, for any input.

`ControllerCore.step` takes a scalar path for one link (`_step_one_link`) because numpy calls on
1-element arrays cost far more than their arithmetic; the offline study's bank takes the
vectorised path. Lock-step node runs are tested equal to the offline study, so the two paths must
give the same bits: every field of the step, the weights and their norms, NaN in the same places,
over sequences of steps with the bad inputs a driver can send (NaN, ±inf, huge values, odd dt)
and weights driven onto their bound. Without ROS.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rbf_controller.core.config import ControllerConfig, build_controller
from rbf_controller.core.kernels import KERNEL_NAMES

VALUES = st.one_of(
    st.floats(-4.0, 4.0),  # inside the joint's bounds
    st.floats(allow_nan=True, allow_infinity=True),  # anything a broken driver can send
    st.sampled_from([0.0, -0.0, 5e-324, 1e308, -1e308]),
)
DTS = st.one_of(st.none(), st.floats(0.0, 0.01), st.sampled_from([float("nan"), -0.002, 2.0, 0.0, 0.002]))
STEP = st.tuples(VALUES, VALUES, VALUES, VALUES, VALUES, DTS)


def cores(kernel: str, **parameters):
    """(the core as built, the same core made to take the vectorised path)."""
    config = ControllerConfig.from_parameters({"kernel": kernel, **parameters})
    scalar, vectorised = build_controller([config]), build_controller([config])
    assert scalar._one_link is not None  # a one-link node takes the scalar path
    vectorised._one_link = None
    return scalar, vectorised


def bits(array) -> bytes:
    return np.ascontiguousarray(array, dtype=np.float64).tobytes()


def run_both(kernel: str, steps, **parameters) -> None:
    scalar, vectorised = cores(kernel, **parameters)
    weights_scalar = weights_vectorised = scalar.estimator.initial_weights()
    for index, (q, q_dot, q_ref, qd_ref, qdd_ref, dt) in enumerate(steps):
        inputs = [np.array([value]) for value in (q, q_dot, q_ref, qd_ref, qdd_ref)]
        with np.errstate(all="ignore"):  # the vectorised path may warn where floats do not
            weights_scalar, out_scalar = scalar.step(weights_scalar, *inputs, dt)
            weights_vectorised, out_vectorised = vectorised.step(weights_vectorised, *inputs, dt)
        for name in out_scalar._fields:
            a, b = getattr(out_scalar, name), getattr(out_vectorised, name)
            assert a.shape == b.shape == (1,) and bits(a) == bits(b), (index, name, a, b)
        assert bits(weights_scalar) == bits(weights_vectorised), index
        assert np.all(np.isfinite(out_scalar.pwm)) and abs(out_scalar.pwm[0]) <= 1.0


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
@settings(max_examples=60, deadline=None)
@given(steps=st.lists(STEP, min_size=1, max_size=30))
def test_the_scalar_path_equals_the_vectorised_law_for_any_input(kernel, steps):
    run_both(kernel, steps)


@pytest.mark.parametrize("kernel", ("gaussian", "imq"))
def test_the_scalar_path_equals_the_vectorised_law_on_the_weight_bound(kernel):
    # A small ball and a large gain put the weights on their bound within a few steps, so the
    # projection's tangential and radial branches run.
    rng = np.random.default_rng(7)
    steps = [(*rng.uniform(-0.5, 0.5, 2), *rng.uniform(-0.5, 0.5, 3), 0.002) for _ in range(400)]
    run_both(kernel, steps, eta=5000.0, mu=0.5)
    scalar, _ = cores(kernel, eta=5000.0, mu=0.5)
    weights = scalar.estimator.initial_weights()
    norms = []
    for q, q_dot, q_ref, qd_ref, qdd_ref, dt in steps:
        weights, out = scalar.step(weights, *[np.array([v]) for v in (q, q_dot, q_ref, qd_ref, qdd_ref)], dt)
        norms.append(out.weight_norm[0])
    assert max(norms) > 0.49 and max(norms) <= 0.5  # the bound was reached and held


def test_other_shapes_and_models_take_the_vectorised_path():
    scalar, _ = cores("gaussian")
    weights = scalar.estimator.initial_weights()
    # a column of one joint broadcasts as numpy does, as before the scalar path existed
    _, out = scalar.step(weights, *[np.array([[0.1]])] * 5)
    assert out.pwm.shape == (1, 1)
    two = build_controller([ControllerConfig.from_parameters({"joints": ["a_joint", "b_joint"]})])
    assert two._one_link is None
