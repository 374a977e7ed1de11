"""The closed loop behaves as the control law promises (doc/method.md)."""

import dataclasses

import numpy as np
import pytest

from rbf_controller.core.config import ControllerConfig, build_controller
from rbf_controller.core.control_law import torque_to_pwm
from sim_plant.joint import JointState, SimulatedJoint

LAMBDA = 30.0


def _controller(**overrides):
    return build_controller([ControllerConfig(lam=LAMBDA, torque_per_pwm=400.0, **overrides)])


def _run_on_plant(core, plant, initial_position, seconds):
    state = JointState(np.array([initial_position]), np.zeros(1))
    weights = core.estimator.initial_weights()
    zero = np.zeros(1)
    errors, combined = [], []
    for _ in range(int(round(seconds / core.dt))):
        measured = plant.measure(state)
        weights, out = core.step(weights, measured.position, measured.velocity, zero, zero, zero)
        errors.append(out.error[0])
        combined.append(out.combined_error[0])
        state = plant.step(state, out.pwm)
    return np.arange(len(errors)) * core.dt, np.array(errors), np.array(combined)


def _sampled_loop_error(lam, dt, e0, samples):
    """e_k of the double integrator under this law with the command held for dt (no model error).

    x_{k+1} = (A - B K) x_k with x = (e, e'), A = [[1, dt], [0, 1]], B = [dt²/2, dt], K = [λ², 2λ]
    (u/M = -λ e' - λ s = -2λ e' - λ² e). As dt → 0 this tends to e0 (1 + λ t) exp(-λ t).
    """
    closed_loop = np.array([[1.0, dt], [0.0, 1.0]]) - np.array([[dt**2 / 2.0], [dt]]) @ np.array([[lam**2, 2.0 * lam]])
    x = np.array([e0, 0.0])
    errors = np.empty(samples)
    for k in range(samples):
        errors[k] = x[0]
        x = closed_loop @ x
    return errors


@pytest.mark.parametrize("rate_hz", [500.0, 5000.0])
def test_perfect_model_without_estimator_decays_at_rate_lambda(ideal_plant_config, rate_hz):
    """With d = d^ = 0 the loop is s' = -λ s, e' + λ e = s: e(t) = e0 (1 + λ t) exp(-λ t)."""
    plant = SimulatedJoint(dataclasses.replace(ideal_plant_config, torque_per_pwm=400.0,
                                               sample_period=1.0 / rate_hz, substeps=4))
    core = _controller(kernel="none", rate_hz=rate_hz)
    e0 = 0.05
    t, error, combined = _run_on_plant(core, plant, e0, 0.4)
    # Gravity is cancelled at each sample and varies a little within the period: the only
    # difference from the ideal sampled loop.
    np.testing.assert_allclose(error, _sampled_loop_error(LAMBDA, core.dt, e0, len(t)), atol=0.01 * e0)
    if rate_hz == 5000.0:
        # Fast enough sampling for the continuous-time promise itself: s decays at exactly λ.
        window = (t > 0.02) & (t < 0.3)
        slope = np.polyfit(t[window], np.log(np.abs(combined[window])), 1)[0]
        assert -slope == pytest.approx(LAMBDA, rel=0.02)
        analytic = e0 * (1.0 + LAMBDA * t) * np.exp(-LAMBDA * t)
        assert np.max(np.abs(error - analytic)) < 0.01 * e0


def _run_with_constant_disturbance(core, d0, seconds):
    """Ideal double integrator q'' = u / M + d0 (no gravity), integrated exactly over each period."""
    inertia = core.model.inertia(None)[0]
    q, v = np.zeros(1), np.zeros(1)
    weights = core.estimator.initial_weights()
    zero = np.zeros(1)
    errors = []
    for _ in range(int(round(seconds / core.dt))):
        weights, out = core.step(weights, q, v, zero, zero, zero)
        acceleration = out.pwm * core.torque_per_pwm / inertia + d0
        q = q + v * core.dt + 0.5 * acceleration * core.dt**2
        v = v + acceleration * core.dt
        errors.append(out.error[0])
    return np.array(errors)


def test_constant_unmodelled_acceleration_leaves_the_analytic_steady_error_without_estimator():
    d0 = 2.0  # rad/s²
    errors = _run_with_constant_disturbance(_controller(kernel="none", gravity=0.0), d0, 3.0)
    assert errors[-1] == pytest.approx(d0 / LAMBDA**2, rel=1e-3)


@pytest.mark.parametrize("kernel", ["gaussian", "laplacian", "imq"])
def test_the_estimator_removes_most_of_a_constant_unmodelled_acceleration(kernel):
    d0 = 2.0
    errors = _run_with_constant_disturbance(_controller(kernel=kernel, gravity=0.0), d0, 20.0)
    steady = np.abs(errors[-500:]).max()
    assert steady < 0.05 * d0 / LAMBDA**2


def test_pwm_is_the_torque_over_the_gain_saturated_at_the_limit():
    torque = np.array([-100.0, -4.0, 0.0, 2.0, 100.0])
    np.testing.assert_allclose(torque_to_pwm(torque, 40.0, 0.8), [-0.8, -0.1, 0.0, 0.05, 0.8])


def test_control_law_matches_the_formula_for_n_joints():
    config = ControllerConfig(joints=["a", "b", "c"], lam=[10.0, 20.0, 30.0], kernel="none",
                              nominal_mass=[1.0, 2.0, 3.0], torque_per_pwm=1e4)
    core = build_controller([config])
    q, q_dot = np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.0, -1.0])
    q_ref, qd_ref, qdd_ref = np.array([0.0, 0.1, 0.2]), np.array([0.2, 0.2, 0.2]), np.array([1.0, -1.0, 0.0])
    _, out = core.step(core.estimator.initial_weights(), q, q_dot, q_ref, qd_ref, qdd_ref)
    lam = np.array([10.0, 20.0, 30.0])
    mass = np.array([1.0, 2.0, 3.0])
    inertia = mass * 0.35**2 + 0.051
    drift = mass * 0.35 * 9.81 * np.sin(q) / inertia
    e, e_dot = q - q_ref, q_dot - qd_ref
    s = e_dot + lam * e
    np.testing.assert_allclose(out.combined_error, s)
    np.testing.assert_allclose(out.torque, inertia * (-drift + qdd_ref - lam * e_dot - lam * s))
