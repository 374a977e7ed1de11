"""The physics behind an emulated qarm_usb: the existing sim_plant models, one period per sample.

Two backings, each with `state()` -> (position, velocity, torque, duty) of the four joints
(arrays (4,), [rad], [rad/s], [N·m], [-]), `measured()` (the same with the plant's own encoder
quantisation and seeded noise on the physical joints), `step(modes, pwm, reference)` (advance
one period) and `set_period(period)`:

- `SingleLinkBacking`: sim_plant.joint.SimulatedJoint (config/plant.yaml) is one QArm joint; the
  three others have no physics: they follow their profiled position command exactly (an ideal
  servo: position and speed are the profile's, torque, current and PWM 0). A PWM-mode joint
  other than the simulated one cannot be emulated: refused when the modes are set.
- `ArmBacking`: sim_plant.arm.ArmTwin (config/qarm4.yaml), all four joints physical, any mix of
  modes.

A physical joint in position mode is driven by `PositionServo`, a PID on the profiled command
whose duty cycle goes through the same amplifier model (saturation at |PWM| = 1) as a PWM-mode
joint: the emulator's stand-in for the servo's own firmware, which Quanser does not document.
The position command itself is shaped by `Profile` (Quanser's jN_profile_velocity and
jN_profile_acceleration options), as on a Dynamixel-class servo.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rbf_controller.core.model import link_inertia
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from sim_plant.joint import PlantConfig, SimulatedJoint

ARM_JOINTS = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint")
# Quanser's joint limits (the issue; urdf/qarm.urdf holds the same): base ±170°, shoulder ±85°,
# elbow −95° … +75°, wrist ±160°. The profile never commands beyond them.
JOINT_LIMITS = np.radians([[-170.0, 170.0], [-85.0, 85.0], [-95.0, 75.0], [-160.0, 160.0]])
POSITION_MODE, PWM_MODE = 0, 1


class Profile:
    """The position command as the servo follows it: a trapezoidal velocity profile towards the
    written target, per joint, |speed| <= velocity limit, |acceleration| <= acceleration limit
    (a limit of 0 = unlimited, as Dynamixel's profile registers; both 0: the target itself).
    `advance(target, period)` moves `position`, `velocity` (arrays (4,)) by one period."""

    def __init__(self, position: np.ndarray) -> None:
        self.position = np.array(position, dtype=float)
        self.velocity = np.zeros(4)
        self.velocity_limit = np.zeros(4)
        self.acceleration_limit = np.zeros(4)

    def advance(self, target: np.ndarray, period: float) -> None:
        # Python floats, joint by joint: four joints cost less than the numpy calls would.
        position, velocity = self.position.tolist(), self.velocity.tolist()
        for j, (goal, v_max, a_max) in enumerate(zip(target.tolist(), self.velocity_limit.tolist(),
                                                     self.acceleration_limit.tolist())):
            goal = min(max(goal, _LOW[j]), _HIGH[j])
            error = goal - position[j]
            if error == 0.0 and velocity[j] == 0.0:
                continue  # at rest on its target
            if v_max == 0.0 and a_max == 0.0:
                velocity[j], position[j] = error / period, goal
                continue
            # The speed from which the target can still be reached braking at a_max, capped at v_max.
            wanted = abs(error) / period if a_max == 0.0 else math.sqrt(2.0 * a_max * abs(error))
            if v_max > 0.0:
                wanted = min(wanted, v_max)
            change = math.copysign(wanted, error) - velocity[j]
            if a_max > 0.0:
                change = min(max(change, -a_max * period), a_max * period)
            speed = velocity[j] + change
            if abs(speed * period) >= abs(error) and abs(speed) <= max(a_max * period, abs(error) / period):
                position[j], velocity[j] = goal, 0.0  # arrives within this period
            else:
                position[j] += speed * period
                velocity[j] = speed
        self.position[:], self.velocity[:] = position, velocity


_LOW, _HIGH = JOINT_LIMITS[:, 0].tolist(), JOINT_LIMITS[:, 1].tolist()


class PositionServo:
    """A PID servo per joint for physical joints in position mode: duty = (Kp e + Ki ∫e + Kd ė) /
    torque_per_pwm, saturated at ±1, with e = reference − position. Kp = J ω², Kd = 2 ζ J ω,
    Ki = Kp · ω · integral_ratio, with J the joint's inertia (armature included) at the start
    pose and ω = 2π · bandwidth; the integral stops while the duty saturates (anti-windup)."""

    def __init__(self, inertia, torque_per_pwm, bandwidth_hz: float, damping_ratio: float,
                 integral_ratio: float) -> None:
        omega = 2.0 * math.pi * bandwidth_hz
        inertia = np.asarray(inertia, dtype=float)
        self.kp = inertia * omega**2
        self.kd = 2.0 * damping_ratio * inertia * omega
        self.ki = self.kp * omega * integral_ratio
        self.torque_per_pwm = np.asarray(torque_per_pwm, dtype=float)
        self.integral = np.zeros(len(inertia))

    def duty(self, j: int, reference: float, reference_velocity: float, position: float, velocity: float,
             period: float) -> float:
        error = reference - position
        torque = self.kp[j] * error + self.ki[j] * self.integral[j] + self.kd[j] * (reference_velocity - velocity)
        duty = torque / self.torque_per_pwm[j]
        if abs(duty) < 1.0:
            self.integral[j] += error * period
        return min(max(duty, -1.0), 1.0)

    def reset(self, j: int) -> None:
        self.integral[j] = 0.0


def applied_duty(pwm: float) -> float:
    """The duty cycle the amplifier applies: clip to [-1, 1], NaN as 0 (as sim_plant's models)."""
    return 0.0 if pwm != pwm else min(max(float(pwm), -1.0), 1.0)


class SingleLinkBacking:
    """sim_plant.joint.SimulatedJoint as joint `joint_index` of the arm; see the module docstring."""

    physical = None  # set in __init__: a bool mask (4,) of the joints with physics

    def __init__(self, config: PlantConfig, joint_index: int, initial: np.ndarray, servo_settings) -> None:
        self.joint_index = joint_index
        self.physical = np.zeros(4, dtype=bool)
        self.physical[joint_index] = True
        self._config = dataclasses.replace(config, home_position=float(initial[joint_index]))
        self.period = self._config.sample_period
        self._joint = SimulatedJoint(self._config)
        self._state = self._joint.initial_state()
        self.torque_per_pwm = np.zeros(4)
        self.torque_per_pwm[joint_index] = config.torque_per_pwm
        inertia = link_inertia(config.mass, config.com_distance, config.inertia, config.payload_mass,
                               config.link_length)
        self.servo = PositionServo([inertia] * 4, [config.torque_per_pwm] * 4, *servo_settings)
        self._kinematic = np.array(initial, dtype=float)
        self._kinematic_velocity = np.zeros(4)
        self._duty = 0.0

    def set_period(self, period: float) -> None:
        """Run the joint at `period` [s] from now on (its state kept)."""
        if period != self.period:
            try:
                self._config = dataclasses.replace(self._config, sample_period=period)
            except ConfigError as error:
                raise ConfigError(f"single link at {1.0 / period:g} Hz: {error}") from None
            self._joint = SimulatedJoint(self._config)
            self.period = period

    def check_modes(self, modes) -> str:
        """Why these modes cannot be emulated ("" when they can)."""
        others = [ARM_JOINTS[j] for j in range(4) if modes[j] == PWM_MODE and j != self.joint_index]
        if others:
            return (f"the single_link backing simulates only {ARM_JOINTS[self.joint_index]}; PWM mode on "
                    f"{', '.join(others)} needs backing qarm4")
        return ""

    def step(self, modes, pwm, profile: Profile) -> None:
        j = self.joint_index
        if modes[j] == PWM_MODE:
            duty = float(pwm[j])
        else:
            duty = self.servo.duty(j, profile.position[j], profile.velocity[j], float(self._state.position[0]),
                                   float(self._state.velocity[0]), self.period)
        self._state = self._joint.step(self._state, np.array([duty]))
        self._duty = applied_duty(duty)
        self._kinematic[:] = profile.position
        self._kinematic_velocity[:] = profile.velocity

    def _arrays(self, position_j: float, velocity_j: float):
        j = self.joint_index
        position, velocity = self._kinematic.copy(), self._kinematic_velocity.copy()
        position[j], velocity[j] = position_j, velocity_j
        torque, duty = np.zeros(4), np.zeros(4)
        torque[j] = 0.0 if self._state.torque is None else float(self._state.torque[0])
        duty[j] = self._duty
        return position, velocity, torque, duty

    def state(self):
        return self._arrays(float(self._state.position[0]), float(self._state.velocity[0]))

    def torque(self) -> np.ndarray:
        """[N·m] (4,): the motor torques applied over the last period."""
        torque = np.zeros(4)
        torque[self.joint_index] = 0.0 if self._state.torque is None else float(self._state.torque[0])
        return torque

    def measured(self):
        m = self._joint.measure(self._state)
        return self._arrays(float(m.position[0]), float(m.velocity[0]))

    def measured_lists(self):
        """`measured` as four lists of 4 Python floats (the board builds each sample from them)."""
        m = self._joint.measure(self._state)
        j = self.joint_index
        position, velocity = self._kinematic.tolist(), self._kinematic_velocity.tolist()
        position[j], velocity[j] = float(m.position[0]), float(m.velocity[0])
        torque, duty = [0.0] * 4, [0.0] * 4
        torque[j] = 0.0 if self._state.torque is None else float(self._state.torque[0])
        duty[j] = self._duty
        return position, velocity, torque, duty

    def torque_list(self) -> list[float]:
        """`torque` as 4 Python floats."""
        torque = [0.0] * 4
        torque[self.joint_index] = 0.0 if self._state.torque is None else float(self._state.torque[0])
        return torque


class ArmBacking:
    """sim_plant.arm.ArmTwin for the four joints; see the module docstring."""

    def __init__(self, config, initial: np.ndarray, servo_settings) -> None:
        import mujoco  # only the arm needs MuJoCo

        from sim_plant.arm import ArmTwin

        self.physical = np.ones(4, dtype=bool)
        self._config = dataclasses.replace(config, home_position=tuple(float(v) for v in initial))
        self.period = self._config.sample_period
        self._twin = ArmTwin(self._config)
        self._state = self._twin.initial_state()
        self.torque_per_pwm = np.array(self._config.torque_per_pwm, dtype=float)
        model = self._twin.model
        data = mujoco.MjData(model)
        dofs = [model.jnt_dofadr[model.joint(name).id] for name in self._config.joint_names]
        for name, q in zip(self._config.joint_names, initial):
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = q
        mujoco.mj_forward(model, data)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)  # MuJoCo 4: (model, data, dst)
        self.servo = PositionServo(np.diag(full)[dofs], self.torque_per_pwm, *servo_settings)
        self._duty = np.zeros(4)

    def set_period(self, period: float) -> None:
        if period != self.period:
            from sim_plant.arm import ArmTwin

            try:
                self._config = dataclasses.replace(self._config, sample_period=period)
            except ConfigError as error:
                raise ConfigError(f"arm twin at {1.0 / period:g} Hz: {error}") from None
            self._twin = ArmTwin(self._config)
            self.period = period

    def check_modes(self, modes) -> str:
        return ""

    def step(self, modes, pwm, profile: Profile) -> None:
        duty = np.zeros(4)
        for j in range(4):
            if modes[j] == PWM_MODE:
                duty[j] = pwm[j]
            else:
                duty[j] = self.servo.duty(j, profile.position[j], profile.velocity[j], float(self._state.position[j]),
                                          float(self._state.velocity[j]), self.period)
        self._state = self._twin.step(self._state, duty)
        self._duty = self._twin.duty(duty)

    def torque(self) -> np.ndarray:
        return np.asarray(self._state.torque, dtype=float)

    def state(self):
        s = self._state
        return s.position.copy(), s.velocity.copy(), np.array(s.torque, dtype=float), self._duty.copy()

    def measured(self):
        m = self._twin.measure(self._state)
        return m.position, m.velocity, np.array(m.effort, dtype=float), self._duty.copy()

    def measured_lists(self):
        """`measured` as four lists of 4 Python floats."""
        return tuple(np.asarray(values, dtype=float).tolist() for values in self.measured())

    def torque_list(self) -> list[float]:
        return self.torque().tolist()


def build_backing(settings):
    """The backing of `settings` (a BoardSettings), at its plant config's sample period."""
    from rbf_controller.core.params_file import node_parameters

    servo = (settings.servo_bandwidth_hz, settings.servo_damping_ratio, settings.servo_integral_ratio)
    if settings.backing == "single_link":
        config = settings.plant
        if config is None:
            path = settings.plant_file or config_file("plant.yaml")
            config = PlantConfig.from_mapping(node_parameters(path, "plant"))
        if not isinstance(config, PlantConfig):
            raise ConfigError(f"plant = {type(config).__name__}: backing single_link needs a PlantConfig")
        name = settings.single_link_joint or config.joint_name
        if name not in ARM_JOINTS:
            raise ConfigError(f"single_link_joint = {name!r}; allowed: {', '.join(ARM_JOINTS)}")
        index = ARM_JOINTS.index(name)
        initial = np.zeros(4)
        initial[index] = config.home_position
        if settings.initial_position is not None:
            initial = np.array(settings.initial_position, dtype=float)
        return SingleLinkBacking(config, index, initial, servo)
    from sim_plant.arm import ArmConfig

    config = settings.plant
    if config is None:
        config = ArmConfig.from_params_file(settings.plant_file or config_file("qarm4.yaml"))
    if not isinstance(config, ArmConfig):
        raise ConfigError(f"plant = {type(config).__name__}: backing qarm4 needs an ArmConfig")
    if tuple(config.joint_names) != ARM_JOINTS:
        raise ConfigError(f"qarm4 joint_names = {list(config.joint_names)}; the board needs {list(ARM_JOINTS)}")
    initial = np.array(settings.initial_position if settings.initial_position is not None else config.home_position,
                       dtype=float)
    return ArmBacking(config, initial, servo)
