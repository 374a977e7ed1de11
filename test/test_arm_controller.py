"""The controller on the QArm's coupled joints: the nominal model from the URDF (`model: urdf`),
the control law through it, and the motor-side invariant for any input."""

import numpy as np
import pytest

from rbf_controller.core.config import ControllerConfig, build_controller
from rbf_controller.core.rigid_body import RigidBodyArm
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import urdf_file

ARM = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint")


def arm_config(**changes) -> ControllerConfig:
    return ControllerConfig(**{"joints": ARM, "model": "urdf", "kernel": "gaussian", **changes})


def test_the_law_uses_the_coupled_model_of_the_urdf():
    # Without the estimator the torque is the computed-torque law on the URDF's model:
    # u = M(q) (q_d'' - Λ e' - Λ s) + k - h, with the full (coupled) M.
    config = arm_config(kernel="none", **{"lam": (30.0, 20.0, 25.0, 10.0)})
    core = build_controller([config])
    arm = RigidBodyArm(urdf_file("qarm.urdf"), ARM)
    rng = np.random.default_rng(7)
    lam = np.array(config.lam)
    coupling = 0.0
    for _ in range(50):
        q = rng.uniform(arm.position_lower, arm.position_upper) * 0.9
        q_dot, q_ref, qd_ref, qdd_ref = (rng.normal(0, 1, 4) for _ in range(4))
        _, out = core.step(core.estimator.initial_weights(), q, q_dot, q_ref, qd_ref, qdd_ref)
        error, error_rate = q - q_ref, q_dot - qd_ref
        combined = error_rate + lam * error
        expected = arm.inertia(q) @ (qdd_ref - lam * error_rate - lam * combined) + arm.bias(q, q_dot)
        np.testing.assert_allclose(out.torque, expected, rtol=1e-12, atol=1e-12)
        coupling = max(coupling, np.abs(arm.inertia(q) - np.diag(np.diag(arm.inertia(q)))).max())
    assert coupling > 0.01  # [kg·m²]: the model really couples the joints


class DriftForm:
    """The arm's model without `torque`: the law takes u = M^ (-f^ + a) through CRBA and ABA."""

    coupled = True

    def __init__(self, arm: RigidBodyArm) -> None:
        self.inertia, self.drift_acceleration = arm.inertia, arm.drift_acceleration


@pytest.mark.parametrize("joints", [ARM, ("arm_joint", "base_joint", "wrist_joint", "shoulder_joint")])
def test_the_torque_form_of_the_law_is_the_drift_form(joints):
    # u = M^ a + bias^ by one inverse-dynamics pass (what the law uses for the arm) and
    # u = M^ (-f^ + a) by CRBA and ABA are the same law: over random states, weights and
    # references, in the URDF's joint order and another one.
    config = arm_config(joints=joints)
    core = build_controller([config])
    drift = build_controller([config])
    drift.model = DriftForm(core.model)
    arm = core.model
    rng = np.random.default_rng(10)
    worst = 0.0
    for _ in range(300):
        q = rng.uniform(arm.position_lower, arm.position_upper)
        q_dot = rng.uniform(-arm.velocity_limit, arm.velocity_limit)
        q_ref, qd_ref = q + rng.normal(0, 0.1, 4), q_dot + rng.normal(0, 1, 4)
        qdd_ref = rng.normal(0, 20, 4)
        weights = rng.normal(0, 30, core.estimator.initial_weights().shape)
        next_weights, out = core.step(weights, q, q_dot, q_ref, qd_ref, qdd_ref)
        drift_weights, expected = drift.step(weights, q, q_dot, q_ref, qd_ref, qdd_ref)
        worst = max(worst, np.abs(out.torque - expected.torque).max() / np.abs(expected.torque).max())
        np.testing.assert_array_equal(next_weights, drift_weights)  # the estimator does not see the form
        acceleration = rng.normal(0, 50, 4)
        np.testing.assert_allclose(arm.torque(q, q_dot, acceleration),
                                   arm.inertia(q) @ acceleration + arm.bias(q, q_dot), rtol=0,
                                   atol=1e-12 * np.abs(arm.inertia(q) @ acceleration).max())
    assert worst < 1e-10, worst


def test_one_joint_with_an_impossible_s_sends_pwm_0_on_every_joint():
    # The coupled model puts every joint's state into every joint's torque: a NaN or an s beyond
    # the bound on one joint commands nothing on all four, and no weight moves.
    core = build_controller([arm_config()])
    rng = np.random.default_rng(3)
    weights = rng.normal(0, 10, core.estimator.initial_weights().shape)
    q, zero = np.array([0.2, -0.3, 0.4, 0.1]), np.zeros(4)
    _, valid = core.step(weights, q, zero, q, zero, zero)  # e = 0, so s = q'
    assert np.abs(valid.pwm).min() > 0
    beyond = 1.01 * core.s_bound
    for joint in range(4):
        for field, value in [(1, np.nan), (0, np.nan), (2, np.nan), (3, np.nan), (1, beyond[joint]),
                             (1, -beyond[joint])]:
            inputs = [q.copy(), zero.copy(), q.copy(), zero.copy(), zero.copy()]
            inputs[field][joint] = value
            next_weights, out = core.step(weights, *inputs)
            np.testing.assert_array_equal(out.pwm, zero, err_msg=f"joint {joint}, input {field} = {value}")
            np.testing.assert_array_equal(next_weights, weights)


def test_a_subset_of_joints_locks_the_others():
    core = build_controller([arm_config(joints=("arm_joint", "shoulder_joint"))])
    assert core.model.joints == ("arm_joint", "shoulder_joint")
    assert core.model.inertia(np.zeros(2)).shape == (2, 2)


