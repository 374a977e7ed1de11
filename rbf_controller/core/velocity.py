"""Joint velocity from positions alone, for drivers that publish no velocity.

sensor_msgs/JointState allows an empty `velocity`; the control law needs q' (in e' and s). The
estimate is the backward difference of the measured position passed through a first-order
low-pass filter of cut-off f_c, discretised with the actual sample interval:

    v_raw(k) = (q(k) - q(k-1)) / dt(k)                         [rad/s]
    v(k)     = v(k-1) + a(k) (v_raw(k) - v(k-1)),  a(k) = dt(k) / (τ + dt(k)),  τ = 1 / (2π f_c)

so that v(k) = v(k-1) + (q(k) - q(k-1) - dt·v(k-1)) / (τ + dt): a short or jittery interval
cannot blow the estimate up (a dt → 0 gives a → 0), and the filter's time constant stays τ
whatever the driver's rate. The price is a lag of about τ (3.2 ms at the default 50 Hz) and
the encoder's quantisation, which the filter spreads out rather than removes: at 4096 counts
per revolution and 500 Hz one count is 0.77 rad/s of raw difference.

The filter starts from rest (v = 0) at the first sample, as every trial starts at rest at home.
State is explicit: `initial_state(n)`, then `update(state, q, dt)` returns (state, v).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class VelocityEstimate(NamedTuple):
    """Filter state: the last position [rad] (None before the first sample) and estimate [rad/s], shape (n,)."""

    position: np.ndarray | None
    velocity: np.ndarray


class FilteredDifference:
    """First-order low-pass filtered backward difference of position, cut-off `cutoff_hz` [Hz] > 0."""

    def __init__(self, cutoff_hz: float) -> None:
        if not cutoff_hz > 0.0 or not math.isfinite(cutoff_hz):
            raise ValueError(f"cutoff_hz = {cutoff_hz!r} must be a positive number")
        self.cutoff_hz = float(cutoff_hz)
        self.time_constant = 1.0 / (2.0 * math.pi * self.cutoff_hz)  # τ [s]

    @staticmethod
    def initial_state(n_joints: int) -> VelocityEstimate:
        return VelocityEstimate(None, np.zeros(n_joints))

    def update(self, state: VelocityEstimate, position: np.ndarray, dt: float) -> tuple[VelocityEstimate, np.ndarray]:
        """(next state, v [rad/s]) after measuring `position` [rad], shape (n,), dt [s] > 0 after the last one."""
        position = np.array(position, dtype=float)
        if state.position is None:
            return VelocityEstimate(position, state.velocity), state.velocity
        velocity = state.velocity + (position - state.position - dt * state.velocity) / (self.time_constant + dt)
        return VelocityEstimate(position, velocity), velocity

    @staticmethod
    def restart(state: VelocityEstimate, position: np.ndarray) -> VelocityEstimate:
        """Take `position` as the last sample without updating the estimate: after a gap or a time jump
        the difference to the previous sample means nothing, the next interval is measured from here."""
        return VelocityEstimate(np.array(position, dtype=float), state.velocity)
