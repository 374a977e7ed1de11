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

Two forms: `SimulatedJoint.step` on arrays of lanes (the definition, the offline study's numpy
bank) and `hold_one_lane` in floats, bit for bit the same per lane, which the plant node runs for
its one lane (ten times cheaper) and the offline study's compiled loop compiles
(`rbf_controller.study.compiled_loop`).

State is explicit (`JointState` tuples in and out, python-control style), the torque applied
over the last period included, since the measurement reports it; only the measurement noise
generator lives in the plant, seeded from the configuration so runs repeat exactly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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


# What each parameter is (the node's descriptors and doc/nodes.md's table); the values and their
# sources are in config/plant.yaml.
PLANT_DESCRIPTIONS = {
    "joint_name": "name of the simulated joint in joint_states and joint_pwm_cmd",
    "mass": "link mass m [kg]",
    "com_distance": "axis-to-COM distance r [m]",
    "link_length": "axis-to-tip distance l [m] (where a payload sits)",
    "inertia": "inertia about the COM I [kg·m²]",
    "gravity": "gravity g [m/s²]",
    "payload_mass": "payload at the tip m_p [kg], unknown to the controller's nominal model",
    "viscous_friction": "viscous friction b [N·m·s/rad]",
    "coulomb_friction": "Coulomb friction F_c [N·m]",
    "friction_smoothing_velocity": "v_s [rad/s] in F_c tanh(q'/v_s)",
    "torque_per_pwm": "motor torque per unit duty cycle [N·m], saturating at |PWM| = 1",
    "position_min": "lower joint limit [rad] (< position_max)",
    "position_max": "upper joint limit [rad]",
    "encoder_counts_per_rev": "encoder resolution of the published position; 0 = no quantisation",
    "position_noise_std": "standard deviation of the position noise [rad] (seeded)",
    "velocity_noise_std": "standard deviation of the velocity noise [rad/s] (seeded)",
    "noise_seed": "seed of the sensor noise",
    "sample_period": "[s] period of the published states (sample and hold of the command)",
    "substeps": "integration steps per sample period",
    "home_position": "[rad] position every run starts from, at rest; within the joint limits",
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


class LaneParameters(NamedTuple):
    """`SimulatedJoint.lane_parameters`: per lane, shape (lanes,) — torque_per_pwm [N·m],
    gravity_peak G [N·m], velocity_gain h/M [1/(kg·m²)·s], inverse_smoothing 1/v_s [s/rad],
    coulomb_friction [N·m], viscous_friction [N·m·s/rad], position_min/max [rad], resolution of
    the encoder [rad] (0: not quantised); for all lanes substep h [s] and substeps."""

    torque_per_pwm: np.ndarray
    gravity_peak: np.ndarray
    velocity_gain: np.ndarray
    inverse_smoothing: np.ndarray
    coulomb_friction: np.ndarray
    viscous_friction: np.ndarray
    position_min: np.ndarray
    position_max: np.ndarray
    resolution: np.ndarray
    substep: float
    substeps: int


class LaneConstants(NamedTuple):
    """One lane's parameters as `hold_one_lane` takes them, Python floats (compiled: float64), the
    units of `LaneParameters`' fields of the same names; substep h [s] and substeps."""

    torque_per_pwm: float
    gravity_peak: float
    velocity_gain: float
    inverse_smoothing: float
    coulomb_friction: float
    viscous_friction: float
    position_min: float
    position_max: float
    substep: float
    substeps: int


def numpy_tanh(x: float) -> float:
    """numpy's tanh of one float [-]: its own SIMD kernel, which differs from libm's (math.tanh) in
    the last bit for a quarter to a half of the friction arguments. Compiled (`hold_one_lane` in
    the offline study's loop), `study._compiled_kernels` calls numpy's same float64 loop."""
    return float(np.tanh(x))


def hold_one_lane(lane: LaneConstants, position: float, velocity: float, pwm: float) -> tuple[float, float, float]:
    """One lane of `SimulatedJoint.step`: from position [rad] and velocity [rad/s], hold `pwm` [-]
    over one sample period; returns (position, velocity, motor torque [N·m]).

    The one form of the plant besides the vectorised `step`, in three pieces (motor torque,
    substep, end stop): the plant node runs it interpreted (one lane); the offline study's compiled
    loop compiles the pieces (numba, `study._compiled_kernels`) and runs them lane after lane, with
    each substep's tanh taken on the vector of lanes (numpy's loop costs ~80 ns a call: one call
    per lane doubled the study's time). Both give the bits of a lane of the vectorised loop: the
    same operations in its order on the same operands, sin and tanh numpy's own (numpy_tanh;
    compiled, sin is libm's, which `study.compiled_loop.available()` checks equal to numpy's), NaN
    and the end stops taking the same branches. Tested against the vectorised loop through the
    study (test_offline_compiled) and the node runs (test_nodes)."""
    torque = motor_torque_one_lane(lane, pwm)
    for _ in range(lane.substeps):
        friction_tanh = numpy_tanh(velocity * lane.inverse_smoothing)
        position, velocity = substep_one_lane(lane, position, velocity, torque, friction_tanh)
    position, velocity = end_stop_one_lane(lane, position, velocity)
    return position, velocity, torque


def motor_torque_one_lane(lane: LaneConstants, pwm: float) -> float:
    """τ_motor [N·m] for the duty cycle `pwm`, as `SimulatedJoint.motor_torque`: saturated at
    |PWM| = 1, NaN is no torque."""
    duty = 0.0 if pwm != pwm else min(max(pwm, -1.0), 1.0)
    return lane.torque_per_pwm * duty


def substep_one_lane(lane: LaneConstants, position: float, velocity: float, torque: float,
                     friction_tanh: float) -> tuple[float, float]:
    """One semi-implicit Euler substep of `SimulatedJoint.step` under the motor torque [N·m];
    friction_tanh = numpy_tanh(velocity · lane.inverse_smoothing) of the velocity given."""
    gravity = float(np.sin(position)) * lane.gravity_peak
    friction = friction_tanh * lane.coulomb_friction
    friction = friction - gravity + velocity * lane.viscous_friction
    velocity += (torque - friction) * lane.velocity_gain
    position += velocity * lane.substep
    return position, velocity


def end_stop_one_lane(lane: LaneConstants, position: float, velocity: float) -> tuple[float, float]:
    """The inelastic end stop of `SimulatedJoint.step`: a position beyond a limit is held at it and
    the velocity into the limit removed."""
    if position < lane.position_min:
        position = lane.position_min
        if velocity < 0.0:
            velocity = 0.0
    elif position > lane.position_max:
        position = lane.position_max
        if velocity > 0.0:
            velocity = 0.0
    return position, velocity


class SimulatedJoint:
    """The simulated joint, as `lanes` copies that do not interact.

    Copies exist so that an experiment can run several trials side by side in one vectorised
    simulation. `config` is one PlantConfig for `lanes` identical copies, or a sequence of them,
    one per lane (a bank of different plants: `SimulatedJoint.bank`); every lane of a bank must
    share sample_period and substeps, since the bank advances them together.

    Noise. Identical copies receive the same measurement-noise sample at each period (common
    random numbers, one generator), so copies differ only through their commands, exactly as
    separate trials of one seeded plant would. In a bank of different configs each lane draws
    from its own generator seeded by its config's noise_seed, in the order a lone plant draws
    (position, then velocity, each only when its std is non-zero), so a lane's numbers are those
    of its plant simulated alone, whichever lanes share the bank. (Lanes with the same seed and
    the same noise switches draw the same numbers, so they share one generator; for identical
    copies this is the common-random-number case above.)

    config: the common configuration of identical copies; in a bank of different plants the
    first lane's (configs: every lane's).
    """

    def __init__(self, config: PlantConfig | Sequence[PlantConfig], lanes: int | None = None) -> None:
        if isinstance(config, PlantConfig):
            configs = (config,) * (1 if lanes is None else lanes)
        else:
            configs = tuple(config)
            if not configs:
                raise ConfigError("a plant bank needs at least one PlantConfig")
            if lanes is not None and lanes != len(configs):
                raise ConfigError(f"lanes = {lanes} disagrees with the {len(configs)} plant configs given")
            rates = {(c.sample_period, c.substeps) for c in configs}
            if len(rates) != 1:
                raise ConfigError("the lanes of a plant bank advance together: they need one sample_period and "
                                  f"substeps; got (sample_period [s], substeps) {sorted(rates)}")
        config = configs[0]
        lanes = len(configs)
        self.config, self.configs, self.lanes = config, configs, lanes
        # Identical lanes keep the scalar parameters (and with them the arithmetic) of before the
        # bank existed; a bank of different plants gets one array entry per lane instead, which
        # gives each lane the same IEEE results (elementwise scalar·x and array·x agree).
        self._uniform = all(c == config for c in configs)
        links = GravityLinks([c.link() for c in configs])
        self._inverse_inertia = links.inverse_inertia(None)
        self._gravity_peak = links.external_torque(np.full(lanes, math.pi / 2), None)
        self._substep = config.sample_period / config.substeps
        self._velocity_gain = self._substep * self._inverse_inertia
        self._gravity_buffer, self._friction_buffer = np.empty(lanes), np.empty(lanes)
        if self._uniform:
            self._inverse_smoothing = 1.0 / config.friction_smoothing_velocity
            self._torque_per_pwm, self._coulomb, self._viscous = (
                config.torque_per_pwm, config.coulomb_friction, config.viscous_friction)
            self._position_min, self._position_max = config.position_min, config.position_max
            self._resolution = 2.0 * math.pi / config.encoder_counts_per_rev if config.encoder_counts_per_rev else 0.0
            self._rng = np.random.default_rng(config.noise_seed)
        else:
            def per_lane(name):
                return np.array([getattr(c, name) for c in configs], dtype=float)

            self._inverse_smoothing = 1.0 / per_lane("friction_smoothing_velocity")
            self._torque_per_pwm, self._coulomb, self._viscous = (
                per_lane("torque_per_pwm"), per_lane("coulomb_friction"), per_lane("viscous_friction"))
            self._position_min, self._position_max = per_lane("position_min"), per_lane("position_max")
            self._lane_noise = _LaneNoise(configs)
        # The operands of the vectorised substep as arrays of the lanes' shape: a Python float
        # operand costs a numpy call half again as much, and the products are the same.
        self._substep_operands = tuple(
            np.array(np.broadcast_to(np.asarray(value, dtype=float), (lanes,)))
            for value in (self._inverse_smoothing, self._coulomb, self._viscous, self._substep))
        # One lane (the plant node): its step in Python floats, ten times cheaper than the
        # vectorised loop, where each numpy call costs far more than its arithmetic.
        self._one_lane = self.lane_constants(0) if lanes == 1 else None

    @classmethod
    def bank(cls, configs: Sequence[PlantConfig]) -> "SimulatedJoint":
        """One lane per config (see the class docstring); ConfigError when their sample_period or
        substeps differ."""
        return cls(tuple(configs))

    def initial_state(self) -> JointState:
        """At rest at the home position: the state every trial starts from."""
        home = (np.full(self.lanes, self.config.home_position) if self._uniform else
                np.array([c.home_position for c in self.configs], dtype=float))
        return JointState(home, np.zeros(self.lanes), np.zeros(self.lanes))

    def motor_torque(self, pwm: np.ndarray) -> np.ndarray:
        """τ_motor [N·m] for a duty cycle; the amplifier saturates at |PWM| = 1. NaN counts as 0."""
        duty = np.minimum(np.maximum(pwm, -1.0), 1.0)  # NaN survives min/max; it is zeroed next
        duty[np.isnan(duty)] = 0.0
        return self._torque_per_pwm * duty

    def step(self, state: JointState, pwm: np.ndarray) -> JointState:
        """Advance one sample period holding `pwm` (shape (lanes,)); returns the new state, with
        the torque that was applied."""
        if self._one_lane is not None:
            position, velocity, torque = hold_one_lane(self._one_lane, float(state.position[0]),
                                                       float(state.velocity[0]), float(pwm[0]))
            return JointState(np.array([position]), np.array([velocity]), np.array([torque]))
        torque = self.motor_torque(pwm)
        position, velocity = state.position.copy(), state.velocity.copy()
        # In-place ufuncs on preallocated buffers: at a dozen lanes the cost is per numpy call,
        # not per element, and this loop runs four times per control period.
        gravity, friction = self._gravity_buffer, self._friction_buffer
        inverse_smoothing, coulomb, viscous, substep = self._substep_operands
        gravity_peak, velocity_gain = self._gravity_peak, self._velocity_gain
        # Positional out= (the keyword costs a numpy call more); same operations, same order.
        for _ in range(self.config.substeps):
            np.sin(position, gravity)
            np.multiply(gravity, gravity_peak, gravity)
            np.multiply(velocity, inverse_smoothing, friction)
            np.tanh(friction, friction)
            np.multiply(friction, coulomb, friction)
            np.subtract(friction, gravity, friction)  # h = +G sin(q) drives the link, friction opposes it
            np.multiply(velocity, viscous, gravity)
            np.add(friction, gravity, friction)
            np.subtract(torque, friction, friction)
            np.multiply(friction, velocity_gain, friction)
            np.add(velocity, friction, velocity)
            np.multiply(velocity, substep, gravity)
            np.add(position, gravity, position)
        below, above = position < self._position_min, position > self._position_max
        if below.any() or above.any():
            position = np.clip(position, self._position_min, self._position_max)
            velocity = np.where((below & (velocity < 0)) | (above & (velocity > 0)), 0.0, velocity)
        return JointState(position, velocity, torque)

    def lane_parameters(self) -> "LaneParameters":
        """Every lane's parameters as the vectorised `step` and `measure` use them, one float64
        array of shape (lanes,) each (identical copies: the common value repeated), for a loop
        that advances the lanes elementwise elsewhere (`rbf_controller.study.compiled_loop`)."""
        def lanes(value):
            return np.array(np.broadcast_to(np.asarray(value, dtype=float), (self.lanes,)))

        resolution = (self._resolution if self._uniform else
                      [2.0 * math.pi / c.encoder_counts_per_rev if c.encoder_counts_per_rev else 0.0 for c in self.configs])
        return LaneParameters(
            torque_per_pwm=lanes(self._torque_per_pwm), gravity_peak=lanes(self._gravity_peak),
            velocity_gain=lanes(self._velocity_gain), inverse_smoothing=lanes(self._inverse_smoothing),
            coulomb_friction=lanes(self._coulomb), viscous_friction=lanes(self._viscous),
            position_min=lanes(self._position_min), position_max=lanes(self._position_max),
            resolution=lanes(resolution), substep=float(self._substep), substeps=int(self.config.substeps))

    def lane_constants(self, lane: int) -> "LaneConstants":
        """`lane`'s parameters as Python floats, as `hold_one_lane` takes them."""
        p = self.lane_parameters()
        return LaneConstants(*(float(getattr(p, name)[lane]) for name in LaneConstants._fields[:-2]),
                             p.substep, p.substeps)

    def measurement_noise(self, samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The noise of the next `samples` calls of `measure`, drawn now from the same generators
        in the same order: (position increment [rad], shape (samples, lanes); lanes with position
        noise, bool (lanes,); velocity increment [rad/s]; lanes with velocity noise). Each
        increment is std · z, the product `measure` adds; a lane without that noise gets 0 and
        must be left untouched (not x + 0). The generators advance as that many measurements
        would have advanced them (a bank's by exactly `samples`, not to the next block)."""
        if not self._uniform:
            return self._lane_noise.increments(samples)
        c = self.config
        draws = int(bool(c.position_noise_std)) + int(bool(c.velocity_noise_std))
        normal = self._rng.standard_normal(samples * draws).reshape(samples, draws)
        position, velocity = np.zeros((samples, self.lanes)), np.zeros((samples, self.lanes))
        if c.position_noise_std:
            position[:] = (c.position_noise_std * normal[:, 0])[:, None]
        if c.velocity_noise_std:
            velocity[:] = (c.velocity_noise_std * normal[:, draws - 1])[:, None]
        return (position, np.full(self.lanes, bool(c.position_noise_std)),
                velocity, np.full(self.lanes, bool(c.velocity_noise_std)))

    def measure(self, state: JointState) -> Measurement:
        """The driver's reading of `state`: quantised, optionally noisy (draws from the seeded
        generator(s)); the effort is the state's torque."""
        if not self._uniform:
            position, velocity = self._lane_noise.measure(state.position, state.velocity)
            effort = np.zeros(self.lanes) if state.torque is None else state.torque
            return Measurement(position, velocity, effort)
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


class _LaneNoise:
    """Measurement of a bank of different plants: each lane's noise from its own seeded stream,
    and its own encoder resolution.

    A lone plant draws, per measurement, one position sample (when position_noise_std > 0) then
    one velocity sample (when velocity_noise_std > 0) from default_rng(noise_seed). Lanes with
    the same (seed, position on, velocity on) therefore draw the same numbers: they share a
    stream. Each stream is drawn in blocks (Generator.standard_normal(n) gives the numbers of n
    single draws, in order), and one gather per measurement hands each lane its stream's sample,
    so the cost does not grow with the number of distinct plants. Lanes without a noise or
    quantisation are left untouched (no `x + 0·z`, which could turn -0.0 into 0.0).
    """

    BLOCK = 4096  # measurements drawn per refill: 4096 × streams × 2 floats

    def __init__(self, configs: Sequence[PlantConfig]) -> None:
        lanes = len(configs)
        keys = [(c.noise_seed, bool(c.position_noise_std), bool(c.velocity_noise_std)) for c in configs]
        streams = [key for key in dict.fromkeys(keys) if key[1] or key[2]]
        self._generators = [np.random.default_rng(seed) for seed, _, _ in streams]
        self._draws_per_measurement = [int(p) + int(v) for _, p, v in streams]
        stream_of = {key: index for index, key in enumerate(streams)}
        position_std = np.array([c.position_noise_std for c in configs], dtype=float)
        velocity_std = np.array([c.velocity_noise_std for c in configs], dtype=float)
        self._position_lanes, self._position_column = self._columns(keys, stream_of, position_std, 1)
        self._velocity_lanes, self._velocity_column = self._columns(keys, stream_of, velocity_std, 2)
        self._position_std = position_std[self._position_lanes]
        self._velocity_std = velocity_std[self._velocity_lanes]
        resolution = np.array([2.0 * math.pi / c.encoder_counts_per_rev if c.encoder_counts_per_rev else 0.0
                               for c in configs])
        self._quantised = np.flatnonzero(resolution)
        self._quantised_mask = resolution != 0.0
        self._resolution = resolution[self._quantised]
        self._all_quantised = len(self._quantised) == lanes
        self._offsets = np.concatenate([[0], np.cumsum(self._draws_per_measurement)[:-1]]).astype(np.intp)
        self._position_index = np.array([self._offsets[s] for s, _ in self._position_column], dtype=np.intp)
        self._velocity_index = np.array([self._offsets[s] + int(after_position) for s, after_position in
                                         self._velocity_column], dtype=np.intp)
        self._block, self._used = None, self.BLOCK

    @staticmethod
    def _columns(keys, stream_of, std, switch):
        """The lanes with this noise on, and for each (its stream, whether the stream draws a
        position sample before this one): a row of draws holds the streams side by side, each
        with its position draw (if on) then its velocity draw (if on)."""
        lanes, columns = [], []
        for lane, key in enumerate(keys):
            if std[lane]:
                lanes.append(lane)
                columns.append((stream_of[key], switch == 2 and key[1]))
        return np.array(lanes, dtype=np.intp), columns

    def _refill(self) -> None:
        """Draw BLOCK measurements of every stream: rows are measurements, and each stream's
        columns hold its draws of that measurement in the lone plant's order."""
        block = np.empty((self.BLOCK, sum(self._draws_per_measurement)))
        for generator, draws, offset in zip(self._generators, self._draws_per_measurement, self._offsets):
            block[:, offset:offset + draws] = generator.standard_normal(self.BLOCK * draws).reshape(self.BLOCK, draws)
        self._block, self._used = block, 0

    def increments(self, samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`SimulatedJoint.measurement_noise` of the bank: the next `samples` rows of draws (the
        rows `measure` would take, from the same streams), as per-lane increments std · z."""
        lanes = len(self._quantised_mask)
        rows = np.empty((samples, sum(self._draws_per_measurement)))
        start = self._used if self._block is not None else self.BLOCK
        taken = min(samples, self.BLOCK - start) if self._generators else 0
        if taken:  # rows of the current block not used yet come first
            rows[:taken] = self._block[start:start + taken]
            self._used += taken
        rest = samples - taken
        if rest:
            for generator, draws, offset in zip(self._generators, self._draws_per_measurement, self._offsets):
                rows[taken:, offset:offset + draws] = generator.standard_normal(rest * draws).reshape(rest, draws)
            self._block, self._used = None, self.BLOCK  # the next measure draws a new block
        position, velocity = np.zeros((samples, lanes)), np.zeros((samples, lanes))
        position_noisy, velocity_noisy = np.zeros(lanes, dtype=bool), np.zeros(lanes, dtype=bool)
        if len(self._position_lanes):
            position[:, self._position_lanes] = self._position_std * rows[:, self._position_index]
            position_noisy[self._position_lanes] = True
        if len(self._velocity_lanes):
            velocity[:, self._velocity_lanes] = self._velocity_std * rows[:, self._velocity_index]
            velocity_noisy[self._velocity_lanes] = True
        return position, position_noisy, velocity, velocity_noisy

    def measure(self, position: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(measured position [rad], measured velocity [rad/s]), shape (lanes,), from the true ones."""
        if self._generators:
            if self._used == self.BLOCK:
                self._refill()
            row = self._block[self._used]
            self._used += 1
            if len(self._position_lanes):
                position = position.copy()
                position[self._position_lanes] += self._position_std * row[self._position_index]
            if len(self._velocity_lanes):
                velocity = velocity.copy()
                velocity[self._velocity_lanes] += self._velocity_std * row[self._velocity_index]
        if self._all_quantised:
            position = np.round(position / self._resolution) * self._resolution
        elif len(self._quantised):
            position = position.copy()
            lanes = self._quantised
            position[lanes] = np.round(position[lanes] / self._resolution) * self._resolution
        return position, velocity
