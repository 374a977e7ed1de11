"""`controller`: the ROS 2 adapter around `ControllerCore` (the control law of `core/`).

    controller --ros-args -p kernel:=laplacian
    controller --ros-args --params-file config/controller.yaml -p use_sim_time:=true

It takes `joint_states` and `reference` and publishes `joint_pwm_cmd`, `controller_state` and
`/diagnostics`: one control step per JointState (or per period of its own timer). Its topics,
QoS, message layouts, timing, parameters and run-time changes are in doc/nodes.md#controller;
what it does with every bad, late or missing input is in doc/nodes.md#faults-and-timeouts.
Parameters are declared from `CONTROL_PARAMETERS` (the control law's, `core.config`) and
`OPTION_PARAMETERS` (the node's own, below) by `ros.parameters`. What to command for each input
is decided by `ControlLoop` (nodes/control_loop.py, no ROS); this node takes the DDS inputs to
it and publishes what it decides.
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

from rbf_controller.core.config import CONTROL_PARAMETERS, ControllerConfig
from rbf_controller.core.inputs import VELOCITY_SOURCES
from rbf_controller.core.state_layout import MAX_SAMPLES_PER_MESSAGE, SAMPLE_DIMENSION, STATE_FIELDS
from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real
from rbf_controller.nodes.control_loop import ControlLoop, LoopOptions
from rbf_controller.nodes.controller_hil import HARDWARES
from rbf_controller.nodes.reference_loader import RECOMMENDED_SWITCH_INTERVAL
from rbf_controller.nodes.watchdog import TIMEOUT_PERIODS
from rbf_controller.ros.common import (LATCHED, QUIET_PUBLISHER, VOLATILE_REFERENCE, IncompatibleQosReport,
                                       PayloadTemplate, serialized_float64_data, stream_qos)
from rbf_controller.ros.parameters import ConfigParameters, Param
from rbf_controller.ros.runner import FastPath, run
from rbf_controller.wire.joint_state_cdr import JointStateDecoder, MalformedJointState

TRIGGERS = ("joint_states", "timer")
RELIABILITIES = ("auto", "reliable", "best_effort")
DURABILITIES = ("transient_local", "volatile")
# [s] the periodic check on the wall clock, where the watchdog and partial batches are alarms: it
# only picks up references decoded while no JointState comes (a step takes them itself) and logs
# the measured rate, so it need not wake the node 400 times a second.
WALL_CLOCK_CHECK_PERIOD = 0.05
PEER_WARNING_AFTER = 3.0  # [s] of commanding before a missing driver (no reader, no writer) is reported
SHUTDOWN_ACK_TIMEOUT = 0.5  # [s]
STATE_HISTORY = 1000  # controller_state messages kept for slow readers (2 s of steps unbatched; 40 s at 20 per message)


@dataclasses.dataclass(frozen=True)
class NodeOptions(LoopOptions):
    """Settings of the adapter itself (not of the control law); fixed for the node's life: the
    loop's (`LoopOptions`: trigger, state_timeout, state_batch, velocity_source,
    velocity_cutoff_hz) and the DDS ones. Checked against `OPTION_PARAMETERS`."""

    hardware: str = "dds"
    state_reliability: str = "auto"
    reference_durability: str = "transient_local"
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
    _choice("hardware", HARDWARES, "dds: joint_states in, joint_pwm_cmd out over DDS (a driver or the plant); "
            "qarm_hil: the control step inside the QArm's hardware-clocked loop in this process (the hardware "
            "parameters below; no joint_pwm_cmd)"),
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


def _intervals(lower, upper) -> str:
    return ", ".join(f"[{low:.4g}, {high:.4g}]" for low, high in zip(lower, upper))


class Publications:
    """The loop's outputs (`control_loop.Outputs`) on DDS: joint_pwm_cmd and controller_state.
    `state_payload` is the serialized controller_state message whose data the loop's batch
    writes into."""

    def __init__(self, command_pub, commands: CommandPayloads, state_pub, state_payload, joints) -> None:
        self._command_pub, self._commands = command_pub, commands
        self._state_pub, self._state_payload, self._joints = state_pub, state_payload, joints

    def command(self, pwm) -> None:
        self._command_pub.publish(self._commands.of(pwm))

    def zero(self) -> None:
        self._commands.last = self._commands.zero
        self._command_pub.publish(self._commands.zero)

    def repeat(self) -> None:
        self._command_pub.publish(self._commands.last)

    def state(self) -> None:
        self._state_pub.publish(bytes(self._state_payload))

    def partial_state(self, rows) -> None:
        partial = state_message(self._joints, len(rows))
        partial.data = rows.ravel().tolist()
        self._state_pub.publish(partial)


class ControllerNode(Node):
    """The adapter: parameters in, joint_states and reference in, joint_pwm_cmd and controller_state
    out. Every decision is `loop`'s (`ControlLoop`): a decoded JointState (`_on_joint_state`) is
    handed to it, and so are the node's own timer periods, the checks (see `fast_path` for when
    they run) and accepted parameter changes; it publishes through `Publications`."""

    def __init__(self) -> None:
        super().__init__("controller")
        # An accepted change goes to the loop, which builds its core in the parameter callback
        # (between steps); its next step only swaps it in.
        self.parameters = ConfigParameters(self, CONTROL_PARAMETERS, ControllerConfig.from_parameters,
                                           on_accept=self._prepare_config, labels=lambda config: config.joints)
        self.options = ConfigParameters(self, OPTION_PARAMETERS, NodeOptions).config
        config = self.parameters.config
        command_joints, command_index = self.options.command_layout(config.joints)
        self._sim_time = bool(self.get_parameter("use_sim_time").value)
        self._decoder = JointStateDecoder()
        self._peer_warnings: set[str] = set()
        self._commanding_since_ns: int | None = None
        self.realtime = None  # what ros.realtime applied (RealtimeReport), set by the runner before spinning
        self.hardware = None
        if self.options.hardware == "qarm_hil":
            self._start_in_hardware_loop()
            return
        state_payload, state_data = serialized_float64_data(state_message(config.joints, self.options.state_batch))
        qos = IncompatibleQosReport(self.get_logger())  # the runner makes it quick after the build: rare lines
        self._create_publishers(qos)
        publications = Publications(self._command_pub, CommandPayloads(command_joints, command_index),
                                    self._state_pub, state_payload, config.joints)
        # The logger is asked for at every line: the runner swaps in a quicker one after the build.
        self.loop = ControlLoop(config, self.options, publications, self.get_logger,
                                lambda: self.get_clock().now().nanoseconds, sim_time=self._sim_time,
                                state_buffer=state_data)
        self._create_subscriptions(qos)
        self.create_timer(1.0, self._publish_diagnostics)
        if self.options.trigger == "timer" and self._sim_time:
            self.create_timer(self.config.dt, self.loop.on_timer)
        self._log_start(command_joints)

    def _start_in_hardware_loop(self) -> None:
        """hardware:=qarm_hil: the loop is `HilHardware`'s (nodes/controller_hil.py); this node keeps
        the reference subscription, controller_state and /diagnostics."""
        from rbf_controller.nodes.controller_hil import PUBLISH_PERIOD, HilHardware

        if self.options.trigger != "joint_states":
            raise ConfigError("trigger = timer with hardware qarm_hil: the hardware clock paces the loop")
        if self._sim_time:
            raise ConfigError("use_sim_time with hardware qarm_hil: the hardware clock is the loop's time")
        self.done, self.exit_code = False, 0
        qos = IncompatibleQosReport(self.get_logger())
        self._state_pub = self.create_publisher(Float64MultiArray, "controller_state", STATE_HISTORY,
                                                event_callbacks=QUIET_PUBLISHER)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10,
                                                      event_callbacks=QUIET_PUBLISHER)
        self.hardware = HilHardware(self, state_message)
        self.loop = self.hardware.control_loop
        latched = self.options.reference_durability == "transient_local"
        self.create_subscription(
            JointTrajectory, "reference", self.loop.reference.loader.submit, LATCHED if latched else VOLATILE_REFERENCE,
            event_callbacks=qos.subscription("reference", {}), raw=True)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(PUBLISH_PERIOD, self.hardware.publish)

    @property
    def config(self) -> ControllerConfig:
        """The running configuration (`parameters.config` is the latest accepted)."""
        return self.loop.config

    @property
    def core(self):
        """The running `ControllerCore`."""
        return self.loop.core

    def _create_publishers(self, qos: IncompatibleQosReport) -> None:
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

    def _create_subscriptions(self, qos: IncompatibleQosReport) -> None:
        reliability = self.options.state_reliability
        if reliability == "auto":
            # Best effort matches every driver; lock-step needs every sample delivered.
            reliability = "reliable" if self._sim_time else "best_effort"
        self._state_reliability = reliability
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
            JointTrajectory, "reference", self.loop.reference.loader.submit, LATCHED if latched else VOLATILE_REFERENCE,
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
            f"|q'| <= {list(config.max_velocity)} rad/s; joint limits "
            f"{_intervals(*config.joint_limits())} rad, references and the limit guard inside "
            f"{_intervals(*config.reference_window())} rad")

    def fast_path(self) -> FastPath:
        """The runner waits on joint_states alone. On the wall clock the watchdog is an alarm
        (`ControlLoop.alarm_ns`): due exactly when the latest JointState expires, so PWM 0 follows the
        timeout by the scheduler's wake-up latency, not by a check period; then re-armed every
        quarter of the timeout (at most 5 ms) while no data comes, each time repeating PWM 0; the
        same alarm flushes a partial batch when it is due. The periodic check then only picks up
        references decoded while no state comes, every WALL_CLOCK_CHECK_PERIOD. On sim time the
        periodic check, every quarter of the state timeout at start-up (at most 5 ms), is the
        watchdog (it measures the age of the last JointState on the node clock, so it never
        fires while the clock stands). In timer mode on the wall clock the control period is an
        absolute deadline too; on sim time the node clock's timer paces the steps."""
        loop = self.loop
        if self.hardware is not None:
            self.hardware.start()  # the hardware clock paces the loop thread; the executor publishes
            return None
        if self._sim_time:
            return FastPath([self._state_sub], [(loop.watchdog.repeat_period(), loop.on_check)])
        timers = [(WALL_CLOCK_CHECK_PERIOD, loop.check_inputs)]
        if self.options.trigger == "timer":
            timers.insert(0, (self.config.dt, loop.on_timer))
        return FastPath([self._state_sub], timers, alarm=loop.alarm_ns, on_alarm=loop.on_check)

    # -- parameters ---------------------------------------------------------------------------

    def _prepare_config(self, new: ControllerConfig) -> None:
        """A change was accepted (the parameter callback, between steps): the loop builds its
        core now and switches to it at its next step (with hardware qarm_hil: the loop thread, between
        two samples)."""
        if self.hardware is not None:
            self.hardware.prepare(new)
            return
        self.loop.prepare(new, self.parameters.change_started)

    # -- inputs -------------------------------------------------------------------------------

    def _on_joint_state(self, payload: bytes, info: dict) -> None:
        try:
            message = self._decoder.decode(payload)
        except MalformedJointState as error:
            self.loop.on_malformed(error)
            return
        self.loop.on_state(message, info.get("source_timestamp", 0), info.get("publication_sequence_number"))

    # -- diagnostics and shutdown ------------------------------------------------------------------

    def _check_peers(self) -> None:
        """Say once, with the fix, when commands reach no driver or no driver publishes: the two
        ways a driver swap leaves the loop open."""
        if self.loop.reference.trajectory is None:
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
        if self.hardware is not None:
            array = DiagnosticArray(status=[self.hardware.diagnostics()])
            array.header.stamp = self.get_clock().now().to_msg()
            self._diagnostics_pub.publish(array)
            return
        self._check_peers()
        loop = self.loop
        status = DiagnosticStatus(name=f"{self.get_fully_qualified_name()}: rbf controller",
                                  hardware_id=",".join(self.config.joints))
        rejected = {k: v for k, v in loop.counters.items() if k.startswith("rejected")}
        if loop.watchdog.stale or loop.latest_state is None:
            status.level, status.message = DiagnosticStatus.ERROR, "no joint_states"
        elif loop.reference.dropped:
            status.level, status.message = DiagnosticStatus.ERROR, "reference dropped (outside lowered bounds): PWM 0"
        elif loop.reference.trajectory is None:
            status.level, status.message = DiagnosticStatus.WARN, "no reference"
        elif loop.refusing is not None:
            status.level, status.message = DiagnosticStatus.ERROR, f"joint_states refused: {loop.refusing}"
        elif rejected:
            status.level, status.message = DiagnosticStatus.WARN, "inputs rejected: " + ", ".join(
                f"{k} {v}" for k, v in sorted(rejected.items()))
        else:
            status.level, status.message = DiagnosticStatus.OK, "controlling"
        mean_s, max_s = loop.take_compute_times()
        rate = loop.measured_rate_hz()
        values = {"kernel": self.config.kernel, "compute_time_us_mean": f"{mean_s * 1e6:.1f}",
                  "compute_time_us_max": f"{max_s * 1e6:.1f}",
                  "weight_norm": ",".join(f"{v:.4g}" for v in np.linalg.norm(loop.weights, axis=1)),
                  "measured_rate_hz": f"{rate:.2f}" if rate else "unknown",
                  "state_timeout_ms": f"{loop.state_timeout() * 1e3:.1f}",
                  "state_reliability": self._state_reliability,
                  "velocity_source": loop.measurement.velocity_source or "none yet",
                  "joint_states_publishers": str(self._state_sub.get_publisher_count()),
                  "joint_pwm_cmd_subscribers": str(self._command_pub.get_subscription_count())}
        if self.realtime is not None:
            values.update(self.realtime.diagnostic_values())
        values.update({k: str(v) for k, v in sorted(loop.counters.items())})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics_pub.publish(array)

    def shutdown(self) -> None:
        """Leave the joint unpowered: a last PWM 0; publish the steps still batched.

        Both are waited for until every matched reader acknowledged them, SHUTDOWN_ACK_TIMEOUT
        at most for the two: a process that exits right after publishing can take its last
        samples with it before the readers fetched them. The wait ends with the last
        acknowledgement, which a reader sends in answer to the writer's heartbeat (Fast DDS:
        every 3 s by default, so the bound is reached unless the heartbeat is shorter; the study's
        trials set 50 ms for controller_state, config/fastdds_discovery.xml).
        """
        if self.hardware is not None:
            self.hardware.shutdown()
            self._state_pub.wait_for_all_acked(Duration(nanoseconds=int(SHUTDOWN_ACK_TIMEOUT * 1e9)))
            return
        self.loop.finish()
        deadline_ns = time.monotonic_ns() + int(SHUTDOWN_ACK_TIMEOUT * 1e9)
        for publisher in (self._command_pub, self._state_pub):
            publisher.wait_for_all_acked(Duration(nanoseconds=max(0, deadline_ns - time.monotonic_ns())))
        self.loop.close()


def main(argv: list[str] | None = None) -> int:
    # The reference loader's thread decodes while this one controls: hand the GIL over within
    # 0.5 ms instead of 5 (see reference_loader).
    sys.setswitchinterval(RECOMMENDED_SWITCH_INTERVAL)
    return run("controller", ControllerNode, argv, hot_loop_gc=True)


if __name__ == "__main__":
    sys.exit(main())
