"""Whether the latest JointState is still fresh enough to control with.

The controller commands PWM 0 rather than a torque computed from an old measurement. A state is
too old when it is older than the state timeout (`state_timeout` seconds, or by default
`TIMEOUT_PERIODS` periods of the rate the stamps show), judged three ways:

- its age: on the wall clock since it arrived (steady clock), whatever the driver stamps; on sim
  time since its stamp, the simulated time of the measurement (this node's view of /clock lags
  the simulation, and a lagging clock that jumps forward must not look like silence, or a
  lock-step run would get a spurious PWM 0 as an extra command);
- its lateness on arrival (wall clock only): the DDS transit time less the quickest of the last
  `LATENESS_WINDOW` seconds (`core.inputs.ArrivalDelay`), i.e. the time it waited behind a stall
  of this process;
- the step that answers it (`stalled`): a step that finished later than the timeout after the
  state's origin (its arrival less its lateness) answers an old measurement.

On the wall clock the controller checks it by an alarm (`alarm_ns`): due when the latest state
expires, then, while no fresh state comes, every `repeat_period` (a quarter of the timeout, at
most 5 ms), so PWM 0 is repeated on a schedule rather than found by a fast periodic check.

No ROS import: the clocks are passed in, so the class is tested with fake ones.
"""

from __future__ import annotations

import enum
import time
from collections.abc import Callable

from rbf_controller.core.inputs import ArrivalDelay, SampleClock

TIMEOUT_PERIODS = 5  # the automatic state timeout, in periods of the measured rate
REPEATS_PER_TIMEOUT = 4  # while silent, PWM 0 again every quarter of the timeout...
REPEAT_PERIOD_MAX = 0.005  # [s] ...or every 5 ms if that is shorter
REPEAT_CATCH_UP = 10  # repetitions made up after a late wake-up before the schedule is re-based (as ros.runner's periodic calls)
LATENESS_WINDOW = 2.0  # [s] over which the quickest JointState transit is the reference for lateness


class Freshness(enum.Enum):
    """What a periodic check found."""

    FRESH = "fresh"
    EXPIRED = "expired"  # the latest state just became too old: PWM 0, and say so
    SILENT = "silent"  # still too old: PWM 0 again
    RESUMED = "resumed"  # a fresh state after an expiry


class StateWatchdog:
    """Age, lateness and expiry of the latest JointState.

    sim_time: the node runs on /clock; fixed_timeout [s]: the `state_timeout` parameter (0: automatic);
    nominal_period [s]: 1 / rate_hz, the automatic timeout's base until `sample_clock` measured the
    rate; node_now_ns: the node clock [ns] (read for unstamped states on sim time and for their
    age); steady_ns, wall_ns: the steady and the wall clock [ns] (time.monotonic_ns, time.time_ns).
    `stale` is true from an expiry until the next fresh state.
    """

    def __init__(self, sim_time: bool, fixed_timeout: float, nominal_period: float, sample_clock: SampleClock,
                 node_now_ns: Callable[[], int], steady_ns: Callable[[], int] = time.monotonic_ns,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.sim_time = sim_time
        self._fixed_timeout = fixed_timeout
        self._nominal_period = nominal_period
        self._sample_clock = sample_clock
        self._node_now_ns, self._steady_ns, self._wall_ns = node_now_ns, steady_ns, wall_ns
        self._arrival = ArrivalDelay(LATENESS_WINDOW)
        self.stale = False
        self._stamp_ns: int | None = None  # of the latest state; None before the first
        self._received_ns = 0  # node clock; kept only for unstamped states on sim time
        self._received_steady_ns = 0
        self._origin_steady_ns = 0  # arrival less the time it waited in queues (its lateness)
        self._repeat_due_ns = 0  # steady clock: when a silent check is due next (while stale)

    def timeout(self) -> float:
        """[s] the age of the latest JointState at which the joint is commanded PWM 0."""
        if self._fixed_timeout > 0.0:
            return self._fixed_timeout
        return TIMEOUT_PERIODS * (self._sample_clock.measured_period or self._nominal_period)

    def lateness(self, sent_ns: int) -> float:
        """[s] how much later than usual a state sent at `sent_ns` (its DDS source timestamp;
        0: unknown) is taken now; 0 on sim time, where a stall is no age."""
        if not sent_ns or self.sim_time:
            return 0.0
        return self._arrival.lateness(sent_ns, self._wall_ns())

    def received(self, stamp_ns: int, lateness: float = 0.0) -> None:
        """A state stamped `stamp_ns` (0: unstamped) was taken, `lateness` [s] late."""
        self._stamp_ns = stamp_ns
        self._received_steady_ns = self._steady_ns()
        self._origin_steady_ns = self._received_steady_ns - int(lateness * 1e9)
        if self.sim_time and not stamp_ns:
            self._received_ns = self._node_now_ns()

    def age(self) -> float | None:
        """Seconds since the latest JointState (see the module docstring); None before the first."""
        if self._stamp_ns is None:
            return None
        if not self.sim_time:
            return (self._steady_ns() - self._received_steady_ns) * 1e-9
        return (self._node_now_ns() - (self._stamp_ns or self._received_ns)) * 1e-9

    def expiry_ns(self) -> int | None:
        """Steady-clock time [ns] at which the latest state is older than the timeout; None when
        there is none, or the expiry was already reported."""
        if self.stale or self._stamp_ns is None:
            return None
        return self._received_steady_ns + int(self.timeout() * 1e9) + 1

    def repeat_period(self) -> float:
        """[s] between two silent checks: a quarter of the timeout, at most REPEAT_PERIOD_MAX."""
        return min(self.timeout() / REPEATS_PER_TIMEOUT, REPEAT_PERIOD_MAX)

    def alarm_ns(self) -> int | None:
        """Steady-clock time [ns] of the next check the latest state needs (wall clock): its
        expiry, then, after a check found it expired, every `repeat_period` until a fresh state
        comes; None before the first state."""
        return self._repeat_due_ns if self.stale else self.expiry_ns()

    def check(self) -> tuple[Freshness, float] | None:
        """(what the latest state's age means now, the age [s]); None before the first state.
        An expired or silent verdict schedules the next silent check (`alarm_ns`) one
        `repeat_period` after the one due now: on a fixed schedule, so repetitions a late wake-up
        missed are made up at once, unless REPEAT_CATCH_UP were missed (then it starts again
        from now)."""
        age = self.age()
        if age is None:
            return None
        if age >= self.timeout():
            verdict = Freshness.SILENT if self.stale else Freshness.EXPIRED
            self.stale = True
            now, period = self._steady_ns(), int(self.repeat_period() * 1e9)
            due = self._repeat_due_ns
            if verdict is Freshness.EXPIRED or now - due > REPEAT_CATCH_UP * period:
                self._repeat_due_ns = now + period  # the first repetition, or the schedule was lost
            elif now >= due:
                self._repeat_due_ns = due + period
            return verdict, age
        if self.stale:
            self.stale = False
            return Freshness.RESUMED, age
        return Freshness.FRESH, age

    def stalled(self) -> bool:
        """Whether now is later than the timeout after the latest state's origin (wall clock only)."""
        return not self.sim_time and self._steady_ns() - self._origin_steady_ns > self.timeout() * 1e9
