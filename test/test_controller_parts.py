"""The controller's plain parts, without ROS: the controller_state batch (rows by field name),
the JointState watchdog, the reference clock and the state measurement. (The batch's test uses
rclpy's serializer, not its middleware: it checks what subscribers decode.)"""

from __future__ import annotations

import numpy as np
import pytest

from rbf_controller.core.control_law import ControlStep
from rbf_controller.core.inputs import InputBounds, InputRejected, SampledTrajectory, StateMeasurement
from rbf_controller.core.state_layout import STATE_FIELDS
from rbf_controller.nodes.reference_clock import ReferenceClock
from rbf_controller.nodes.reference_loader import LoadedReference
from rbf_controller.nodes.state_batch import FIELD_INDEX, StateBatch
from rbf_controller.nodes.watchdog import TIMEOUT_PERIODS, Freshness, StateWatchdog
from rbf_controller.core.inputs import SampleClock

MS = 1_000_000


# -- StateBatch ------------------------------------------------------------------------------------

def control_step(k: float, n: int = 2) -> ControlStep:
    return ControlStep(*[np.full(n, k + 0.1 * (i + 1)) for i in range(len(ControlStep._fields))])


def test_rows_are_written_by_field_name_into_the_serialized_message():
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from rbf_controller.nodes.controller import state_message
    from rbf_controller.ros.common import serialized_float64_data

    payload, data = serialized_float64_data(state_message(["a_joint", "b_joint"], 3))
    batch = StateBatch(2, 3, buffer=data)
    step = control_step(1.0)
    assert not batch.add(5, 0.25, [1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0], step)
    # what a subscriber decodes from the published bytes (rclpy's own deserializer)
    message = deserialize_message(bytes(payload), Float64MultiArray)
    assert [d.label for d in message.layout.dim] == ["sample", "a_joint,b_joint", ",".join(STATE_FIELDS)]
    rows = np.array(message.data).reshape(3, 2, len(STATE_FIELDS))[0]
    assert list(rows[:, FIELD_INDEX["stamp"]]) == [0.25, 0.25]
    assert list(rows[:, FIELD_INDEX["reference"]]) == [1.0, 2.0]
    assert list(rows[:, FIELD_INDEX["reference_velocity"]]) == [3.0, 4.0]
    assert list(rows[:, FIELD_INDEX["position"]]) == [5.0, 6.0]
    assert list(rows[:, FIELD_INDEX["velocity"]]) == [7.0, 8.0]
    for name in ControlStep._fields:  # every field the law computes, in its own column
        assert list(rows[:, FIELD_INDEX[name]]) == list(getattr(step, name)), name
    assert set(FIELD_INDEX) == set(STATE_FIELDS) and batch.count == 1 and batch.last_ns == 5


def test_a_full_batch_is_reported_and_the_next_step_starts_a_new_one():
    batch = StateBatch(1, 2)
    zeros = np.zeros(1)
    assert not batch.add(1, 0.0, zeros, zeros, zeros, zeros, control_step(0.0, 1))
    assert batch.add(2, 0.002, zeros, zeros, zeros, zeros, control_step(1.0, 1))
    assert batch.count == 0 and list(batch.samples[:, 0, FIELD_INDEX["stamp"]]) == [0.0, 0.002]
    assert batch.take_partial() is None
    batch.add(3, 0.004, zeros, zeros, zeros, zeros, control_step(2.0, 1))
    assert list(batch.samples[:, 0, FIELD_INDEX["stamp"]]) == [0.004, 0.002]  # overwritten in place


