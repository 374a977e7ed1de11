"""The controller inside the hardware loop (`HilControlLoop`), in process against the HIL emulator:
no DDS on the control path, no ROS. What a user relies on: every sample is answered by the
controller's own step; a late sample, an implausible reading, a hot motor and an unplugged card
each end in PWM 0 as doc/nodes.md#inside-the-hardware-loop says; every PWM written is finite and
within pwm_limit."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from rbf_controller.core.validation import ConfigError
from rbf_controller.hardware.qarm_board import QArmBoard, error_text
from rbf_controller.hardware.safety import FAULT, LED_FAULT, LED_RUNNING, RUNNING, DriverSafety
from rbf_controller.nodes.control_loop import LoopOptions
from rbf_controller.nodes.hil_loop import HilControlLoop, TaskClock
from rbf_controller.paths import config_file
from rbf_controller.study.config import StudyConfig
from rbf_controller.study.hil_trials import reference_payload
from sim_plant import hil_emulator
from sim_plant.hil_api import load_hil

HIL = load_hil("emulator")
STUDY = StudyConfig.from_file(config_file("study.yaml")).subset(duration=8.0)
# The study's gaussian controller on its sine, started at once (the study holds home for 1 s first).
TRIAL = [t for t in STUDY.trials() if t.reference_name == "sine" and t.kernel == "gaussian"][0]
TRIAL = dataclasses.replace(TRIAL, reference=dataclasses.replace(TRIAL.reference, start_delay=0.0))


@pytest.fixture(autouse=True)
def fresh_boards():
    hil_emulator.forget_boards()
    yield
    hil_emulator.forget_boards()


class Lines:
    """A logger-like object that keeps every line."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text, **_):
        self.lines.append(("info", text))

    def warning(self, text, **_):
        self.lines.append(("warning", text))

    error = fatal = warning

    def texts(self, level=None) -> list[str]:
        return [text for kind, text in self.lines if level is None or kind == level]


class Run:
    """A started loop on an emulated board, recording per sample: the PWM written, whether the
    controller computed it, and the PWM the emulator received."""

    def __init__(self, clock="lockstep", faults=(), config=None, pwm_joints=("shoulder_joint",), buffer=1000,
                 **settings) -> None:
        self.emulated = HIL.register_board("0", HIL.BoardSettings(clock=clock, plant=STUDY.plant, faults=faults,
                                                                   **settings))
        self.board = QArmBoard(HIL, "0", pwm_joints=pwm_joints, rate_hz=500.0, task_buffer_samples=buffer)
        self.safety = DriverSafety.for_qarm(pwm_joints, command_timeout=0.02, limit_margin=0.05,
                                            temperature_limit=70.0)
        self.log = Lines()
        self.config = config or TRIAL.controller
        self.loop = HilControlLoop(self.board, self.safety, self.config, LoopOptions(), lambda: self.log,
                                   lockstep=clock == "lockstep")
        self.loop.submit_reference(reference_payload(STUDY, dataclasses.replace(TRIAL, controller=self.config)))
        assert self.loop.wait_for_reference()
        self.board.start()
        self.written: list[np.ndarray] = []
        self.received: list[float] = []  # the shoulder's PWM command the emulator holds after the write
        self.computed: list[bool] = []
        self.leds: list[tuple] = []

    def sample(self, before=None) -> None:
        computed = self.loop.counters["computed"]
        if before is not None:
            before(len(self.written))
        pwm = self.loop.run_sample()
        self.written.append(pwm.copy())
        self.received.append(float(self.emulated.pwm_command[1]))
        self.computed.append(self.loop.counters["computed"] > computed)
        self.leds.append(tuple(self.emulated.led))

    def samples(self, count: int, before=None) -> None:
        for _ in range(count):
            self.sample(before)

    def close(self) -> list[str]:
        return self.loop.close()


def test_every_sample_is_answered_by_the_controller_s_own_step_and_written_to_the_card():
    run = Run()
    run.samples(500)
    assert all(run.computed)
    assert run.loop.loop.counters["steps"] == 500  # one ControlLoop step per sample, nothing else
    # the controller got the sample stamped k / rate_hz in integer ns from the task start
    assert run.loop.loop.latest_state.stamp_ns == 499 * 2_000_000
    written = np.array(run.written)[:, 0]
    np.testing.assert_array_equal(written, run.received)  # the card holds what the loop wrote
    assert np.count_nonzero(written) > 450 and run.leds[-1] == LED_RUNNING
    assert run.close() == []
    assert run.emulated.pwm_command[1] == 0.0  # the close wrote PWM 0


