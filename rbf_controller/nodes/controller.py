"""`controller`: the ROS 2 adapter around `ControllerCore` (the control law of `core/`).

    controller --ros-args -p kernel:=laplacian
    controller --ros-args --params-file config/controller.yaml -p use_sim_time:=true

It takes `joint_states` and `reference` and publishes `joint_pwm_cmd`, `controller_state` and
`/diagnostics`: one control step per JointState (or per period of its own timer). Its topics,
QoS, message layouts, timing, parameters and run-time changes are in doc/nodes.md#controller;
what it does with every bad, late or missing input is in doc/nodes.md#faults-and-timeouts.
Parameters are declared from `CONTROL_PARAMETERS` (the control law's, `core.config`) and
`OPTION_PARAMETERS` (the node's own, below) by `ros.parameters`.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory

from rbf_controller.core.config import CONTROL_PARAMETERS, ControllerConfig, build_controller, carried_weights
from rbf_controller.core.inputs import VELOCITY_SOURCES, InputBounds, InputRejected, StateMeasurement
from rbf_controller.core.state_layout import MAX_SAMPLES_PER_MESSAGE, SAMPLE_DIMENSION, STATE_FIELDS
from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real
from rbf_controller.nodes.reference_clock import ReferenceClock
from rbf_controller.nodes.reference_loader import RECOMMENDED_SWITCH_INTERVAL, ReferenceLoader
from rbf_controller.nodes.state_batch import StateBatch
from rbf_controller.nodes.watchdog import TIMEOUT_PERIODS, Freshness, StateWatchdog
from rbf_controller.ros.common import (LATCHED, QUIET_PUBLISHER, VOLATILE_REFERENCE, IncompatibleQosReport,
                                       PayloadTemplate, serialized_float64_data, stream_qos)
from rbf_controller.ros.parameters import ConfigParameters, Param
from rbf_controller.ros.runner import FastPath, run
from rbf_controller.wire.joint_state_cdr import DecodedJointState, JointStateDecoder, MalformedJointState

TRIGGERS = ("joint_states", "timer")
RELIABILITIES = ("auto", "reliable", "best_effort")
DURABILITIES = ("transient_local", "volatile")
# [s] the periodic check on the wall clock, where the watchdog and partial batches are alarms: it
# only picks up references decoded while no JointState comes (a step takes them itself) and logs
# the measured rate, so it need not wake the node 400 times a second.
WALL_CLOCK_CHECK_PERIOD = 0.05
STAMP_JUMP_LIMIT = 1.0  # [s] a JointState stamped later than this after the previous one is a jump, not a sample
PEER_WARNING_AFTER = 3.0  # [s] of commanding before a missing driver (no reader, no writer) is reported
RATE_LOG_CHANGE = 0.1  # the measured rate is logged again when it moves by this fraction
SHUTDOWN_ACK_TIMEOUT = 0.5  # [s]
STATE_HISTORY = 1000  # controller_state messages kept for slow readers (2 s of steps unbatched; 40 s at 20 per message)


@dataclasses.dataclass(frozen=True)
class NodeOptions:
    """Settings of the adapter itself (not of the control law); fixed for the node's life.
    Checked against `OPTION_PARAMETERS`."""

    trigger: str = "joint_states"
    state_timeout: float = 0.0  # [s]; 0: TIMEOUT_PERIODS periods of the measured rate
    state_reliability: str = "auto"
    reference_durability: str = "transient_local"
    state_batch: int = 1
    velocity_source: str = "auto"
    velocity_cutoff_hz: float = 50.0
    command_joints: tuple = ()  # empty: the controlled joints

    def __post_init__(self) -> None:
        for param in OPTION_PARAMETERS:
            if param.check is not None:
                object.__setattr__(self, param.name, param.checked(getattr(self, param.name)))
        # ROS cannot declare an empty string array: [""] is its "not set".
        joints = tuple(self.command_joints)
        object.__setattr__(self, "command_joints", () if joints == ("",) else joints)

    def command_layout(self, joints) -> tuple[tuple[str, ...], list[int]]:
        """(the joints of a command, in order; where each controlled joint's value goes)."""
        layout = self.command_joints or tuple(joints)
        if len(set(layout)) != len(layout) or not all(isinstance(j, str) and j for j in layout):
            raise ConfigError(f"command_joints = {list(layout)!r} must be distinct, non-empty names")
        missing = [j for j in joints if j not in layout]
        if missing:
            raise ConfigError(f"command_joints = {list(layout)!r} lacks the controlled joint(s) {', '.join(missing)}")
        return layout, [layout.index(j) for j in joints]


_OPTION_DEFAULTS = {field.name: field.default for field in dataclasses.fields(NodeOptions)}


def _choice(name: str, choices, description: str) -> Param:
    return Param(name, _OPTION_DEFAULTS[name], description, check=check_choice, limits=dict(choices=choices),
                 read_only=True)


OPTION_PARAMETERS = (
    _choice("trigger", TRIGGERS, "joint_states: one step per JointState; timer: own rate_hz timer on the node clock"),
    Param("state_timeout", _OPTION_DEFAULTS["state_timeout"], f"[s] PWM 0 when no JointState for this long; 0: "
          f"{TIMEOUT_PERIODS} periods of the measured rate", check=check_real, limits=dict(low=0.0, high=10.0),
          read_only=True),
    _choice("state_reliability", RELIABILITIES, "QoS reliability of the joint_states subscription; auto: "
            "best_effort on the wall clock (matches every driver), reliable on sim time"),
    _choice("reference_durability", DURABILITIES, "QoS durability of the reference subscription: transient_local "
            "receives a latched reference published before the controller started; volatile matches publishers "
            "that do not latch"),
    Param("state_batch", _OPTION_DEFAULTS["state_batch"], "steps per controller_state message (1: one message per "
          "step, 2-D layout; more: an outer 'sample' dimension)", check=check_int,
          limits=dict(low=1, high=MAX_SAMPLES_PER_MESSAGE), read_only=True),
    _choice("velocity_source", VELOCITY_SOURCES, "auto: the driver's velocity, estimated from positions when "
            "joint_states carry none; measured: refuse states without velocity; estimated: always estimate"),
    Param("velocity_cutoff_hz", _OPTION_DEFAULTS["velocity_cutoff_hz"], "[Hz] cut-off of the low-pass filter of "
          "the velocity estimate (0.1 Hz: a 1.6 s lag, slower than any control use)", check=check_real,
          limits=dict(low=0.1, high=10000.0),
          read_only=True),
    Param("command_joints", [""], "joint order of joint_pwm_cmd, for a driver that takes a value per joint "
          "(others get 0); [\"\"] (not set): the controlled joints",
          constraints="distinct names including every controlled joint", read_only=True),
)


def state_message(joints, samples: int) -> Float64MultiArray:
    """An empty controller_state message for `samples` steps (zeros; layout: `core.state_layout`,
    doc/nodes.md#controller_state-layout)."""
    n, fields = len(joints), len(STATE_FIELDS)
    dims = [MultiArrayDimension(label=",".join(joints), size=n, stride=n * fields),
            MultiArrayDimension(label=",".join(STATE_FIELDS), size=fields, stride=fields)]
    if samples > 1:
        dims.insert(0, MultiArrayDimension(label=SAMPLE_DIMENSION, size=samples, stride=samples * n * fields))
    message = Float64MultiArray()
    message.layout.dim = dims
    message.data = [0.0] * (samples * n * fields)
    return message


class CommandPayloads:
    """joint_pwm_cmd, serialized once; each step patches the controlled joints' duty cycles into it
    (`PayloadTemplate`). `last` is the payload sent last (re-sent for a repeated JointState)."""

    def __init__(self, command_joints, command_index) -> None:
        command = Float64MultiArray()
        command.layout.dim = [MultiArrayDimension(label=",".join(command_joints), size=len(command_joints),
                                                  stride=len(command_joints))]
        command.data = [0.0] * len(command_joints)
        self._template = PayloadTemplate(
            command, [("d", lambda m, v, i=i: m.data.__setitem__(i, v)) for i in command_index])
        self.zero = self.last = self._template.payload(*[0.0] * len(command_index))

    def of(self, pwm) -> bytes:
        """The payload commanding `pwm` (one duty cycle per controlled joint), now `last`."""
        self.last = self._template.payload(*pwm)
        return self.last


class Counters(dict):
    def bump(self, key: str) -> None:
        self[key] = self.get(key, 0) + 1


class ControllerNode(Node):
    """The adapter: parameters in, joint_states and reference in, joint_pwm_cmd and controller_state
    out. A control step (`_step`) runs for each JointState (`_on_joint_state`), or on the node's
    own timer; the checks (`_check`, `_check_inputs`; see `fast_path` for when they run) switch
    references, flush partial batches, run the watchdog and answer a state that waited for its
    reference."""

    def __init__(self) -> None:
        super().__init__("controller")
        # An accepted change is built into a core in the parameter callback (between steps); the
        # next step only swaps it in: a step never builds a model (1.2 ms on the arm).
        self._prepared: tuple[ControllerConfig, object] | None = None  # (config, its core)
        self._prepare_seconds = 0.0  # [s] the latest accepted change's parameter callback
        self.parameters = ConfigParameters(self, CONTROL_PARAMETERS, ControllerConfig.from_parameters,
                                           on_accept=self._prepare_config, labels=lambda config: config.joints)
        self.config = self.parameters.config  # the running one; parameters.config is the latest accepted
        self.options = ConfigParameters(self, OPTION_PARAMETERS, NodeOptions).config
        command_joints, command_index = self.options.command_layout(self.config.joints)
        self.core = build_controller([self.config])
        # The latest nominal model built (model_key, model): a change that leaves the model's
        # fields as they were (gains, limits) keeps it instead of building it again.
        self._model = self.config.model_key(), self.core.model
        self.weights = self.core.estimator.initial_weights()
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        bounds = InputBounds.of(self.config)
        self._input = StateMeasurement(self.config.joints, bounds, self.options.velocity_source,
                                       self.options.velocity_cutoff_hz, STAMP_JUMP_LIMIT)
        self._watchdog = StateWatchdog(self._sim_time, self.options.state_timeout, self.config.dt, self._input.clock,
                                       lambda: self.get_clock().now().nanoseconds)
        # Received raw, decoded and checked on the loader's thread, taken at a step.
        self._reference = ReferenceClock(ReferenceLoader(self.config.joints, bounds))
        self._decoder = JointStateDecoder()
        self._latest_state: DecodedJointState | None = None
        self._answered_stamp_ns: int | None = None
        self._last_sequence: int | None = None  # the driver's publication sequence number
        self._measured: tuple | None = None  # (the latest JointState a step used, (q, q', interval) of it)
        self._refusing: str | None = None  # the reason of the ongoing refusal of joint_states
        self.counters = Counters()
        self._compute_times: list[float] = []
        self._logged_rate_hz: float | None = None
        self._commanding_since_ns: int | None = None
        self._peer_warnings: set[str] = set()
        self.realtime = None  # what ros.realtime applied (RealtimeReport), set by the runner before spinning
        self._commands = CommandPayloads(command_joints, command_index)
        self._state_payload, state_data = serialized_float64_data(
            state_message(self.config.joints, self.options.state_batch))
        self._batch = StateBatch(self.config.n_joints, self.options.state_batch, buffer=state_data)
        self._create_endpoints()
        self.create_timer(1.0, self._publish_diagnostics)
        if self.options.trigger == "timer" and self._sim_time:
            self.create_timer(self.config.dt, self._step)
        self._log_start(command_joints)

    def _create_endpoints(self) -> None:
        reliability = self.options.state_reliability
        if reliability == "auto":
            # Best effort matches every driver; lock-step needs every sample delivered.
            reliability = "reliable" if self._sim_time else "best_effort"
        self._state_reliability = reliability
        qos = IncompatibleQosReport(self.get_logger())  # the runner makes it quick after the build: rare lines
        self._command_pub = self.create_publisher(
            Float64MultiArray, "joint_pwm_cmd", 10, event_callbacks=qos.publisher("joint_pwm_cmd", {
                "DURABILITY": "joint_pwm_cmd is volatile (a stale command must never reach a late driver): "
                              "subscribe to it with volatile durability."}))
        # A deep history: a recorder that falls behind for a while (a stalled process, a slow
        # disk) gets the messages later rather than losing them to a 10-deep queue.
        self._state_pub = self.create_publisher(Float64MultiArray, "controller_state", STATE_HISTORY,
                                                event_callbacks=QUIET_PUBLISHER)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10,
                                                      event_callbacks=QUIET_PUBLISHER)
        # Depth 1: a step only ever uses the newest JointState, and a queued older one is stale.
        self._state_sub = self.create_subscription(
            JointState, "joint_states", self._on_joint_state, stream_qos(reliability, depth=1),
            event_callbacks=qos.subscription("joint_states", {
                "RELIABILITY": "The driver publishes best effort: start the controller with "
                               "-p state_reliability:=best_effort (or auto, the default on the wall clock).",
                "DURABILITY": "The subscription is volatile, which matches every publisher: check the "
                              "driver's QoS."}),
            raw=True)  # decoded by JointStateDecoder
        latched = self.options.reference_durability == "transient_local"
        self.create_subscription(
            JointTrajectory, "reference", self._reference.loader.submit, LATCHED if latched else VOLATILE_REFERENCE,
            event_callbacks=qos.subscription("reference", {
                "DURABILITY": "The reference publisher is not latched (volatile durability): publish it with "
                              "transient_local durability (ros2 topic pub --qos-durability transient_local), "
                              "or start the controller with -p reference_durability:=volatile.",
                "RELIABILITY": "The reference publisher is best effort: a whole trajectory must arrive "
                               "intact; publish it reliably."}),
            raw=True)  # decoded by the loader, off the control path

    def _log_start(self, command_joints) -> None:
        config = self.config
        pacing = ("one step per JointState, adapting over the measured interval; rate_hz "
                  f"{config.rate_hz:g} Hz until the rate is measured" if self.options.trigger == "joint_states"
                  else f"own timer at {config.rate_hz:g} Hz")
        model = "independent links (nominal.*)" if config.model == "single_link" else \
            f"coupled rigid-body model of {self.core.model.urdf} (Pinocchio)"
        self.get_logger().info(
            f"controlling {', '.join(config.joints)} with kernel {config.kernel}: {pacing}; nominal model {model}; "
            f"joint_states QoS {self._state_reliability}, velocity {self.options.velocity_source}; commands on "
            f"{self._command_pub.topic_name} for [{', '.join(command_joints)}]; limits (lower only): "
            f"|PWM| <= {list(config.pwm_limit)}, |q| <= {list(config.max_position)} rad, "
            f"|q'| <= {list(config.max_velocity)} rad/s")

    def fast_path(self) -> FastPath:
        """The runner waits on joint_states alone. On the wall clock the watchdog is an alarm
        (`_alarm_ns`): due exactly when the latest JointState expires, so PWM 0 follows the
        timeout by the scheduler's wake-up latency, not by a check period; then re-armed every
        quarter of the timeout (at most 5 ms) while no data comes, each time repeating PWM 0; the
        same alarm flushes a partial batch when it is due. The periodic check then only picks up
        references decoded while no state comes, every WALL_CLOCK_CHECK_PERIOD. On sim time the
        periodic check, every quarter of the state timeout at start-up (at most 5 ms), is the
        watchdog (it measures the age of the last JointState on the node clock, so it never
        fires while the clock stands). In timer mode on the wall clock the control period is an
        absolute deadline too; on sim time the node clock's timer paces the steps."""
        if self._sim_time:
            return FastPath([self._state_sub], [(self._watchdog.repeat_period(), self._check)])
        timers = [(WALL_CLOCK_CHECK_PERIOD, self._check_inputs)]
        if self.options.trigger == "timer":
            timers.insert(0, (self.config.dt, self._step))
        return FastPath([self._state_sub], timers, alarm=self._alarm_ns, on_alarm=self._check)

    def _alarm_ns(self) -> int | None:
        """Steady-clock time [ns] of the next check due (wall clock): the latest JointState's
        expiry or, once expired, the next repetition of PWM 0 (none before a state and a
        reference), or a partial batch's flush, whichever comes first; None for none."""
        due = self._watchdog.alarm_ns() if self._reference.commanding else None
        flush = self._batch.due_ns()
        return flush if due is None else due if flush is None else min(due, flush)

    # -- parameters ---------------------------------------------------------------------------

    def _prepare_config(self, new: ControllerConfig) -> None:
        """A change was accepted (the parameter callback, between steps): build its core now,
        with the latest nominal model when the change leaves its fields as they were. The
        callback runs on the thread that steps, and building the URDF's model (1.1 ms on the
        arm, 5 ms and more on a loaded machine) had delayed the next JointState's step past
        the state timeout (issue 21: seven changes in a row, "no joint_states for 14.4 ms").
        A change of several parameters at once (set_parameters_atomically) is one `new`."""
        key = new.model_key()
        core = build_controller([new], model=self._model[1] if key == self._model[0] else None)
        self._model = key, core.model
        self._prepared = new, core
        self._prepare_seconds = time.perf_counter() - self.parameters.change_started

    def _apply_config(self, new: ControllerConfig) -> bool:
        """Switch to the accepted configuration `new` (its core prepared by `_prepare_config`);
        False when the active reference lies outside its (lowered) bounds and was dropped (PWM 0
        sent)."""
        old = self.config
        prepared, self._prepared = self._prepared, None
        core = prepared[1] if prepared is not None and prepared[0] is new else build_controller([new])
        self.weights = carried_weights(self.weights, old, new, core.estimator)
        self.core, self.config = core, new
        self.get_logger().info(f"configuration changed: kernel {new.kernel}, lambda {new.lam}, eta {new.eta}, "
                               f"mu {new.mu}, neurons {new.neurons}, gamma {new.gamma} (validated and built "
                               f"in {self._prepare_seconds * 1e3:.2f} ms, between steps)")
        if any(getattr(new, f) != getattr(old, f) for f in ("max_position", "max_velocity", "max_acceleration")):
            bounds = InputBounds.of(new)
            self._input.selector.bounds = self._reference.loader.bounds = bounds
            if self._reference.trajectory is not None and not bounds.admits(self._reference.trajectory.peaks()):
                self.counters.bump("rejected_reference_out_of_range")
                self.get_logger().warning("the active reference lies outside the lowered bounds: dropped, PWM 0 "
                                          "until a reference inside them arrives")
                self._reference.drop()
                self._publish_zero()
                return False
        return True

    # -- inputs -------------------------------------------------------------------------------

    def _on_joint_state(self, payload: bytes, info: dict) -> None:
        try:
            message = self._decoder.decode(payload)
        except MalformedJointState as error:
            # Not a measurement at all: treated as an invalid one, it does not refresh the watchdog.
            self._refuse(InputRejected("malformed", str(error)), command=self._reference.commanding)
            return
        sequence = info.get("publication_sequence_number")
        if sequence is not None:
            # Newer JointStates replace older untaken ones (depth 1): count what was never seen.
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self.counters["skipped_states"] = self.counters.get("skipped_states", 0) + sequence - self._last_sequence - 1
            self._last_sequence = sequence
        # A JointState that waited longer than the timeout (this process was stalled) is no
        # measurement of now: PWM 0 in its place, and it does not refresh the watchdog.
        lateness = self._watchdog.lateness(info.get("source_timestamp", 0))
        if lateness > self.state_timeout():
            self._refuse(InputRejected("stale", f"a JointState taken {lateness * 1e3:.1f} ms later than "
                                                f"usual (timeout {self.state_timeout() * 1e3:.1f} ms)"),
                         command=self._reference.commanding)
            return
        self._latest_state = message
        self._watchdog.received(message.stamp_ns, lateness)
        if self.options.trigger == "joint_states":
            self._step()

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
            self._step()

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

    def _step(self) -> None:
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
                self._command_pub.publish(self._commands.last)
                return
            self._answered_stamp_ns = stamp_ns
            control_ns = stamp_ns or self.get_clock().now().nanoseconds
        else:
            if self._watchdog.stale:
                return
            control_ns = self.get_clock().now().nanoseconds
        if self.parameters.config is not self.config and not self._apply_config(self.parameters.config):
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
        if self._watchdog.stalled():
            # The process stalled between taking the JointState and now (seen with SIGSTOP
            # mid-step): the command would answer an old measurement. PWM 0, weights unmoved.
            self._refuse(InputRejected("stale", "the step finished later than the state timeout after its "
                                                "JointState"))
            return
        self.weights = weights
        self._command_pub.publish(self._commands.of(out.pwm))
        self.counters.bump("steps")
        if self._batch.add(time.monotonic_ns(), control_ns * 1e-9, q_ref, qd_ref, q, q_dot, out):
            self._state_pub.publish(bytes(self._state_payload))
        self._compute_times.append(time.perf_counter() - started)

    def _flush_state(self) -> None:
        """Publish the samples of a batch that is not full (rare: a pause, or shutdown)."""
        rows = self._batch.take_partial()
        if rows is not None:
            partial = state_message(self.config.joints, len(rows))
            partial.data = rows.ravel().tolist()
            self._state_pub.publish(partial)

    def state_timeout(self) -> float:
        """[s] the age of the latest JointState at which the joint is commanded PWM 0."""
        return self._watchdog.timeout()

    def measured_rate_hz(self) -> float | None:
        period = self._input.clock.measured_period
        return 1.0 / period if period else None

    def _check(self) -> None:
        """The watchdog's check (the periodic check on sim time, the alarm on the wall clock),
        after `_check_inputs`."""
        self._check_inputs()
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

    def _check_inputs(self) -> None:
        """References decoded meanwhile, partial batches due, the measured rate."""
        if self._take_reference():
            self._answer_waiting_state()
        if self._batch.due(time.monotonic_ns()):
            self._flush_state()
        rate = self.measured_rate_hz()
        if rate is not None and (self._logged_rate_hz is None
                                 or abs(rate - self._logged_rate_hz) > RATE_LOG_CHANGE * self._logged_rate_hz):
            self._logged_rate_hz = rate
            self.get_logger().info(f"joint_states arrive at {rate:.1f} Hz by their stamps (rate_hz "
                                   f"{self.config.rate_hz:g}): state timeout {self.state_timeout() * 1e3:.1f} ms")

    # -- diagnostics and shutdown ------------------------------------------------------------------

    def _check_peers(self) -> None:
        """Say once, with the fix, when commands reach no driver or no driver publishes: the two
        ways a driver swap leaves the loop open."""
        if self._reference.trajectory is None:
            self._commanding_since_ns = None
            return
        now = time.monotonic_ns()
        if self._commanding_since_ns is None:
            self._commanding_since_ns = now
        if (now - self._commanding_since_ns) * 1e-9 < PEER_WARNING_AFTER:
            return
        peers = [
            ("joint_pwm_cmd", self._command_pub.get_subscription_count(), self._command_pub.topic_name,
             "nobody subscribes to the commands: remap joint_pwm_cmd:=<the driver's PWM command topic>"),
            ("joint_states", self._state_sub.get_publisher_count(), self._state_sub.topic_name,
             "nobody publishes joint states: remap joint_states:=<the driver's joint state topic>"),
        ]
        for topic, count, resolved, advice in peers:
            if count == 0 and topic not in self._peer_warnings:
                self._peer_warnings.add(topic)
                self.get_logger().error(f"{resolved}: {advice}")
            elif count:
                self._peer_warnings.discard(topic)

    def _publish_diagnostics(self) -> None:
        self._check_peers()
        status = DiagnosticStatus(name=f"{self.get_fully_qualified_name()}: rbf controller",
                                  hardware_id=",".join(self.config.joints))
        rejected = {k: v for k, v in self.counters.items() if k.startswith("rejected")}
        if self._watchdog.stale or self._latest_state is None:
            status.level, status.message = DiagnosticStatus.ERROR, "no joint_states"
        elif self._reference.dropped:
            status.level, status.message = DiagnosticStatus.ERROR, "reference dropped (outside lowered bounds): PWM 0"
        elif self._reference.trajectory is None:
            status.level, status.message = DiagnosticStatus.WARN, "no reference"
        elif self._refusing is not None:
            status.level, status.message = DiagnosticStatus.ERROR, f"joint_states refused: {self._refusing}"
        elif rejected:
            status.level, status.message = DiagnosticStatus.WARN, "inputs rejected: " + ", ".join(
                f"{k} {v}" for k, v in sorted(rejected.items()))
        else:
            status.level, status.message = DiagnosticStatus.OK, "controlling"
        times = np.array(self._compute_times or [0.0]) * 1e6
        self._compute_times = []
        rate = self.measured_rate_hz()
        values = {"kernel": self.config.kernel, "compute_time_us_mean": f"{times.mean():.1f}",
                  "compute_time_us_max": f"{times.max():.1f}",
                  "weight_norm": ",".join(f"{v:.4g}" for v in np.linalg.norm(self.weights, axis=1)),
                  "measured_rate_hz": f"{rate:.2f}" if rate else "unknown",
                  "state_timeout_ms": f"{self.state_timeout() * 1e3:.1f}",
                  "state_reliability": self._state_reliability,
                  "velocity_source": self._input.velocity_source or "none yet",
                  "joint_states_publishers": str(self._state_sub.get_publisher_count()),
                  "joint_pwm_cmd_subscribers": str(self._command_pub.get_subscription_count())}
        if self.realtime is not None:
            values.update(self.realtime.diagnostic_values())
        values.update({k: str(v) for k, v in sorted(self.counters.items())})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    def _publish_zero(self) -> None:
        self._commands.last = self._commands.zero
        self._command_pub.publish(self._commands.zero)

    def shutdown(self) -> None:
        """Leave the joint unpowered: a last PWM 0; publish the steps still batched.

        Both are waited for until every matched reader acknowledged them, SHUTDOWN_ACK_TIMEOUT
        at most for the two: a process that exits right after publishing can take its last
        samples with it before the readers fetched them. The wait ends with the last
        acknowledgement, which a reader sends in answer to the writer's heartbeat (Fast DDS:
        every 3 s by default, so the bound is reached unless the heartbeat is shorter; the study's
        trials set 50 ms for controller_state, config/fastdds_discovery.xml).
        """
        self._publish_zero()
        self._flush_state()
        self.get_logger().info("summary: " + ", ".join(f"{k} {v}" for k, v in sorted(self.counters.items())))
        deadline_ns = time.monotonic_ns() + int(SHUTDOWN_ACK_TIMEOUT * 1e9)
        for publisher in (self._command_pub, self._state_pub):
            publisher.wait_for_all_acked(Duration(nanoseconds=max(0, deadline_ns - time.monotonic_ns())))
        self._reference.loader.close()


def main(argv: list[str] | None = None) -> int:
    # The reference loader's thread decodes while this one controls: hand the GIL over within
    # 0.5 ms instead of 5 (see reference_loader).
    sys.setswitchinterval(RECOMMENDED_SWITCH_INTERVAL)
    return run("controller", ControllerNode, argv, hot_loop_gc=True)


if __name__ == "__main__":
    sys.exit(main())
