"""The controller's decisions in-process (`ControlLoop`, no ROS, fake clocks): what a driver gets
for a stale, invalid, repeated or late JointState, when states stop, when the reference comes
late or is dropped, and when the step itself stalls. The node tests (test_node_faults.py) check
the same promises over DDS; these check each decision exactly, command by command."""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np
import pytest

from rbf_controller.core.config import ControllerConfig, build_controller
from rbf_controller.core.state_layout import STATE_FIELDS
from rbf_controller.nodes import control_loop
from rbf_controller.nodes.control_loop import ControlLoop, LoopOptions
from rbf_controller.nodes.state_batch import FIELD_INDEX, FLUSH_AFTER_NS
from rbf_controller.wire.joint_state_cdr import DecodedJointState
from rbf_controller.wire.trajectory_cdr import serialize_trajectory

MS = 1_000_000
PERIOD_NS = 2 * MS  # 500 Hz, the default rate_hz
TIMEOUT_NS = 10 * MS  # the benches' state_timeout (5 periods, as the automatic one would be at 500 Hz)
TRANSIT_NS = 100_000  # DDS transit of a JointState that did not wait
JOINT = "shoulder_joint"


class Clocks:
    """The node, steady and wall clocks [ns], moved by hand (all three together by `advance`)."""

    def __init__(self) -> None:
        self.node = self.steady = self.wall = 1_000_000 * MS

    def advance(self, ns: int) -> None:
        self.node += ns
        self.steady += ns
        self.wall += ns


class Sent:
    """An `Outputs` that records what the loop sends: the commands in order, ("pwm", array),
    ("zero",) or ("repeat",), in `items`; every computed command in `pwm`; the controller_state
    messages, ("state", rows) or ("partial", rows), in `states`. `rows` is the batch's buffer,
    shape (state_batch, n_joints, F)."""

    def __init__(self, rows: np.ndarray) -> None:
        self.items: list[tuple] = []
        self.rows = rows
        self.pwm: list[np.ndarray] = []
        self.states: list[tuple] = []

    def command(self, pwm) -> None:
        self.pwm.append(np.array(pwm))
        self.items.append(("pwm", self.pwm[-1]))

    def zero(self) -> None:
        self.items.append(("zero",))

    def repeat(self) -> None:
        self.items.append(("repeat",))

    def state(self) -> None:
        self.states.append(("state", self.rows.copy()))

    def partial_state(self, rows) -> None:
        self.states.append(("partial", rows))

    def take(self) -> list[str]:
        """The kinds of command sent since the last take."""
        kinds, self.items = [item[0] for item in self.items], []
        return kinds


class Log:
    """A logger as the loop uses one (rclpy's filters such as throttle_duration_sec accepted and
    ignored): (level, text) per line."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text, **filters) -> None:
        self.lines.append(("info", str(text)))

    def warning(self, text, **filters) -> None:
        self.lines.append(("warning", str(text)))

    def error(self, text, **filters) -> None:
        self.lines.append(("error", str(text)))

    def count(self, level: str, words: str) -> int:
        return sum(1 for lev, text in self.lines if lev == level and words in text)


class Bench:
    """A ControlLoop on the wall clock (or on sim time), fed states as a driver at 500 Hz would."""

    def __init__(self, config: ControllerConfig | None = None, sim_time: bool = False, **options) -> None:
        config = config or ControllerConfig()
        options = LoopOptions(**{"state_timeout": TIMEOUT_NS * 1e-9, **options})
        self.clocks = Clocks()
        buffer = np.zeros(options.state_batch * config.n_joints * len(STATE_FIELDS))
        self.sent = Sent(buffer.reshape(options.state_batch, config.n_joints, len(STATE_FIELDS)))
        self.log = Log()
        self.loop = ControlLoop(config, options, self.sent, lambda: self.log, lambda: self.clocks.node,
                                sim_time=sim_time, state_buffer=buffer, steady_ns=lambda: self.clocks.steady,
                                wall_ns=lambda: self.clocks.wall)
        self.stamp_ns = self.clocks.wall

    def close(self) -> None:
        self.loop.close()

    def state(self, position: float = 0.1, velocity: float = 0.0, *, stamp_ns: int | None = None,
              waited_ns: int = 0, sequence: int | None = None) -> list[str]:
        """One JointState stamped a period after the previous one (or `stamp_ns`), which arrives
        after TRANSIT_NS plus `waited_ns` in queues; what the loop sent for it."""
        if stamp_ns is None:
            self.stamp_ns += PERIOD_NS
            stamp_ns = self.stamp_ns
        message = DecodedJointState(stamp_ns, (JOINT,), np.array([position]), np.array([velocity]), np.zeros(0))
        self.loop.on_state(message, self.clocks.wall - TRANSIT_NS - waited_ns, sequence)
        return self.sent.take()

    def run(self, states: int) -> list[str]:
        """`states` JointStates a period apart on every clock; what was sent."""
        kinds = []
        for _ in range(states):
            self.clocks.advance(PERIOD_NS)
            kinds += self.state()
        return kinds

    def reference(self, amplitude: float = 0.5, points: int = 2001, payload: bytes | None = None) -> None:
        """Publish a sine reference (10 ms between points, unstamped: it starts with the next
        step), or `payload`, and wait until the loop's check took it or refused it."""
        if payload is None:
            times = np.arange(points) * 10 * MS
            omega = 2 * np.pi * 0.5
            tau = times * 1e-9
            payload = serialize_trajectory([JOINT], times, amplitude * np.sin(omega * tau)[:, None],
                                           amplitude * omega * np.cos(omega * tau)[:, None],
                                           -amplitude * omega ** 2 * np.sin(omega * tau)[:, None])
        before = self.loop.reference.trajectory
        refused = self.refused_references()
        self.loop.reference.loader.submit(payload)
        deadline = time.monotonic() + 10.0
        while ((self.loop.reference.trajectory is before or self.loop.reference.trajectory is None)
               and self.refused_references() == refused):
            assert time.monotonic() < deadline, "the reference was not decoded in 10 s"
            time.sleep(0.001)
            self.loop.check_inputs()

    def refused_references(self) -> int:
        return sum(v for k, v in self.loop.counters.items() if k.startswith("rejected_reference"))