def test_the_controlled_joints_must_be_in_pwm_mode():
    HIL.register_board("0", HIL.BoardSettings(clock="lockstep", plant=STUDY.plant))
    board = QArmBoard(HIL, "0", pwm_joints=("base_joint",), rate_hz=500.0)
    safety = DriverSafety.for_qarm(("base_joint",), command_timeout=0.02, limit_margin=0.05, temperature_limit=70.0)
    with pytest.raises(ConfigError) as refused:
        HilControlLoop(board, safety, TRIAL.controller, LoopOptions(), Lines)
    assert "shoulder_joint not among pwm_joints ['base_joint']" in str(refused.value)
    assert "\n" not in str(refused.value)


def test_a_clock_stalled_50_ms_gets_pwm_0_for_the_late_sample_and_control_resumes_by_itself():
    run = Run(clock="realtime", faults=("stall delay=0.05 at=150",))
    run.samples(400)
    run.close()
    # the late sample: PWM 0, no step computed from it (nor from its predecessor, answered before)
    assert not run.computed[150] and run.written[150][0] == 0.0 and run.received[150] == 0.0
    assert run.loop.counters["late_samples"] >= 1
    assert any("sample 150 returned" in line for line in run.log.texts("warning"))
    # control resumes by itself: the next samples are controlled again, on the moved schedule
    resumed = next(k for k in range(151, 400) if run.computed[k])
    assert resumed <= 157  # three late samples in a row that were waited for move the schedule
    assert sum(run.computed[resumed:]) >= 0.95 * (400 - resumed)
    assert run.loop.loop.counters["steps"] == sum(run.computed)  # a stalled step is no step


def test_samples_that_waited_behind_a_stall_of_this_process_get_pwm_0_until_it_caught_up():
    run = Run(clock="realtime")
    run.samples(300, before=lambda k: time.sleep(0.06) if k == 150 else None)
    run.close()
    # sample 150 was due before the sleep; it and the samples buffered meanwhile returned late
    late = [k for k in range(150, 300) if not run.computed[k]]
    assert late[0] == 150 and len(late) >= 15
    assert all(run.written[k][0] == 0.0 for k in late)
    assert run.computed[-50:].count(True) >= 45  # then on time again


def test_a_step_that_finishes_too_late_writes_pwm_0_and_leaves_the_weights_unmoved():
    run = Run(clock="realtime")
    control = run.loop.loop
    step = control.core.step
    stall = [False]

    def slow_step(*args):
        result = step(*args)
        if stall[0]:
            time.sleep(0.03)  # this process stalled mid-step, past the 10 ms state timeout
        return result

    control.core.step = slow_step
    run.samples(150)
    stalled, refused, weights = run.loop.counters["stalled_steps"], control.counters.get("rejected_state_stale", 0), \
        control.weights.copy()
    stall[0] = True
    run.sample()
    run.close()
    assert run.loop.counters["stalled_steps"] == stalled + 1
    assert control.counters["rejected_state_stale"] == refused + 1
    assert run.written[-1][0] == 0.0 and not run.computed[-1]
    assert np.array_equal(control.weights, weights)  # as over DDS: the discarded step did not adapt


def test_samples_the_card_s_buffer_dropped_keep_their_place_on_the_task_clock():
    run = Run(clock="realtime", buffer=10)
    run.samples(200, before=lambda k: time.sleep(0.1) if k == 110 else None)
    run.close()
    lost = run.loop.counters["lost_samples"]
    assert lost >= 30  # about 50 samples came during the sleep, 10 fit in the buffer
    assert run.loop.index == 200 + lost  # the next sample's index counts the lost ones
    assert run.loop.loop.latest_state.stamp_ns == (199 + lost) * 2_000_000
    assert sum(run.computed[-40:]) >= 36  # control goes on after the loss


def test_the_task_clock_moves_with_a_late_clock_but_not_with_a_late_reader():
    clock = TaskClock(500.0)
    timeout = 10_000_000
    assert clock.lateness_ns(0, 1_000_000, timeout) == 0
    assert clock.lateness_ns(1, 3_000_000, timeout) == 0
    # sample 2 came 50 ms late, and samples 3 and 4 a period after each other: the clock's schedule
    # moved; the third late sample in a row that had to be waited for is on the new schedule
    assert clock.lateness_ns(2, 55_000_000, timeout) == 50_000_000
    assert clock.lateness_ns(3, 57_000_000, timeout) == 50_000_000
    assert clock.lateness_ns(4, 59_000_000, timeout) == 0
    # samples 5 and 6 waited in the buffer behind this process (one right after the other): both
    # late, the schedule kept; sample 7, due when it came, is on time
    assert clock.lateness_ns(5, 90_000_000, timeout) > timeout
    assert clock.lateness_ns(6, 90_100_000, timeout) > timeout
    assert clock.due_ns(7) == 59_000_000 + 3 * 2_000_000
    assert clock.lateness_ns(7, clock.due_ns(7) + 100_000, timeout) == 100_000


