"""The controller inside the hardware-clocked loop, without ROS: one process, no DDS on the control path.

    board = QArmBoard(hil, "0", pwm_joints=("shoulder_joint",), rate_hz=500.0)
    safety = DriverSafety.for_qarm(board.pwm_joints, command_timeout=0.02, limit_margin=0.05,
                                   temperature_limit=70.0)
    loop = HilControlLoop(board, safety, config, options, logger)
    loop.submit_reference(payload)      # a serialized JointTrajectory (the DDS node's `reference`)
    board.start(); loop.run(until)      # or loop.run_sample() per sample; loop.close() at the end

Each sample, in this order (`run_sample`):
1. `QArmBoard.read_sample` blocks until the hardware clock's next sample k.
2. Lateness (real time only): sample k is due at origin + k · period on the monotonic clock
   (`TaskClock`); a sample returned later than the state timeout after its due time is no
   measurement of now: PWM 0, and it is not given to the controller.
3. Otherwise its five joints go to `ControlLoop.on_state` as a decoded JointState stamped
   stamp_origin_ns + k / rate_hz (integer ns; the origin 0, or the node's ROS time at the start); the controller's decision (a computed command, PWM 0 for
   a refusal, the last command again, or nothing before a reference: PWM 0) is captured by
   `SampleOutputs`. A step that finished later than the state timeout after the sample's due
   time (the process stalled mid-step) gives PWM 0 instead and leaves the weights unmoved:
   ControlLoop's stall check, given the task clock's view (`step_stalled`), as over DDS.
4. `DriverSafety` (hot motor latched, implausible reading, limits, command validity) decides
   the PWM that reaches the motors, and `QArmBoard.write` writes it with the LED.
5. After the write: `on_sample(k, stamp_ns, sample, pwm)` (the node hands the sample to its
   publishing thread), and every CHECK_EVERY samples the controller's `check_inputs` and the
   card's count of samples its buffer dropped (OVERWRITE_ON_OVERFLOW: k counts them too).

The controller_state rows the loop hands out (`on_state_rows`) are stamped as the DDS controller
stamps them, stamp_ns · 1e-9 [s]; with `stamp_grid` k · (1 / rate_hz) instead (the same sample
time with the single-link offline study's rounding, so that study on this loop gives its tables
to the last digit; the arm's offline study stamps as the nodes).

`close()` is the board's close (PWM 0 first if the card answers, task stop and delete, card
close) and the reference loader's stop. No ROS import: the fault cases are tested in-process
against the HIL emulator (test/test_hil_loop.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.state_layout import STAMP_FIELD, STATE_FIELDS
from rbf_controller.core.validation import ConfigError
from rbf_controller.hardware.qarm_board import CURRENT, POSITION, QARM_JOINTS, SPEED, QArmBoard, Sample
from rbf_controller.hardware.safety import DriverSafety
from rbf_controller.nodes.control_loop import ControlLoop, LoopOptions
from rbf_controller.wire.joint_state_cdr import DecodedJointState

CHECK_EVERY = 25  # samples between two `check_inputs` (50 ms at 500 Hz: references, partial batches)
_STAMP_COLUMN = STATE_FIELDS.index(STAMP_FIELD)


class TaskEnded(RuntimeError):
    """The reader task delivered no sample (stopped, or it took all its samples)."""


class TaskClock:
    """The hardware clock's schedule as seen from this process: sample k is due at
    origin_ns + k · period on the monotonic clock [ns].

    The origin is the return time of sample 0, moved earlier whenever a sample returns before its
    due time (the clock's phase lies at or before every return). A sample returned more than the
    timeout after its due time is late. Late samples in a row tell a late clock from a late
    reader: samples that waited in the card's buffer behind a stall of this process come one
    right after the other, each late, until the loop has caught up (the schedule is kept); when
    REPHASE_SAMPLES late samples in a row each had to be waited for (each came REPHASE_GAP
    periods or more after the previous one), the clock itself came late (a stalled clock whose
    schedule moved): the origin moves with it and the last of them is on time, so control
    resumes by itself. Several, not one: a single long gap is also what a preemption of this
    process between two buffered samples looks like.
    """

    REPHASE_GAP = 0.75  # [periods] between two late samples' returns: the second was not waiting in the buffer
    REPHASE_SAMPLES = 3

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = 1e9 / rate_hz
        self.origin_ns: int | None = None
        self._late_waited = 0  # late samples in a row that had to be waited for
        self._previous_late = False
        self._previous_return_ns = 0

    def lateness_ns(self, k: int, returned_ns: int, timeout_ns: int) -> int:
        """[ns] how much later than due sample k returned at `returned_ns` (0 when on time)."""
        if self.origin_ns is None:
            self.origin_ns = returned_ns - round(k * self.period_ns)
        lateness = returned_ns - self.origin_ns - round(k * self.period_ns)
        if lateness < 0:
            self.origin_ns += lateness
            lateness = 0
        if lateness > timeout_ns:
            waited = (not self._previous_late
                      or returned_ns - self._previous_return_ns >= self.REPHASE_GAP * self.period_ns)
            self._late_waited = self._late_waited + 1 if waited else 0
            if self._late_waited >= self.REPHASE_SAMPLES:
                self.origin_ns += lateness
                lateness = 0
        if lateness <= timeout_ns:
            self._late_waited = 0
        self._previous_late = lateness > timeout_ns
        self._previous_return_ns = returned_ns
        return lateness

    def due_ns(self, k: int) -> int:
        return self.origin_ns + round(k * self.period_ns)


class SampleOutputs:
    """The controller's decision for one sample (`control_loop.Outputs`): `pwm`, one duty cycle
    per pwm_joints entry (the controlled joints at `command_index`, 0 elsewhere); `decided`: the
    controller answered this sample. Batches of controller_state rows go to `on_rows(rows)`,
    rows of shape (count, n_joints, F); with `dt` [s] restamped k · dt by the sample indices of
    their steps (None: as the controller stamped them)."""

    def __init__(self, n_pwm: int, command_index, dt: float | None, batch_size: int, on_rows) -> None:
        self.pwm = np.zeros(n_pwm)
        self._index = np.asarray(command_index, dtype=np.intp)
        self.decided = False
        self.computed = False
        self.sample_index = 0
        self._dt = dt
        self._step_indices = np.zeros(batch_size, dtype=np.int64)
        self._steps = 0
        self._on_rows = on_rows
        self.rows: np.ndarray | None = None  # the loop's batch buffer (ControlLoop's StateBatch.samples)

    def begin(self, sample_index: int) -> None:
        self.decided = self.computed = False
        self.sample_index = sample_index

    def command(self, pwm) -> None:
        self.pwm[self._index] = pwm
        self.decided = self.computed = True
        self._step_indices[self._steps % len(self._step_indices)] = self.sample_index
        self._steps += 1

    def zero(self) -> None:
        self.pwm[:] = 0.0
        self.decided = True

    def repeat(self) -> None:
        self.decided = True

    def _stamped(self, rows: np.ndarray) -> np.ndarray:
        if self._dt is not None:
            rows[:, :, _STAMP_COLUMN] = (self._step_indices[:len(rows)] * self._dt)[:, None]
        return rows

    def state(self) -> None:
        self._steps = 0
        if self._on_rows is not None:
            self._on_rows(self._stamped(self.rows))

    def partial_state(self, rows) -> None:
        self._steps = 0
        if self._on_rows is not None:
            self._on_rows(self._stamped(rows))


class HilControlLoop:
    """`ControlLoop` between task_read and write (see the module docstring).

    board: a QArmBoard (the caller starts it after the reference is in, and closes it by `close`); safety: its DriverSafety; config:
    the controller's ControllerConfig (its `joints` among board.pwm_joints); options: LoopOptions
    (trigger joint_states only); logger: a callable returning a logger-like object; lockstep: the
    clock is the emulator's lock-step one (virtual time: no sample is late on the monotonic
    clock); on_sample(k, stamp_ns, sample, pwm): after each write; on_state_rows(rows): each batch
    of controller_state rows; stamp_grid: those rows stamped k · dt (module docstring); clock: the
    monotonic clock [ns].
    """

    def __init__(self, board: QArmBoard, safety: DriverSafety, config: ControllerConfig, options: LoopOptions,
                 logger: Callable, *, lockstep: bool = False, on_sample=None, on_state_rows=None,
                 stamp_grid: bool = False, clock: Callable[[], int] = time.monotonic_ns) -> None:
        missing = [joint for joint in config.joints if joint not in board.pwm_joints]
        if missing:
            raise ConfigError(f"joints {list(config.joints)}: {', '.join(missing)} not among pwm_joints "
                              f"{list(board.pwm_joints)}; the controller drives only joints in PWM mode")
        if options.trigger != "joint_states":
            raise ConfigError("trigger = timer: the hardware clock paces the loop (trigger joint_states only)")
        if abs(config.rate_hz - board.rate_hz) > 1e-9 * board.rate_hz:
            raise ConfigError(f"rate_hz = {config.rate_hz:g} of the controller differs from the board's "
                              f"{board.rate_hz:g} Hz: give both the same rate")
        self.board, self.safety, self.get_logger = board, safety, logger
        self.lockstep = lockstep
        self.rate_hz = board.rate_hz
        self._clock = clock
        self._on_sample = on_sample
        self.outputs = SampleOutputs(len(board.pwm_joints), [board.pwm_joints.index(j) for j in config.joints],
                                     config.dt if stamp_grid else None, options.state_batch, on_state_rows)
        # The node clock of the controller is the task clock: the time of the latest sample.
        self._task_now_ns = 0
        rows = np.zeros((options.state_batch, config.n_joints, len(STATE_FIELDS)))
        self.outputs.rows = rows
        self.loop = ControlLoop(config, options, self.outputs, logger, lambda: self._task_now_ns, sim_time=True,
                                state_buffer=rows.reshape(-1), step_stalled=None if lockstep else self._step_stalled)
        self.task_clock = TaskClock(self.rate_hz)
        self.index = 0  # the next sample's index on the hardware clock
        self.stamp_origin_ns = 0  # [ns] the stamp of sample 0 (the node: its ROS time at the start)
        self.counters = dict(samples=0, late_samples=0, stalled_steps=0, uncommanded_samples=0, computed=0,
                             lost_samples=0)
        self.late = False  # an ongoing episode of late samples (logged once)
        self._sample_index, self._sample_timeout_ns = 0, 0  # of the sample being decided
        # Two message buffers, alternately filled, never the one the controller holds as its latest:
        # each a copy of the whole sample (one copy per sample) and its position, speed and current views.
        self._slots = []
        for _ in range(2):
            values = np.zeros_like(board.sample.values)
            self._slots.append((values, values[POSITION], values[SPEED], values[CURRENT]))
        self.latency_ns = 0  # sample returned -> write done, of the latest sample

    @property
    def timeout_ns(self) -> int:
        return int(self.loop.state_timeout() * 1e9)

    def submit_reference(self, payload: bytes) -> None:
        """A serialized JointTrajectory for the controller (decoded on the loader's thread)."""
        self.loop.reference.loader.submit(payload)

    def wait_for_reference(self, timeout: float = 10.0) -> bool:
        """Take the submitted reference once the loader has decoded it; False if none by `timeout` [s]."""
        deadline = time.monotonic() + timeout
        while self.loop.reference.trajectory is None and time.monotonic() < deadline:
            self.loop.check_inputs()
            if self.loop.reference.trajectory is None:
                time.sleep(0.001)
        return self.loop.reference.trajectory is not None

    def _message(self, sample: Sample, stamp_ns: int) -> DecodedJointState:
        held = self.loop.latest_state
        slot = self._slots[0] if held is None or held.position is not self._slots[0][1] else self._slots[1]
        values, position, velocity, effort = slot
        np.copyto(values, sample.values)
        return DecodedJointState(stamp_ns, QARM_JOINTS, position, velocity, effort)

    def _step_stalled(self) -> bool:
        """ControlLoop's stall check by the task clock (real time only): the step of sample k
        finished later than the state timeout after k's due time, so it answers an old
        measurement; ControlLoop then commands PWM 0 and keeps its weights unmoved."""
        if self._clock() - self.task_clock.due_ns(self._sample_index) > self._sample_timeout_ns:
            self.counters["stalled_steps"] += 1
            return True
        return False

    def run_sample(self) -> np.ndarray:
        """One sample: read, decide, write (module docstring); the PWM written (pwm_joints order,
        a view). TaskEnded when the task delivers no sample; HILError from the card."""
        clock = self._clock
        sample = self.board.read_sample()
        returned = clock()
        if sample is None:
            raise TaskEnded("the reader task delivered no sample (stopped)")
        k = self.index
        self.index = k + 1
        rate = self.rate_hz
        # k / rate_hz [ns], rounded, in integers where the rate is one (exact at any k)
        stamp_ns = self.stamp_origin_ns + ((2 * k * 1_000_000_000 + int(rate)) // (2 * int(rate))
                                           if rate == int(rate) else round(k * 1e9 / rate))
        outputs = self.outputs
        outputs.begin(k)
        timeout_ns = self.timeout_ns
        self._sample_index, self._sample_timeout_ns = k, timeout_ns  # for `_step_stalled`
        lateness = 0 if self.lockstep else self.task_clock.lateness_ns(k, returned, timeout_ns)
        if lateness > timeout_ns:
            self.counters["late_samples"] += 1
            if not self.late:
                self.late = True
                self.get_logger().warning(f"sample {k} returned {lateness * 1e-6:.1f} ms after its due time "
                                          f"(state timeout {timeout_ns * 1e-6:.1f} ms): PWM 0, not controlled with")
            outputs.pwm[:] = 0.0
        else:
            if self.late:
                self.late = False
                self.get_logger().info(f"samples on time again from sample {k}: control resumes")
            self._task_now_ns = stamp_ns
            self.loop.on_state(self._message(sample, stamp_ns))
            if not outputs.decided:
                outputs.pwm[:] = 0.0  # no reference yet (or none after a drop): nothing commanded
                self.counters["uncommanded_samples"] += 1
            elif outputs.computed:
                self.counters["computed"] += 1
        safety = self.safety
        safety.accept_command(outputs.pwm, returned)
        pwm = safety.decide(sample, returned)
        self.board.write(pwm, safety.led)
        self.latency_ns = clock() - returned
        self.counters["samples"] += 1
        if self._on_sample is not None:
            self._on_sample(k, stamp_ns, sample, pwm)
        if k % CHECK_EVERY == 0:
            self.loop.check_inputs()
            lost = self.board.buffer_overflows()
            if lost != self.counters["lost_samples"]:
                # Samples the card's buffer dropped still took their place on the clock: the
                # next sample's index (its stamp and its due time) counts them.
                self.index += lost - self.counters["lost_samples"]
                self.counters["lost_samples"] = lost
        return pwm

    def run(self, samples: int | None = None, stop: Callable[[], bool] | None = None) -> None:
        """`run_sample` for `samples` samples (None: until `stop()` is true or the task ends)."""
        count = 0
        while (samples is None or count < samples) and not (stop is not None and stop()):
            self.run_sample()
            count += 1

    def finish(self) -> None:
        """The controller's end (`ControlLoop.finish`: the steps still batched are handed out, its
        counters logged), then this loop's counters."""
        self.loop.finish()
        self.get_logger().info("hardware loop: " + ", ".join(f"{k} {v}" for k, v in sorted(
            {**self.counters, **self.safety.counters}.items())))

    def close(self, led=(0.0, 0.0, 0.0)) -> list[str]:
        """The board's close (PWM 0 first if the card answers) and the loader's stop; the close
        steps that failed, as one-line texts."""
        failed = self.board.close(led)
        self.loop.close()
        return failed