@pytest.fixture
def bench():
    made = []

    def make(config=None, **options) -> Bench:
        made.append(Bench(config, **options))
        return made[-1]
    yield make
    for each in made:
        each.close()


# -- a state that cannot be used -------------------------------------------------------------------

def test_a_state_that_waited_longer_than_the_timeout_gets_pwm_zero_and_control_resumes_with_the_next(bench):
    b = bench()
    b.reference()
    assert b.run(10) == ["pwm"] * 10
    weights = b.loop.weights.copy()
    b.clocks.advance(PERIOD_NS)
    # A JointState that waited in a queue for 3 timeouts (this process was stalled): not a measurement of now.
    assert b.state(waited_ns=3 * TIMEOUT_NS) == ["zero"]
    assert b.loop.counters["rejected_state_stale"] == 1 and np.array_equal(b.loop.weights, weights)
    assert b.log.count("warning", "joint_states refused (stale)") == 1
    assert b.loop.refusing == "stale"
    # It did not refresh the watchdog: the state before it is what the age counts from.
    assert b.loop.watchdog.age() == pytest.approx(PERIOD_NS * 1e-9)
    assert b.run(1) == ["pwm"]
    assert b.loop.refusing is None and b.log.count("info", "joint_states valid again") == 1


@pytest.mark.parametrize("position, velocity, reason", [
    (float("nan"), 0.0, "non_finite"),
    (0.1, float("inf"), "non_finite"),
    (50.0, 0.0, "out_of_range"),  # beyond max_position 3.5 rad
])
def test_an_invalid_state_gets_pwm_zero_once_per_state_one_warning_per_episode_and_the_weights_stay(
        bench, position, velocity, reason):
    b = bench()
    b.reference()
    b.run(10)
    weights = b.loop.weights.copy()
    for _ in range(3):
        b.clocks.advance(PERIOD_NS)
        assert b.state(position, velocity) == ["zero"]
    assert b.loop.counters[f"rejected_state_{reason}"] == 3 and np.array_equal(b.loop.weights, weights)
    assert b.log.count("warning", f"joint_states refused ({reason})") == 1  # once per episode
    assert b.run(2) == ["pwm", "pwm"]
    assert b.log.count("info", "joint_states valid again: control resumes") == 1
    assert not np.array_equal(b.loop.weights, weights)  # adapting again


def test_a_malformed_payload_gets_pwm_zero_only_once_something_is_commanded(bench):
    b = bench()
    b.loop.on_malformed(ValueError("truncated"))
    assert b.sent.take() == []  # nothing commanded yet: the driver's own timeout holds the joint
    b.reference()
    b.run(3)
    b.loop.on_malformed(ValueError("truncated"))
    assert b.sent.take() == ["zero"] and b.loop.counters["rejected_state_malformed"] == 2