@pytest.mark.parametrize("channel, value", [(1001, math.nan), (3001, 1e300), (6, -math.inf), (10001, math.nan)])
def test_an_implausible_reading_is_refused_with_pwm_0_then_control_recovers(channel, value):
    run = Run(faults=(f"corrupt channel={channel} value={value} count=3 at=200",))
    run.samples(260)
    run.close()
    assert all(run.computed[:200]) and all(np.count_nonzero(run.written[k]) for k in range(190, 200))
    for k in (200, 201, 202):
        assert run.written[k][0] == 0.0 and run.received[k] == 0.0 and run.leds[k] == LED_FAULT
    assert all(run.computed[204:]) and np.count_nonzero(np.array(run.written[204:])) > 50
    assert run.safety.state == RUNNING and run.leds[-1] == LED_RUNNING
    assert run.safety.counters["implausible_samples"] == 3


def test_a_hot_motor_latches_pwm_0_until_restart():
    run = Run(faults=("hot joint=1 temperature=90 at=200",))
    run.samples(600)
    run.close()
    assert np.count_nonzero(np.array(run.written[150:200])) > 40
    assert all(run.written[k][0] == 0.0 and run.received[k] == 0.0 for k in range(200, 600))
    assert run.safety.state == FAULT and "latched" in run.safety.reason and run.leds[-1] == LED_FAULT
    assert run.safety.counters["hot_faults"] == 1


def test_unplugged_mid_run_the_loop_stops_with_one_line_and_the_card_is_closed():
    run = Run(faults=("unplug at=300",))
    with pytest.raises(HIL.HILError) as fault:
        run.samples(400)
    assert len(run.written) == 300  # the fault came at the read of sample 300
    line = error_text(fault.value)
    assert "unplugged" in line and "\n" not in line
    failed = run.close()
    # PWM 0 was attempted first (the card no longer answers), then the task and the card closed
    assert failed[0].startswith("PWM 0: ") and "unplugged" in failed[0]
    assert run.board.closed and not run.board.card.is_valid()
    assert run.emulated.task is None or not run.emulated.task.running


def test_a_stopped_loop_leaves_pwm_0_on_a_card_that_still_answers():
    """A signal (or an error of the loop, not of the card): the close writes PWM 0 and the LED off."""
    run = Run()
    run.samples(100)
    assert run.emulated.pwm_command[1] != 0.0
    assert run.close() == []
    assert run.emulated.pwm_command[1] == 0.0 and tuple(run.emulated.led) == (0.0, 0.0, 0.0)


def test_every_pwm_written_is_finite_and_within_pwm_limit_over_a_fuzzed_run():
    rng = np.random.default_rng(22)
    values = [math.nan, math.inf, -math.inf, 1e300, -1e300, 40.0, -40.0]
    channels = [5, 6, 1001, 1000, 3001, 10001, 11001]
    faults = []
    for at in sorted(rng.choice(np.arange(50, 2900), size=60, replace=False)):
        kind = rng.integers(3)
        if kind == 0:
            faults.append(f"corrupt channel={rng.choice(channels)} value={rng.choice(values)} "
                          f"count={rng.integers(1, 6)} at={at}")
        elif kind == 1:
            faults.append(f"drop count={rng.integers(1, 4)} at={at}")
        else:
            faults.append(f"stall delay={rng.choice([0.004, 0.02, 0.05])} at={at}")
    config = dataclasses.replace(TRIAL.controller, pwm_limit=(0.3,))  # the sine saturates it
    run = Run(faults=tuple(faults), config=config)
    run.samples(3000)
    run.close()
    written = np.array(run.written)[:, 0]
    assert np.isfinite(written).all() and np.abs(written).max() <= 0.3
    np.testing.assert_array_equal(written, run.received)
    assert np.abs(written).max() == pytest.approx(0.3)  # the limit was reached, not merely respected
    assert run.safety.counters["implausible_samples"] > 0 and sum(run.computed) > 2000
