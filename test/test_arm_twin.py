"""The MuJoCo twin of the 4-DOF QArm (sim_plant.arm): the physics it adds to the URDF, what the
driver reports, and the refusals of bad configurations. No ROS."""

import math

import mujoco
import numpy as np
import pytest

from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file, urdf_file
from sim_plant.arm import ArmConfig, ArmTwin
from sim_plant.joint import JointState

QARM4 = config_file("qarm4.yaml")
DRIVER_JOINTS = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint")


def _config(**overrides) -> ArmConfig:
    return ArmConfig.from_params_file(QARM4, **overrides)


def _hold(twin, pwm, seconds, state=None):
    state = state or twin.initial_state()
    for _ in range(int(round(seconds / twin.config.sample_period))):
        state = twin.step(state, np.asarray(pwm, dtype=float))
    return state


def test_the_shipped_twin_has_the_urdfs_joints_and_limits():
    twin = ArmTwin(_config())
    assert twin.config.joint_names == DRIVER_JOINTS[:4]
    np.testing.assert_allclose(twin.position_min, [-17 * math.pi / 18, -17 * math.pi / 36, -19 * math.pi / 36, -8 * math.pi / 9], atol=1e-15)
    np.testing.assert_allclose(twin.position_max, [17 * math.pi / 18, 17 * math.pi / 36, 15 * math.pi / 36, 8 * math.pi / 9], atol=1e-15)
    assert twin.model.opt.timestep == pytest.approx(0.0005)
    np.testing.assert_array_equal(twin.model.dof_armature, [0.004, 0.004, 0.004, 0.002])


def test_without_friction_and_damping_the_arm_conserves_energy():
    # RK4 with 0.5 ms steps (the shipped twin) over 5 s. The limits' constraint is switched off in
    # the compiled model: the undamped arm would reach a stop within a second from any pose, and a
    # soft limit dissipates. Measured drift: 5.8e-9 J of 3.66 J (implicitfast would drift 0.07 J).
    twin = ArmTwin(_config(damping=0.0, friction_loss=0.0))
    model = twin.model
    model.jnt_limited[:] = 0
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    data = mujoco.MjData(model)

    def energy(state):
        data.qpos[:], data.qvel[:] = state.position, state.velocity
        mujoco.mj_forward(model, data)
        assert data.nefc == 0  # no constraint acts: nothing but the rigid bodies and gravity
        return float(data.energy.sum())  # potential (gravity) + kinetic (armature included)

    state = JointState(np.array([0.3, 0.6, 0.9, 0.7]), np.array([1.0, -0.5, 0.8, 2.0]))
    initial, drift = energy(state), 0.0
    low = high = state.position
    for _ in range(2500):
        state = twin.step(state, np.zeros(4))
        drift = max(drift, abs(energy(state) - initial))
        low, high = np.minimum(low, state.position), np.maximum(high, state.position)
    print(f"energy {initial:.3f} J, drift over 5 s {drift:.1e} J")
    assert (high - low > 4.0).all()  # every joint swung through a wide range: a real test
    assert drift < 1e-7


def test_a_payload_adds_its_weight_times_the_lever_arm_to_the_gravity_torques():
    payload = 0.5
    gravity = {}
    for mass in (0.0, payload):
        model = ArmTwin(_config(payload_mass=mass)).model
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)  # q = 0, q' = 0: the bias is the gravity torque g(q)
        gravity[mass] = data.qfrc_bias.copy()
    # Hand computation at q = 0: the gripper frame is 0.45 m ahead of the shoulder axis and 0.40 m
    # ahead of the elbow's (0.05 + 0.25 + 0.15, URDF); the base axis is vertical and the wrist's
    # runs through the payload. Gravity pulls the links forward (+), so holding takes -m_p g x.
    np.testing.assert_allclose(gravity[payload] - gravity[0.0],
                               [0.0, -payload * 9.81 * 0.45, -payload * 9.81 * 0.40, 0.0], atol=1e-12)
    # and the nominal arm's own: 2.48 N·m at the shoulder (config/qarm4.yaml's comment)
    assert gravity[0.0][1] == pytest.approx(-9.81 * (0.6 * 0.025 + 0.5 * 0.175 + 0.4 * 0.375), abs=1e-12)


def test_pwm_saturates_and_nan_gives_zero_torque():
    twin = ArmTwin(_config())
    np.testing.assert_array_equal(twin.motor_torque(np.array([5.0, -3.0, np.nan, 0.5])), [10.0, -10.0, 0.0, 2.5])
    state = twin.initial_state()
    wild = twin.step(state, np.array([np.inf, -7.0, np.nan, 1.5]))
    clipped = twin.step(state, np.array([1.0, -1.0, 0.0, 1.0]))
    np.testing.assert_array_equal(wild.torque, [10.0, -10.0, 0.0, 5.0])
    np.testing.assert_array_equal(wild.position, clipped.position)
    np.testing.assert_array_equal(wild.velocity, clipped.velocity)
    np.testing.assert_array_equal(twin.measure(wild).effort, [10.0, -10.0, 0.0, 5.0])


