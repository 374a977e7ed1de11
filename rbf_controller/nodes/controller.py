"""`controller`: the ROS 2 adapter around `ControllerCore`.

    controller --ros-args -p kernel:=laplacian
    controller --ros-args --params-file config/controller.yaml -p use_sim_time:=true

Topics (all relative, so namespaces and remapping work):

- subscribes `joint_states` (sensor_msgs/JointState): the controlled joints are picked by name
  (parameter `joints`), so a driver publishing more joints works unchanged;
- subscribes `reference` (trajectory_msgs/JointTrajectory, latched QoS accepted): a one-point
  message is a setpoint used as is; a longer one is a trajectory sampled at the control time
  τ = t − t0, where t0 is header.stamp, or, when the stamp is zero, the control time of the
  first step that uses it (the trajectory starts when control does). Between points the last point at or before τ
  is held; after the last point its position is held at rest. It is taken raw and decoded and
  checked on a thread of its own (`reference_loader`: 1.2 ms for 31,000 points), so a long
  trajectory arriving mid-run never stalls the loop; the switch happens between two steps;
- publishes `joint_pwm_cmd` (std_msgs/Float64MultiArray): one duty cycle per joint, in `joints`
  order (or `command_joints` order), in [-pwm_limit, pwm_limit]; dim[0].label names the joints;
- publishes `controller_state` (std_msgs/Float64MultiArray) once per step, for analysis
  (layout in `state_layout`): dim[0].label = the joint names, comma-separated; dim[1].label =
  the field names, comma-separated (`STATE_FIELDS`); data[i·F + j] = field j of joint i. With
  `state_batch` B > 1 one message carries B consecutive steps, with an outer dimension labelled
  `sample`: data[b·n·F + i·F + j]; a batch that is not full is sent when steps pause for 50 ms
  (steady clock) and on shutdown, with dim[0].size the samples it holds. Batching saves one
  publication (and one recorded message) per step, which the lock-step study uses;
- publishes `/diagnostics` (diagnostic_msgs/DiagnosticArray) once per second.

Timing. With `trigger: joint_states` (default) one control step runs per JointState received: the
driver's clock sets the rate (200 Hz for the QArm driver, 500 Hz for the simulated joint), the
command follows the measurement it was computed from as soon as possible, and lock-step
simulation needs nothing else. The control time is the JointState's header stamp (the
measurement time; the node clock if the stamp is zero), and the adaptation integrates over the
interval since the previous JointState's stamp (`SampleClock`; the first step uses
1 / rate_hz), bounded by the state timeout. The rate the stamps show is measured (median of the
last 64 intervals), logged and reported in diagnostics. With `trigger: timer` the node runs its
own `rate_hz` timer on the node clock, uses the latest JointState and adapts over 1 / rate_hz.

Inputs from a real driver. The state subscription is best effort on the wall clock (it matches
best-effort and reliable drivers alike) and reliable on sim time (a lock-step run must not lose
a sample); `state_reliability` overrides it. A QoS mismatch on any topic is logged once, with
what to change. A driver that publishes no velocity (an empty `velocity` array) gets it estimated
from the positions (`core.velocity.FilteredDifference`, cut-off `velocity_cutoff_hz`); the log
and diagnostics say so. `command_joints` lays the command out for a driver that wants a value for
each of its joints (the ones this controller does not control get 0).

Faults. A JointState that lacks a controlled joint, names one twice, has arrays of mismatched
length, carries non-finite values for a controlled joint or values beyond `max_position` /
`max_velocity`, whose stamp goes backwards or jumps forward by more than 1 s, or that is taken
later than the state timeout after it was sent (`stale`: this process was stalled; the lateness
is the DDS transit time minus the quickest of the last 2 s, `core.inputs.ArrivalDelay`; checked
again before a computed command is published, so a stall in the middle of a step is caught too)
is not used: PWM 0 is published in its place (no torque rather than a
torque computed from nothing), the weights do not move, the reason is counted in diagnostics and
logged once per episode; a stamp that jumped becomes the new time base, so control resumes by
itself with the next good JointState. A repeated JointState (same stamp) re-sends the last
command without a new step. When no JointState has arrived for the state timeout (`state_timeout`
seconds, or by default 5 periods of the measured rate: 10 ms at 500 Hz, 25 ms at 200 Hz; node
clock, and on sim time measured from the JointState stamps, so a lock-step run never times out),
PWM 0 is published when it expires (on the wall clock an alarm due at exactly that time) and
every quarter of the timeout after until data returns; control resumes with the next
valid JointState. Without a reference no command is sent at all: the driver's own command
timeout keeps the joint unpowered. On shutdown a last PWM 0 is sent.

Parameter changes at run time are validated by the same `ControllerConfig` as at start-up; a
refused change leaves the running configuration as it was. The safety limits (`pwm_limit`,
`max_position`, `max_velocity`, `max_acceleration`) may only be lowered, so the start-up values
bound every command whatever is changed later; a bound lowered below the active reference
drops it (PWM 0). An accepted change takes effect at
the next step. Weights policy: a change of `kernel` or `neurons` resets the weights to zero (they
were learned for other basis functions); a smaller `mu` scales them back into the new ball;
any other change keeps them.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory

from rbf_controller.core.config import PER_JOINT_PARAMETERS, ControllerConfig, build_controller, check_limits_not_raised
from rbf_controller.core.inputs import ArrivalDelay, InputBounds, InputRejected, JointSelector, SampleClock, SampledTrajectory
from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real
from rbf_controller.core.velocity import FilteredDifference
from rbf_controller.wire.joint_state_cdr import DecodedJointState, JointStateDecoder, MalformedJointState
from rbf_controller.ros.runner import FastPath, run
from rbf_controller.nodes.reference_loader import RECOMMENDED_SWITCH_INTERVAL, ReferenceLoader
from rbf_controller.ros.common import (LATCHED, QUIET_PUBLISHER, VOLATILE_REFERENCE, IncompatibleQosReport, PayloadTemplate,
                         declare, parameter_values, plain, stream_qos)
from rbf_controller.core.state_layout import MAX_SAMPLES_PER_MESSAGE, SAMPLE_DIMENSION, STATE_FIELDS


TRIGGERS = ("joint_states", "timer")
RELIABILITIES = ("auto", "reliable", "best_effort")
DURABILITIES = ("transient_local", "volatile")
VELOCITY_SOURCES = ("auto", "measured", "estimated")
TIMEOUT_PERIODS = 5  # the automatic state timeout, in periods of the measured rate
WATCHDOG_CHECKS_PER_TIMEOUT = 4  # PWM 0 at most a quarter of a timeout after it expired
WATCHDOG_PERIOD_MAX = 0.005  # [s]
LATENESS_WINDOW = 2.0  # [s] over which the quickest JointState transit is the reference for lateness
STAMP_JUMP_LIMIT = 1.0  # [s] a JointState stamped later than this after the previous one is a jump, not a sample
PEER_WARNING_AFTER = 3.0  # [s] of commanding before a missing driver (no reader, no writer) is reported
RATE_LOG_CHANGE = 0.1  # the measured rate is logged again when it moves by this fraction
SHUTDOWN_ACK_TIMEOUT = 0.5  # [s]
STATE_HISTORY = 1000  # controller_state messages kept for slow readers (2 s of steps unbatched; 40 s at 20 per message)
BATCH_FLUSH_AFTER_NS = 50_000_000  # a partial controller_state batch waits at most this long after its last step
CONTROL_PARAMETERS = ("joints", "kernel", "rate_hz") + tuple(ros for ros, *_ in PER_JOINT_PARAMETERS.values())


@dataclasses.dataclass(frozen=True)
class NodeOptions:
    """Settings of the adapter itself (not of the control law); fixed for the node's life."""

    trigger: str = "joint_states"
    state_timeout: float = 0.0  # [s]; 0: TIMEOUT_PERIODS periods of the measured rate
    state_reliability: str = "auto"
    reference_durability: str = "transient_local"
    state_batch: int = 1
    velocity_source: str = "auto"
    velocity_cutoff_hz: float = 50.0
    command_joints: tuple = ()  # empty: the controlled joints

    def __post_init__(self) -> None:
        check_choice("trigger", self.trigger, TRIGGERS)
        check_real("state_timeout", self.state_timeout, low=0.0, high=10.0)
        check_choice("state_reliability", self.state_reliability, RELIABILITIES)
        check_choice("reference_durability", self.reference_durability, DURABILITIES)
        check_int("state_batch", self.state_batch, low=1, high=MAX_SAMPLES_PER_MESSAGE)
        check_choice("velocity_source", self.velocity_source, VELOCITY_SOURCES)
        check_real("velocity_cutoff_hz", self.velocity_cutoff_hz, low=0.0, low_open=True, high=10000.0)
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


