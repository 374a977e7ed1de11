"""What a real driver sends, checked without ROS: stamps at any rate, position-only states, odd joint lists."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rbf_controller.core.inputs import InputRejected, JointSelector, SampleClock
from rbf_controller.core.velocity import FilteredDifference

MS = 1_000_000  # [ns]


# -- the sample clock -------------------------------------------------------------------------------

@pytest.mark.parametrize("rate_hz", [200, 500, 1000])
def test_intervals_of_a_steady_driver_are_exact_and_its_rate_is_measured(rate_hz):
    clock = SampleClock(jump_limit_s=1.0)
    period_ns = 1_000_000_000 // rate_hz
    start = 1_797_000_000_000_000_000  # a wall-clock stamp in 2026, ns
    assert clock.interval(start) is None  # the first has no predecessor
    intervals = [clock.interval(start + k * period_ns) for k in range(1, 100)]
    # Integer nanoseconds divided once: exactly the double nearest to 1 / rate, as the offline study uses.
    assert set(intervals) == {1.0 / rate_hz}
    assert clock.measured_period == 1.0 / rate_hz


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=4 * MS, max_value=6 * MS), min_size=64, max_size=64),
       st.lists(st.integers(min_value=0, max_value=63), max_size=5))
def test_the_measured_period_ignores_jitter_and_the_odd_late_sample(jitter_ns, late):
    clock = SampleClock(jump_limit_s=1.0)
    stamp = 10**18
    clock.interval(stamp)
    intervals = list(jitter_ns)
    for k in late:
        intervals[k] = 40 * MS  # a stall: eight periods at once
    for interval in intervals:
        stamp += interval
        clock.interval(stamp)
    assert 4e-3 <= clock.measured_period <= 6e-3


@pytest.mark.parametrize("jump_ns, reason", [(0, "stamp_backwards"), (-3 * MS, "stamp_backwards"),
                                             (-10**10, "stamp_backwards"), (1_000 * MS + 1, "stamp_jump"),
                                             (5 * 10**9, "stamp_jump")])
def test_an_absurd_stamp_is_refused_and_becomes_the_new_time_base(jump_ns, reason):
    clock = SampleClock(jump_limit_s=1.0)
    stamp = 10**18
    for _ in range(10):
        stamp += 5 * MS
        clock.interval(stamp)
    stamp += jump_ns
    with pytest.raises(InputRejected) as refused:
        clock.interval(stamp)
    assert refused.value.reason == reason
    # the next sample after it is accepted again, measured from the refused stamp
    assert clock.interval(stamp + 5 * MS) == 0.005
    assert clock.measured_period == 0.005  # the refusal did not enter the rate


def test_an_interval_up_to_the_jump_limit_is_accepted():
    clock = SampleClock(jump_limit_s=1.0)
    clock.interval(0 + 1)
    assert clock.interval(1 + 1_000 * MS) == 1.0


# -- the velocity estimate --------------------------------------------------------------------------

def test_the_estimate_of_a_constant_speed_converges_to_it_at_any_rate():
    for dt in (0.002, 0.005, 0.0013):
        estimator = FilteredDifference(50.0)
        state = estimator.initial_state(2)
        speed = np.array([0.8, -2.5])  # [rad/s]
        for k in range(200):
            state, velocity = estimator.update(state, speed * k * dt, dt)
        np.testing.assert_allclose(velocity, speed, rtol=1e-9)


def test_the_estimate_lags_a_sine_by_the_filter_time_constant():
    estimator = FilteredDifference(50.0)
    dt, frequency = 0.002, 1.0
    time = np.arange(0, 3.0, dt)
    state = estimator.initial_state(1)
    estimates = []
    for t in time:
        state, velocity = estimator.update(state, np.array([np.sin(2 * np.pi * frequency * t)]), dt)
        estimates.append(velocity[0])
    estimates = np.array(estimates)[time > 1.0]
    true = 2 * np.pi * frequency * np.cos(2 * np.pi * frequency * time[time > 1.0])
    # compared with the true velocity shifted by τ + dt/2 (filter lag + backward difference)
    lag = estimator.time_constant + dt / 2
    shifted = 2 * np.pi * frequency * np.cos(2 * np.pi * frequency * (time[time > 1.0] - lag))
    assert np.abs(estimates - shifted).max() < 0.01 * np.abs(true).max()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(-2.0, 2.0), st.floats(1e-9, 0.5)), min_size=2, max_size=50),
       st.floats(0.1, 1000.0))
def test_each_estimate_lies_between_the_previous_one_and_the_raw_difference(samples, cutoff_hz):
    """A convex combination: whatever the intervals (1 ns to 0.5 s), the filter cannot overshoot."""
    estimator = FilteredDifference(cutoff_hz)
    state = estimator.initial_state(1)
    state, _ = estimator.update(state, np.array([samples[0][0]]), samples[0][1])
    for position, dt in samples[1:]:
        previous_velocity, previous_position = state.velocity[0], state.position[0]
        state, velocity = estimator.update(state, np.array([position]), dt)
        raw = (position - previous_position) / dt
        low, high = min(previous_velocity, raw), max(previous_velocity, raw)
        assert low - 1e-9 * abs(raw) <= velocity[0] <= high + 1e-9 * abs(raw)
        assert math.isfinite(velocity[0])


def test_a_restart_keeps_the_estimate_and_measures_from_the_new_position():
    estimator = FilteredDifference(50.0)
    state = estimator.initial_state(1)
    for k in range(100):
        state, velocity = estimator.update(state, np.array([0.01 * k]), 0.005)
    before = velocity.copy()
    state = estimator.restart(state, np.array([5.0]))  # after a time jump: far away
    np.testing.assert_array_equal(state.velocity, before)
    state, velocity = estimator.update(state, np.array([5.0 + 0.01]), 0.005)
    assert velocity[0] == pytest.approx(2.0, rel=0.05)  # no spike from the jump


def test_a_bad_cutoff_is_refused():
    for cutoff in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            FilteredDifference(cutoff)


# -- the joint selector ------------------------------------------------------------------------------

def test_a_position_only_state_gives_no_velocity():
    selector = JointSelector(["shoulder_joint"])
    q, q_dot = selector.state(["base_joint", "shoulder_joint"], [0.1, 0.2], [])
    assert q.tolist() == [0.2] and q_dot is None


def test_a_controlled_joint_named_twice_is_refused_but_another_duplicate_is_not():
    selector = JointSelector(["shoulder_joint"])
    with pytest.raises(InputRejected) as refused:
        selector.state(["shoulder_joint", "base_joint", "shoulder_joint"], [0.1, 0.0, 0.2], [0.0] * 3)
    assert refused.value.reason == "duplicate_joint"
    q, _ = selector.state(["gripper_joint", "shoulder_joint", "gripper_joint"], [0.0, 0.3, 0.0], [0.0] * 3)
    assert q.tolist() == [0.3]


def test_a_velocity_array_of_another_length_is_still_refused():
    selector = JointSelector(["shoulder_joint"])
    with pytest.raises(InputRejected) as refused:
        selector.state(["base_joint", "shoulder_joint"], [0.1, 0.2], [0.0])
    assert refused.value.reason == "length_mismatch"


def test_an_effort_array_of_another_length_is_refused_and_an_empty_one_allowed():
    selector = JointSelector(["shoulder_joint"])
    names = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint"]
    with pytest.raises(InputRejected) as refused:
        selector.state(names, [0.0, 0.2, 0.0, 0.0, 0.0], [0.0] * 5, [1.0, 2.0])
    assert refused.value.reason == "length_mismatch"
    for effort in ([], [0.5] * 5):
        q, q_dot = selector.state(names, [0.0, 0.2, 0.0, 0.0, 0.0], [0.0] * 5, effort)
        assert q.tolist() == [0.2] and q_dot.tolist() == [0.0]


def test_arrival_lateness_ignores_a_clock_offset_sees_a_stall_and_forgets_a_clock_step():
    from rbf_controller.core.inputs import ArrivalDelay

    delay = ArrivalDelay(window_s=2.0)
    offset = -3_600_000_000_000  # the sender's clock an hour behind: another machine
    taken = 10**18
    for k in range(1000):  # 2 s at 500 Hz, transit 300 µs ± 50 µs
        taken += 2_000_000
        lateness = delay.lateness(taken - 300_000 - (k % 3) * 50_000 + offset, taken)
        assert 0.0 <= lateness <= 100e-6
    # A stall of 0.4 s: the JointState taken now was sent 0.4 s ago.
    taken += 400_000_000
    assert delay.lateness(taken - 400_300_000 + offset, taken) == pytest.approx(0.4, abs=1e-4)
    # The sender's clock steps back by 1 s: every message looks 1 s late until the window passed.
    lates = []
    for _ in range(1500):
        taken += 2_000_000
        lates.append(delay.lateness(taken - 300_000 + offset - 1_000_000_000, taken))
    assert lates[0] == pytest.approx(1.0, abs=1e-3)
    assert max(lates[-250:]) < 1e-3  # learnt within the 2 s window (3 s of messages)
