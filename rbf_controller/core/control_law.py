"""Feedback-linearising tracking law with the RBF estimate of the model error (doc/method.md).

    e  = q - q_d,  e' = q' - q_d',  s = e' + Λ e            [rad], [rad/s], [rad/s]
    u  = M^ ( -f^ - d^ + q_d'' - Λ e' - Λ s )                [N·m]
    PWM = clip(u / k_pwm, -PWM_max, PWM_max)                  [-], k_pwm [N·m per unit duty]

With a perfect model and d^ = d the closed loop is s' + Λ s = d - d^ = 0. Everything is per
joint: arrays have shape (n_joints,), Λ is the diagonal as a vector.

The nominal model gives u in one of two forms (`control_torque`). A model with
`torque(q, q', a)` = M^(q) a + bias^(q, q') [N·m] (inverse dynamics, bias^ = k^ - h^: the coupled
arm, `rigid_body.RigidBodyArm`, one RNEA pass) is used as

    u = torque(q, q', q_d'' - d^ - Λ e' - Λ s) = M^ (q_d'' - d^ - Λ e' - Λ s) + bias^,

the same law since M^ f^ = h^ - k^ = -bias^. Any other model gives inertia(q) (the diagonal,
shape (n,), or the full (n, n)) and drift_acceleration(q, q') = f^ [rad/s²], and u = M^ (-f^ + ...)
is computed as written above (the study's single link, `model.GravityLinks`, whose numbers the
tests pin).

`ControllerCore` is the whole controller of one sample: it takes the explicit weight state and
returns the next one, so the same code serves the ROS node, the offline study and the tests.

It is the law's one definition: the nodes run it for any number of joints, the offline study's
numpy bank too, and its only other form is the study's compiled loop (`study.compiled_loop`,
bit for bit; its docstring gives the figures of why the single link has no scalar copy here).

Total for any float64 input. For inputs inside the joint's bounds (|q|, |q_d| ≤ max_position,
|q'|, |q_d'| ≤ max_velocity) |s| ≤ 2·max_velocity + 2·λ·max_position; a joint whose s is beyond that,
or NaN, measured nothing real: it gets PWM 0 and its weights do not move (what the node does for
a refused JointState, here as the core's own guarantee). A dt that is NaN, negative or above
`MAX_STEP_DT` adapts nothing. Whatever else happens inside (an infinite reference acceleration),
`torque_to_pwm` saturates ±inf and turns NaN into 0, so the command is always finite and within
±pwm_limit, and the weights stay finite in their ball: a valid input afterwards is controlled as
by a controller that never saw the bad one.

The limit guard, independent of the reference: a joint beyond its guard position (its joint limit
less the margin, `position_guard`) that the law commands further outward gets PWM 0, and its
weights do not move (the loop is open there: what the joint does is not the law's doing). Inward
commands pass, so a joint in the margin is always driven back; `limit_guard` marks the joints cut.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rbf_controller.core.estimator import RBFEstimator

MAX_STEP_DT = 1.0  # [s] the longest interval one adaptation step may integrate over


class ControlStep(NamedTuple):
    """What one control sample computed; every field has shape (n_joints,)."""

    error: np.ndarray  # e [rad]
    error_rate: np.ndarray  # e' [rad/s]
    combined_error: np.ndarray  # s [rad/s]
    disturbance_estimate: np.ndarray  # d^ [rad/s²]
    weight_norm: np.ndarray  # ‖w‖ after this sample's adaptation [rad/s²]
    torque: np.ndarray  # u before saturation [N·m]
    pwm: np.ndarray  # saturated duty cycle [-]
    limit_guard: np.ndarray  # 1.0 where the limit guard cut an outward command to PWM 0, else 0.0 [-]


def control_torque(model, lam, q, q_dot, qdd_ref, error_rate, combined_error, disturbance_estimate):
    """u = M^ (-f^ - d^ + q_d'' - Λ e' - Λ s) [N·m], shape (n_joints,).

    `model` provides either torque(q, q', a) = M^ a + bias^ [N·m], called with
    a = q_d'' - d^ - Λ e' - Λ s [rad/s²], or inertia(q) (diagonal (n,) or full (n, n)) and
    drift_acceleration(q, q') (module docstring).
    """
    torque = getattr(model, "torque", None)
    if torque is not None:
        return torque(q, q_dot, qdd_ref - disturbance_estimate - lam * (error_rate + combined_error))
    # Unchanged from before the torque form, operation for operation: the single link's numbers.
    desired_acceleration = (
        qdd_ref - model.drift_acceleration(q, q_dot) - disturbance_estimate - lam * (error_rate + combined_error)
    )
    inertia = model.inertia(q)
    return inertia * desired_acceleration if inertia.ndim == 1 else inertia @ desired_acceleration


def torque_to_pwm(torque, torque_per_pwm, pwm_limit):
    """Signed duty cycle for `torque` [N·m]: u / k_pwm saturated to ±pwm_limit; 0 where u is NaN.

    The motor-side invariant lives here, at the last operation before the wire: whatever the
    inputs were, the duty cycle is finite and within ±pwm_limit (±inf saturates, NaN is no torque).
    """
    return _saturated_pwm(torque, torque_per_pwm, -pwm_limit, pwm_limit)


def _saturated_pwm(torque, torque_per_pwm, lowest, highest):
    """torque_to_pwm with the bounds given, so a controller negates its limit once, not per sample."""
    # minimum/maximum rather than np.clip: the same result at half the cost on small arrays.
    pwm = np.minimum(np.maximum(torque / torque_per_pwm, lowest), highest)
    if np.count_nonzero(pwm != pwm):  # NaN; maximum/minimum propagate it
        pwm = np.nan_to_num(pwm, nan=0.0)
    return pwm


class ControllerCore:
    """Estimator + control law for n joints at a fixed sample period.

    model: nominal model (torque, or M^ and f^: `control_torque`; `coupled`: whether a joint's
    torque depends on the other joints' state, so that one joint's impossible s sends PWM 0 on all
    of them); lam: Λ diagonal [1/s], shape (n,); torque_per_pwm [N·m],
    pwm_limit [-] in (0, 1], shape (n,) or scalar; estimator: RBFEstimator; dt: sample period [s];
    max_position [rad], max_velocity [rad/s]: the input bounds, shape (n,), that bound s (see the
    module docstring; None: unbounded, only NaN is refused). position_guard: (low, high) [rad],
    shape (n,) each: the limit guard's positions, the joint limits less the margin (module
    docstring; None: no guard).
    """

    def __init__(self, model, lam, torque_per_pwm, pwm_limit, estimator: RBFEstimator, dt: float,
                 max_position=None, max_velocity=None, position_guard=None) -> None:
        self.model = model
        self.lam = np.asarray(lam, dtype=float)
        self.s_bound = (np.full(self.lam.shape, np.inf) if max_position is None else
                        2.0 * np.asarray(max_velocity, dtype=float) + 2.0 * self.lam * np.asarray(max_position, dtype=float))
        self.torque_per_pwm = np.asarray(torque_per_pwm, dtype=float)
        self.pwm_limit = np.asarray(pwm_limit, dtype=float)
        self._lowest_pwm = -self.pwm_limit
        self.estimator = estimator
        self.dt = float(dt)
        low, high = (-np.inf, np.inf) if position_guard is None else position_guard
        self.guard_low = np.broadcast_to(np.asarray(low, dtype=float), self.lam.shape).copy()
        self.guard_high = np.broadcast_to(np.asarray(high, dtype=float), self.lam.shape).copy()
        self._unguarded = np.zeros(self.lam.shape)
        self._unguarded.flags.writeable = False  # returned by every step that cuts nothing: shared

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
        pwm = _saturated_pwm(torque, self.torque_per_pwm, self._lowest_pwm, self.pwm_limit)
        dt = self.dt if dt is None else dt
        if not 0.0 <= dt <= MAX_STEP_DT:  # NaN fails too
            dt = 0.0
        adapted_error = combined_error
        limit_guard = self._unguarded
        # One count for the common case, no joint in its margin (NaN compares False: the s check's).
        if np.count_nonzero((q > self.guard_high) | (q < self.guard_low)):
            outward = ((q > self.guard_high) & (pwm > 0.0)) | ((q < self.guard_low) & (pwm < 0.0))
            if np.count_nonzero(outward):
                pwm = np.where(outward, 0.0, pwm)
                adapted_error = np.where(outward, 0.0, combined_error)
                limit_guard = outward.astype(float)
        bounded = np.abs(combined_error) <= self.s_bound  # NaN compares False
        # One count for both questions (ndarray.all costs as much as the comparison).
        if np.count_nonzero(bounded) != len(bounded):
            if self.model.coupled:
                bounded[:] = False  # every joint's torque came through M(q) and k(q, q') of that state
            pwm = np.where(bounded, pwm, 0.0)
            adapted_error = np.where(bounded, adapted_error, 0.0)  # s = 0: no adaptation
        next_weights, weight_norm = self.estimator.adapt(weights, adapted_error, phi, dt)
        return next_weights, ControlStep(error, error_rate, combined_error, disturbance_estimate, weight_norm,
                                         torque, pwm, limit_guard)
