"""Feedback-linearising tracking law with the RBF estimate of the model error (spec section 1).

    e  = q - q_d,  e' = q' - q_d',  s = e' + Λ e            [rad], [rad/s], [rad/s]
    u  = M^ ( -f^ - d^ + q_d'' - Λ e' - Λ s )                [N·m]
    PWM = clip(u / k_pwm, -PWM_max, PWM_max)                  [-], k_pwm [N·m per unit duty]

With a perfect model and d^ = d the closed loop is s' + Λ s = d - d^ = 0. Everything is per
joint: arrays have shape (n_joints,), Λ is the diagonal as a vector.

`ControllerCore` is the whole controller of one sample: it takes the explicit weight state and
returns the next one, so the same code serves the ROS node, the offline study and the tests.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .estimator import RBFEstimator


class ControlStep(NamedTuple):
    """What one control sample computed; every field has shape (n_joints,)."""

    error: np.ndarray  # e [rad]
    error_rate: np.ndarray  # e' [rad/s]
    combined_error: np.ndarray  # s [rad/s]
    disturbance_estimate: np.ndarray  # d^ [rad/s²]
    weight_norm: np.ndarray  # ‖w‖ after this sample's adaptation [rad/s²]
    torque: np.ndarray  # u before saturation [N·m]
    pwm: np.ndarray  # saturated duty cycle [-]


def control_torque(model, lam, q, q_dot, qdd_ref, error_rate, combined_error, disturbance_estimate):
    """u = M^ (-f^ - d^ + q_d'' - Λ e' - Λ s) [N·m], shape (n_joints,).

    `model` provides inertia(q) (diagonal (n,) or full (n, n)) and drift_acceleration(q, q').
    """
    desired_acceleration = (
        qdd_ref - model.drift_acceleration(q, q_dot) - disturbance_estimate - lam * (error_rate + combined_error)
    )
    inertia = model.inertia(q)
    return inertia * desired_acceleration if inertia.ndim == 1 else inertia @ desired_acceleration


def torque_to_pwm(torque, torque_per_pwm, pwm_limit):
    """Signed duty cycle for `torque` [N·m]: u / k_pwm saturated to ±pwm_limit."""
    # minimum/maximum rather than np.clip: the same result at half the cost on small arrays.
    return np.minimum(np.maximum(torque / torque_per_pwm, -pwm_limit), pwm_limit)


class ControllerCore:
    """Estimator + control law for n joints at a fixed sample period.

    model: nominal model (M^, f^); lam: Λ diagonal [1/s], shape (n,); torque_per_pwm [N·m],
    pwm_limit [-] in (0, 1], shape (n,) or scalar; estimator: RBFEstimator; dt: sample period [s].
    """

    def __init__(self, model, lam, torque_per_pwm, pwm_limit, estimator: RBFEstimator, dt: float) -> None:
        self.model = model
        self.lam = np.asarray(lam, dtype=float)
        self.torque_per_pwm = np.asarray(torque_per_pwm, dtype=float)
        self.pwm_limit = np.asarray(pwm_limit, dtype=float)
        self.estimator = estimator
        self.dt = float(dt)

    def step(self, weights, q, q_dot, q_ref, qd_ref, qdd_ref, dt: float | None = None) -> tuple[np.ndarray, ControlStep]:
        """One sample: returns (weights for the next sample, what was computed now).

        d^ uses the current weights; the weights then adapt with this sample's s and φ over
        `dt` [s] (default: the nominal period; the node passes the measured interval), so the
        update takes effect at the next sample, as a causal discrete implementation must.
        """
        error = q - q_ref
        error_rate = q_dot - qd_ref
        combined_error = error_rate + self.lam * error
        phi = self.estimator.features(combined_error)
        disturbance_estimate = self.estimator.estimate(weights, phi)
        torque = control_torque(self.model, self.lam, q, q_dot, qdd_ref, error_rate, combined_error,
                                disturbance_estimate)
        pwm = torque_to_pwm(torque, self.torque_per_pwm, self.pwm_limit)
        next_weights, weight_norm = self.estimator.adapt(weights, combined_error, phi, self.dt if dt is None else dt)
        return next_weights, ControlStep(error, error_rate, combined_error, disturbance_estimate, weight_norm,
                                         torque, pwm)