def test_a_repeated_stamp_gets_the_last_command_again_and_no_new_step(bench):
    b = bench()
    b.reference()
    b.run(5)
    weights, steps = b.loop.weights.copy(), b.loop.counters["steps"]
    b.clocks.advance(PERIOD_NS)
    assert b.state(stamp_ns=b.stamp_ns) == ["repeat"]
    assert b.loop.counters["repeated_states"] == 1 and b.loop.counters["steps"] == steps
    assert np.array_equal(b.loop.weights, weights)
    assert b.run(1) == ["pwm"]


def test_unstamped_states_on_the_wall_clock_are_each_a_new_measurement(bench):
    b = bench()
    b.reference()
    for _ in range(3):
        b.clocks.advance(PERIOD_NS)
        assert b.state(stamp_ns=0) == ["pwm"]
    assert "repeated_states" not in b.loop.counters


def test_states_never_seen_are_counted_from_the_sequence_numbers(bench):
    b = bench()
    b.reference()
    for sequence in (1, 2, 5, 6, 10):
        b.clocks.advance(PERIOD_NS)
        b.state(sequence=sequence)
    assert b.loop.counters["skipped_states"] == 2 + 3


# -- states stop -----------------------------------------------------------------------------------

def test_when_states_stop_pwm_zero_comes_at_the_timeout_and_again_every_repeat_period_until_they_resume(bench):
    b = bench()
    b.reference()
    b.run(10)
    expiry = b.loop.alarm_ns()
    assert expiry == b.clocks.steady + TIMEOUT_NS + 1  # the alarm is the latest state's expiry
    b.clocks.advance(TIMEOUT_NS - MS)
    b.loop.on_check()
    assert b.sent.take() == []  # a millisecond early: still fresh
    b.clocks.advance(expiry - b.clocks.steady)
    b.loop.on_check()
    assert b.sent.take() == ["zero"] and b.loop.counters["state_timeouts"] == 1
    assert b.log.count("warning", "no joint_states for 10.0 ms") == 1
    repeat_ns = TIMEOUT_NS // 4  # a quarter of the timeout (under 5 ms)
    for _ in range(5):
        assert b.loop.alarm_ns() == b.clocks.steady + repeat_ns
        b.clocks.advance(repeat_ns)
        b.loop.on_check()
        assert b.sent.take() == ["zero"]
    assert b.loop.counters["state_timeouts"] == 1  # one outage, counted and said once
    b.stamp_ns = b.clocks.wall
    assert b.run(1) == ["pwm"]
    b.loop.on_check()
    assert b.sent.take() == [] and b.log.count("info", "joint_states back: control resumes") == 1
    assert b.loop.alarm_ns() == b.clocks.steady + TIMEOUT_NS + 1


def test_without_a_reference_nothing_is_sent_even_when_states_stop(bench):
    b = bench()
    assert b.run(5) == []
    b.clocks.advance(5 * TIMEOUT_NS)
    b.loop.on_check()
    assert b.sent.take() == [] and b.loop.alarm_ns() is None


# -- the reference comes late, or goes -------------------------------------------------------------

def test_a_state_that_came_before_the_reference_is_answered_once_the_reference_arrives(bench):
    b = bench()
    assert b.run(1) == []  # no reference: no command
    b.reference()  # the check that takes it answers the waiting state (a lock-step plant waits on it)
    assert b.sent.take() == ["pwm"] and b.loop.counters["steps"] == 1
    b.loop.check_inputs()
    assert b.sent.take() == []  # answered once


def test_a_reference_arriving_after_the_states_stopped_commands_nothing_from_the_old_state(bench):
    b = bench()
    b.run(1)
    b.clocks.advance(2 * TIMEOUT_NS)
    b.reference()
    assert b.sent.take() == [] and "steps" not in b.loop.counters


def test_a_bound_lowered_below_the_reference_gives_pwm_zero_at_the_loop_rate_until_a_reference_inside_it(bench):
    b = bench()
    b.reference(amplitude=0.5)
    b.run(5)
    lowered = dataclasses.replace(b.loop.config, max_position=(0.3,))
    b.loop.prepare(lowered)
    assert b.run(1) == ["zero"]  # the step that switches drops the reference
    assert b.loop.config is lowered and b.loop.reference.trajectory is None and b.loop.reference.dropped
    assert b.loop.counters["rejected_reference_out_of_range"] == 1
    assert b.run(4) == ["zero"] * 4  # every JointState, not just once
    b.clocks.advance(TIMEOUT_NS + 1)
    b.loop.on_check()
    assert b.sent.take() == ["zero"]  # and the watchdog's PWM 0 when states stop
    b.stamp_ns = b.clocks.wall
    b.reference(amplitude=0.2)
    b.sent.take()
    assert b.run(2) == ["pwm", "pwm"] and not b.loop.reference.dropped


