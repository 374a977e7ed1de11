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

from rbf_controller.core.validation import ConfigError, check_choice, check_real, refuse_unknown_keys

SHAPES = ("square", "triangle", "sine")
PHASE_LAG_LIMITS = dict(low=0.0, high=1.0, high_open=True)  # [periods]


@dataclass(frozen=True)
class ReferenceConfig:
    """One reference wave. amplitude [rad] > 0, period [s] > 0, offset [rad], start_delay [s] ≥ 0."""

    shape: str
    amplitude: float
    period: float
    offset: float = 0.0
    start_delay: float = 0.0

    def __post_init__(self) -> None:
        check_choice("shape", self.shape, SHAPES)
        object.__setattr__(self, "amplitude", check_real("amplitude", self.amplitude, low=0.0, low_open=True))
        object.__setattr__(self, "period", check_real("period", self.period, low=0.0, low_open=True))
        object.__setattr__(self, "offset", check_real("offset", self.offset))
        object.__setattr__(self, "start_delay", check_real("start_delay", self.start_delay, low=0.0))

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
