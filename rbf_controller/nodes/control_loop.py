"""The controller's decisions, without ROS: what to command for each JointState, timer period and check.

`ControlLoop` owns the controller's state (the running `ControllerConfig`, its `ControllerCore`
and weights, the `StateMeasurement`, the `StateWatchdog`, the `ReferenceClock`, the counters, the
ongoing refusal, the `StateBatch` of controller_state rows) and decides, for what arrives, what
goes out: a decoded JointState is refused (stale, malformed, invalid), answered with the last
command again (a repeated stamp), with PWM 0 (a dropped reference, a stalled step) or with a
computed command; a check finds the latest state expired and commands PWM 0, repeats it while no
state comes, answers a state that waited for its reference, flushes a partial batch. What
doc/nodes.md#faults-and-timeouts promises is decided here.

What arrives is passed in: `on_state` (a decoded JointState, with its DDS source timestamp and
publication sequence number when known), `on_malformed`, `on_timer` (one period of the timer
trigger), `on_check` / `check_inputs` (the periodic check or the watchdog's alarm, `alarm_ns`),
`prepare` (an accepted parameter change, built off the step). What goes out is handed to an
`Outputs` (the DDS node's publishers, or a test's recorder) in the order it is decided: the
command first, then a full batch of controller_state rows. Log lines go through `logger()`, a
callable returning a logger-like object (`info`, `warning`, `error`, with rclpy's
`throttle_duration_sec`); it is called for every line, so the node passes its `get_logger`
(the runner swaps the node's logger for a quicker one after the node is built).

Clocks are passed in: `node_now_ns` (the node clock: wall or /clock), `steady_ns` and `wall_ns`
(time.monotonic_ns, time.time_ns by default), so every fault case runs in-process with fake
clocks (test/test_control_loop.py). All calls come from the control thread; only the reference
loader decodes on its own thread. No ROS import.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from rbf_controller.core.config import ControllerConfig, build_controller, carried_weights
from rbf_controller.core.inputs import InputBounds, InputRejected, StateMeasurement
from rbf_controller.nodes.reference_clock import ReferenceClock
from rbf_controller.nodes.reference_loader import ReferenceLoader
from rbf_controller.nodes.state_batch import StateBatch
from rbf_controller.nodes.watchdog import Freshness, StateWatchdog
from rbf_controller.wire.joint_state_cdr import DecodedJointState

STAMP_JUMP_LIMIT = 1.0  # [s] a JointState stamped later than this after the previous one is a jump, not a sample
RATE_LOG_CHANGE = 0.1  # the measured rate is logged again when it moves by this fraction


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """How the loop is paced and measures (fixed for its life); the node's `NodeOptions` adds the
    DDS settings and checks every value against its parameter rows.

    trigger: "joint_states" (one step per JointState) or "timer" (`on_timer`); state_timeout [s]
    (0: TIMEOUT_PERIODS periods of the measured rate); state_batch: steps per controller_state
    message; velocity_source: "auto", "measured" or "estimated"; velocity_cutoff_hz [Hz]: the
    velocity estimate's low-pass cut-off.
    """

    trigger: str = "joint_states"
    state_timeout: float = 0.0  # [s]; 0: TIMEOUT_PERIODS periods of the measured rate
    state_batch: int = 1
    velocity_source: str = "auto"
    velocity_cutoff_hz: float = 50.0


class Outputs(Protocol):
    """Where the loop's decisions go (the node: joint_pwm_cmd and controller_state)."""

    def command(self, pwm: np.ndarray) -> None:
        """Command `pwm`, the duty cycles of the controlled joints, shape (n_joints,), each within
        ±pwm_limit; it becomes the last command."""

    def zero(self) -> None:
        """Command PWM 0 on every joint; it becomes the last command."""

    def repeat(self) -> None:
        """Command the last command again (the answer to a repeated JointState)."""

    def state(self) -> None:
        """A batch of controller_state rows is full in the loop's state buffer: send it as it stands."""

    def partial_state(self, rows: np.ndarray) -> None:
        """Send `rows`, shape (count, n_joints, F), a batch that is not full (a pause, shutdown)."""


class Counters(dict):
    def bump(self, key: str) -> None:
        self[key] = self.get(key, 0) + 1