def test_a_partial_batch_is_due_after_the_flush_delay_and_taken_as_a_copy():
    batch = StateBatch(1, 4, flush_after_ns=50 * MS)
    zeros = np.zeros(1)
    assert not batch.due(10**12)
    batch.add(100 * MS, 0.0, zeros, zeros, zeros, zeros, control_step(0.0, 1))
    batch.add(110 * MS, 0.002, zeros, zeros, zeros, zeros, control_step(1.0, 1))
    assert not batch.due(160 * MS) and batch.due(160 * MS + 1)
    assert batch.due_ns() == 160 * MS + 1  # when the controller's alarm flushes it
    rows = batch.take_partial()
    assert rows.shape == (2, 1, len(STATE_FIELDS)) and list(rows[:, 0, FIELD_INDEX["stamp"]]) == [0.0, 0.002]
    assert batch.count == 0 and not batch.due(10**12) and batch.due_ns() is None
    batch.add(200 * MS, 9.0, zeros, zeros, zeros, zeros, control_step(0.0, 1))
    assert rows[0, 0, FIELD_INDEX["stamp"]] == 0.0  # the taken rows are not the buffer


# -- StateWatchdog ---------------------------------------------------------------------------------

class Clocks:
    def __init__(self) -> None:
        self.steady = 10**12
        self.wall = 5 * 10**15
        self.node = 0

    def watchdog(self, sim_time=False, fixed_timeout=0.0, sample_clock=None) -> StateWatchdog:
        return StateWatchdog(sim_time, fixed_timeout, 0.002, sample_clock or SampleClock(1.0), lambda: self.node,
                             steady_ns=lambda: self.steady, wall_ns=lambda: self.wall)


def test_the_timeout_is_fixed_or_periods_of_the_measured_rate():
    clocks = Clocks()
    assert clocks.watchdog(fixed_timeout=0.05).timeout() == 0.05
    sample_clock = SampleClock(1.0)
    watchdog = clocks.watchdog(sample_clock=sample_clock)
    assert watchdog.timeout() == TIMEOUT_PERIODS * 0.002  # the nominal period until measured
    for k in range(SampleClock.MIN_INTERVALS + 1):
        sample_clock.interval(k * 5 * MS)
    assert watchdog.timeout() == pytest.approx(TIMEOUT_PERIODS * 0.005)


def test_the_alarm_is_due_at_expiry_then_every_quarter_timeout_until_a_fresh_state():
    clocks = Clocks()
    watchdog = clocks.watchdog()  # timeout 10 ms: PWM 0 again every 2.5 ms while silent
    assert watchdog.alarm_ns() is None
    watchdog.received(stamp_ns=1)
    expiry = clocks.steady + 10 * MS + 1
    assert watchdog.alarm_ns() == expiry
    clocks.steady = expiry + MS // 10  # the alarm wakes 0.1 ms late
    assert watchdog.check()[0] is Freshness.EXPIRED
    assert watchdog.alarm_ns() == clocks.steady + 2500 * 1000
    for _ in range(3):  # on a fixed schedule: a late wake-up does not delay the next repetition
        due = watchdog.alarm_ns()
        clocks.steady = due + MS // 5
        assert watchdog.check()[0] is Freshness.SILENT and watchdog.alarm_ns() == due + 2500 * 1000
    clocks.steady = watchdog.alarm_ns() - MS  # a check before it is due keeps the schedule
    due = watchdog.alarm_ns()
    assert watchdog.check()[0] is Freshness.SILENT and watchdog.alarm_ns() == due
    clocks.steady = due + 6 * MS  # a wake-up 2.4 periods late: the missed repetitions are made up at once
    for missed in range(3):
        assert watchdog.check()[0] is Freshness.SILENT and watchdog.alarm_ns() == due + (missed + 1) * 2500 * 1000
    assert watchdog.alarm_ns() > clocks.steady
    clocks.steady = watchdog.alarm_ns() + 30 * MS  # more than 10 periods late: re-based on now
    assert watchdog.check()[0] is Freshness.SILENT and watchdog.alarm_ns() == clocks.steady + 2500 * 1000
    watchdog.received(stamp_ns=2)
    assert watchdog.check()[0] is Freshness.RESUMED and watchdog.alarm_ns() == clocks.steady + 10 * MS + 1
    assert watchdog.repeat_period() == pytest.approx(0.0025)
    assert clocks.watchdog(fixed_timeout=0.1).repeat_period() == 0.005  # at most 5 ms


