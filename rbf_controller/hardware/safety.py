"""The QArm driver's safety rules, without ROS: which PWM reaches the motors at each sample.

    safety = DriverSafety.for_qarm(board.pwm_joints, command_timeout=0.02, limit_margin=0.05,
                                   temperature_limit=70.0)
    safety.accept_command(values, now_ns)          # each joint_pwm_cmd, one value per PWM joint
    pwm = safety.decide(sample, now_ns)            # each hardware-clock sample -> PWM to write
    board.write(pwm, safety.led)

At each sample, in this order (the first that applies sets `state` and `reason`):
1. hot motor (FAULT, latched until restart): a plausible temperature of any of the five motors
   above `temperature_limit` -> PWM 0 on every PWM joint from then on.
2. implausible reading (FAULT, while it lasts): any of the 25 values non-finite or beyond its
   plausible range (`PLAUSIBLE`: a position more than 0.5 rad beyond the URDF's limits, a speed
   above 10 x the URDF's velocity limit, ...) -> PWM 0 on every PWM joint; control resumes at
   the first valid sample.
3. no valid command (WATCHDOG): none yet, the latest was invalid (wrong length, non-finite), or
   the latest valid one arrived more than `command_timeout` ago -> PWM 0 on every PWM joint.
   A command is held for one period, so PWM 0 is written at most command_timeout + one period
   after the last command arrived.
4. otherwise (RUNNING): the command, except PWM 0 on a joint within `limit_margin` of its URDF
   limit and commanded outward (positive PWM drives a joint towards its upper limit, as
   torque = torque_per_pwm · PWM in the plant models); that joint is counted in `limit_stops`.

The LED (`led`, RGB in [0, 1]) shows the state: green running, yellow watchdog, red fault.
`decide` works on the sample as Python floats (cheaper than numpy calls on 25 values) and
writes into the preallocated `pwm`.
"""

from __future__ import annotations

import math

import numpy as np

from rbf_controller.core.urdf_limits import joint_limits
from rbf_controller.core.validation import ConfigError, check_real
from rbf_controller.hardware.qarm_board import (ARM_JOINTS, CURRENT, MEASURED_PWM, POSITION, SAMPLE_SIZE, SPEED,
                                                TEMPERATURE, Sample, check_pwm_joints)
from rbf_controller.paths import urdf_file

RUNNING, WATCHDOG, FAULT = "running", "watchdog", "fault"
LED_RUNNING, LED_WATCHDOG, LED_FAULT, LED_OFF = (0.0, 1.0, 0.0), (1.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0)
_TEMPERATURE_START = TEMPERATURE.start
LEDS = {RUNNING: LED_RUNNING, WATCHDOG: LED_WATCHDOG, FAULT: LED_FAULT}

# What a reading may be before it is taken for a fault of the sensor or the link rather than a
# state of the arm (a value beyond these is no joint's state: a unit error, a bit flip, NaN).
PLAUSIBLE_POSITION_MARGIN = 0.5   # [rad] beyond the URDF's limits (the arm's hard stops are closer)
PLAUSIBLE_SPEED_FACTOR = 10.0     # x the URDF's velocity limit [rad/s]
PLAUSIBLE_GRIPPER = (-0.5, 1.5)   # gripper position (0.1 open ... 0.9 closed)
PLAUSIBLE_CURRENT = 100.0         # [A] (a stall is 8.8 A)
PLAUSIBLE_TEMPERATURE = (-50.0, 300.0)  # [°C]
PLAUSIBLE_PWM = 1.5               # measured duty cycle (the amplifier applies [-1, 1])

SAFETY_LIMITS = {  # parameter: (checker limits) - the driver's parameter rows use them
    "command_timeout": dict(low=0.0, low_open=True, high=10.0),
    "limit_margin": dict(low=0.0, high=0.5),
    "temperature_limit": dict(low=0.0, high=PLAUSIBLE_TEMPERATURE[1]),
}


