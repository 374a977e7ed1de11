"""The simulated 4-DOF QArm: a MuJoCo twin of urdf/qarm.urdf (see doc/method.md).

The rigid-body dynamics are MuJoCo's, from the URDF as it is; the twin adds, per joint i (in the
order of `joint_names`):

    M(q) q'' + c(q, q') + g(q) = τ_motor - b_i q'_i - friction_i + τ_limit
    τ_motor,i = k_pwm,i · clip(PWM_i, -1, 1)        (NaN counts as 0, as in SimulatedJoint)

- b_i: viscous damping (MuJoCo joint `damping`, integrated implicitly by the implicit integrators);
- friction_i: dry (Coulomb) friction of at most F_c,i, MuJoCo's `frictionloss`: a constraint
  solved with the contacts, so it (nearly) sticks at rest instead of being smoothed by a tanh;
- armature a_i: the rotor's reflected inertia J_rotor N², added to M(q)'s diagonal;
- τ_limit: the URDF's joint limits as MuJoCo's (soft) limit constraints;
- an optional payload m_p, a point mass at the gripper frame added with MjSpec before compiling:
  the controller's nominal model (Pinocchio on the same URDF) does not know it.

The motors are MuJoCo `motor` actuators, one per joint, gain k_pwm,i, control range [-1, 1]: the
compiled model then carries the PWM -> torque map itself, so MuJoCo's batched rollout and viewer
take PWM sequences directly. `step` clips and zeroes NaN before MuJoCo sees a command (MuJoCo would
drop all four torques on one NaN control and print a warning each step) and reports the torque
it applied.

Sample-and-hold: the PWM is held over one `sample_period` while MuJoCo takes `substeps` steps of
sample_period / substeps. Warm starting of the constraint solver is disabled, so a step is a pure
function of (state, PWM): `JointState` (qpos, qvel, applied torque) is the whole state, and the same
state and PWM give bit-identical results whatever ran before.

What the driver reports (`measure`): positions quantised to 2π / encoder_counts_per_rev plus
optional seeded Gaussian noise, velocities plus optional noise, efforts = the applied torques, all
shape (n_joints,) in `joint_names` order. The driver publishes five names; the gripper is a fixed
joint in the URDF, so `published` places its position, velocity and effort as 0 (any name in
FIXED_JOINTS) where a list of the driver's names asks for it.

Speed (one arm, 500 Hz control, 4 RK4 steps of 0.5 ms per period; best of 5 timeit runs of 2 500
periods on this machine): 11 700 periods/s (85 µs each, of which mj_step takes 80), 23x real time.
implicitfast runs 21 400 periods/s but drifts 0.07 J in the energy test where RK4 drifts 6e-9 J.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from rbf_controller.core.params_file import complete_config, node_parameters
from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real, per_joint
from rbf_controller.paths import resolve_urdf
from sim_plant.joint import JointState, Measurement

# The driver's joints that the URDF keeps fixed: reported at 0 where the driver's names are needed.
FIXED_JOINTS = ("gripper_joint",)
# The frame the payload sits at (a link of the URDF).
PAYLOAD_LINK = "gripper_link"
INTEGRATORS = {
    "RK4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "Euler": mujoco.mjtIntegrator.mjINT_EULER,
}

# The joint limits' constraint: with MuJoCo's default (20 ms time constant, impedance 0.9-0.95)
# a joint driven into its stop at full PWM overshoots by 0.06 rad and rests 0.045 rad beyond it
# (the wrist, lightest). 2 ms (4 steps of 0.5 ms; MuJoCo raises it to 2 timesteps if the timestep
# is coarser) with impedance 0.99-0.999: 5 mrad overshoot at impacts up to 8.6 rad/s, 0.09 mrad
# at rest (test_arm_twin).
LIMIT_SOLREF = [0.002, 1.0]
LIMIT_SOLIMP = [0.99, 0.999, 0.001, 0.5, 2.0]
# Dry friction is a soft constraint too: with the default impedance (0.9) the wrist, held by a
# torque of half its F_c, creeps at 20 mrad/s; at 0.999, at 0.3 mrad/s (the other joints: 0.01-
# 0.03 mrad/s), a fifth of an encoder count (1.5 mrad) per second.
FRICTION_SOLIMP = [0.999, 0.999, 0.001, 0.5, 2.0]

# Per joint numbers: physical ranges, far beyond any joint yet far inside float64 (as PLANT_LIMITS).
PER_JOINT_LIMITS = {
    "damping": dict(low=0.0, high=1e4),
    "friction_loss": dict(low=0.0, high=1e4),
    "armature": dict(low=0.0, high=1e4),
    "torque_per_pwm": dict(low=1e-6, high=1e6),
    "home_position": dict(low=-1e3, high=1e3),
}
ARM_LIMITS = {
    "gravity": (check_real, dict(low=0.0, high=100.0)),
    "payload_mass": (check_real, dict(low=0.0, high=1e4)),
    "position_noise_std": (check_real, dict(low=0.0, high=1e3)),
    "velocity_noise_std": (check_real, dict(low=0.0, high=1e3)),
    "sample_period": (check_real, dict(low=1e-5, high=1.0)),
    "encoder_counts_per_rev": (check_int, dict(low=0, high=2**31)),
    "noise_seed": (check_int, dict(low=0, high=2**63)),
    "substeps": (check_int, dict(low=1, high=1000)),
}


@dataclass(frozen=True)
class ArmConfig:
    """Every parameter of the arm twin, SI units. Per-joint fields are tuples in `joint_names`
    order (a scalar is given to every joint). No defaults: config/qarm4.yaml holds the values,
    each with its source or assumption.

    `urdf` is a file name in the package's urdf/ folder or a path. Whether the URDF loads, names
    these joints and holds home_position inside its limits is checked when the twin is built
    (`ArmTwin`), where the file is read.
    """

    urdf: str
    joint_names: tuple[str, ...]
    damping: tuple[float, ...]
    friction_loss: tuple[float, ...]
    armature: tuple[float, ...]
    torque_per_pwm: tuple[float, ...]
    home_position: tuple[float, ...]
    gravity: float
    payload_mass: float
    encoder_counts_per_rev: int
    position_noise_std: float
    velocity_noise_std: float
    noise_seed: int
    sample_period: float
    substeps: int
    integrator: str

    def __post_init__(self) -> None:
        if not isinstance(self.urdf, (str, Path)) or not str(self.urdf):
            raise ConfigError(f"urdf = {self.urdf!r} is not a file name; allowed: a URDF in urdf/ or a path")
        names = self.joint_names
        if isinstance(names, str) or not names or not all(isinstance(n, str) and n for n in names):
            raise ConfigError(f"joint_names = {names!r} is not a list of joint names; allowed: the URDF's moving joints")
        if len(set(names)) != len(names):
            raise ConfigError(f"joint_names = {list(names)} names a joint twice")
        object.__setattr__(self, "joint_names", tuple(names))
        for name, limits in PER_JOINT_LIMITS.items():
            object.__setattr__(self, name, per_joint(name, getattr(self, name), len(names), check_real, **limits))
        for name, (check, limits) in ARM_LIMITS.items():
            object.__setattr__(self, name, check(name, getattr(self, name), **limits))
        check_choice("integrator", self.integrator, INTEGRATORS)

    @classmethod
    def from_mapping(cls, values: dict) -> "ArmConfig":
        return complete_config(cls, values, "plant")

    @classmethod
    def from_params_file(cls, path, node_name: str = "plant", **overrides) -> "ArmConfig":
        return cls.from_mapping({**node_parameters(path, node_name), **overrides})

    def urdf_path(self) -> Path:
        """A bare file name is one of the package's URDFs; anything with a folder is a path."""
        return resolve_urdf(self.urdf)