def test_the_timer_trigger_gives_pwm_zero_each_period_after_a_dropped_reference(bench):
    b = bench(trigger="timer")
    b.reference(amplitude=0.5)
    b.run(1)
    b.loop.on_timer()
    assert b.sent.take() == ["pwm"]
    b.loop.prepare(dataclasses.replace(b.loop.config, max_position=(0.3,)))
    b.loop.on_timer()
    b.loop.on_timer()
    assert b.sent.take() == ["zero", "zero"]


# -- the step itself stalls ------------------------------------------------------------------------

def test_a_step_that_finishes_later_than_the_timeout_after_its_state_sends_pwm_zero_and_keeps_the_weights(bench):
    b = bench()
    b.reference()
    b.run(5)
    weights = b.loop.weights.copy()
    step = b.loop.core.step

    def stalled_step(*args):  # the process is stopped mid-step (SIGSTOP) for three timeouts
        b.clocks.advance(3 * TIMEOUT_NS)
        return step(*args)

    b.loop.core.step = stalled_step
    b.clocks.advance(PERIOD_NS)
    assert b.state() == ["zero"]
    assert b.loop.counters["rejected_state_stale"] == 1 and np.array_equal(b.loop.weights, weights)
    b.loop.core.step = step
    b.stamp_ns = b.clocks.wall
    assert b.run(1) == ["pwm"]


# -- what is computed, recorded and left at the end ------------------------------------------------

def test_commands_are_finite_within_pwm_limit_and_every_step_is_recorded_in_batches(bench):
    config = dataclasses.replace(ControllerConfig(), pwm_limit=(0.2,))
    b = bench(config, state_batch=4)
    b.reference(amplitude=1.0)
    for _ in range(10):
        b.clocks.advance(PERIOD_NS)
        b.loop.on_state(DecodedJointState(b.stamp_ns, (JOINT,), np.array([-1.0]), np.array([0.0]), np.zeros(0)),
                        b.clocks.wall - TRANSIT_NS)
        b.stamp_ns += PERIOD_NS
    pwm = b.sent.pwm
    assert len(pwm) == 10 and all(np.isfinite(p).all() and abs(p[0]) <= 0.2 for p in pwm)
    assert any(abs(p[0]) == 0.2 for p in pwm)  # the limit is reached, and holds
    full = [rows for kind, rows in b.sent.states if kind == "state"]
    assert len(full) == 2 == len(b.sent.states) and full[0].shape == (4, 1, len(STATE_FIELDS))
    assert list(np.concatenate(full)[:, 0, FIELD_INDEX["pwm"]]) == [p[0] for p in pwm[:8]]
    b.clocks.advance(FLUSH_AFTER_NS)
    b.loop.check_inputs()
    assert len(b.sent.states) == 2  # a partial batch waits FLUSH_AFTER_NS after its last step...
    b.clocks.advance(1)
    b.loop.check_inputs()  # ...then its two steps are sent
    partial = b.sent.states[-1]
    assert partial[0] == "partial" and list(partial[1][:, 0, FIELD_INDEX["pwm"]]) == [p[0] for p in pwm[8:]]


def test_the_step_times_are_summarised_in_constant_memory_whoever_asks_for_them(bench):
    """Diagnostics take the mean and the longest step time once a second; a loop nobody asks (the
    hardware study, a benchmark) must not keep one entry per step (a 10^6-cycle run grew 46 MiB)."""
    b = bench()
    b.reference()
    b.run(50)
    mean, longest = b.loop.take_compute_times()
    assert 0.0 < mean <= longest
    assert b.loop.take_compute_times() == (0.0, 0.0)  # taken: the next summary starts afresh
    before = sys.getsizeof(vars(b.loop)) + sum(sys.getsizeof(v) for v in vars(b.loop).values())
    b.run(2000)
    after = sys.getsizeof(vars(b.loop)) + sum(sys.getsizeof(v) for v in vars(b.loop).values())
    assert after == before


def test_finish_leaves_the_joint_at_pwm_zero_and_sends_the_batched_steps(bench):
    b = bench(state_batch=4)
    b.reference()
    b.run(3)
    b.loop.finish()
    assert b.sent.take() == ["zero"] and [kind for kind, _ in b.sent.states] == ["partial"]
    assert len(b.sent.states[0][1]) == 3
    assert b.log.count("info", "summary: steps 3") == 1


# -- what a step computes --------------------------------------------------------------------------