class DriverSafety:
    """The rules of the module docstring for PWM joints at `pwm_indices` (into base, shoulder,
    elbow, wrist), with the arm's URDF limits `lower`, `upper` [rad] and `velocity_limit`
    [rad/s] (shape (4,), ARM_JOINTS order). Times [s]; temperatures [°C]."""

    def __init__(self, pwm_indices, lower, upper, velocity_limit, *, command_timeout: float, limit_margin: float,
                 temperature_limit: float) -> None:
        self.pwm_indices = np.array(pwm_indices, dtype=np.intp)
        self.n = len(self.pwm_indices)
        self.command_timeout = check_real("command_timeout", command_timeout, **SAFETY_LIMITS["command_timeout"])
        self.limit_margin = check_real("limit_margin", limit_margin, **SAFETY_LIMITS["limit_margin"])
        self.temperature_limit = check_real("temperature_limit", temperature_limit,
                                            **SAFETY_LIMITS["temperature_limit"])
        lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        velocity_limit = np.asarray(velocity_limit, dtype=float)
        if lower.shape != (4,) or upper.shape != (4,) or velocity_limit.shape != (4,):
            raise ConfigError("lower, upper, velocity_limit: 4 values each (base, shoulder, elbow, wrist)")
        self._timeout_ns = int(round(self.command_timeout * 1e9))
        self._upper_guard = upper[self.pwm_indices] - self.limit_margin
        self._lower_guard = lower[self.pwm_indices] + self.limit_margin
        self.lower, self.upper = lower, upper
        # Plausible range of each of the 25 sample values (Sample.values layout).
        low, high = np.empty(SAMPLE_SIZE), np.empty(SAMPLE_SIZE)
        low[CURRENT], high[CURRENT] = -PLAUSIBLE_CURRENT, PLAUSIBLE_CURRENT
        low[POSITION] = np.append(lower - PLAUSIBLE_POSITION_MARGIN, PLAUSIBLE_GRIPPER[0])
        high[POSITION] = np.append(upper + PLAUSIBLE_POSITION_MARGIN, PLAUSIBLE_GRIPPER[1])
        fastest = np.append(velocity_limit, velocity_limit.max()) * PLAUSIBLE_SPEED_FACTOR
        low[SPEED], high[SPEED] = -fastest, fastest
        low[TEMPERATURE], high[TEMPERATURE] = PLAUSIBLE_TEMPERATURE
        low[MEASURED_PWM], high[MEASURED_PWM] = -PLAUSIBLE_PWM, PLAUSIBLE_PWM
        self.plausible_low, self.plausible_high = low, high
        self._low_list, self._high_list = low.tolist(), high.tolist()
        self._upper_guard_list, self._lower_guard_list = self._upper_guard.tolist(), self._lower_guard.tolist()
        self._position_sample_indices = [POSITION.start + int(j) for j in self.pwm_indices]

        self.command = np.zeros(self.n)     # the latest valid command
        self.command_ns: int | None = None  # when it arrived (monotonic [ns])
        self.command_valid = False          # False: none yet, or the latest one was invalid
        self.pwm = np.zeros(self.n)         # what decide() returned last
        self.state, self.reason = WATCHDOG, "no command yet"
        self.hot_joint: int | None = None   # the motor (0-4) whose temperature latched the fault
        self.counters = dict(commands=0, invalid_commands=0, command_timeouts=0, implausible_samples=0,
                             limit_stops=0, hot_faults=0)
        self._command_floats: list[float] = [0.0] * self.n  # `command` as Python floats
        self._timed_out = False

    @classmethod
    def for_qarm(cls, pwm_joints, *, urdf=None, **rules) -> "DriverSafety":
        """The rules for the QArm's `pwm_joints` with the limits of `urdf` (default the package's
        urdf/qarm.urdf); `rules`: command_timeout, limit_margin, temperature_limit."""
        names = check_pwm_joints(pwm_joints)
        lower, upper, velocity = joint_limits(urdf if urdf is not None else urdf_file("qarm.urdf"), ARM_JOINTS)
        return cls([ARM_JOINTS.index(name) for name in names], lower, upper, velocity, **rules)

    # -- commands ---------------------------------------------------------------------------------

    def accept_command(self, values, now_ns: int) -> bool:
        """Take a command (one duty cycle per PWM joint); False (PWM 0 until a valid one comes)
        when it has the wrong length or a non-finite value."""
        self.counters["commands"] += 1
        # A float array (the one-process loop's, each sample): its few values as Python floats,
        # which check quicker than a numpy call on them; anything else through numpy as given.
        if type(values) is np.ndarray and values.dtype == np.float64 and values.ndim == 1:
            floats = values.tolist()
            finite = len(floats) == self.n and all(map(math.isfinite, floats))
        else:
            floats = None
            finite = values is not None and len(values) == self.n and bool(np.isfinite(values).all())
        if not finite:
            self.counters["invalid_commands"] += 1
            self.command_valid = False
            return False
        self.command[:] = values
        self._command_floats = floats if floats is not None else self.command.tolist()
        self.command_ns = now_ns
        self.command_valid = True
        self._timed_out = False
        return True

    def command_age(self, now_ns: int) -> float | None:
        """[s] since the latest valid command arrived; None before the first."""
        return None if self.command_ns is None else (now_ns - self.command_ns) * 1e-9

    # -- each sample ------------------------------------------------------------------------------

    def decide(self, sample: Sample, now_ns: int) -> np.ndarray:
        """The PWM to write for `sample` at `now_ns` (monotonic [ns]): shape (n,), pwm_joints order
        (the array `pwm`, overwritten by the next call)."""
        # Python floats: 25 comparisons and a few joints cost less than the numpy calls on them.
        values = sample.values.tolist()
        plausible = True
        for low, value, high in zip(self._low_list, values, self._high_list):
            if not low <= value <= high:  # NaN fails both comparisons
                plausible = False
                break
        if plausible and self.hot_joint is None:
            temperatures = values[_TEMPERATURE_START:_TEMPERATURE_START + 5]
            hottest_temperature = max(temperatures)
            if hottest_temperature > self.temperature_limit:
                self.hot_joint = temperatures.index(hottest_temperature)  # the first of the hottest
                self.counters["hot_faults"] += 1
        if self.hot_joint is not None:
            return self._zero(FAULT, f"motor {self.hot_joint} above temperature_limit {self.temperature_limit:g} "
                                     "(latched until restart)")
        if not plausible:
            self.counters["implausible_samples"] += 1
            return self._zero(FAULT, "implausible reading")
        if not self.command_valid:
            return self._zero(WATCHDOG, "no command yet" if self.command_ns is None else "invalid command")
        if now_ns - self.command_ns > self._timeout_ns:
            if not self._timed_out:
                self._timed_out = True
                self.counters["command_timeouts"] += 1
            return self._zero(WATCHDOG, "command older than command_timeout")
        # Within the margin of a limit and commanded outward: PWM 0 on that joint.
        pwm = self.pwm
        stopped = False
        for i, (command, sample_index, upper_guard, lower_guard) in enumerate(zip(
                self._command_floats, self._position_sample_indices, self._upper_guard_list, self._lower_guard_list)):
            position = values[sample_index]
            if (position >= upper_guard and command > 0.0) or (position <= lower_guard and command < 0.0):
                command = 0.0
                stopped = True
            pwm[i] = command
        if stopped:
            self.counters["limit_stops"] += 1
        self.state, self.reason = RUNNING, ""
        return pwm

    def _zero(self, state: str, reason: str) -> np.ndarray:
        self.pwm[:] = 0.0
        self.state, self.reason = state, reason
        return self.pwm

    @property
    def led(self) -> tuple:
        """The LED colour of the current state (RGB in [0, 1])."""
        return LEDS[self.state]


__all__ = ["DriverSafety", "RUNNING", "WATCHDOG", "FAULT", "LED_RUNNING", "LED_WATCHDOG", "LED_FAULT", "LED_OFF",
           "LEDS", "SAFETY_LIMITS", "PLAUSIBLE_POSITION_MARGIN", "PLAUSIBLE_SPEED_FACTOR"]
