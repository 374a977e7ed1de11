"""core.rigid_body: the nominal model of a URDF arm by Pinocchio — agreement with Pinocchio used
directly, joint subsets and their order, the single link of core.model, the computed-torque law's
analytic error decay on the exact model, and every refusal of a bad file."""


import numpy as np
import pinocchio as pin
import pytest

from rbf_controller.core.control_law import ControllerCore
from rbf_controller.core.estimator import RBFEstimator
from rbf_controller.core.model import GravityLinks, LinkParameters
from rbf_controller.core.rigid_body import RigidBodyArm
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import urdf_file

URDF = urdf_file("qarm.urdf")
QARM = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint")


@pytest.fixture(scope="module")
def arm():
    return RigidBodyArm(URDF, QARM)


@pytest.fixture(scope="module")
def direct():
    model = pin.buildModelFromUrdf(str(URDF))
    return model, model.createData()


def random_states(arm, count, seed=20261217):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        q = rng.uniform(arm.position_lower, arm.position_upper)
        yield q, rng.uniform(-3.0, 3.0, arm.n_joints), rng.uniform(-5.0, 5.0, arm.n_joints)


def symmetric_crba(model, data, q):
    upper = np.triu(pin.crba(model, data, q))
    return upper + np.triu(upper, 1).T


def test_the_whole_arm_is_pinocchio_used_directly(arm, direct):
    model, data = direct
    for q, q_dot, torque in random_states(arm, 200):
        np.testing.assert_array_equal(arm.inertia(q), symmetric_crba(model, data, q))
        np.testing.assert_array_equal(arm.bias(q, q_dot), pin.rnea(model, data, q, q_dot, np.zeros(4)))
        np.testing.assert_array_equal(arm.gravity(q), pin.computeGeneralizedGravity(model, data, q))
        np.testing.assert_array_equal(arm.forward_dynamics(q, q_dot, torque), pin.aba(model, data, q, q_dot, torque))
        np.testing.assert_array_equal(arm.drift_acceleration(q, q_dot), pin.aba(model, data, q, q_dot, np.zeros(4)))
    np.testing.assert_array_equal(arm.position_lower, model.lowerPositionLimit)
    np.testing.assert_array_equal(arm.position_upper, model.upperPositionLimit)
    np.testing.assert_array_equal(arm.velocity_limit, model.velocityLimit)
    np.testing.assert_array_equal(arm.effort_limit, model.effortLimit)


def test_the_three_algorithms_describe_one_model(arm):
    # u = M q'' + bias inverts ABA; M is symmetric positive definite; bias(q, 0) is gravity.
    for q, q_dot, acceleration in random_states(arm, 100):
        inertia = arm.inertia(q)
        np.testing.assert_array_equal(inertia, inertia.T)
        assert np.linalg.eigvalsh(inertia)[0] > 0
        torque = inertia @ acceleration + arm.bias(q, q_dot)
        np.testing.assert_allclose(arm.forward_dynamics(q, q_dot, torque), acceleration, rtol=0, atol=1e-10)
        np.testing.assert_allclose(arm.bias(q, np.zeros(4)), arm.gravity(q), rtol=0, atol=1e-14)