class ControlLoop:
    """The controller's state and decisions (see the module docstring).

    config: the starting configuration; options: a `LoopOptions` (or the node's `NodeOptions`);
    outputs: an `Outputs`; logger: a callable returning a logger-like object; node_now_ns: the
    node clock [ns]; sim_time: the node clock is /clock; state_buffer: flat float64 storage for
    the batch of controller_state rows (the serialized message's data; None: its own); step_stalled: an
    extra stall check, called after each computed step (the hardware loop's task clock: True
    when the step finished later than the state timeout after its sample's due time); a stalled
    step gives PWM 0 and leaves the weights unmoved, as the watchdog's own check.
    """

    def __init__(self, config: ControllerConfig, options: LoopOptions, outputs: Outputs, logger: Callable,
                 node_now_ns: Callable[[], int], *, sim_time: bool, state_buffer=None,
                 steady_ns: Callable[[], int] = time.monotonic_ns, wall_ns: Callable[[], int] = time.time_ns,
                 step_stalled: Callable[[], bool] | None = None) -> None:
        self.config = config  # the running one; `accepted` is the latest accepted
        self.accepted = config
        self.options = options
        self.get_logger = logger
        self._out = outputs
        self._sim_time = sim_time
        self._node_now_ns, self._steady_ns = node_now_ns, steady_ns
        # Another view of the stall check than the watchdog's (the hardware loop's task clock,
        # whose node clock is sim time): True when the step now ending answers an old measurement.
        self._step_stalled = step_stalled
        # An accepted change is built into a core by `prepare` (between steps); the next step only
        # swaps it in: a step never builds a model (1.2 ms on the arm).
        self._prepared: tuple[ControllerConfig, object] | None = None  # (config, its core)
        self._prepare_seconds: float | None = None  # [s] the latest accepted change's parameter callback
        self.core = build_controller([self.config])
        # The latest nominal model built (model_key, model): a change that leaves the model's
        # fields as they were (gains, limits) keeps it instead of building it again.
        self._model = self.config.model_key(), self.core.model
        self.weights = self.core.estimator.initial_weights()
        bounds = InputBounds.of(self.config)
        self._input = StateMeasurement(self.config.joints, bounds, self.options.velocity_source,
                                       self.options.velocity_cutoff_hz, STAMP_JUMP_LIMIT)
        self._watchdog = StateWatchdog(self._sim_time, self.options.state_timeout, self.config.dt, self._input.clock,
                                       node_now_ns, steady_ns, wall_ns)
        # Received raw, decoded and checked on the loader's thread, taken at a step.
        self._reference = ReferenceClock(ReferenceLoader(self.config.joints, bounds))
        self._latest_state: DecodedJointState | None = None
        self._answered_stamp_ns: int | None = None
        self._last_sequence: int | None = None  # the driver's publication sequence number
        self._measured: tuple | None = None  # (the latest JointState a step used, (q, q', interval) of it)
        self._refusing: str | None = None  # the reason of the ongoing refusal of joint_states
        self._guarding: tuple = ()  # the joints the limit guard cut at the latest step
        self.counters = Counters()
        # The steps' durations since the last take_compute_times [s]: count, sum, max (not a list: a
        # loop nobody asks, the hardware study's, would grow one float per step).
        self._compute_count, self._compute_sum, self._compute_max = 0, 0.0, 0.0
        self._logged_rate_hz: float | None = None
        self._batch = StateBatch(self.config.n_joints, self.options.state_batch, buffer=state_buffer)

    # -- what the adapter reads ---------------------------------------------------------------

    @property
    def reference(self) -> ReferenceClock:
        """The active reference and its loader (the node hands it the raw reference payloads)."""
        return self._reference

    @property
    def watchdog(self) -> StateWatchdog:
        return self._watchdog

    @property
    def measurement(self) -> StateMeasurement:
        return self._input

    @property
    def latest_state(self) -> DecodedJointState | None:
        """The latest JointState taken (not refused on arrival); None before the first."""
        return self._latest_state

    @property
    def refusing(self) -> str | None:
        """The reason of the ongoing refusal of joint_states; None while they are used."""
        return self._refusing

    def take_compute_times(self) -> tuple[float, float]:
        """(mean, max) [s] of the computed steps' durations since the last call (0, 0 for none)."""
        count, total, longest = self._compute_count, self._compute_sum, self._compute_max
        self._compute_count, self._compute_sum, self._compute_max = 0, 0.0, 0.0
        return (total / count if count else 0.0), longest

    def state_timeout(self) -> float:
        """[s] the age of the latest JointState at which the joint is commanded PWM 0."""
        return self._watchdog.timeout()

    def measured_rate_hz(self) -> float | None:
        period = self._input.clock.measured_period
        return 1.0 / period if period else None

    # -- parameters ---------------------------------------------------------------------------

    def prepare(self, new: ControllerConfig, started: float | None = None) -> None:
        """A change was accepted (the parameter callback, between steps): build its core now, with
        the latest nominal model when the change leaves its fields as they were; the next step
        switches to it. The callback runs on the thread that steps, and building the URDF's model
        (1.1 ms on the arm, 5 ms and more on a loaded machine) had delayed the next JointState's
        step past the state timeout (issue 21: seven changes in a row, "no joint_states for
        14.4 ms"). A change of several parameters at once (set_parameters_atomically) is one
        `new`. `started`: time.perf_counter() [s] when the change came in, to log its cost."""
        self.accepted = new
        key = new.model_key()
        core = build_controller([new], model=self._model[1] if key == self._model[0] else None)
        self._model = key, core.model
        self._prepared = new, core
        self._prepare_seconds = None if started is None else time.perf_counter() - started

    def apply_config(self, new: ControllerConfig) -> bool:
        """Switch to the accepted configuration `new` (its core prepared by `prepare`);
        False when the active reference lies outside its (lowered) bounds and was dropped (PWM 0
        sent)."""
        old = self.config
        prepared, self._prepared = self._prepared, None
        core = prepared[1] if prepared is not None and prepared[0] is new else build_controller([new])
        self.weights = carried_weights(self.weights, old, new, core.estimator)
        self.core, self.config = core, new
        cost = "" if self._prepare_seconds is None else \
            f" (validated and built in {self._prepare_seconds * 1e3:.2f} ms, between steps)"
        self.get_logger().info(f"configuration changed: kernel {new.kernel}, lambda {new.lam}, eta {new.eta}, "
                               f"mu {new.mu}, neurons {new.neurons}, gamma {new.gamma}{cost}")
        if any(getattr(new, f) != getattr(old, f) for f in ("max_position", "max_velocity", "max_acceleration")):
            bounds = InputBounds.of(new)
            self._input.selector.bounds = self._reference.loader.bounds = bounds
            refusal = None if self._reference.trajectory is None else \
                bounds.reference_refusal(self._reference.trajectory.peaks())
            if refusal is not None:
                self.counters.bump(f"rejected_reference_{refusal.reason}")
                self.get_logger().warning(f"the active reference lies outside the lowered bounds ({refusal}): dropped, "
                                          "PWM 0 until a reference inside them arrives")
                self._reference.drop()
                self._publish_zero()
                return False
        return True

    # -- inputs -------------------------------------------------------------------------------

    def on_malformed(self, error: Exception) -> None:
        """A JointState payload that did not decode: not a measurement at all, it is treated as an
        invalid one and does not refresh the watchdog."""
        self._refuse(InputRejected("malformed", str(error)), command=self._reference.commanding)

    def on_state(self, message: DecodedJointState, sent_ns: int = 0, sequence: int | None = None) -> None:
        """A JointState arrived: `sent_ns` its DDS source timestamp [ns, wall clock] (0: unknown),
        `sequence` its publication sequence number (None: unknown). With the joint_states
        trigger it is answered at once."""
        if sequence is not None:
            # Newer JointStates replace older untaken ones (depth 1): count what was never seen.
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self.counters["skipped_states"] = self.counters.get("skipped_states", 0) + sequence - self._last_sequence - 1
            self._last_sequence = sequence
        # A JointState that waited longer than the timeout (this process was stalled) is no
        # measurement of now: PWM 0 in its place, and it does not refresh the watchdog.
        lateness = self._watchdog.lateness(sent_ns)
        if lateness > self.state_timeout():
            self._refuse(InputRejected("stale", f"a JointState taken {lateness * 1e3:.1f} ms later than "
                                                f"usual (timeout {self.state_timeout() * 1e3:.1f} ms)"),
                         command=self._reference.commanding)
            return
        self._latest_state = message
        self._watchdog.received(message.stamp_ns, lateness)
        if self.options.trigger == "joint_states":
            self.step()

    def _take_reference(self) -> bool:
        """Switch to a reference the loader finished, if any (on the control thread, between
        steps, so a step never mixes two references); True when it switched."""
        taken = self._reference.take(self._input.selector.bounds)
        if taken is None:
            return False
        if isinstance(taken, InputRejected):
            self.counters.bump(f"rejected_reference_{taken.reason}")
            self.get_logger().warning(f"reference refused, keeping the previous one: {taken}")
            return False
        self.get_logger().info(f"new reference: {taken.point_count} point(s), decoded in "
                               f"{taken.decode_seconds * 1e3:.1f} ms")
        return True

    def _answer_waiting_state(self) -> None:
        """A state that arrived before any reference has not been answered yet: answer it once
        the reference is in, so a lock-step plant waiting on that state does not wait forever.
        Only a fresh one: a command computed from a measurement older than the timeout is worse
        than none."""
        message = self._latest_state
        if (self.options.trigger == "joint_states" and message is not None
                and self._answered_stamp_ns != message.stamp_ns
                and self._watchdog.age() <= self.state_timeout()):
            self.step()

    def _refuse(self, rejection: InputRejected, command: bool = True) -> None:
        """A JointState not used: count it, say so once per episode, and answer it with PWM 0."""
        self.counters.bump(f"rejected_state_{rejection.reason}")
        if self._refusing != rejection.reason:
            self._refusing = rejection.reason
            self.get_logger().warning(f"joint_states refused ({rejection.reason}): {rejection}; "
                                      "PWM 0 until a valid one arrives")
        if command:
            self._publish_zero()

    def _measure(self, message: DecodedJointState, stamp_ns: int):
        """(q, q' [rad, rad/s], interval since the previous JointState [s] or None) of a new
        JointState measured at `stamp_ns` [ns]; InputRejected when it cannot be used."""
        measurement = self._input
        names, source = measurement.names, measurement.velocity_source
        try:
            return measurement.measure(message.names, message.position, message.velocity, stamp_ns, message.effort)
        finally:
            if names is not None and measurement.names is not names and measurement.names != names:
                self.get_logger().info(f"joint_states now carry [{', '.join(measurement.names)}] (were "
                                       f"[{', '.join(names)}]): joints picked by name", throttle_duration_sec=5.0)
            if measurement.velocity_source != source:
                self.get_logger().info(
                    f"velocity estimated from joint_states positions (filtered difference, cut-off "
                    f"{self.options.velocity_cutoff_hz:g} Hz)" if measurement.velocity_source == "estimated"
                    else "velocity taken from joint_states")

    # -- the control step -----------------------------------------------------------------------

    def on_timer(self) -> None:
        """One period of the timer trigger: a step on the latest JointState."""
        self.step()

    def step(self) -> None:
        self._take_reference()
        message = self._latest_state
        if message is None:
            return
        if self._reference.trajectory is None:
            if self._reference.dropped and not (self.options.trigger == "timer" and self._watchdog.stale):
                # The reference was dropped by a lowered bound: PWM 0 at the loop rate (each
                # JointState, or each timer period) until a reference inside the bounds comes;
                # a stale state's PWM 0 comes from the watchdog, as with a reference.
                self._publish_zero()
            return
        started = time.perf_counter()
        stamp_ns = message.stamp_ns
        if self.options.trigger == "joint_states":
            # A zero stamp is t = 0 on sim time (the first lock-step sample) but "unstamped" on
            # the wall clock, where it cannot tell a repeat from a new measurement.
            if stamp_ns == self._answered_stamp_ns and (stamp_ns or self._sim_time):
                self.counters.bump("repeated_states")
                self._out.repeat()
                return
            self._answered_stamp_ns = stamp_ns
            control_ns = stamp_ns or self._node_now_ns()
        else:
            if self._watchdog.stale:
                return
            control_ns = self._node_now_ns()
        if self.accepted is not self.config and not self.apply_config(self.accepted):
            return
        if self._measured is not None and message is self._measured[0]:
            # Timer trigger, no new JointState since the last step: the same measurement (its
            # stamp and velocity estimate must not be taken twice).
            q, q_dot, interval = self._measured[1]
        else:
            try:
                q, q_dot, interval = self._measure(message, message.stamp_ns or control_ns)
            except InputRejected as rejection:
                self._refuse(rejection)
                return
            self._measured = message, (q, q_dot, interval)
        if self._refusing is not None:
            self._refusing = None
            self.get_logger().info("joint_states valid again: control resumes")
        # The adaptation integrates over the time this sample stands for: the measured interval
        # (bounded by the timeout, so an outage is not one huge step), or the timer's period.
        dt = self.config.dt if interval is None or self.options.trigger == "timer" \
            else min(interval, self.state_timeout())
        q_ref, qd_ref, qdd_ref = self._reference.at(control_ns)
        weights, out = self.core.step(self.weights, q, q_dot, q_ref, qd_ref, qdd_ref, dt)
        if self._watchdog.stalled() or (self._step_stalled is not None and self._step_stalled()):
            # The process stalled between taking the JointState and now (seen with SIGSTOP
            # mid-step): the command would answer an old measurement. PWM 0, weights unmoved.
            self._refuse(InputRejected("stale", "the step finished later than the state timeout after its "
                                                "JointState"))
            return
        self.weights = weights
        self._out.command(out.pwm)
        self.counters.bump("steps")
        if np.count_nonzero(out.limit_guard) or self._guarding:
            self._report_limit_guard(out.limit_guard, q)
        if self._batch.add(self._steady_ns(), control_ns * 1e-9, q_ref, qd_ref, q, q_dot, out):
            self._out.state()
        elapsed = time.perf_counter() - started
        self._compute_count += 1
        self._compute_sum += elapsed
        if elapsed > self._compute_max:
            self._compute_max = elapsed

    def _report_limit_guard(self, limit_guard, q) -> None:
        """Count the steps the limit guard cut, and say when it starts and stops cutting a joint (at
        most once a second each: a joint held at the margin's edge may be cut every other step)."""
        guarded = tuple(joint for joint, cut in zip(self.config.joints, limit_guard) if cut)
        if guarded:
            self.counters.bump("limit_guard_steps")
        if guarded != self._guarding:
            if guarded:
                lower, upper = self.config.joint_limits()
                self.get_logger().warning(
                    "limit guard: PWM 0 on " + ", ".join(
                        f"{joint} at {q[i]:.4g} rad (limits [{lower[i]:.4g}, {upper[i]:.4g}], margin "
                        f"{self.config.limit_margin[i]:g})" for i, joint in enumerate(self.config.joints)
                        if joint in guarded) + ": commanded further outward", throttle_duration_sec=1.0)
            else:
                self.get_logger().info("limit guard released: every joint is driven again", throttle_duration_sec=1.0)
            self._guarding = guarded

    def _flush_state(self) -> None:
        """Send the samples of a batch that is not full (rare: a pause, or shutdown)."""
        rows = self._batch.take_partial()
        if rows is not None:
            self._out.partial_state(rows)

    def _publish_zero(self) -> None:
        self._out.zero()

    # -- checks -------------------------------------------------------------------------------

    def on_check(self) -> None:
        """The watchdog's check (the periodic check on sim time, the alarm on the wall clock),
        after `check_inputs`."""
        self.check_inputs()
        if not self._reference.commanding:
            return  # nothing commanded yet: stay silent, as without a reference
        checked = self._watchdog.check()
        if checked is None:
            return
        freshness, age = checked
        if freshness is Freshness.EXPIRED:
            self.counters.bump("state_timeouts")
            self.get_logger().warning(f"no joint_states for {age * 1e3:.1f} ms (timeout "
                                      f"{self.state_timeout() * 1e3:.1f} ms): commanding PWM 0")
        elif freshness is Freshness.RESUMED:
            self.get_logger().info("joint_states back: control resumes")
        if freshness in (Freshness.EXPIRED, Freshness.SILENT):
            self._publish_zero()

    def check_inputs(self) -> None:
        """References decoded meanwhile, partial batches due, the measured rate."""
        if self._take_reference():
            self._answer_waiting_state()
        if self._batch.due(self._steady_ns()):
            self._flush_state()
        rate = self.measured_rate_hz()
        if rate is not None and (self._logged_rate_hz is None
                                 or abs(rate - self._logged_rate_hz) > RATE_LOG_CHANGE * self._logged_rate_hz):
            self._logged_rate_hz = rate
            self.get_logger().info(f"joint_states arrive at {rate:.1f} Hz by their stamps (rate_hz "
                                   f"{self.config.rate_hz:g}): state timeout {self.state_timeout() * 1e3:.1f} ms")

    def alarm_ns(self) -> int | None:
        """Steady-clock time [ns] of the next check due (wall clock): the latest JointState's
        expiry or, once expired, the next repetition of PWM 0 (none before a state and a
        reference), or a partial batch's flush, whichever comes first; None for none."""
        due = self._watchdog.alarm_ns() if self._reference.commanding else None
        flush = self._batch.due_ns()
        return flush if due is None else due if flush is None else min(due, flush)

    # -- the end ------------------------------------------------------------------------------

    def finish(self) -> None:
        """Leave the joint unpowered: a last PWM 0; send the steps still batched; log the counters."""
        self._publish_zero()
        self._flush_state()
        self.get_logger().info("summary: " + ", ".join(f"{k} {v}" for k, v in sorted(self.counters.items())))

    def close(self) -> None:
        """Stop the reference loader's thread."""
        self._reference.loader.close()
