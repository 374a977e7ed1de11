"""The QArm's robot description: what the driver publishes, the published kinematics and limits,
and two independent rigid-body engines (Pinocchio, MuJoCo) that read the same file as it is and
agree on its dynamics."""

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from rbf_controller.paths import urdf_file

URDF = urdf_file("qarm.urdf")
CONTROLLED = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint")
PUBLISHED_LIMITS = {  # [rad]: base ±170°, shoulder ±85°, elbow -95°..+75°, wrist ±160°
    "base_joint": (-17 * math.pi / 18, 17 * math.pi / 18),
    "shoulder_joint": (-17 * math.pi / 36, 17 * math.pi / 36),
    "arm_joint": (-19 * math.pi / 36, 15 * math.pi / 36),
    "wrist_joint": (-8 * math.pi / 9, 8 * math.pi / 9),
}


@pytest.fixture(scope="module")
def pinocchio_model():
    model = pin.buildModelFromUrdf(str(URDF))
    return model, model.createData()


@pytest.fixture(scope="module")
def mujoco_model():
    model = mujoco.MjModel.from_xml_path(str(URDF))
    return model, mujoco.MjData(model)


def test_joint_names_and_limits_are_the_drivers_and_the_published_ones(pinocchio_model, mujoco_model):
    model, _ = pinocchio_model
    assert tuple(model.names[1:]) == CONTROLLED
    np.testing.assert_allclose(model.lowerPositionLimit, [PUBLISHED_LIMITS[j][0] for j in CONTROLLED], rtol=0, atol=1e-15)
    np.testing.assert_allclose(model.upperPositionLimit, [PUBLISHED_LIMITS[j][1] for j in CONTROLLED], rtol=0, atol=1e-15)
    assert model.existFrame("gripper_joint")  # the driver's fifth joint: fixed here
    mj, _ = mujoco_model
    assert tuple(mj.joint(i).name for i in range(mj.njnt)) == CONTROLLED
    np.testing.assert_allclose(mj.jnt_range, [PUBLISHED_LIMITS[j] for j in CONTROLLED], rtol=0, atol=1e-15)
    assert mj.jnt_limited.all()


def test_published_kinematics_at_the_home_pose(pinocchio_model):
    # q = 0: shoulder 0.14 m above the base, elbow 0.35 m up and 0.05 m ahead, wrist 0.25 m and
    # gripper 0.15 m further forward.
    model, data = pinocchio_model
    pin.framesForwardKinematics(model, data, np.zeros(model.nq))
    where = {name: data.oMf[model.getFrameId(name)].translation for name in
             ("shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint")}
    np.testing.assert_allclose(where["shoulder_joint"], [0, 0, 0.14], atol=1e-15)
    np.testing.assert_allclose(where["arm_joint"], [0.05, 0, 0.49], atol=1e-15)
    np.testing.assert_allclose(where["wrist_joint"], [0.30, 0, 0.49], atol=1e-15)
    np.testing.assert_allclose(where["gripper_joint"], [0.45, 0, 0.49], atol=1e-15)


def test_the_moving_mass_is_two_kilograms_with_valid_inertias(pinocchio_model):
    model, _ = pinocchio_model
    moving = [model.inertias[i] for i in range(1, model.njoints)]
    assert sum(inertia.mass for inertia in moving) == pytest.approx(2.0, abs=1e-12)
    for inertia in moving:
        principal = np.linalg.eigvalsh(inertia.inertia)
        assert (principal > 0).all()
        # Triangle inequality of a physical rigid body's principal moments.
        assert principal[0] + principal[1] >= principal[2] - 1e-15


def test_pinocchio_and_mujoco_agree_on_inertia_and_gravity(pinocchio_model, mujoco_model):
    model, data = pinocchio_model
    mj, mj_data = mujoco_model
    rng = np.random.default_rng(20261217)
    worst_inertia = worst_gravity = 0.0
    for _ in range(500):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        inertia = pin.crba(model, data, q)
        inertia = np.triu(inertia) + np.triu(inertia, 1).T  # crba fills the upper triangle
        gravity = pin.computeGeneralizedGravity(model, data, q)
        mj_data.qpos[:] = q
        mj_data.qvel[:] = 0.0
        mujoco.mj_forward(mj, mj_data)
        mj_inertia = np.zeros((mj.nv, mj.nv))
        mujoco.mj_fullM(mj, mj_data, mj_inertia)
        worst_inertia = max(worst_inertia, float(np.abs(mj_inertia - inertia).max()))
        worst_gravity = max(worst_gravity, float(np.abs(mj_data.qfrc_bias - gravity).max()))
    print(f"500 configurations: |ΔM| <= {worst_inertia:.1e} kg·m², |Δg| <= {worst_gravity:.1e} N·m")
    assert worst_inertia < 1e-9
    assert worst_gravity < 1e-9