def state_message(joints, samples: int) -> Float64MultiArray:
    """An empty controller_state message for `samples` steps (zeros; layout as documented above)."""
    n, fields = len(joints), len(STATE_FIELDS)
    dims = [MultiArrayDimension(label=",".join(joints), size=n, stride=n * fields),
            MultiArrayDimension(label=",".join(STATE_FIELDS), size=fields, stride=fields)]
    if samples > 1:
        dims.insert(0, MultiArrayDimension(label=SAMPLE_DIMENSION, size=samples, stride=samples * n * fields))
    message = Float64MultiArray()
    message.layout.dim = dims
    message.data = [0.0] * (samples * n * fields)
    return message


class Counters(dict):
    def bump(self, key: str) -> None:
        self[key] = self.get(key, 0) + 1


class ControllerNode(Node):
    def __init__(self) -> None:
        super().__init__("controller")
        self._declare_parameters()
        self.config = ControllerConfig.from_parameters(parameter_values(self, CONTROL_PARAMETERS))
        self.options = NodeOptions(**parameter_values(self, [f.name for f in dataclasses.fields(NodeOptions)]))
        command_joints, command_index = self.options.command_layout(self.config.joints)
        self.core = build_controller([self.config])
        self.weights = self.core.estimator.initial_weights()
        self._pending_config: ControllerConfig | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._sim_time = bool(self.get_parameter("use_sim_time").value)

        n = self.config.n_joints
        self._bounds = InputBounds.of(self.config)
        self._selector = JointSelector(self.config.joints, self._bounds)
        # Received raw, decoded and checked on the loader's thread, taken at a step.
        self._reference_loader = ReferenceLoader(self.config.joints, self._bounds)
        self._lateness = ArrivalDelay(LATENESS_WINDOW)
        self._last_sequence: int | None = None  # the driver's publication sequence number
        self._trajectory: SampledTrajectory | None = None
        self._trajectory_start_ns: int | None = None
        self._decoder = JointStateDecoder()
        self._latest_state: DecodedJointState | None = None
        self._latest_state_received_ns: int | None = None  # node clock; kept only for unstamped states on sim time
        self._latest_state_received_steady_ns = 0
        # Steady-clock time the latest JointState stands for: its arrival less the time it waited
        # in queues (its lateness); a computed command older than the timeout from it is not sent.
        self._latest_state_origin_steady_ns = 0
        self._answered_stamp_ns: int | None = None
        self._stale = False
        self.counters = Counters()
        self._compute_times: list[float] = []
        # What the inputs are like: measured rate, velocity source, joint names, ongoing refusal.
        self._sample_clock = SampleClock(STAMP_JUMP_LIMIT)
        self._logged_rate_hz: float | None = None
        self._velocity_filter = FilteredDifference(self.options.velocity_cutoff_hz)
        self._velocity_state = self._velocity_filter.initial_state(n)
        self._velocity_stamp_ns: int | None = None  # control time of the last position the filter saw
        self._velocity_source: str | None = None
        self._state_names: tuple[str, ...] | None = None
        self._measured_message: DecodedJointState | None = None  # the latest JointState a step used
        self._measurement: tuple | None = None  # (q, q', interval) of it
        self._refusing: str | None = None
        self._commanding_since_ns: int | None = None
        self._peer_warnings: set[str] = set()

        # Messages are built once. The command is serialized once and each step patches its
        # values; the state is written in place through a numpy view of the message's data.
        command = Float64MultiArray()
        command.layout.dim = [MultiArrayDimension(label=",".join(command_joints), size=len(command_joints),
                                                  stride=len(command_joints))]
        command.data = [0.0] * len(command_joints)
        self._command_payload = PayloadTemplate(
            command, [("d", lambda m, v, i=i: m.data.__setitem__(i, v)) for i in command_index])
        self._zero_command = self._command_payload.payload(*[0.0] * n)
        self._last_command = self._zero_command
        batch = self.options.state_batch
        self._state = state_message(self.config.joints, batch)
        # (batch, n, F) view of the message's data; _batched counts the samples filled
        self._state_samples = np.frombuffer(self._state.data, dtype=np.float64).reshape(batch, n, len(STATE_FIELDS))
        self._batched = 0
        self._batched_steady_ns = 0

        reliability = self.options.state_reliability
        if reliability == "auto":
            # Best effort matches every driver; lock-step needs every sample delivered.
            reliability = "reliable" if self._sim_time else "best_effort"
        self._state_reliability = reliability
        qos = IncompatibleQosReport(self.get_logger())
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
        self._reference_sub = self.create_subscription(
            JointTrajectory, "reference", self._reference_loader.submit, LATCHED if latched else VOLATILE_REFERENCE,
            event_callbacks=qos.subscription("reference", {
                "DURABILITY": "The reference publisher is not latched (volatile durability): publish it with "
                              "transient_local durability (ros2 topic pub --qos-durability transient_local), "
                              "or start the controller with -p reference_durability:=volatile.",
                "RELIABILITY": "The reference publisher is best effort: a whole trajectory must arrive "
                               "intact; publish it reliably."}),
            raw=True)  # decoded by the loader, off the control path
        self.create_timer(1.0, self._publish_diagnostics)
        if self.options.trigger == "timer" and self._sim_time:
            self.create_timer(self.config.dt, self._step)
        pacing = ("one step per JointState, adapting over the measured interval; rate_hz "
                  f"{self.config.rate_hz:g} Hz until the rate is measured" if self.options.trigger == "joint_states"
                  else f"own timer at {self.config.rate_hz:g} Hz")
        self.get_logger().info(
            f"controlling {', '.join(self.config.joints)} with kernel {self.config.kernel}: {pacing}; "
            f"joint_states QoS {reliability}, velocity {self.options.velocity_source}; commands on "
            f"{self._command_pub.topic_name} for [{', '.join(command_joints)}]; limits (lower only): "
            f"|PWM| <= {list(self.config.pwm_limit)}, |q| <= {list(self.config.max_position)} rad, "
            f"|q'| <= {list(self.config.max_velocity)} rad/s")

    def fast_path(self) -> FastPath:
        """The runner waits on joint_states alone. On the wall clock the watchdog is an alarm due
        exactly when the latest JointState expires (`_state_expiry_ns`), so PWM 0 follows the
        timeout by the scheduler's wake-up latency, not by a check period. The periodic check,
        every quarter of the state timeout at start-up (at most 5 ms), repeats PWM 0 while no data
        comes, picks up decoded references, and is the watchdog on sim time (it measures the age
        of the last JointState on the node clock, so it never fires while the clock stands).
        In timer mode on the wall clock the control period is an absolute deadline too; on sim
        time the node clock's timer paces the steps."""
        timers = [(min(self.state_timeout() / WATCHDOG_CHECKS_PER_TIMEOUT, WATCHDOG_PERIOD_MAX), self._watchdog)]
        if self.options.trigger == "timer" and not self._sim_time:
            timers.insert(0, (self.config.dt, self._step))
        alarm = None if self._sim_time else self._state_expiry_ns
        return FastPath([self._state_sub], timers, alarm=alarm, on_alarm=self._watchdog)

    def _state_expiry_ns(self) -> int | None:
        """Steady-clock time [ns] at which the latest JointState is older than the timeout; None
        when there is nothing to guard (no state or no reference yet, or PWM 0 already sent)."""
        if self._stale or self._trajectory is None or self._latest_state is None:
            return None
        return self._latest_state_received_steady_ns + int(self.state_timeout() * 1e9) + 1

    # -- parameters ---------------------------------------------------------------------------

    def _declare_parameters(self) -> None:
        defaults = ControllerConfig().as_parameters()
        options = NodeOptions()
        declare(self, "joints", defaults["joints"], "joints to control, picked by name from joint_states; "
                "PWM is published in this order", read_only=True)
        declare(self, "kernel", defaults["kernel"], "RBF activation kernel; none = baseline without estimator",
                constraints="one of: " + ", ".join(KERNEL_NAMES))
        declare(self, "rate_hz", defaults["rate_hz"], "nominal control rate [Hz]: the timer trigger's rate; with "
                "trigger joint_states the first step's dt and the timeout base until the rate is measured",
                read_only=True, constraints="(0, 10000]")
        for ros_name, _, _, description in PER_JOINT_PARAMETERS.values():
            declare(self, ros_name, defaults[ros_name], description + " (one value or one per joint)", dynamic=True)
        declare(self, "trigger", options.trigger, "joint_states: one step per JointState; timer: own "
                "rate_hz timer on the node clock", read_only=True, constraints="one of: " + ", ".join(TRIGGERS))
        declare(self, "state_timeout", options.state_timeout, f"[s] PWM 0 when no JointState for this long; 0: "
                f"{TIMEOUT_PERIODS} periods of the measured rate", read_only=True, constraints="[0, 10]")
        declare(self, "state_reliability", options.state_reliability, "QoS reliability of the joint_states "
                "subscription; auto: best_effort on the wall clock (matches every driver), reliable on sim time",
                read_only=True, constraints="one of: " + ", ".join(RELIABILITIES))
        declare(self, "reference_durability", options.reference_durability, "QoS durability of the reference "
                "subscription: transient_local receives a latched reference published before the controller "
                "started; volatile matches publishers that do not latch", read_only=True,
                constraints="one of: " + ", ".join(DURABILITIES))
        declare(self, "state_batch", options.state_batch, "steps per controller_state message (1: one "
                "message per step, 2-D layout; more: an outer 'sample' dimension)", read_only=True,
                constraints=f"[1, {MAX_SAMPLES_PER_MESSAGE}]")
        declare(self, "velocity_source", options.velocity_source, "auto: the driver's velocity, estimated from "
                "positions when joint_states carry none; measured: refuse states without velocity; estimated: "
                "always estimate", read_only=True, constraints="one of: " + ", ".join(VELOCITY_SOURCES))
        declare(self, "velocity_cutoff_hz", options.velocity_cutoff_hz, "[Hz] cut-off of the low-pass filter "
                "of the velocity estimate", read_only=True, constraints="(0, 10000]")
        declare(self, "command_joints", [""], "joint order of joint_pwm_cmd, for a driver that takes a value "
                "per joint (others get 0); empty: the controlled joints", read_only=True)

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        changes = {p.name: plain(p.value) for p in parameters if p.name in CONTROL_PARAMETERS}
        if not changes:
            return SetParametersResult(successful=True)
        base = self._pending_config or self.config
        try:
            candidate = ControllerConfig.from_parameters(changes, base=base)
            check_limits_not_raised(base, candidate)
        except ConfigError as error:
            self.get_logger().warning(f"refused parameter change: {error}")
            return SetParametersResult(successful=False, reason=str(error))
        self._pending_config = candidate
        return SetParametersResult(successful=True)

    def _apply_pending_config(self) -> bool:
        """Switch to the accepted configuration; False when the active reference lies outside its
        (lowered) bounds and was dropped (PWM 0 sent)."""
        new, old = self._pending_config, self.config
        self._pending_config = None
        core = build_controller([new])
        if new.kernel != old.kernel or new.neurons != old.neurons:
            self.weights = core.estimator.initial_weights()
        else:
            norms = np.linalg.norm(self.weights, axis=1)
            limit = core.estimator.mu * (1.0 - 1e-12)
            shrink = np.where(norms > limit, limit / np.where(norms > 0, norms, 1.0), 1.0)
            self.weights = self.weights * shrink[:, None]
        self.core, self.config = core, new
        self.get_logger().info(f"configuration changed: kernel {new.kernel}, lambda {new.lam}, eta {new.eta}, "
                               f"mu {new.mu}, neurons {new.neurons}, gamma {new.gamma}")
        if any(getattr(new, f) != getattr(old, f) for f in ("max_position", "max_velocity", "max_acceleration")):
            bounds = InputBounds.of(new)
            self._bounds = self._selector.bounds = self._reference_loader.bounds = bounds
            if self._trajectory is not None and not bounds.admits(self._trajectory.peaks()):
                self.counters.bump("rejected_reference_out_of_range")
                self.get_logger().warning("the active reference lies outside the lowered bounds: dropped, PWM 0 "
                                          "until a reference inside them arrives")
                self._reference_loader.retire(self._trajectory)
                self._trajectory = None
                self._publish_zero()
                return False
        return True

    # -- inputs -------------------------------------------------------------------------------

    def _on_joint_state(self, payload: bytes, info: dict) -> None:
        try:
            message = self._decoder.decode(payload)
        except MalformedJointState as error:
            # Not a measurement at all: treated as an invalid one, it does not refresh the watchdog.
            self._refuse(InputRejected("malformed", str(error)), command=self._trajectory is not None)
            return
        sequence = info.get("publication_sequence_number")
        if sequence is not None:
            # Newer JointStates replace older untaken ones (depth 1): count what was never seen.
            if self._last_sequence is not None and sequence > self._last_sequence + 1:
                self.counters["skipped_states"] = self.counters.get("skipped_states", 0) + sequence - self._last_sequence - 1
            self._last_sequence = sequence
        sent_ns = info.get("source_timestamp", 0)
        lateness = 0.0
        if sent_ns and not self._sim_time:
            # A JointState that waited longer than the timeout (this process was stalled) is no
            # measurement of now: PWM 0 in its place, and it does not refresh the watchdog.
            lateness = self._lateness.lateness(sent_ns, time.time_ns())
            if lateness > self.state_timeout():
                self._refuse(InputRejected("stale", f"a JointState taken {lateness * 1e3:.1f} ms later than "
                                                    f"usual (timeout {self.state_timeout() * 1e3:.1f} ms)"),
                             command=self._trajectory is not None)
                return
        self._latest_state = message
        self._latest_state_received_steady_ns = time.monotonic_ns()
        self._latest_state_origin_steady_ns = self._latest_state_received_steady_ns - int(lateness * 1e9)
        if self._sim_time and not message.stamp_ns:
            self._latest_state_received_ns = self.get_clock().now().nanoseconds
        if self.options.trigger == "joint_states":
            self._step()

    def _take_reference(self) -> bool:
        """Switch to a reference the loader finished, if any (on the control thread, between
        steps, so a step never mixes two references); True when it switched."""
        loaded = self._reference_loader.take()
        if loaded is None:
            return False
        rejection = loaded.rejection
        if (rejection is None and loaded.bounds is not self._bounds
                and not self._bounds.admits(loaded.trajectory.peaks())):  # checked before a limit was lowered
            rejection = InputRejected("out_of_range", "reference beyond the limits lowered while it was decoded")
            self._reference_loader.retire(loaded.trajectory)
        if rejection is not None:
            self.counters.bump(f"rejected_reference_{rejection.reason}")
            self.get_logger().warning(f"reference refused, keeping the previous one: {rejection}")
            return False
        self._reference_loader.retire(self._trajectory)  # a large one is freed off the control thread
        self._trajectory = loaded.trajectory
        # Zero stamp: the trajectory starts at the first control step that uses it, so a run
        # whose clock starts with its first sample (lock-step) or late (a slow start) begins at τ = 0.
        self._trajectory_start_ns = loaded.stamp_ns or None
        self.get_logger().info(f"new reference: {loaded.point_count} point(s), decoded in "
                               f"{loaded.decode_seconds * 1e3:.1f} ms")
        return True

    def _answer_waiting_state(self) -> None:
        """A state that arrived before any reference has not been answered yet: answer it once
        the reference is in, so a lock-step plant waiting on that state does not wait forever.
        Only a fresh one: a command computed from a measurement older than the timeout is worse
        than none."""
        message = self._latest_state
        if (self.options.trigger == "joint_states" and message is not None
                and self._answered_stamp_ns != message.stamp_ns
                and self.state_age() <= self.state_timeout()):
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
        try:
            interval = self._sample_clock.interval(stamp_ns)
        except InputRejected:
            self._velocity_stamp_ns = None  # the time base restarts: no difference across the jump
            raise
        if message.names is not self._state_names:
            if self._state_names is not None and message.names != self._state_names:
                self.get_logger().info(f"joint_states now carry [{', '.join(message.names)}] (were "
                                       f"[{', '.join(self._state_names)}]): joints picked by name",
                                       throttle_duration_sec=5.0)
            self._state_names = message.names
        q, q_dot = self._selector.state(message.names, message.position, message.velocity)
        source = self.options.velocity_source
        if source == "measured" and q_dot is None:
            raise InputRejected("no_velocity", "joint_states carry no velocity and velocity_source is measured")
        if source == "estimated" or q_dot is None:
            q_dot = self._estimate_velocity(q, stamp_ns)
            self._note_velocity_source("estimated")
        else:
            self._note_velocity_source("measured")
        return q, q_dot, interval

    def _estimate_velocity(self, q: np.ndarray, control_ns: int) -> np.ndarray:
        since = self._velocity_stamp_ns
        self._velocity_stamp_ns = control_ns
        if since is None or not 0 < control_ns - since <= STAMP_JUMP_LIMIT * 1e9:
            self._velocity_state = self._velocity_filter.restart(self._velocity_state, q)
            return self._velocity_state.velocity
        self._velocity_state, velocity = self._velocity_filter.update(self._velocity_state, q,
                                                                      (control_ns - since) / 1e9)
        return velocity

    def _note_velocity_source(self, source: str) -> None:
        if source != self._velocity_source:
            self._velocity_source = source
            if source == "estimated":
                self.get_logger().info(f"velocity estimated from joint_states positions (filtered difference, "
                                       f"cut-off {self.options.velocity_cutoff_hz:g} Hz)")
            else:
                self.get_logger().info("velocity taken from joint_states")

    # -- the control step -----------------------------------------------------------------------

    def _step(self) -> None:
        self._take_reference()
        message = self._latest_state
        if message is None or self._trajectory is None:
            return
        started = time.perf_counter()
        stamp_ns = message.stamp_ns
        if self.options.trigger == "joint_states":
            # A zero stamp is t = 0 on sim time (the first lock-step sample) but "unstamped" on
            # the wall clock, where it cannot tell a repeat from a new measurement.
            if stamp_ns == self._answered_stamp_ns and (stamp_ns or self._sim_time):
                self.counters.bump("repeated_states")
                self._command_pub.publish(self._last_command)
                return
            self._answered_stamp_ns = stamp_ns
            control_ns = stamp_ns or self.get_clock().now().nanoseconds
        else:
            if self._stale:
                return
            control_ns = self.get_clock().now().nanoseconds
        if self._pending_config is not None and not self._apply_pending_config():
            return
        if message is self._measured_message:
            # Timer trigger, no new JointState since the last step: the same measurement (its
            # stamp and velocity estimate must not be taken twice).
            q, q_dot, interval = self._measurement
        else:
            try:
                q, q_dot, interval = self._measure(message, message.stamp_ns or control_ns)
            except InputRejected as rejection:
                self._refuse(rejection)
                return
            self._measured_message, self._measurement = message, (q, q_dot, interval)
        if self._refusing is not None:
            self._refusing = None
            self.get_logger().info("joint_states valid again: control resumes")
        # The adaptation integrates over the time this sample stands for: the measured interval
        # (bounded by the timeout, so an outage is not one huge step), or the timer's period.
        dt = self.config.dt if interval is None or self.options.trigger == "timer" \
            else min(interval, self.state_timeout())
        if self._trajectory_start_ns is None:
            self._trajectory_start_ns = control_ns
        q_ref, qd_ref, qdd_ref = self._trajectory.at(control_ns - self._trajectory_start_ns)
        weights, out = self.core.step(self.weights, q, q_dot, q_ref, qd_ref, qdd_ref, dt)
        if not self._sim_time and (time.monotonic_ns() - self._latest_state_origin_steady_ns
                                   > self.state_timeout() * 1e9):
            # The process stalled between taking the JointState and now (seen with SIGSTOP
            # mid-step): the command would answer an old measurement. PWM 0, weights unmoved.
            self._refuse(InputRejected("stale", "the step finished later than the state timeout after its "
                                                "JointState"))
            return
        self.weights = weights
        self._last_command = self._command_payload.payload(*out.pwm)
        self._command_pub.publish(self._last_command)
        self.counters.bump("steps")

        rows = self._state_samples[self._batched]
        rows[:, 0] = control_ns * 1e-9
        rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4] = q_ref, qd_ref, q, q_dot
        rows[:, 5], rows[:, 6], rows[:, 7] = out.error, out.error_rate, out.combined_error
        rows[:, 8], rows[:, 9], rows[:, 10], rows[:, 11] = (
            out.disturbance_estimate, out.weight_norm, out.torque, out.pwm)
        self._batched += 1
        self._batched_steady_ns = time.monotonic_ns()
        if self._batched == len(self._state_samples):
            self._state_pub.publish(self._state)
            self._batched = 0
        self._compute_times.append(time.perf_counter() - started)

    def _flush_state(self) -> None:
        """Publish the samples of a batch that is not full (rare: a pause, or shutdown)."""
        if self._batched:
            partial = state_message(self.config.joints, self._batched)
            partial.data = self._state_samples[:self._batched].ravel().tolist()
            self._state_pub.publish(partial)
            self._batched = 0

    def state_timeout(self) -> float:
        """[s] the age of the latest JointState at which the joint is commanded PWM 0."""
        if self.options.state_timeout > 0.0:
            return self.options.state_timeout
        return TIMEOUT_PERIODS * (self._sample_clock.measured_period or self.config.dt)

    def state_age(self) -> float | None:
        """Seconds since the latest JointState, on the node clock; None before the first.

        On the wall clock it is measured from the arrival (steady clock), whatever the driver
        stamps. On sim time it is measured from the JointState's stamp, the simulated time of
        the measurement: this node's view of /clock lags the simulation, and a lagging clock
        that jumps forward must not look like silence, or a lock-step run would get a spurious
        PWM 0 as an extra command.
        """
        if self._latest_state is None:
            return None
        if not self._sim_time:
            return (time.monotonic_ns() - self._latest_state_received_steady_ns) * 1e-9
        since = self._latest_state.stamp_ns or self._latest_state_received_ns
        return (self.get_clock().now().nanoseconds - since) * 1e-9

    def measured_rate_hz(self) -> float | None:
        period = self._sample_clock.measured_period
        return 1.0 / period if period else None

    def _watchdog(self) -> None:
        if self._take_reference():
            self._answer_waiting_state()
        if self._batched and time.monotonic_ns() - self._batched_steady_ns > BATCH_FLUSH_AFTER_NS:
            self._flush_state()
        rate = self.measured_rate_hz()
        if rate is not None and (self._logged_rate_hz is None
                                 or abs(rate - self._logged_rate_hz) > RATE_LOG_CHANGE * self._logged_rate_hz):
            self._logged_rate_hz = rate
            self.get_logger().info(f"joint_states arrive at {rate:.1f} Hz by their stamps (rate_hz "
                                   f"{self.config.rate_hz:g}): state timeout {self.state_timeout() * 1e3:.1f} ms")
        age = self.state_age()
        if age is None or self._trajectory is None:
            return  # nothing commanded yet: stay silent, as without a reference
        timeout = self.state_timeout()
        if age >= timeout:
            if not self._stale:
                self.counters.bump("state_timeouts")
                self.get_logger().warning(f"no joint_states for {age * 1e3:.1f} ms (timeout {timeout * 1e3:.1f} ms): "
                                          "commanding PWM 0")
                self._stale = True
            self._publish_zero()
        elif self._stale:
            self._stale = False
            self.get_logger().info("joint_states back: control resumes")

    # -- diagnostics and shutdown ------------------------------------------------------------------

    def _check_peers(self) -> None:
        """Say once, with the fix, when commands reach no driver or no driver publishes: the two
        ways a driver swap leaves the loop open."""
        if self._trajectory is None:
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
        if self._stale or self._latest_state is None:
            status.level, status.message = DiagnosticStatus.ERROR, "no joint_states"
        elif self._trajectory is None:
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
                  "velocity_source": self._velocity_source or "none yet",
                  "joint_states_publishers": str(self._state_sub.get_publisher_count()),
                  "joint_pwm_cmd_subscribers": str(self._command_pub.get_subscription_count())}
        values.update({k: str(v) for k, v in sorted(self.counters.items())})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    def _publish_zero(self) -> None:
        self._last_command = self._zero_command
        self._command_pub.publish(self._zero_command)

    def shutdown(self) -> None:
        """Leave the joint unpowered: a last PWM 0; publish the steps still batched.

        Both are waited for until every matched reader acknowledged them (at most
        SHUTDOWN_ACK_TIMEOUT each): a process that exits right after publishing can take its
        last samples with it before the readers fetched them.
        """
        self._publish_zero()
        self._flush_state()
        self.get_logger().info("summary: " + ", ".join(f"{k} {v}" for k, v in sorted(self.counters.items())))
        for publisher in (self._command_pub, self._state_pub):
            publisher.wait_for_all_acked(Duration(seconds=SHUTDOWN_ACK_TIMEOUT))
        self._reference_loader.close()


def main(argv: list[str] | None = None) -> int:
    # The reference loader's thread decodes while this one controls: hand the GIL over within
    # 0.5 ms instead of 5 (see reference_loader).
    sys.setswitchinterval(RECOMMENDED_SWITCH_INTERVAL)
    return run("controller", ControllerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