def test_a_step_depends_on_the_state_and_the_pwm_only():
    twin = ArmTwin(_config())
    state = JointState(np.array([0.5, 0.3, -0.4, 1.0]), np.array([0.2, -0.1, 0.3, 0.5]))
    pwm = np.array([0.1, 0.4, -0.2, 0.05])
    first = twin.step(state, pwm)
    _hold(twin, [1.0, -1.0, 1.0, -1.0], 0.2)  # anything else in between (limits, friction sticking)
    again = twin.step(state, pwm)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    other = ArmTwin(_config())
    for a, b in zip(first, other.step(state, pwm)):
        np.testing.assert_array_equal(a, b)
    assert state.position[0] == 0.5  # the caller's state is not touched


def test_positions_are_reported_in_encoder_counts_and_noise_is_seeded():
    twin = ArmTwin(_config())
    state = _hold(twin, [0.3, 0.2, -0.2, 0.3], 0.3)
    counts = twin.measure(state).position / (2 * math.pi / 4096)
    np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-9)
    assert np.abs(twin.measure(state).position - state.position).max() <= math.pi / 4096 + 1e-15
    noisy = [ArmTwin(_config(position_noise_std=0.001, velocity_noise_std=0.01, noise_seed=7)) for _ in range(2)]
    readings = [[t.measure(state) for _ in range(3)] for t in noisy]
    for a, b in zip(*readings):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.velocity, b.velocity)
    assert not np.array_equal(readings[0][0].velocity, readings[0][1].velocity)


def test_damping_and_friction_bring_a_moving_arm_to_rest():
    twin = ArmTwin(_config(gravity=0.0))  # no gravity: only damping and friction act
    moving = JointState(np.zeros(4), np.array([2.0, -1.5, 1.0, 3.0]))
    state = _hold(twin, np.zeros(4), 2.0, moving)
    assert np.abs(state.velocity).max() < 1e-6
    assert (state.position > twin.position_min).all() and (state.position < twin.position_max).all()
    # friction alone stops it too (damping off), within the time F_c / I predicts (well below 2 s)
    state = _hold(ArmTwin(_config(gravity=0.0, damping=0.0)), np.zeros(4), 2.0, moving)
    assert np.abs(state.velocity).max() < 1e-6


def test_dry_friction_holds_a_torque_below_it():
    config = _config(gravity=0.0)
    twin = ArmTwin(config)
    half = 0.5 * np.array(config.friction_loss) / np.array(config.torque_per_pwm)
    state = _hold(twin, half, 1.0)
    # MuJoCo's friction is a soft constraint: it creeps, measured 0.28 mrad/s at the wrist
    # (lightest), 0.01-0.03 mrad/s elsewhere; without friction they would turn at 0.07 rad/s.
    assert np.abs(state.velocity).max() < 1e-3
    assert np.abs(state.position).max() < 1e-3


def test_the_joint_limits_hold_the_arm_in_its_range():
    twin = ArmTwin(_config())
    for pwm in (np.ones(4), -np.ones(4)):
        state, worst = twin.initial_state(), 0.0
        for _ in range(1000):  # 2 s at full torque into the stops
            state = twin.step(state, pwm)
            worst = max(worst, float(np.max(np.maximum(twin.position_min - state.position,
                                                       state.position - twin.position_max))))
        # measured: 5 mrad while hitting the stop at speed, 0.09 mrad resting against it
        assert worst < 0.01
        at_stop = twin.position_max if pwm[0] > 0 else twin.position_min
        np.testing.assert_allclose(state.position, at_stop, rtol=0, atol=2e-4)
        assert np.abs(state.velocity).max() < 1e-9
    # From home, gravity tips the shoulder onto its stop; the forearm swings down, overdamped
    # (time constant ~1 s), into the pose where its gravity torque equals dry friction.
    released = _hold(twin, np.zeros(4), 6.0)
    assert np.abs(released.velocity).max() < 1e-3
    assert (released.position >= twin.position_min - 2e-4).all() and (released.position <= twin.position_max + 2e-4).all()


