"""The simulated QArm joint (see doc/method.md): the rigid link plus what makes d non-zero.

Continuous dynamics, per joint (q from upright [rad], q' [rad/s]):

    M q'' = τ_motor + G sin(q) - b q' - F_c tanh(q' / v_s)
    τ_motor = k_pwm · clip(PWM, -1, 1)

with M = m r² + I + m_p l², G = (m r + m_p l) g: the model's h = m r g sin(q), gravity pulling the
link away from upright (q = 0). Coulomb friction is smoothed by tanh so that
it is a continuous function of speed (v_s sets how sharp). The PWM is held over one control
period (sample-and-hold) and the dynamics are integrated with `substeps` semi-implicit Euler
steps inside it. The joint stops at its limits: the position is held at the limit and the
velocity into the limit is removed (an inelastic end stop, checked once per control period).

What the driver reports: position quantised to the encoder resolution plus optional seeded
Gaussian noise; velocity as the true velocity plus optional noise (the vendor driver reports a
filtered velocity estimate, not a finite difference); effort as the motor torque [N·m] applied
over the last period.

State is explicit (`JointState` tuples in and out, python-control style), the torque applied
over the last period included, since the measurement reports it; only the measurement noise
generator lives in the plant, seeded from the configuration so runs repeat exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rbf_controller.core.model import MIN_MODEL_INERTIA, GravityLinks, LinkParameters, link_inertia
from rbf_controller.core.params_file import complete_config, node_parameters
from rbf_controller.core.validation import ConfigError, check_int, check_real


# The range of each number, by field: physical ranges, far beyond any joint yet far inside float64
# (a 1e308 mass or a subnormal period made the simulation NaN; see core.config for the
# controller's). home_position is also checked against the joint limits.
PLANT_LIMITS = {
    "mass": (check_real, dict(low=0.0, low_open=True, high=1e4)),
    "com_distance": (check_real, dict(low=0.0, high=100.0)),
    "link_length": (check_real, dict(low=0.0, low_open=True, high=100.0)),
    "inertia": (check_real, dict(low=0.0, high=1e4)),
    "gravity": (check_real, dict(low=0.0, high=100.0)),
    "payload_mass": (check_real, dict(low=0.0, high=1e4)),
    "viscous_friction": (check_real, dict(low=0.0, high=1e4)),
    "coulomb_friction": (check_real, dict(low=0.0, high=1e4)),
    "friction_smoothing_velocity": (check_real, dict(low=1e-6, high=1e3)),
    "torque_per_pwm": (check_real, dict(low=1e-6, high=1e6)),
    "position_min": (check_real, dict(low=-1e3, high=1e3)),
    "position_max": (check_real, dict(low=-1e3, high=1e3)),
    "position_noise_std": (check_real, dict(low=0.0, high=1e3)),
    "velocity_noise_std": (check_real, dict(low=0.0, high=1e3)),
    "sample_period": (check_real, dict(low=1e-5, high=1.0)),
    "home_position": (check_real, {}),
    "encoder_counts_per_rev": (check_int, dict(low=0, high=2**31)),
    "noise_seed": (check_int, dict(low=0, high=2**63)),
    "substeps": (check_int, dict(low=1, high=1000)),
}


@dataclass(frozen=True)
class PlantConfig:
    """Every parameter of the simulated joint, SI units.

    There are deliberately no defaults here: config/plant.yaml is the one place the values live,
    each with a comment saying where it comes from.
    """

    joint_name: str
    mass: float
    com_distance: float
    link_length: float
    inertia: float
    gravity: float
    payload_mass: float
    viscous_friction: float
    coulomb_friction: float
    friction_smoothing_velocity: float
    torque_per_pwm: float
    position_min: float
    position_max: float
    encoder_counts_per_rev: int
    position_noise_std: float
    velocity_noise_std: float
    noise_seed: int
    sample_period: float
    substeps: int
    home_position: float

    def __post_init__(self) -> None:
        for name, (check, limits) in PLANT_LIMITS.items():
            object.__setattr__(self, name, check(name, getattr(self, name), **limits))
        inertia = link_inertia(self.mass, self.com_distance, self.inertia, self.payload_mass, self.link_length)
        if not inertia >= MIN_MODEL_INERTIA:
            raise ConfigError(f"mass, com_distance, inertia and payload_mass give a joint inertia m r² + I + m_p l² "
                              f"= {inertia:g} kg·m²; allowed: >= {MIN_MODEL_INERTIA:g}")
        if not self.position_min < self.position_max:
            raise ConfigError(f"position_min = {self.position_min:g} must be below position_max = {self.position_max:g}")
        check_real("home_position", self.home_position, low=self.position_min, high=self.position_max)

    @classmethod
    def from_mapping(cls, values: dict) -> "PlantConfig":
        return complete_config(cls, values, "plant")

    @classmethod
    def from_params_file(cls, path, node_name: str = "plant", **overrides) -> "PlantConfig":
        return cls.from_mapping({**node_parameters(path, node_name), **overrides})

    def link(self) -> LinkParameters:
        return LinkParameters(self.mass, self.com_distance, self.link_length, self.inertia, self.payload_mass, self.gravity)


class JointState(NamedTuple):
    """True state, each shape (n,) — the lanes of `SimulatedJoint` or the joints of
    `sim_plant.arm.ArmTwin`: position [rad], velocity [rad/s], and the motor torque [N·m] applied
    over the period that led to it (None: no period yet, as in a state made by hand; measured as
    zero effort)."""

    position: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray | None = None


class Measurement(NamedTuple):
    """What the driver publishes: position [rad], velocity [rad/s], effort [N·m], shape (n,)."""

    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


class SimulatedJoint:
    """The simulated joint, as `lanes` identical copies that do not interact.

    Copies exist so that an experiment can run several trials side by side in one vectorised
    simulation. Every copy receives the same measurement-noise sample at each period (common
    random numbers), so copies differ only through their commands, exactly as separate trials
    of one seeded plant would.
    """

    def __init__(self, config: PlantConfig, lanes: int = 1) -> None:
        self.config = config
        self.lanes = lanes
        links = GravityLinks([config.link()] * lanes)
        self._inverse_inertia = links.inverse_inertia(None)
        self._gravity_peak = links.external_torque(np.full(lanes, math.pi / 2), None)
        self._substep = config.sample_period / config.substeps
        self._velocity_gain = self._substep * self._inverse_inertia
        self._inverse_smoothing = 1.0 / config.friction_smoothing_velocity
        self._gravity_buffer, self._friction_buffer = np.empty(lanes), np.empty(lanes)
        self._resolution = 2.0 * math.pi / config.encoder_counts_per_rev if config.encoder_counts_per_rev else 0.0
        self._rng = np.random.default_rng(config.noise_seed)

    def initial_state(self) -> JointState:
        """At rest at the home position: the state every trial starts from."""
        return JointState(np.full(self.lanes, self.config.home_position), np.zeros(self.lanes), np.zeros(self.lanes))

    def motor_torque(self, pwm: np.ndarray) -> np.ndarray:
        """τ_motor [N·m] for a duty cycle; the amplifier saturates at |PWM| = 1. NaN counts as 0."""
        duty = np.minimum(np.maximum(pwm, -1.0), 1.0)  # NaN survives min/max; it is zeroed next
        duty[np.isnan(duty)] = 0.0
        return self.config.torque_per_pwm * duty

    def step(self, state: JointState, pwm: np.ndarray) -> JointState:
        """Advance one sample period holding `pwm` (shape (lanes,)); returns the new state, with
        the torque that was applied."""
        if self.lanes == 1:
            return self._step_one_lane(state, float(pwm[0]))
        c = self.config
        torque = self.motor_torque(pwm)
        position, velocity = state.position.copy(), state.velocity.copy()
        # In-place ufuncs on preallocated buffers: at a dozen lanes the cost is per numpy call,
        # not per element, and this loop runs four times per control period.
        gravity, friction = self._gravity_buffer, self._friction_buffer
        for _ in range(c.substeps):
            np.sin(position, out=gravity)
            gravity *= self._gravity_peak
            np.multiply(velocity, self._inverse_smoothing, out=friction)
            np.tanh(friction, out=friction)
            friction *= c.coulomb_friction
            friction -= gravity  # h = +G sin(q) drives the link, friction opposes it
            np.multiply(velocity, c.viscous_friction, out=gravity)
            friction += gravity
            np.subtract(torque, friction, out=friction)
            friction *= self._velocity_gain
            velocity += friction
            np.multiply(velocity, self._substep, out=gravity)
            position += gravity
        below, above = position < c.position_min, position > c.position_max
        if below.any() or above.any():
            position = np.clip(position, c.position_min, c.position_max)
            velocity = np.where((below & (velocity < 0)) | (above & (velocity > 0)), 0.0, velocity)
        return JointState(position, velocity, torque)

    def _step_one_lane(self, state: JointState, pwm: float) -> JointState:
        """`step` for one lane (the plant node) in Python floats, ten times cheaper: at one lane
        a numpy call costs far more than its arithmetic. The operations and their order are those
        of the vectorised loop, and sin and tanh are numpy's own (numpy's tanh kernel differs
        from libm's in the last bit), so the result is bit-identical to the lane of a
        vectorised run, which keeps node runs equal to the offline study."""
        c = self.config
        duty = 0.0 if math.isnan(pwm) else min(max(pwm, -1.0), 1.0)  # as motor_torque
        torque = c.torque_per_pwm * duty
        gravity_peak, velocity_gain = float(self._gravity_peak[0]), float(self._velocity_gain[0])
        position, velocity = float(state.position[0]), float(state.velocity[0])
        for _ in range(c.substeps):
            gravity = float(np.sin(position)) * gravity_peak
            friction = float(np.tanh(velocity * self._inverse_smoothing)) * c.coulomb_friction
            friction = friction - gravity + velocity * c.viscous_friction
            velocity += (torque - friction) * velocity_gain
            position += velocity * self._substep
        if position < c.position_min:  # the inelastic stop of the vectorised loop
            position, velocity = c.position_min, 0.0 if velocity < 0 else velocity
        elif position > c.position_max:
            position, velocity = c.position_max, 0.0 if velocity > 0 else velocity
        return JointState(np.array([position]), np.array([velocity]), np.array([torque]))

    def measure(self, state: JointState) -> Measurement:
        """The driver's reading of `state`: quantised, optionally noisy (draws from the seeded
        generator); the effort is the state's torque."""
        c = self.config
        position = state.position
        if c.position_noise_std:
            position = position + c.position_noise_std * self._rng.standard_normal()
        if self._resolution:
            position = np.round(position / self._resolution) * self._resolution
        velocity = state.velocity
        if c.velocity_noise_std:
            velocity = velocity + c.velocity_noise_std * self._rng.standard_normal()
        effort = np.zeros(self.lanes) if state.torque is None else state.torque
        return Measurement(position, velocity, effort)
