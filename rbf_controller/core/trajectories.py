"""Reference trajectories: square, triangular and sinusoidal waves with their derivatives.

Every wave holds `offset` until `start_delay`, then oscillates with `amplitude` around it:

    sine:      q_d = offset + A sin(2π τ / P)                        τ = t - start_delay ≥ 0
    triangle:  q_d = offset + A tri(τ / P), tri rising from 0 to 1 at P/4, to -1 at 3P/4
    square:    q_d = offset + A sign(sin(2π τ / P)): +A for the first half period, then -A

Velocity and acceleration are the analytic derivatives where they exist; at the corners of the
triangle and the jumps of the square they are taken as their one-sided value (0 for the square),
since a step has no finite derivative to feed forward. Positions are [rad], velocities [rad/s],
accelerations [rad/s²]; `t` [s] may be a scalar or an array of any shape.

Phase lags (`phase_lagged`): for several joints moving together, joint i gets the same wave
delayed by lags[i] periods, lags[i] in [0, 1):

    q_d,i(t) = q_d(t - lags[i] P)        for t ≥ start_delay + lags[i] P

It is the wave with start delay start_delay + lags[i] P: each joint holds the offset until its own
start, then begins the wave from its beginning, so a lag adds no jump in position (the sine and
the triangle start from the offset; the square takes its first step then, as without a lag). A
lag of 0 is the wave itself. Lags are fractions of a period: a lag of 1 or more is refused, as
it would be a lag below 1 plus whole periods of waiting at the offset.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rbf_controller.core.inputs import InputBounds, InputRejected, JointSelector, checked_reference
from rbf_controller.core.validation import ConfigError, check_choice, check_joint_names, check_real, refuse_unknown_keys

SHAPES = ("square", "triangle", "sine")
PHASE_LAG_LIMITS = dict(low=0.0, high=1.0, high_open=True)  # [periods]
# The waves' ranges (ReferenceConfig; the reference node's parameters). Positions up to the top of
# the controller's max_position range (1000 rad): a wave beyond it is refused by every controller.
# Periods from 1 ms (a wave that no 500 Hz loop follows any more) to 10^6 s (11.6 days).
MAX_POSITION = 1e3  # [rad]; test_references checks it is core.config's top of max_position
AMPLITUDE_LIMITS = dict(low=0.0, low_open=True, high=MAX_POSITION)  # [rad]
OFFSET_LIMITS = dict(low=-MAX_POSITION, high=MAX_POSITION)  # [rad]
PERIOD_LIMITS = dict(low=1e-3, high=1e6)  # [s]
START_DELAY_LIMITS = dict(low=0.0, high=1e6)  # [s], as given; a phase lag adds up to one period
# A published trajectory: at most MAX_POINTS points, counted before anything is allocated. The
# reference node's peak resident memory is ≈1.0 KiB per point for one joint, ≈1.4 KiB for four
# (measured: 1,044 and 1,473 MiB at 10^6 points), so 2·10^6 points take ≈2 and ≈2.9 GiB; the
# controller decodes such trajectories off its loop (benchmarks/realtime.py: ~10^6 points).
MAX_POINTS = 2_000_000
DURATION_LIMITS = dict(low=0.0, low_open=True, high=1e6)  # [s]
SAMPLE_PERIOD_LIMITS = dict(low=1e-4, high=1e3)  # [s]; 10 kHz at most, for a trajectory or a stream


@dataclass(frozen=True)
class ReferenceConfig:
    """One reference wave. amplitude [rad] in (0, 1000], period [s] in [10⁻³, 10⁶], offset [rad]
    in [-1000, 1000], start_delay [s] in [0, 2·10⁶] (up to 10⁶ as given, plus a phase lag of
    up to one period: `phase_lagged`). The ranges are the *_LIMITS above."""

    shape: str
    amplitude: float
    period: float
    offset: float = 0.0
    start_delay: float = 0.0

    def __post_init__(self) -> None:
        check_choice("shape", self.shape, SHAPES)
        object.__setattr__(self, "amplitude", check_real("amplitude", self.amplitude, **AMPLITUDE_LIMITS))
        object.__setattr__(self, "period", check_real("period", self.period, **PERIOD_LIMITS))
        object.__setattr__(self, "offset", check_real("offset", self.offset, **OFFSET_LIMITS))
        object.__setattr__(self, "start_delay", check_real("start_delay", self.start_delay, low=0.0,
                                                           high=START_DELAY_LIMITS["high"] + PERIOD_LIMITS["high"]))

    @classmethod
    def from_mapping(cls, values: dict) -> "ReferenceConfig":
        refuse_unknown_keys("reference", values, cls.__dataclass_fields__)
        return cls(**values)

    def limits(self) -> tuple[float, float]:
        """Lowest and highest position the wave reaches [rad]."""
        return self.offset - self.amplitude, self.offset + self.amplitude


def sample(config: ReferenceConfig, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, acceleration) of the reference at times `t`, each shaped like `t`."""
    t = np.asarray(t, dtype=float)
    tau = t - config.start_delay
    started = tau >= 0.0
    tau = np.where(started, tau, 0.0)
    amplitude, period = config.amplitude, config.period
    omega = 2.0 * np.pi / period
    if config.shape == "sine":
        unit = np.sin(omega * tau)
        unit_rate = omega * np.cos(omega * tau)
        unit_accel = -(omega**2) * unit
    elif config.shape == "triangle":
        phase = np.mod(tau / period, 1.0)
        # rising on [0, 1/4) and [3/4, 1), falling on [1/4, 3/4): slope ±4/P
        rising = (phase < 0.25) | (phase >= 0.75)
        unit = np.where(phase < 0.25, 4.0 * phase, np.where(phase < 0.75, 2.0 - 4.0 * phase, 4.0 * phase - 4.0))
        unit_rate = np.where(rising, 4.0 / period, -4.0 / period)
        unit_accel = np.zeros_like(tau)
    else:  # square
        unit = np.where(np.mod(tau / period, 1.0) < 0.5, 1.0, -1.0)
        unit_rate = np.zeros_like(tau)
        unit_accel = np.zeros_like(tau)
    position = config.offset + amplitude * np.where(started, unit, 0.0)
    velocity = amplitude * np.where(started, unit_rate, 0.0)
    acceleration = amplitude * np.where(started, unit_accel, 0.0)
    return position, velocity, acceleration