def build_model(config: ArmConfig) -> mujoco.MjModel:
    """The compiled MuJoCo model: the URDF plus the twin's joint properties, motors, payload and
    options. Refuses (ConfigError, one line naming the file, the element and the value) a URDF
    that does not load, a joint name not in it, masses or limits that are not finite and positive,
    and a home position outside a joint's limits."""
    path = config.urdf_path()
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as error:  # MuJoCo raises ValueError for a missing file and for a bad one
        raise ConfigError(f"urdf {path}: MuJoCo cannot load it: {_one_line(error)}") from None
    moving = [j.name for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    for name in config.joint_names:
        if name not in moving:
            raise ConfigError(f"joint_names: {name!r} is not a revolute joint of {path}; allowed: {', '.join(moving)}")
    left_out = [name for name in moving if name not in config.joint_names]
    if left_out or len(moving) != len(spec.joints):
        raise ConfigError(f"joint_names = {list(config.joint_names)} must list every moving joint of {path}: "
                          f"{', '.join(moving)} (only revolute joints are simulated)")
    for i, name in enumerate(config.joint_names):
        joint = spec.joint(name)
        low, high = (float(v) for v in joint.range)
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ConfigError(f"urdf {path}: joint {name} limits [{low:g}, {high:g}]; allowed: finite, lower < upper")
        check_real(f"home_position[{i}]", config.home_position[i], low=low, high=high)
        link = joint.parent  # the link the joint moves
        moments = [float(v) for v in link.fullinertia[:3]]  # ixx, iyy, izz as the URDF gives them
        if not (math.isfinite(link.mass) and link.mass > 0.0 and all(math.isfinite(v) and v > 0.0 for v in moments)):
            raise ConfigError(f"urdf {path}: link {link.name} mass = {link.mass:g} kg, inertia ixx, iyy, izz = "
                              f"{', '.join(f'{v:g}' for v in moments)} kg·m²; allowed: finite, > 0")
        joint.damping = [config.damping[i], 0.0, 0.0]  # linear term only (the others: dampingpoly)
        joint.frictionloss = config.friction_loss[i]
        joint.armature = config.armature[i]
        joint.solref_limit, joint.solimp_limit = LIMIT_SOLREF, LIMIT_SOLIMP
        joint.solimp_friction = FRICTION_SOLIMP
        motor = spec.add_actuator(name=f"{name}_motor", target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        motor.set_to_motor()
        motor.gainprm[0] = config.torque_per_pwm[i]  # actuator_force is then the torque [N·m]
        motor.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        motor.ctrlrange = [-1.0, 1.0]
    if config.payload_mass > 0.0:
        try:
            carrier = spec.body(PAYLOAD_LINK)
        except Exception:
            carrier = None
        if carrier is None:
            raise ConfigError(f"payload_mass = {config.payload_mass:g}: {path} has no link {PAYLOAD_LINK}")
        carrier.add_body(name="payload", mass=config.payload_mass, ipos=[0.0, 0.0, 0.0],
                         inertia=[0.0, 0.0, 0.0], explicitinertial=True)  # a point mass
    spec.option.gravity = [0.0, 0.0, -config.gravity]
    spec.option.timestep = config.sample_period / config.substeps
    spec.option.integrator = INTEGRATORS[config.integrator]
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART  # a step depends on the state only
    try:
        model = spec.compile()
    except Exception as error:
        raise ConfigError(f"urdf {path}: MuJoCo cannot compile it: {_one_line(error)}") from None
    return model


def _one_line(error: Exception) -> str:
    """MuJoCo's message (the error, then the element it concerns) as one line."""
    return "; ".join(line.strip() for line in str(error).strip().splitlines()[:2])


class ArmTwin:
    """The simulated arm, with the interface of SimulatedJoint: initial_state(), step(state, pwm),
    measure(state), motor_torque(pwm); arrays of shape (n_joints,) in `joint_names` order."""

    def __init__(self, config: ArmConfig) -> None:
        self.config = config
        self.model = build_model(config)
        self._data = mujoco.MjData(self.model)
        joints = [self.model.joint(name).id for name in config.joint_names]
        self._qpos = self.model.jnt_qposadr[joints].copy()
        self._qvel = self.model.jnt_dofadr[joints].copy()
        self.position_min = self.model.jnt_range[joints, 0].copy()
        self.position_max = self.model.jnt_range[joints, 1].copy()
        self._torque_per_pwm = np.array(config.torque_per_pwm)
        counts = config.encoder_counts_per_rev
        self._resolution = 2.0 * math.pi / counts if counts else 0.0
        self._rng = np.random.default_rng(config.noise_seed)

    @property
    def n_joints(self) -> int:
        return len(self.config.joint_names)

    def initial_state(self) -> JointState:
        """At rest at the home position: the state every trial starts from."""
        n = self.n_joints
        return JointState(np.array(self.config.home_position), np.zeros(n), np.zeros(n))

    def duty(self, pwm) -> np.ndarray:
        """The duty cycle the amplifiers apply: clip(PWM, -1, 1), NaN as 0; shape (n_joints,)."""
        duty = np.minimum(np.maximum(np.asarray(pwm, dtype=float), -1.0), 1.0)  # NaN survives min/max
        duty[np.isnan(duty)] = 0.0
        return duty

    def motor_torque(self, pwm) -> np.ndarray:
        """τ_motor [N·m] per joint for a duty cycle; saturates at |PWM| = 1, NaN counts as 0."""
        return self._torque_per_pwm * self.duty(pwm)

    def step(self, state: JointState, pwm) -> JointState:
        """Advance one sample period holding `pwm` (shape (n_joints,)); returns the new state with
        the torque that was applied."""
        duty = self.duty(pwm)
        data = self._data
        data.qpos[self._qpos] = state.position
        data.qvel[self._qvel] = state.velocity
        data.ctrl[:] = duty
        mujoco.mj_step(self.model, data, self.config.substeps)
        return JointState(data.qpos[self._qpos].copy(), data.qvel[self._qvel].copy(), self._torque_per_pwm * duty)

    def measure(self, state: JointState) -> Measurement:
        """The driver's reading of `state`: quantised, optionally noisy (draws from the seeded
        generator, one sample per joint); the effort is the state's torque."""
        c = self.config
        position = state.position
        if c.position_noise_std:
            position = position + c.position_noise_std * self._rng.standard_normal(self.n_joints)
        if self._resolution:
            position = np.round(position / self._resolution) * self._resolution
        velocity = state.velocity
        if c.velocity_noise_std:
            velocity = velocity + c.velocity_noise_std * self._rng.standard_normal(self.n_joints)
        effort = np.zeros(self.n_joints) if state.torque is None else state.torque
        return Measurement(position, velocity, effort)

    def published(self, measurement: Measurement, names) -> Measurement:
        """`measurement` in the order of the driver's `names`; a joint in FIXED_JOINTS reads 0."""
        index = {name: i for i, name in enumerate(self.config.joint_names)}
        unknown = [n for n in names if n not in index and n not in FIXED_JOINTS]
        if unknown:
            raise ConfigError(f"published joints {unknown} are not simulated; allowed: "
                              f"{', '.join(self.config.joint_names + FIXED_JOINTS)}")

        def pick(values):
            return np.array([values[index[n]] if n in index else 0.0 for n in names])

        return Measurement(pick(measurement.position), pick(measurement.velocity), pick(measurement.effort))