def test_each_command_is_the_control_laws_for_its_state_over_the_interval_of_the_stamps(bench):
    b = bench()
    held = 0.2  # a reference that holds one position: q_ref = 0.2 rad, q_ref' = q_ref'' = 0
    b.reference(payload=serialize_trajectory([JOINT], [0, 10**9], [[held], [held]], [[0.0], [0.0]], [[0.0], [0.0]]))
    law = build_controller([b.loop.config])
    weights = law.estimator.initial_weights()
    rng = np.random.default_rng(5)
    for k in range(50):
        interval_ns = int(rng.integers(1, 4)) * MS  # a driver's jitter: 1 to 3 ms between stamps
        b.clocks.advance(interval_ns)
        b.stamp_ns += interval_ns
        q, q_dot = rng.uniform(-0.5, 0.5), rng.uniform(-2.0, 2.0)
        assert b.state(q, q_dot, stamp_ns=b.stamp_ns) == ["pwm"]
        dt = b.loop.config.dt if k == 0 else interval_ns / 1e9  # the first state has no interval yet
        weights, out = law.step(weights, np.array([q]), np.array([q_dot]), np.array([held]), np.zeros(1),
                                np.zeros(1), dt)
        assert np.array_equal(b.sent.pwm[-1], out.pwm), k
    assert np.array_equal(b.loop.weights, weights)


def test_a_parameter_change_is_switched_to_at_the_next_step_which_builds_nothing(bench, monkeypatch):
    b = bench()
    b.reference()
    b.run(3)
    changed = dataclasses.replace(b.loop.config, kernel="imq")
    b.loop.prepare(changed)  # the parameter callback, between steps: the core is built here
    assert b.loop.config is not changed

    def no_build(configs):
        raise AssertionError("the step built a controller")

    monkeypatch.setattr(control_loop, "build_controller", no_build)
    assert b.run(1) == ["pwm"]
    assert b.loop.config is changed and b.loop.core.estimator.kernel_names == ("imq",)
    assert b.log.count("info", "configuration changed: kernel imq") == 1


# -- more states that cannot be used as they come --------------------------------------------------

@pytest.mark.parametrize("jump_ns, reason", [(5 * 10**9, "stamp_jump"), (-10 * 10**9, "stamp_backwards")])
def test_a_stamp_that_jumps_is_refused_once_and_the_next_state_after_it_is_controlled(bench, jump_ns, reason):
    b = bench()
    b.reference()
    b.run(5)
    b.stamp_ns += jump_ns
    assert b.run(1) == ["zero"]  # the interval cannot be true
    assert b.loop.counters[f"rejected_state_{reason}"] == 1
    assert b.run(2) == ["pwm", "pwm"]  # the jumped stamp is the new time base


def test_on_sim_time_a_repeated_zero_stamp_is_the_first_lock_step_sample_again(bench):
    b = bench(sim_time=True)
    b.reference()
    assert b.state(stamp_ns=0) == ["pwm"]  # t = 0 on /clock: a measurement, not "unstamped"
    assert b.state(stamp_ns=0) == ["repeat"]
    assert b.loop.counters["repeated_states"] == 1 and b.loop.counters["steps"] == 1


def test_on_sim_time_a_state_is_never_stale_by_its_transit(bench):
    b = bench(sim_time=True)
    b.reference()
    b.clocks.node = b.stamp_ns + PERIOD_NS
    # Transit is wall-clock time, which a lock-step run does not keep: only the age on /clock counts.
    assert b.state(waited_ns=100 * TIMEOUT_NS) == ["pwm"]


def test_a_refused_reference_keeps_the_previous_one(bench):
    b = bench()
    b.reference()
    b.run(3)
    active = b.loop.reference.trajectory
    b.reference(payload=serialize_trajectory([JOINT], [0, 10 * MS], [[0.0], [float("nan")]]))
    assert b.loop.counters["rejected_reference_non_finite"] == 1 and b.loop.reference.trajectory is active
    assert b.log.count("warning", "reference refused, keeping the previous one") == 1
    assert b.run(2) == ["pwm", "pwm"]


def test_the_timer_trigger_commands_nothing_from_a_stale_state(bench):
    b = bench(trigger="timer")
    b.reference()
    assert b.run(1) == []  # a JointState is taken, not answered: the timer paces the steps
    b.loop.on_timer()
    b.loop.on_timer()  # no new JointState: the same measurement again
    assert b.sent.take() == ["pwm", "pwm"] and b.loop.counters["steps"] == 2
    b.clocks.advance(TIMEOUT_NS + 1)
    b.loop.on_check()
    assert b.sent.take() == ["zero"]  # the watchdog's PWM 0...
    b.loop.on_timer()
    assert b.sent.take() == []  # ...and no command computed from the old state