def test_the_drivers_five_joints_with_the_fixed_gripper_at_zero():
    twin = ArmTwin(_config())
    measured = twin.measure(twin.step(twin.initial_state(), np.array([0.1, 0.2, 0.3, 0.4])))
    published = twin.published(measured, DRIVER_JOINTS)
    np.testing.assert_array_equal(published.effort, [1.0, 2.0, 3.0, 2.0, 0.0])
    assert published.position[4] == 0.0 and published.velocity[4] == 0.0
    reordered = twin.published(measured, ("wrist_joint", "base_joint"))
    np.testing.assert_array_equal(reordered.effort, [2.0, 1.0])
    with pytest.raises(ConfigError, match="elbow_joint"):
        twin.published(measured, ("elbow_joint",))


@pytest.mark.parametrize("overrides, words", [
    (dict(damping=-1.0), ["damping = -1", "allowed: [0, 10000]"]),
    (dict(damping=[0.1, math.nan, 0.1, 0.1]), ["damping[1] = nan", "not finite"]),
    (dict(damping=[0.1, 0.1]), ["damping has 2 entries", "4 joints"]),
    (dict(friction_loss=math.inf), ["friction_loss = inf", "not finite"]),
    (dict(torque_per_pwm=[10.0, 0.0, 10.0, 5.0]), ["torque_per_pwm[1] = 0", "allowed: [1e-06, 1e+06]"]),
    (dict(armature="big"), ["armature = 'big'", "not a number"]),
    (dict(substeps=0), ["substeps = 0", "integers [1, 1000]"]),
    (dict(integrator="leapfrog"), ["integrator = 'leapfrog'", "RK4"]),
    (dict(joint_names=["base_joint", "base_joint", "arm_joint", "wrist_joint"]), ["names a joint twice"]),
])
def test_bad_values_are_refused_naming_parameter_value_and_range(overrides, words):
    with pytest.raises(ConfigError) as refusal:
        _config(**overrides)
    for word in words:
        assert word in str(refusal.value)


def test_unknown_keys_and_missing_parameters_are_refused():
    with pytest.raises(ConfigError, match="unknown key.*viscous_friction"):
        _config(viscous_friction=0.5)
    values = dict(vars(_config()))
    del values["armature"]
    with pytest.raises(ConfigError, match="missing parameter.*armature"):
        ArmConfig.from_mapping(values)


def test_joints_not_in_the_urdf_and_homes_outside_the_limits_are_refused():
    with pytest.raises(ConfigError, match=r"joint_names: 'elbow_joint' is not a revolute joint of .*qarm.urdf; allowed: base_joint"):
        ArmTwin(_config(joint_names=["base_joint", "shoulder_joint", "elbow_joint", "wrist_joint"]))
    with pytest.raises(ConfigError, match="must list every moving joint"):
        ArmTwin(_config(joint_names=["base_joint", "shoulder_joint", "arm_joint"], damping=1.0, friction_loss=0.1,
                        armature=0.004, torque_per_pwm=10.0, home_position=0.0))
    with pytest.raises(ConfigError, match=r"home_position\[2\] = 1.5 is out of range; allowed: \[-1.65806, 1.309\]"):
        ArmTwin(_config(home_position=[0.0, 0.0, 1.5, 0.0]))


def test_a_urdf_that_does_not_load_is_refused_naming_the_file(tmp_path):
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'><joint></robot>")
    with pytest.raises(ConfigError, match=rf"urdf {broken}: MuJoCo cannot load it"):
        ArmTwin(_config(urdf=str(broken)))
    missing = tmp_path / "missing.urdf"
    with pytest.raises(ConfigError, match=rf"urdf {missing}: MuJoCo cannot load it"):
        ArmTwin(_config(urdf=str(missing)))


@pytest.mark.parametrize("edit, words", [
    (('<mass value="0.6"/>', '<mass value="-0.6"/>'), ["link upper_arm_link mass = -0.6 kg", "allowed: finite, > 0"]),
    (('<mass value="0.6"/>', '<mass value="nan"/>'), ["link upper_arm_link mass = nan kg"]),
    (('ixx="0.00625"', 'ixx="0"'), ["link upper_arm_link", "ixx, iyy, izz = 0, 0.00625, 0.00025"]),
    (('lower="-1.4835298641951802"', 'lower="1.6"'), ["joint shoulder_joint limits [1.6, 1.48353]; allowed: finite, lower < upper"]),
    (('lower="-1.4835298641951802"', 'lower="nan"'), ["joint shoulder_joint limits [nan, 1.48353]"]),
])
def test_urdf_masses_and_limits_that_are_not_finite_and_positive_are_refused(tmp_path, monkeypatch, edit, words):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning about a NaN to MUJOCO_LOG.TXT here
    text = urdf_file("qarm.urdf").read_text()
    assert edit[0] in text
    edited = tmp_path / "edited.urdf"
    edited.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError) as refusal:
        ArmTwin(_config(urdf=str(edited)))
    assert str(refusal.value).startswith(f"urdf {edited}: ")
    for word in words:
        assert word in str(refusal.value)