def wave_peaks(config: ReferenceConfig) -> tuple[float, float, float]:
    """The largest |position| [rad], |velocity| [rad/s], |acceleration| [rad/s²] the wave reaches
    (its samples stay within them): |offset| + A; sine A ω and A ω² (ω = 2π / P); triangle 4A / P
    and 0; square 0 and 0 (its jumps have no derivative fed forward)."""
    amplitude, omega = config.amplitude, 2.0 * np.pi / config.period
    position = abs(config.offset) + amplitude
    if config.shape == "sine":
        return position, amplitude * omega, amplitude * omega**2
    if config.shape == "triangle":
        return position, 4.0 * amplitude / config.period, 0.0
    return position, 0.0, 0.0


def check_phase_lags(lags: Sequence[float]) -> tuple[float, ...]:
    """`lags` [periods] as floats, one per joint: at least one, each finite and in [0, 1).

    ConfigError naming `phase_lags[i]`, its value and the range otherwise.
    """
    is_list = lags.ndim == 1 if isinstance(lags, np.ndarray) else \
        isinstance(lags, Sequence) and not isinstance(lags, (str, bytes))
    if not is_list:
        raise ConfigError(f"phase_lags = {lags!r} is not a list; give one lag [periods] per joint")
    if len(lags) == 0:
        raise ConfigError("phase_lags is empty; give one lag [periods] per joint (0 for none)")
    return tuple(check_real(f"phase_lags[{i}]", lag, **PHASE_LAG_LIMITS) for i, lag in enumerate(lags))


def phase_lagged(config: ReferenceConfig, lags: Sequence[float]) -> tuple[ReferenceConfig, ...]:
    """One wave per joint: `config` delayed by lags[i] periods for joint i (its start_delay
    + lags[i] · period [s]), lags as `check_phase_lags` accepts them."""
    return tuple(dataclasses.replace(config, start_delay=config.start_delay + lag * config.period)
                 for lag in check_phase_lags(lags))


def point_count(duration: float, sample_period: float) -> int:
    """The points of a trajectory over `duration` [s] every `sample_period` [s]:
    round(duration / sample_period), from 1 to MAX_POINTS; ConfigError otherwise. Arithmetic on
    the two numbers only, so nothing is allocated for a count that is refused."""
    ratio = duration / sample_period if sample_period > 0 else float("inf")
    if not ratio < MAX_POINTS + 0.5:  # also inf and NaN
        raise ConfigError(f"duration / sample_period = {duration:g} s / {sample_period:g} s = {ratio:.4g} points, "
                          f"more than the {MAX_POINTS:,} a trajectory may have; raise sample_period or lower duration")
    count = int(round(ratio))
    if count < 1:
        raise ConfigError(f"duration / sample_period = {duration:g} s / {sample_period:g} s rounds to 0 points; "
                          "a trajectory needs at least one: lower sample_period or raise duration")
    return count


def wave_samples(configs: Sequence[ReferenceConfig], duration: float, sample_period: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Joint i's wave configs[i] at k · sample_period [s], k = 0 .. round(duration / sample_period) - 1:
    (times [ns] int64 (M,), positions [rad], velocities [rad/s], accelerations [rad/s²] (M, n)).
    The count is checked first (`point_count`: ConfigError beyond MAX_POINTS or below 1)."""
    samples = point_count(duration, sample_period)
    times = np.arange(samples) * sample_period
    waves = [sample(config, times) for config in configs]
    # (samples, joints) per quantity; with no samples, still one column per joint.
    position, velocity, acceleration = (np.column_stack([wave[k] for wave in waves]) for k in range(3))
    return np.round(times * 1e9).astype(np.int64), position, velocity, acceleration


def widest_bounds() -> InputBounds:
    """The largest max_position [rad], max_velocity [rad/s] and max_acceleration [rad/s²] a
    controller accepts (the upper ends of core.config's ranges): a reference beyond them is
    refused by every controller, whatever its bounds."""
    from rbf_controller.core.config import PER_JOINT_PARAMETERS  # the controller's rows; a heavier module

    return InputBounds(*(PER_JOINT_PARAMETERS[field][2]["high"]
                         for field in ("max_position", "max_velocity", "max_acceleration")))


def check_published_reference(joints: Sequence[str], times_ns, positions, velocities, accelerations) -> None:
    """Refuse a reference for `joints` that a controller of exactly these joints would refuse, as
    far as a publisher knows: the controller's rule for joint names (check_joint_names) and its
    check of a reference (core.inputs.checked_reference: points, lengths, finite values, order),
    against `widest_bounds` (a controller's own bounds are its parameters, unknown here).

    times_ns (M,) [ns]; positions, velocities, accelerations (M, len(joints)). ConfigError
    naming the controller's reason otherwise.
    """
    joints = check_joint_names(list(joints))
    try:
        checked_reference(joints, JointSelector(joints, widest_bounds()), times_ns, positions, velocities,
                          accelerations)
    except InputRejected as error:
        raise ConfigError(f"the controller would refuse this reference ({error.reason}): {error}") from None