def test_on_the_wall_clock_a_state_expires_once_stays_silent_and_resumes():
    clocks = Clocks()
    watchdog = clocks.watchdog()
    assert watchdog.check() is None and watchdog.age() is None and watchdog.expiry_ns() is None
    watchdog.received(stamp_ns=123)
    assert watchdog.expiry_ns() == clocks.steady + 10 * MS + 1
    clocks.steady += 9 * MS
    assert watchdog.check() == (Freshness.FRESH, pytest.approx(0.009))
    clocks.steady += 1 * MS
    assert watchdog.check()[0] is Freshness.EXPIRED and watchdog.stale and watchdog.expiry_ns() is None
    clocks.steady += 3 * MS
    assert watchdog.check()[0] is Freshness.SILENT
    watchdog.received(stamp_ns=124)
    assert watchdog.check()[0] is Freshness.RESUMED and not watchdog.stale
    assert watchdog.check()[0] is Freshness.FRESH


def test_on_sim_time_the_age_is_measured_from_the_stamp_on_the_node_clock():
    clocks = Clocks()
    watchdog = clocks.watchdog(sim_time=True)
    clocks.node = 1_000 * MS
    watchdog.received(stamp_ns=996 * MS)
    clocks.steady += 10**9  # the wall clock runs on: no matter while /clock stands
    assert watchdog.age() == pytest.approx(0.004) and watchdog.check()[0] is Freshness.FRESH
    clocks.node = 1_006 * MS
    assert watchdog.check()[0] is Freshness.EXPIRED
    # an unstamped state: its age counts from its arrival on the node clock
    watchdog.received(stamp_ns=0)
    clocks.node += 2 * MS
    assert watchdog.age() == pytest.approx(0.002)
    assert not watchdog.stalled() and watchdog.lateness(sent_ns=1) == 0.0


def test_lateness_and_a_stalled_step_on_the_wall_clock():
    clocks = Clocks()
    watchdog = clocks.watchdog()
    assert watchdog.lateness(0) == 0.0  # no source timestamp: unknown
    assert watchdog.lateness(clocks.wall - 1 * MS) == 0.0  # the quickest so far
    clocks.wall += 100 * MS
    assert watchdog.lateness(clocks.wall - 31 * MS) == pytest.approx(0.030)  # waited 30 ms behind a stall
    watchdog.received(stamp_ns=1, lateness=0.004)
    assert not watchdog.stalled()
    clocks.steady += 6 * MS
    assert not watchdog.stalled()  # 4 ms late + 6 ms = the 10 ms timeout
    clocks.steady += 1
    assert watchdog.stalled()


# -- ReferenceClock --------------------------------------------------------------------------------

class FakeLoader:
    def __init__(self) -> None:
        self.finished: list[LoadedReference] = []
        self.retired: list = []
        self.bounds = None

    def take(self):
        return self.finished.pop(0) if self.finished else None

    def retire(self, trajectory) -> None:
        self.retired.append(trajectory)


def ramp(points=3) -> SampledTrajectory:
    times = np.arange(points) * 2 * MS
    positions = np.arange(points, dtype=float)[:, None] * 0.1
    return SampledTrajectory(times, positions, np.ones((points, 1)), np.zeros((points, 1)))


def loaded(trajectory=None, stamp_ns=0, rejection=None, bounds=None) -> LoadedReference:
    return LoadedReference(trajectory, rejection, stamp_ns, 0 if trajectory is None else len(trajectory), 0, 0.0,
                           bounds)


BOUNDS = InputBounds([3.5], [20.0], [1000.0])