def test_bad_robot_descriptions_are_refused_naming_file_and_element(tmp_path):
    with pytest.raises(ConfigError, match=r"qarm\.urdf: no joint 'elbow'; its joints: base_joint"):
        arm_config(joints=("elbow",))
    with pytest.raises(ConfigError, match="no such file"):
        arm_config(urdf=str(tmp_path / "missing.urdf"))
    broken = tmp_path / "broken.urdf"
    broken.write_text(urdf_file("qarm.urdf").read_text().replace('<mass value="0.6"/>', '<mass value="-0.6"/>'))
    with pytest.raises(ConfigError, match=r"broken\.urdf.*upper_arm_link.*-0\.6"):
        arm_config(urdf=str(broken))
    with pytest.raises(ConfigError, match="model = 'mujoco' is not valid; allowed: single_link, urdf"):
        arm_config(model="mujoco")


def test_a_coupled_controller_is_not_stacked_with_others():
    with pytest.raises(ConfigError, match="cannot be stacked"):
        build_controller([arm_config(), arm_config()])


def test_the_single_link_default_does_not_load_a_urdf():
    config = ControllerConfig()
    assert config.model == "single_link"
    assert type(build_controller([config]).model).__name__ == "GravityLinks"
    assert ControllerConfig.from_parameters(config.as_parameters()) == config


def test_every_command_is_finite_and_within_the_limit_for_any_input():
    # The motor-side invariant with the coupled model: one NaN or huge coordinate makes M(q) and
    # the bias of every joint non-finite or huge, and still no command may leave the limit.
    limit = (0.8, 0.6, 0.7, 0.5)
    core = build_controller([arm_config(pwm_limit=limit)])
    rng = np.random.default_rng(2026)
    extremes = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 5e-324, 0.0, 1e6, -3.0, 3.0])
    weights = core.estimator.initial_weights()
    for _ in range(2000):
        inputs = [np.where(rng.random(4) < 0.3, rng.choice(extremes, 4), rng.normal(0, 2, 4)) for _ in range(5)]
        weights, out = core.step(weights, *inputs)
        assert np.isfinite(out.pwm).all(), inputs
        assert (np.abs(out.pwm) <= np.array(limit)).all(), (inputs, out.pwm)
        assert np.isfinite(weights).all()
        assert (np.linalg.norm(weights, axis=1) <= np.array(core.estimator.mu) * (1 + 1e-12)).all()
    # And it recovers: valid inputs give the same command as a fresh controller with those weights.
    q = np.array([0.1, -0.2, 0.3, 0.0])
    _, recovered = core.step(weights, q, np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4))
    _, fresh = build_controller([arm_config(pwm_limit=limit)]).step(weights, q, np.zeros(4), np.zeros(4),
                                                                    np.zeros(4), np.zeros(4))
    np.testing.assert_array_equal(recovered.pwm, fresh.pwm)
    assert np.abs(recovered.pwm).max() > 0


def test_the_nominal_armature_adds_to_the_diagonal_of_the_arm_inertia_only():
    joints = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint"]
    bare = ControllerConfig(joints=joints, model="urdf").rigid_body_model()
    geared = ControllerConfig(joints=joints, model="urdf", nominal_armature=(0.004, 0.004, 0.004, 0.002)).rigid_body_model()
    q, q_dot = np.array([0.3, -0.4, 0.5, 1.0]), np.array([0.2, -0.1, 0.3, 0.5])
    np.testing.assert_allclose(geared.inertia(q) - bare.inertia(q), np.diag([0.004, 0.004, 0.004, 0.002]), atol=1e-15)
    np.testing.assert_allclose(geared.bias(q, q_dot), bare.bias(q, q_dot), rtol=0, atol=1e-15)
    torque = np.array([1.0, -2.0, 0.5, 0.1])
    acceleration = geared.forward_dynamics(q, q_dot, torque)
    np.testing.assert_allclose(geared.inertia(q) @ acceleration + geared.bias(q, q_dot), torque, atol=1e-12)
    np.testing.assert_allclose(geared.torque(q, q_dot, acceleration), torque, atol=1e-12)  # the law's form


def test_a_nominal_armature_is_refused_for_the_single_link_model():
    with pytest.raises(ConfigError, match="nominal.armature .* applies to model urdf"):
        ControllerConfig(nominal_armature=0.01)


def test_a_run_time_change_of_a_gain_does_not_rebuild_the_model_to_validate_it(tmp_path, monkeypatch):
    """A parameter change validates the whole config again; the URDF's model, checked when the
    running config was made, is not built again for it (it was 1.0 of the 1.4 ms of a validation
    on the control thread), but is for a change it depends on (armature, an edited file)."""
    import rbf_controller.core.rigid_body as rigid_body

    built = []

    class Counted(RigidBodyArm):
        __slots__ = ()

        def __init__(self, *args, **kwargs):
            built.append(args[0])
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(rigid_body, "RigidBodyArm", Counted)
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(urdf_file("qarm.urdf").read_text())
    running = arm_config(urdf=str(urdf))
    assert len(built) == 1
    changed = ControllerConfig.from_parameters({"eta": 20.0, "lambda": 40.0}, base=running)
    assert changed.eta == (20.0,) * 4 and len(built) == 1, "a gain change rebuilt the Pinocchio model"
    ControllerConfig.from_parameters({"nominal.armature": 0.004}, base=running)
    assert len(built) == 2, "a change of what the model depends on must build it again"
    urdf.write_text(urdf.read_text().replace("<robot", "<robot_broken", 1))  # the file edited on disk
    with pytest.raises(ConfigError):
        ControllerConfig.from_parameters({"eta": 30.0}, base=running)
