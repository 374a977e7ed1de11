"""Checking and selecting what arrives from outside: joint states and reference trajectories.

Pure functions over plain sequences, so the nodes stay thin and every refusal is testable
without ROS. A refusal is an `InputRejected` with a short `reason` key (counted in diagnostics)
and a human-readable message.
"""

from __future__ import annotations

import bisect
import statistics

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from rbf_controller.core.velocity import FilteredDifference

VELOCITY_SOURCES = ("auto", "measured", "estimated")

class InputRejected(ValueError):
    """An input message was not used. `reason` is a stable key for counting."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class InputBounds:
    """The largest magnitudes accepted from outside, per joint (arrays of shape (n_joints,)):
    position [rad] (states and references), velocity [rad/s] (states and references) and
    acceleration [rad/s²] (references). A value beyond them is no measurement of a joint this
    controller drives (a bit flip, a unit error, a wrapped counter): refused as `out_of_range`.
    NaN and ±inf fail the same comparison, so one test per array covers both.

    reference_window: (lowest, highest) [rad], shape (n_joints,) each: where a reference's
    positions must stay, the joint limits less their margin (`ControllerConfig.reference_window`);
    a reference leaving it is refused as `outside_joint_limits`. None: ±position.
    """

    def __init__(self, position, velocity, acceleration, reference_window=None) -> None:
        self.position = np.asarray(position, dtype=float)
        self.velocity = np.asarray(velocity, dtype=float)
        self.acceleration = np.asarray(acceleration, dtype=float)
        low, high = (-self.position, self.position) if reference_window is None else reference_window
        self.reference_low = np.asarray(low, dtype=float)
        self.reference_high = np.asarray(high, dtype=float)

    @classmethod
    def of(cls, config) -> "InputBounds":
        """The bounds of a ControllerConfig (its max_position, max_velocity, max_acceleration and
        the joint limits less the margin)."""
        return cls(config.max_position, config.max_velocity, config.max_acceleration, config.reference_window())

    def reference_refusal(self, peaks: "ReferencePeaks") -> "InputRejected | None":
        """Why a reference with these per-joint peaks is refused (`out_of_range` beyond the
        magnitudes, `outside_joint_limits` outside the window), or None when it is inside."""
        magnitude = np.maximum(-peaks.position_low, peaks.position_high)
        if not ((magnitude <= self.position).all() and (peaks.velocity <= self.velocity).all()
                and (peaks.acceleration <= self.acceleration).all()):
            found = [magnitude.tolist(), peaks.velocity.tolist(), peaks.acceleration.tolist()]
            return InputRejected("out_of_range", f"reference peaks {found} (position rad, velocity rad/s, acceleration "
                                                 f"rad/s²) beyond max_position {self.position.tolist()}, max_velocity "
                                                 f"{self.velocity.tolist()}, max_acceleration {self.acceleration.tolist()}")
        if not ((peaks.position_low >= self.reference_low).all() and (peaks.position_high <= self.reference_high).all()):
            spans = ", ".join(f"[{low:.6g}, {high:.6g}]" for low, high in zip(peaks.position_low, peaks.position_high))
            allowed = ", ".join(f"[{low:.6g}, {high:.6g}]" for low, high in zip(self.reference_low, self.reference_high))
            return InputRejected("outside_joint_limits", f"reference positions span {spans} rad, outside the joint "
                                                         f"limits less limit_margin: {allowed} rad")
        return None


def _outside(values: np.ndarray, bound: np.ndarray) -> bool:
    """True if any |value| exceeds its bound or is not a number (NaN compares False)."""
    if values.shape == bound.shape and values.ndim == 1:
        # Python floats: on the few joints of a step, quicker than three numpy calls
        for value, limit in zip(values.tolist(), bound.tolist()):
            if not abs(value) <= limit:
                return True
        return False
    return np.count_nonzero(np.abs(values) <= bound) != values.size


class JointSelector:
    """Picks the controlled joints, by name, out of messages that may carry more joints, and
    checks their values: finite, and inside `bounds` when given (an `InputBounds`; the node
    replaces it when a limit is lowered).

    The name → index map is cached for the last name list seen: a driver sends the same names
    every time, so the lookup costs one list comparison per message.
    """

    def __init__(self, joints: Sequence[str], bounds: InputBounds | None = None) -> None:
        self.joints = tuple(joints)
        self.bounds = bounds
        self._names: tuple[str, ...] | None = None
        self._index: np.ndarray | None = None

    def indices(self, names: Sequence[str]) -> np.ndarray:
        # A decoder that hands out the same tuple for the same names is matched by identity.
        if names is not self._names and tuple(names) != self._names:
            position = {}
            duplicated = set()
            for i, name in enumerate(names):
                if name in position:
                    duplicated.add(name)
                position[name] = i
            missing = [j for j in self.joints if j not in position]
            if missing:
                raise InputRejected("missing_joint", f"message lacks joint(s) {', '.join(missing)}; "
                                                     f"it has: {', '.join(names) or 'none'}")
            ambiguous = [j for j in self.joints if j in duplicated]
            if ambiguous:
                # Which of the two values is the joint's? Neither can be trusted.
                raise InputRejected("duplicate_joint", f"message names joint(s) {', '.join(ambiguous)} more "
                                                       f"than once: {', '.join(names)}")
            self._names, self._index = tuple(names), np.array([position[j] for j in self.joints])
        return self._index

    def state(self, names: Sequence[str], position, velocity, effort=()) -> tuple[np.ndarray, np.ndarray | None]:
        """(q [rad], q' [rad/s]) of the controlled joints from a JointState's arrays.

        An empty `velocity` is allowed (JointState allows it: a position-only driver); q' is then
        None and the caller estimates it. `effort` [N·m] is not used, but its length is checked
        like the others (empty, or one per name): a driver whose arrays disagree in length is
        not sending what it thinks, and which of its values belong to which joint is unknown.
        """
        if len(position) != len(names) or len(velocity) not in (0, len(names)):
            raise InputRejected("length_mismatch", f"{len(names)} names but {len(position)} positions and "
                                                   f"{len(velocity)} velocities")
        if len(effort) not in (0, len(names)):
            raise InputRejected("length_mismatch", f"{len(names)} names but {len(effort)} efforts")
        index = self.indices(names)
        q = np.asarray(position, dtype=float)[index]
        q_dot = np.asarray(velocity, dtype=float)[index] if len(velocity) else None
        bounds = self.bounds
        if bounds is None:
            if not (np.isfinite(q).all() and (q_dot is None or np.isfinite(q_dot).all())):
                raise InputRejected("non_finite", f"non-finite position or velocity: q = {q}, q' = {q_dot}")
        elif _outside(q, bounds.position) or (q_dot is not None and _outside(q_dot, bounds.velocity)):
            if not (np.isfinite(q).all() and (q_dot is None or np.isfinite(q_dot).all())):
                raise InputRejected("non_finite", f"non-finite position or velocity: q = {q}, q' = {q_dot}")
            raise InputRejected("out_of_range", f"q = {q} rad, q' = {q_dot} rad/s beyond max_position "
                                                f"{bounds.position} rad or max_velocity {bounds.velocity} rad/s")
        return q, q_dot


class SampleClock:
    """The time between measurements, from their stamps, and the rate they actually arrive at.

    The control law adapts over the interval since the previous measurement, whatever rate the
    driver runs at (the QArm driver's 200 Hz as well as the simulated joint's 500 Hz). An interval
    is refused when it cannot be true: a stamp at or before the previous one (`stamp_backwards`:
    a driver restarted, or a clock stepped back) or more than `jump_limit_s` after it
    (`stamp_jump`). A refused stamp becomes the new time base, so the next measurement after it
    is accepted again: control resumes by itself. An accepted interval is used up to `max_dt`
    (the caller's state timeout): after an outage the weights do not take one huge step.

    `measured_period` is the median of the last `history` accepted intervals [s], once
    `MIN_INTERVALS` are known (None before): robust to jitter and to the odd late sample.
    """

    MIN_INTERVALS = 8
    _REFRESH_EVERY = 16  # intervals between two medians: the median is not needed at every step

    def __init__(self, jump_limit_s: float, history: int = 64) -> None:
        self.jump_limit_ns = int(round(jump_limit_s * 1e9))
        self._intervals = np.zeros(history)
        self._count = 0
        self._last_ns: int | None = None
        self.measured_period: float | None = None

    def interval(self, stamp_ns: int) -> float | None:
        """Seconds since the previous stamp (None for the first one); InputRejected when absurd."""
        last, self._last_ns = self._last_ns, stamp_ns
        if last is None:
            return None
        if stamp_ns <= last:
            raise InputRejected("stamp_backwards", f"stamp {stamp_ns * 1e-9:.6f} s is not after the previous one "
                                                   f"({last * 1e-9:.6f} s): time base restarted")
        if stamp_ns - last > self.jump_limit_ns:
            raise InputRejected("stamp_jump", f"stamp jumped {(stamp_ns - last) * 1e-9:.3f} s forward "
                                              f"(limit {self.jump_limit_ns * 1e-9:g} s): time base restarted")
        # Integer nanoseconds divided once: an exact 2 ms interval gives exactly the double 1/500.
        seconds = (stamp_ns - last) / 1e9
        history = len(self._intervals)
        self._intervals[self._count % history] = seconds
        self._count += 1
        if self._count >= self.MIN_INTERVALS and (self._count == self.MIN_INTERVALS
                                                  or self._count % self._REFRESH_EVERY == 0):
            # statistics, not np.median: numpy's first median call took 15 ms here (a lazy import
            # inside numpy), a stall in the middle of a run; this takes 50 µs.
            self.measured_period = statistics.median(self._intervals[:min(self._count, history)].tolist())
        return seconds


class StateMeasurement:
    """q, q' and the sample interval of each new JointState, for the controlled joints.

    The joints are picked by name and checked (`JointSelector`, `selector`); the interval comes
    from the stamps (`SampleClock`, `clock`, refusing absurd stamps as the new time base); the
    velocity is the driver's, or estimated from the positions (`core.velocity.FilteredDifference`,
    cut-off `cutoff_hz`) as `velocity_mode` says: "auto" (estimated when a state carries none),
    "measured" (a state without velocity is refused, `no_velocity`) or "estimated" (always).
    The filter restarts where the time base does (a refused stamp, a gap beyond `jump_limit_s`).

    `names`: the name list of the latest state (the decoder's tuple; replaced when it changes);
    `velocity_source`: "measured" or "estimated", where the latest velocity came from (None
    before the first): the node reports changes of either.
    """

    def __init__(self, joints: Sequence[str], bounds: InputBounds | None = None, velocity_mode: str = "auto",
                 cutoff_hz: float = 50.0, jump_limit_s: float = 1.0) -> None:
        self.selector = JointSelector(joints, bounds)
        self.clock = SampleClock(jump_limit_s)
        self.velocity_mode = velocity_mode
        self._jump_limit_ns = jump_limit_s * 1e9
        self._filter = FilteredDifference(cutoff_hz)
        self._filter_state = self._filter.initial_state(len(self.selector.joints))
        self._filter_ns: int | None = None  # control time of the last position the filter saw
        self.names: Sequence[str] | None = None
        self.velocity_source: str | None = None

    def measure(self, names: Sequence[str], position, velocity, stamp_ns: int, effort=()
                ) -> tuple[np.ndarray, np.ndarray, float | None]:
        """(q [rad], q' [rad/s], interval since the previous state [s] or None for the first) of
        a state measured at `stamp_ns` [ns] (effort: its efforts, length-checked only);
        InputRejected when it cannot be used."""
        try:
            interval = self.clock.interval(stamp_ns)
        except InputRejected:
            self._filter_ns = None  # the time base restarts: no difference across the jump
            raise
        self.names = names
        q, q_dot = self.selector.state(names, position, velocity, effort)
        if self.velocity_mode == "measured" and q_dot is None:
            raise InputRejected("no_velocity", "joint_states carry no velocity and velocity_source is measured")
        if self.velocity_mode == "estimated" or q_dot is None:
            q_dot = self._estimate_velocity(q, stamp_ns)
            self.velocity_source = "estimated"
        else:
            self.velocity_source = "measured"
        return q, q_dot, interval

    def _estimate_velocity(self, q: np.ndarray, control_ns: int) -> np.ndarray:
        since, self._filter_ns = self._filter_ns, control_ns
        if since is None or not 0 < control_ns - since <= self._jump_limit_ns:
            self._filter_state = self._filter.restart(self._filter_state, q)
            return self._filter_state.velocity
        self._filter_state, velocity = self._filter.update(self._filter_state, q, (control_ns - since) / 1e9)
        return velocity


class SampledTrajectory:
    """A reference as samples, held between them: at time τ the last sample at or before τ is used.

    times_ns: (M,) int64, non-decreasing, nanoseconds from the trajectory's start; positions,
    velocities, accelerations: (M, n) [rad, rad/s, rad/s²]. Integer times make the lookup exact,
    so a trajectory sampled at the control period gives the controller exactly those samples.
    Before the first sample the first is held; past the last, its position is held at rest.
    `times_list`: times_ns as a list of ints, when the caller built it already (the reference
    loader builds it in chunks, so that no single call holds the GIL for long).
    """

    def __init__(self, times_ns, positions, velocities, accelerations, times_list: list[int] | None = None) -> None:
        self.times_ns = np.asarray(times_ns, dtype=np.int64)
        self.positions = np.asarray(positions, dtype=float)
        self.velocities = np.asarray(velocities, dtype=float)
        self.accelerations = np.asarray(accelerations, dtype=float)
        self._rest = np.zeros(self.positions.shape[1])
        # bisect on a list: a tenth of np.searchsorted's cost per call
        self._times = self.times_ns.tolist() if times_list is None else times_list
        self._last_time = self._times[-1]

    def __len__(self) -> int:
        return len(self.times_ns)

    def peaks(self) -> "ReferencePeaks":
        """Per-joint extremes (checked again when a limit is lowered)."""
        return reference_peaks(self.positions, self.velocities, self.accelerations)

    def at(self, tau_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        index = bisect.bisect_right(self._times, tau_ns) - 1
        if index < 0:
            index = 0
        if tau_ns > self._last_time and len(self._times) > 1:
            return self.positions[-1], self._rest, self._rest
        return self.positions[index], self.velocities[index], self.accelerations[index]


class ReferencePeaks(NamedTuple):
    """Per joint, shape (n,): a reference's lowest and highest position [rad] and its largest
    |velocity| [rad/s] and |acceleration| [rad/s²]."""

    position_low: np.ndarray
    position_high: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


def reference_peaks(positions, velocities, accelerations) -> ReferencePeaks:
    """The `ReferencePeaks` of (M, n) reference samples (M ≥ 1)."""
    return ReferencePeaks(positions.min(axis=0), positions.max(axis=0), np.abs(velocities).max(axis=0),
                          np.abs(accelerations).max(axis=0))


def trajectory_from_points(joint_names: Sequence[str], selector: JointSelector, times_ns, positions, velocities,
                           accelerations) -> SampledTrajectory:
    """Check and convert JointTrajectory points for the controlled joints (see `checked_reference`)."""
    return SampledTrajectory(*checked_reference(joint_names, selector, times_ns, positions, velocities, accelerations))


def checked_reference(joint_names: Sequence[str], selector: JointSelector, times_ns, positions, velocities,
                      accelerations) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check JointTrajectory points: (times [ns] (M,), positions, velocities, accelerations (M, n))
    of the controlled joints, or InputRejected.

    times_ns: one time_from_start [ns] per point; positions, velocities, accelerations: one array
    per point, or an (M, width) array, indexed like `joint_names` (empty velocities/accelerations
    mean zero). Converted in bulk: a 62 s trajectory at 500 Hz has 31,000 points.
    """
    count = len(times_ns)
    if count == 0:
        raise InputRejected("empty_reference", "reference has no points")
    index = selector.indices(list(joint_names))
    width = len(joint_names)
    columns = []
    for field, per_point in (("positions", positions), ("velocities", velocities), ("accelerations", accelerations)):
        if isinstance(per_point, np.ndarray) and per_point.ndim == 2:
            lengths = {per_point.shape[1]}
        else:
            lengths = {len(values) for values in per_point}
        if field != "positions" and lengths == {0}:
            columns.append(np.zeros((count, len(index))))
            continue
        if lengths != {width}:
            raise InputRejected("length_mismatch", f"reference {field} have {sorted(lengths)} values "
                                                   f"for {width} joint names")
        columns.append(np.asarray(per_point, dtype=float).reshape(count, width)[:, index])
    if not all(np.isfinite(c).all() for c in columns):
        raise InputRejected("non_finite", "reference has non-finite values")
    if selector.bounds is not None:
        refusal = selector.bounds.reference_refusal(reference_peaks(*columns))
        if refusal is not None:
            raise refusal
    times = np.asarray(times_ns, dtype=np.int64)
    if (np.diff(times) < 0).any():
        raise InputRejected("unordered", "reference times_from_start decrease")
    return (times, *columns)


class ArrivalDelay:
    """How much later than usual a message is taken [s]: its transit time (taken − sent) minus the
    smallest transit time seen over the last `window_s`.

    The two times come from two clocks (the sender's, stamped by its middleware, and this
    process's): an offset between them, even of seconds (another machine), cancels out, as long as
    it drifts slowly compared with the window. What remains is time spent queued: a message that
    waited behind a stall of this process (stopped, starved of CPU) is as late as the stall. Should
    the sender's clock step back by X, every message looks X late until the window has passed and
    the new minimum is learnt. The minimum over the window is kept as the minima of two
    half-window blocks, so each message costs a few comparisons.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        self._half_window_ns = int(window_s * 1e9) // 2
        self._block_start_ns: int | None = None
        self._block_min = self._previous_min = float("inf")

    def lateness(self, sent_ns: int, taken_ns: int) -> float:
        """Seconds this message is later than the quickest of the window (0 for the quickest)."""
        transit = taken_ns - sent_ns
        if self._block_start_ns is None or taken_ns - self._block_start_ns >= self._half_window_ns:
            self._previous_min, self._block_min, self._block_start_ns = self._block_min, transit, taken_ns
        elif transit < self._block_min:
            self._block_min = transit
        return (transit - min(self._block_min, self._previous_min)) * 1e-9