def test_the_controllers_joint_order_permutes_every_output(arm):
    order = ("wrist_joint", "arm_joint", "base_joint", "shoulder_joint")
    shuffled = RigidBodyArm(URDF, order)
    index = [QARM.index(name) for name in order]
    for q, q_dot, torque in random_states(arm, 50):
        np.testing.assert_array_equal(shuffled.inertia(q[index]), arm.inertia(q)[np.ix_(index, index)])
        np.testing.assert_array_equal(shuffled.bias(q[index], q_dot[index]), arm.bias(q, q_dot)[index])
        np.testing.assert_array_equal(shuffled.gravity(q[index]), arm.gravity(q)[index])
        np.testing.assert_allclose(shuffled.forward_dynamics(q[index], q_dot[index], torque[index]),
                                   arm.forward_dynamics(q, q_dot, torque)[index], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(shuffled.position_lower, arm.position_lower[index])
    np.testing.assert_array_equal(shuffled.position_upper, arm.position_upper[index])


def test_one_joint_with_the_others_locked_is_that_entry_of_the_whole_arm(arm):
    shoulder = RigidBodyArm(URDF, ["shoulder_joint"])
    assert shoulder.locked_positions == {"base_joint": 0.0, "arm_joint": 0.0, "wrist_joint": 0.0}
    for q_shoulder in np.linspace(-1.4, 1.4, 15):
        q = np.array([0.0, q_shoulder, 0.0, 0.0])
        assert shoulder.inertia(np.array([q_shoulder])).shape == (1, 1)
        np.testing.assert_allclose(shoulder.inertia(np.array([q_shoulder])), [[arm.inertia(q)[1, 1]]], rtol=1e-14, atol=0)
        np.testing.assert_allclose(shoulder.gravity(np.array([q_shoulder])), [arm.gravity(q)[1]], rtol=0, atol=1e-14)
    assert shoulder.position_lower.tolist() == [arm.position_lower[1]]


def test_a_subset_with_locked_joints_away_from_zero_is_the_whole_arm_held_there(arm):
    # The locked joints do not move: the subset's M and bias are the whole arm's rows and columns
    # of the controlled joints, at the locked positions, with the locked rates zero.
    locked = {"base_joint": 0.7, "arm_joint": -0.9}
    pair = RigidBodyArm(URDF, ["wrist_joint", "shoulder_joint"], locked_positions=locked)
    index = [3, 1]
    for q, q_dot, _ in random_states(arm, 50):
        q[0], q[2] = locked["base_joint"], locked["arm_joint"]
        q_dot[0] = q_dot[2] = 0.0
        np.testing.assert_allclose(pair.inertia(q[index]), arm.inertia(q)[np.ix_(index, index)], rtol=0, atol=1e-14)
        np.testing.assert_allclose(pair.bias(q[index], q_dot[index]), arm.bias(q, q_dot)[index], rtol=0, atol=1e-13)
        np.testing.assert_allclose(pair.gravity(q[index]), arm.gravity(q)[index], rtol=0, atol=1e-14)


SINGLE_LINK = """<?xml version="1.0"?>
<robot name="link">
  <link name="base"/>
  <joint name="shoulder_joint" type="revolute">
    <parent link="base"/><child link="arm"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" effort="40" velocity="5"/>
  </joint>
  <link name="arm">
    <inertial>
      <origin xyz="0 0 {r!r}"/>
      <mass value="{m!r}"/>
      <inertia ixx="{i!r}" ixy="0" ixz="0" iyy="{i!r}" iyz="0" izz="0.001"/>
    </inertial>
  </link>
</robot>
"""


def test_one_link_is_the_projects_gravity_link(tmp_path):
    # The study's link (config/plant.yaml): upright at q = 0, rotating about +y, its centre of mass
    # r along the link (+z at q = 0). The URDF angle is the project's q; bias = -(h - k).
    parameters = LinkParameters(mass=5.0, com_distance=0.35, link_length=0.7, inertia=0.051, gravity=9.81)
    path = tmp_path / "link.urdf"
    path.write_text(SINGLE_LINK.format(m=parameters.mass, r=parameters.com_distance, i=parameters.inertia))
    link = RigidBodyArm(path, ["shoulder_joint"], gravity=parameters.gravity)
    nominal = GravityLinks([parameters])
    assert link.inertia(np.zeros(1)) == pytest.approx(5.0 * 0.35**2 + 0.051, rel=1e-15)
    for q in np.linspace(-1.5, 1.5, 31):
        q, q_dot = np.array([q]), np.array([2.0 * q])
        np.testing.assert_allclose(link.inertia(q), nominal.inertia(q)[:, None], rtol=1e-15)
        np.testing.assert_allclose(link.gravity(q), -nominal.external_torque(q, q_dot), rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(link.bias(q, q_dot), link.gravity(q), rtol=0, atol=1e-15)  # no Coriolis
        np.testing.assert_allclose(link.drift_acceleration(q, q_dot), nominal.drift_acceleration(q, q_dot),
                                   rtol=1e-14, atol=1e-15)


def reference(t):
    """Each QArm joint its own wave inside its limits: q_d [rad], q_d' [rad/s], q_d'' [rad/s²]."""
    centre = np.array([0.2, -0.3, 0.1, 0.5])
    amplitude = np.array([1.0, 0.6, 0.5, 1.5])
    omega = np.array([1.3, 2.1, 2.9, 3.7])
    phase = np.array([0.0, 0.8, 1.6, 2.4])
    angle = omega * t + phase
    return (centre + amplitude * np.sin(angle), amplitude * omega * np.cos(angle),
            -amplitude * omega**2 * np.sin(angle))


LAM = np.array([6.0, 10.0, 8.0, 12.0])  # Λ [1/s]
E0 = np.array([0.15, -0.2, 0.1, -0.3])  # e(0) [rad]
E0_RATE = np.array([-0.5, 0.8, 0.0, 1.0])  # e'(0) [rad/s]


def closed_loop_error(arm, step, duration, bias):
    """RK4 on the exact dynamics under u = M (q_d'' - Λ e' - Λ s) + bias(q, q'), in continuous time.

    Returns (t, e(t) - analytic e(t)) at every step; t shape (k,), deviation shape (k, 4).
    """
    def acceleration(t, q, q_dot):
        q_ref, qd_ref, qdd_ref = reference(t)
        error, error_rate = q - q_ref, q_dot - qd_ref
        torque = arm.inertia(q) @ (qdd_ref - LAM * error_rate - LAM * (error_rate + LAM * error)) + bias(q, q_dot)
        return arm.forward_dynamics(q, q_dot, torque)

    q_ref, qd_ref, _ = reference(0.0)
    q, q_dot = q_ref + E0, qd_ref + E0_RATE
    steps = round(duration / step)
    times, deviations = np.arange(1, steps + 1) * step, np.empty((steps, 4))
    for k in range(steps):
        t = k * step
        k1q, k1v = q_dot, acceleration(t, q, q_dot)
        k2q, k2v = q_dot + 0.5 * step * k1v, acceleration(t + 0.5 * step, q + 0.5 * step * k1q, q_dot + 0.5 * step * k1v)
        k3q, k3v = q_dot + 0.5 * step * k2v, acceleration(t + 0.5 * step, q + 0.5 * step * k2q, q_dot + 0.5 * step * k2v)
        k4q, k4v = q_dot + step * k3v, acceleration(t + step, q + step * k3q, q_dot + step * k3v)
        q = q + step / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        q_dot = q_dot + step / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        deviations[k] = q - reference(times[k])[0]
    analytic = (E0 + (E0_RATE + LAM * E0) * times[:, None]) * np.exp(-LAM * times[:, None])
    return times, deviations - analytic


def test_computed_torque_on_the_exact_model_decays_each_joints_error_as_the_analytic_curve(arm):
    # e'' + 2Λe' + Λ²e = 0 per joint, so e_i(t) = (e_i0 + (e_i0' + λ_i e_i0) t) exp(-λ_i t): the
    # coupling through M(q) and C(q, q') q' cancels exactly. What the comparison sees is RK4's
    # truncation error, O(step⁴): 4e-11 rad at step 1 ms and λ = 12 (bound 1e-10 rad), 16 times
    # less at 0.5 ms. Richardson's extrapolation removes that step⁴ term; what is left is the
    # model's part, and it is rounding: ~1e-16 relative over 1500 steps of |q| <= 2 rad. A torque
    # error δ would leave e ≈ δ / (M λ²) beside it: 3e-11 rad at the wrist for δ = 1e-12 N·m.
    times, coarse = closed_loop_error(arm, 1e-3, 1.5, arm.bias)
    fine_times, fine = closed_loop_error(arm, 5e-4, 1.5, arm.bias)
    fine = fine[1::2]  # at the coarse run's times
    np.testing.assert_allclose(fine_times[1::2], times, rtol=0, atol=1e-12)
    extrapolated = fine - (coarse - fine) / 15.0
    worst = [np.abs(deviation).max(axis=0) for deviation in (coarse, fine, extrapolated)]
    print("|e - analytic| per joint [rad], step 1 ms, 0.5 ms, extrapolated:", *worst)
    assert (worst[0] < 1e-10).all()
    assert (worst[1] < worst[0] / 12).all()  # 4th order: 16x
    assert (worst[2] < 1e-13).all()


def test_the_analytic_decay_check_sees_a_missing_coriolis_term(arm):
    # With gravity in place of the whole bias, the velocity-product torques are left uncancelled:
    # the deviation is orders of magnitude above the integrator's.
    _, deviation = closed_loop_error(arm, 1e-3, 1.5, lambda q, q_dot: arm.gravity(q))
    assert np.abs(deviation).max() > 1e-5


def test_the_controller_core_takes_it_as_its_nominal_model(arm):
    # u = M^ (-f^ - d^ + q_d'' - Λ e' - Λ s) with f^ = -M^-1 bias^ and no estimator is the
    # computed-torque law u = M^ (q_d'' - Λ e' - Λ s) + bias^.
    estimator = RBFEstimator(["none"] * 4, [5] * 4, [1.0] * 4, [1.0] * 4, [1.0] * 4, [1.0] * 4)
    core = ControllerCore(arm, LAM, np.full(4, 40.0), 1.0, estimator, 0.002)
    for t, (q, q_dot, _) in zip(np.linspace(0.0, 2.0, 50), random_states(arm, 50)):
        q_ref, qd_ref, qdd_ref = reference(t)
        _, step = core.step(estimator.initial_weights(), q, q_dot, q_ref, qd_ref, qdd_ref)
        error, error_rate = q - q_ref, q_dot - qd_ref
        computed_torque = arm.inertia(q) @ (qdd_ref - LAM * error_rate - LAM * (error_rate + LAM * error)) + arm.bias(q, q_dot)
        np.testing.assert_allclose(step.torque, computed_torque, rtol=0, atol=1e-12)


def test_the_model_is_frozen(arm):
    with pytest.raises(AttributeError):
        arm.joints = ("base_joint",)
    with pytest.raises(ValueError):
        arm.position_upper[0] = 10.0
    with pytest.raises(TypeError):
        arm.locked_positions["base_joint"] = 1.0
    assert "qarm.urdf" in repr(arm)


def broken(tmp_path, old, new, name="broken.urdf"):
    """The QArm's URDF with `old` replaced by `new` (exactly once), written to tmp_path."""
    text = URDF.read_text()
    assert text.count(old) == 1, old
    path = tmp_path / name
    path.write_text(text.replace(old, new))
    return path


# (what is replaced, by what, what the one-line refusal names besides the file)
BROKEN_FILES = {
    "limit not finite": ('lower="-1.6580627893946132"', 'lower="nan"', ['joint "arm_joint"', "lower", "nan"]),
    "limit not a number": ('upper="1.3089969389957472"', 'upper="75deg"', ['joint "arm_joint"', "upper", "75deg"]),
    "lower above upper": ('lower="-1.6580627893946132"', 'lower="1.4"', ['joint "arm_joint"', "lower = 1.4", "upper = 1.309"]),
    "no limit": ('<limit lower="-2.792526803190927" upper="2.792526803190927" effort="5" velocity="6.0"/>', "",
                 ['name="wrist_joint"', "no <limit>"]),
    "negative velocity limit": ('effort="5" velocity="6.0"', 'effort="5" velocity="-6.0"', ['joint "wrist_joint"', "velocity = -6"]),
    "no velocity limit": ('effort="5" velocity="6.0"', 'effort="5"', ['joint "wrist_joint"', 'effort="5">', "has no velocity"]),
    "zero mass": ('<mass value="0.6"/>', '<mass value="0"/>', ['link "upper_arm_link"', "mass = 0 kg", "> 0"]),
    "negative mass": ('<mass value="0.6"/>', '<mass value="-0.6"/>', ['link "upper_arm_link"', "mass = -0.6 kg"]),
    "mass not finite": ('<mass value="0.6"/>', '<mass value="inf"/>', ['link "upper_arm_link"', "value = 'inf'"]),
    "no mass": ('<mass value="0.6"/>', "", ['link "upper_arm_link"', "no <mass>"]),
    "inertia not positive definite": ('ixx="0.00625" ixy="0" ixz="0" iyy="0.00625"', 'ixx="0.00625" ixy="0.01" ixz="0" iyy="0.00625"',
                                      ['link "upper_arm_link"', 'ixy="0.01"', "not positive definite"]),
    "inertia zero": ('iyy="0.00087" iyz="0" izz="0.00087"', 'iyy="0" iyz="0" izz="0.00087"', ['link "wrist_link"', 'iyy="0"']),
    "inertia no rigid body has": ('ixx="0.00024" ixy="0" ixz="0" iyy="0.00087" iyz="0" izz="0.00087"',
                                  'ixx="0.002" ixy="0" ixz="0" iyy="0.00087" iyz="0" izz="0.00087"',
                                  ['link "wrist_link"', 'ixx="0.002"', "violate I1 + I2 >= I3"]),
    "two joints of one name": ('<joint name="arm_joint" type="revolute">', '<joint name="shoulder_joint" type="revolute">',
                               ["two joints named 'shoulder_joint'"]),
    "inertia not finite": ('izz="0.0012"', 'izz="nan"', ['link "yaw_link"', "izz", "nan"]),
    "no such parent link": ('<parent link="forearm_link"/>', '<parent link="fore_arm"/>', ['joint "wrist_joint"', "fore_arm", "forearm_link"]),
    "origin not finite": ('<origin xyz="0.05 0 0.35" rpy="0 0 0"/>', '<origin xyz="0.05 0 inf" rpy="0 0 0"/>',
                          ['joint "arm_joint"', "xyz", "0.05 0 inf"]),
    "zero axis": ('<axis xyz="1 0 0"/>', '<axis xyz="0 0 0"/>', ['joint "wrist_joint"', 'xyz="0 0 0"', "zero"]),
    "not xml": ("</robot>", "</robt>", ["not XML", "line"]),
}


@pytest.mark.parametrize("case", BROKEN_FILES)
def test_a_broken_file_is_refused_in_one_line_naming_the_file_the_element_and_the_value(tmp_path, case):
    old, new, named = BROKEN_FILES[case]
    path = broken(tmp_path, old, new)
    with pytest.raises(ConfigError) as refusal:
        RigidBodyArm(path, QARM)
    message = str(refusal.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    for part in named:
        assert part in message, (part, message)


def test_a_missing_file_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"qarm_v2\.urdf: no such file"):
        RigidBodyArm(tmp_path / "qarm_v2.urdf", QARM)


def test_a_file_that_is_not_a_robot_is_refused(tmp_path):
    path = tmp_path / "scene.urdf"
    path.write_text("<mujoco/>")
    with pytest.raises(ConfigError, match=r"scene\.urdf: the root element is <mujoco>, not <robot>"):
        RigidBodyArm(path, QARM)


def test_a_joint_not_in_the_file_is_refused_naming_those_that_are():
    with pytest.raises(ConfigError) as refusal:
        RigidBodyArm(URDF, ["base_joint", "elbow_joint"])
    message = str(refusal.value)
    assert "no joint 'elbow_joint'" in message
    assert "base_joint (revolute), shoulder_joint (revolute), arm_joint (revolute), wrist_joint (revolute), " \
           "gripper_joint (fixed)" in message


def test_a_joint_that_is_not_revolute_is_refused():
    with pytest.raises(ConfigError, match=r'<joint name="gripper_joint" type="fixed"> is not revolute'):
        RigidBodyArm(URDF, ["shoulder_joint", "gripper_joint"])


def test_a_continuous_joint_is_refused_as_controlled_and_locked_at_an_angle(tmp_path):
    path = broken(tmp_path, '<joint name="base_joint" type="revolute">', '<joint name="base_joint" type="continuous">')
    with pytest.raises(ConfigError, match=r'type="continuous"> is not revolute'):
        RigidBodyArm(path, QARM)
    # Locked, Pinocchio's (cos, sin) coordinate takes the angle: the same as the revolute base there.
    spinning = RigidBodyArm(path, QARM[1:], locked_positions={"base_joint": 2.0})
    revolute = RigidBodyArm(URDF, QARM[1:], locked_positions={"base_joint": 2.0})
    q = np.array([0.4, -0.5, 0.6])
    np.testing.assert_allclose(spinning.inertia(q), revolute.inertia(q), rtol=0, atol=1e-15)
    np.testing.assert_allclose(spinning.gravity(q), revolute.gravity(q), rtol=0, atol=1e-15)


@pytest.mark.parametrize("joints, locked, gravity, named", [
    ([], None, 9.81, "joints = [] is empty"),
    ("shoulder_joint", None, 9.81, "joints = 'shoulder_joint' is a string"),
    (["base_joint", "base_joint"], None, 9.81, "names a joint twice"),
    (["shoulder_joint"], {"arm_joint": 2.0}, 9.81, "locked joint 'arm_joint' at 2 is outside its limits [-1.65806, 1.309]"),
    (["shoulder_joint"], {"arm_joint": float("nan")}, 9.81, "locked_positions['arm_joint'] = nan is not finite"),
    (["shoulder_joint"], {"shoulder_joint": 0.1}, 9.81, "locked_positions names 'shoulder_joint'"),
    (["shoulder_joint"], {"elbow": 0.1}, 9.81, "locked_positions names 'elbow'"),
    (QARM, None, -9.81, "gravity = -9.81 is out of range"),
])
def test_bad_joints_locks_or_gravity_are_refused(joints, locked, gravity, named):
    with pytest.raises(ConfigError) as refusal:
        RigidBodyArm(URDF, joints, locked_positions=locked, gravity=gravity)
    assert named in str(refusal.value)