def test_an_unstamped_reference_starts_at_the_first_step_that_uses_it():
    loader = FakeLoader()
    clock = ReferenceClock(loader)
    assert clock.take(BOUNDS) is None and clock.trajectory is None
    trajectory = ramp()
    loader.finished.append(loaded(trajectory, bounds=BOUNDS))
    assert clock.take(BOUNDS).trajectory is trajectory and clock.start_ns is None
    assert clock.at(1_000 * MS)[0][0] == 0.0 and clock.start_ns == 1_000 * MS
    assert clock.at(1_002 * MS)[0][0] == 0.1
    assert clock.at(1_003 * MS)[0][0] == 0.1  # held until the next point
    q, qd, qdd = clock.at(2_000 * MS)  # past the end: the last position at rest
    assert (q[0], qd[0], qdd[0]) == (pytest.approx(0.2), 0.0, 0.0)


def test_a_stamped_reference_runs_from_its_stamp_and_the_previous_one_is_retired():
    loader = FakeLoader()
    clock = ReferenceClock(loader)
    first, second = ramp(), ramp()
    loader.finished += [loaded(first, bounds=BOUNDS), loaded(second, stamp_ns=500 * MS, bounds=BOUNDS)]
    clock.take(BOUNDS)
    clock.at(0)
    clock.take(BOUNDS)
    assert clock.trajectory is second and clock.start_ns == 500 * MS and loader.retired == [None, first]
    assert clock.at(504 * MS)[0][0] == pytest.approx(0.2)


def test_a_refused_reference_or_one_beyond_bounds_lowered_meanwhile_keeps_the_previous_one():
    loader = FakeLoader()
    clock = ReferenceClock(loader)
    kept = ramp()
    loader.finished.append(loaded(kept, bounds=BOUNDS))
    clock.take(BOUNDS)
    refusal = InputRejected("non_finite", "reference has non-finite values")
    loader.finished.append(loaded(rejection=refusal))
    assert clock.take(BOUNDS) is refusal and clock.trajectory is kept
    lowered = InputBounds([0.1], [20.0], [1000.0])
    too_far = ramp()
    loader.finished.append(loaded(too_far, bounds=BOUNDS))  # checked against the bounds before
    taken = clock.take(lowered)
    assert isinstance(taken, InputRejected) and taken.reason == "out_of_range"
    assert clock.trajectory is kept and loader.retired[-1] is too_far
    inside = ramp(1)
    loader.finished.append(loaded(inside, bounds=BOUNDS))  # checked before, but inside the new bounds
    assert clock.take(lowered).trajectory is inside
    clock.drop()
    assert clock.trajectory is None and loader.retired[-1] is inside


# -- StateMeasurement ------------------------------------------------------------------------------

def test_a_measurement_picks_the_joints_and_estimates_a_missing_velocity():
    measurement = StateMeasurement(["b"], velocity_mode="auto", cutoff_hz=50.0, jump_limit_s=1.0)
    names = ("a", "b")
    q, q_dot, interval = measurement.measure(names, [9.0, 0.5], [9.0, 1.5], 0)
    assert (q[0], q_dot[0], interval) == (0.5, 1.5, None) and measurement.velocity_source == "measured"
    assert measurement.names is names
    q, q_dot, interval = measurement.measure(names, [9.0, 0.6], [], 2 * MS)
    assert interval == 0.002 and measurement.velocity_source == "estimated"
    assert q_dot[0] == 0.0  # the filter starts from rest at its first sample
    q, q_dot, _ = measurement.measure(names, [9.0, 0.7], [], 4 * MS)
    assert 0.0 < q_dot[0] < 0.1 / 0.002


def test_a_measurement_refuses_what_the_mode_and_the_stamps_do_not_allow():
    measurement = StateMeasurement(["a"], velocity_mode="measured")
    with pytest.raises(InputRejected) as refused:
        measurement.measure(("a",), [0.0], [], 0)
    assert refused.value.reason == "no_velocity"
    with pytest.raises(InputRejected) as refused:
        measurement.measure(("a",), [0.0], [0.0], 0)  # the same stamp again
    assert refused.value.reason == "stamp_backwards"
    bounded = StateMeasurement(["a"], InputBounds([1.0], [1.0], [1.0]))
    with pytest.raises(InputRejected) as refused:
        bounded.measure(("a",), [2.0], [0.0], 0)
    assert refused.value.reason == "out_of_range"
