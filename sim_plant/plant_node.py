"""`plant`: the simulated QArm joint behind the interface of Quanser's driver.

    plant                                        # real time, 500 Hz, wall clock
    plant --ros-args -p lockstep:=true -p duration:=62.0
    plant --ros-args -p model:=qarm4             # the 4-DOF QArm (MuJoCo twin, config/qarm4.yaml)

The model (`model`, read-only): `single_link` (default) is the one simulated joint of
`sim_plant.joint` with the parameters of config/plant.yaml (each a ROS parameter of the node);
`qarm4` is the MuJoCo twin of the whole arm (`sim_plant.arm.ArmTwin`: base_joint,
shoulder_joint, arm_joint, wrist_joint, coupled), its parameters read from the file `arm_config`
(default the package's config/qarm4.yaml; its `plant:` section). Both have the same step and
measure, so everything below holds for either; "the joint" is each simulated joint. With qarm4
`command_joints` defaults to the four joints.

From outside it looks like the vendor driver: it publishes `joint_states`
(sensor_msgs/JointState) with the QArm's five joint names (`published_joints`; only the simulated
joints move, the others report 0), position [rad], velocity [rad/s] and effort = motor torque [N·m],
and takes `joint_pwm_cmd` (std_msgs/Float64MultiArray), one duty cycle per joint of
`command_joints`, in that order. To stand in for another driver: remap the topics, set
`published_joints` (names and order), `sample_period` (the rate, e.g. 0.005 for the QArm driver's
200 Hz), `state_reliability` (best_effort, as many drivers publish sensor data) and
`publish_velocity: false` (an empty velocity array, as a position-only driver sends);
config/qarm.yaml holds the QArm driver's set.

Real time: a timer on the wall clock at 1 / sample_period; at each tick the joint advances one
period holding the latest command, then the new state is published, stamped with its sample time
(start + k · sample_period). The joint keeps time with the wall clock: when the loop falls behind
(a stalled machine), the next tick advances it through every period that passed and publishes
the latest state only, as a real joint keeps moving while its driver is late; the skipped samples
are counted as `lost_samples` in diagnostics, and the trial still ends `duration` after it began.
A command counts as on time when it arrived after the previous state was published, i.e. within
its 2 ms slot. A command that would be older than `command_timeout` before the coming period
ends is replaced by zero torque, as a real driver stops a joint whose controller went silent:
the torque is zero at most `command_timeout` after the last command arrived (the published
effort, the torque of the period just simulated, shows it one period later). A command that
arrives later than `command_timeout` after it was sent (the controller's process stalled while
the command was on its way out; lateness as in `core.inputs.ArrivalDelay`) is ignored and
counted as `stale_commands`, as if it had never come. An invalid command (wrong length,
non-finite, not CDR) is counted and replaced by zero torque. With `wait_for_controller` the
loop starts only once a controller subscribes and publishes commands (the study's real-time
trials use it, so no sample of a trial is lost to discovery, which took up to 2 s here).

Lock-step: the plant is the clock. It publishes `/clock` and the state at t = 0, then for every
command it receives advances exactly one sample period with it and publishes the state, stamped
with the simulated time, and `/clock` whenever simulated time crosses a multiple of
`clock_period` (10 ms by default: each /clock message costs every sim-time node a callback, and
the controller takes its control time from the JointState stamps, which carry every sample). Every node then runs on sim time and a trial takes as
long as the messages take, with the numbers an ideal real-time run would give. Start-up waits
until the state has `expected_state_subscribers` subscribers and the command a publisher (plus `startup_delay` for discovery
to settle both ways). The state is published once per step: on reliable QoS nothing is lost, and
the controller answers a state that came before its reference as soon as the reference arrives.
For lossy links `resend_timeout` (wall clock) publishes the state again when no command came;
the controller answers a repeated stamp with its last command, so a resend while that command
was merely late would advance the plant twice: it is off by default. After
`duration` seconds of simulated time (0: no end) the node stops by itself.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import NamedTuple

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMessage
from sensor_msgs.msg import JointState

from rbf_controller.core.inputs import ArrivalDelay
from rbf_controller.core.params_file import node_parameters
from rbf_controller.core.validation import ConfigError, check_choice, check_int, check_real
from rbf_controller.paths import config_file
from rbf_controller.ros.common import QUIET_PUBLISHER, PayloadTemplate, driver_endpoints, set_time
from rbf_controller.ros.parameters import ConfigParameters, Param
from rbf_controller.ros.runner import FastPath, run
from rbf_controller.wire.multiarray_cdr import CommandValues

from sim_plant.joint import PLANT_DESCRIPTIONS, PLANT_LIMITS, PlantConfig, SimulatedJoint

QARM_JOINTS = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint"]
RELIABILITIES = ("reliable", "best_effort")
MODELS = ("single_link", "qarm4")
NOT_NEGATIVE = dict(low=0.0)


def joint_parameters(shipped: dict) -> tuple[Param, ...]:
    """The simulated joint's parameters (`PlantConfig`), with the values of `shipped` (the
    package's plant.yaml, the one place they live) as defaults; --params-file / -p override them."""
    rows = []
    for field in dataclasses.fields(PlantConfig):
        check, limits = PLANT_LIMITS.get(field.name, (None, {}))
        rows.append(Param(field.name, shipped[field.name], f"simulated joint: {PLANT_DESCRIPTIONS[field.name]}",
                          check=check, limits=limits, read_only=True))
    return tuple(rows)


@dataclasses.dataclass(frozen=True)
class PlantModel:
    """Which plant the node simulates: `model` (one of MODELS) and, for qarm4, the arm twin's
    parameter file `arm_config`."""

    model: str
    arm_config: str


MODEL_PARAMETERS = (
    Param("model", "single_link", "the simulated plant: single_link (one joint, the parameters below) or qarm4 "
                                  "(the 4-DOF QArm's MuJoCo twin, parameters from arm_config)",
          check=check_choice, limits=dict(choices=MODELS), read_only=True),
    Param("arm_config", str(config_file("qarm4.yaml")), "model qarm4: the arm twin's parameter file (its plant: "
                                                          "section)", read_only=True),
)


class SimulatedPlant(NamedTuple):
    """The model the node runs: its config (with `sample_period` [s]), the object with
    initial_state(), step(state, pwm) and measure(state) (arrays of shape (n,)), the names of
    its n joints, and the parameter that names them (for refusals)."""

    config: object
    model: object
    joint_names: tuple[str, ...]
    names_parameter: str


def simulated_plant(node: Node, choice: PlantModel) -> SimulatedPlant:
    """Build the chosen model; the single link declares its parameters on `node`. ConfigError
    for bad values (the arm twin's: naming arm_config's file, element and value)."""
    if choice.model == "single_link":
        shipped = node_parameters(config_file("plant.yaml"), "plant")
        config = ConfigParameters(node, joint_parameters(shipped), PlantConfig).config
        return SimulatedPlant(config, SimulatedJoint(config), (config.joint_name,), "joint_name")
    from sim_plant.arm import ArmConfig, ArmTwin  # MuJoCo only for the arm

    try:
        config = ArmConfig.from_params_file(choice.arm_config)
        twin = ArmTwin(config)
    except ConfigError as error:
        raise ConfigError(f"arm_config {choice.arm_config}: {error}") from None
    return SimulatedPlant(config, twin, config.joint_names, "joint_names")


# The node's own options (`PlantOptions`); all read-only, fixed for a trial.
OPTION_PARAMETERS = (
    Param("lockstep", False, "advance one sample per command and publish /clock (faster than real time)"),
    Param("duration", 0.0, "[s] simulated time after which the node stops by itself; 0 = never",
          check=check_real, limits=NOT_NEGATIVE),
    # Above one period: a command is held for a period, so a shorter timeout would never apply one.
    Param("command_timeout", 0.02, "[s] zero torque when the last command is older than this (real time)",
          constraints="> sample_period, <= 10"),
    Param("published_joints", QARM_JOINTS, "joint names in joint_states, as the vendor driver publishes them",
          constraints="must contain the simulated joints"),
    Param("command_joints", ["shoulder_joint"], "joint order of the values in joint_pwm_cmd (qarm4: its four "
          "joints by default)", constraints="must contain the simulated joints"),
    Param("startup_delay", 0.5, "[s] lock-step: wait after discovery before the first state",
          check=check_real, limits=NOT_NEGATIVE),
    Param("resend_timeout", 0.0, "[s] lock-step: publish the state again when no command came for this long; "
                                 "0 = never. Only for lossy (best-effort) links: a resend while the command "
                                 "was merely late makes two commands for one state",
          check=check_real, limits=NOT_NEGATIVE),
    Param("clock_period", 0.01, "[s] lock-step: /clock is published when simulated time crosses a multiple of "
                                "this; every node on sim time pays for each /clock message, the JointState "
                                "stamps carry every sample anyway", check=check_real, limits=NOT_NEGATIVE),
    Param("expected_state_subscribers", 1, "lock-step: start once joint_states has this many subscribers "
                                           "(the controller, plus a recorder that must not miss the start)",
          check=check_int, limits=dict(low=1)),
    Param("state_reliability", "reliable", "QoS reliability of the joint_states publisher (best_effort: as "
                                           "many drivers publish sensor data)",
          check=check_choice, limits=dict(choices=RELIABILITIES)),
    Param("command_reliability", "reliable", "QoS reliability of the joint_pwm_cmd subscription",
          check=check_choice, limits=dict(choices=RELIABILITIES)),
    Param("publish_velocity", True, "publish the velocity in joint_states; false: an empty velocity array, "
                                    "as a position-only driver sends"),
    Param("wait_for_controller", False, "real time: start the 500 Hz loop only once a controller listens and "
                                        "commands (lock-step always does)"),
)
OPTION_PARAMETERS = tuple(dataclasses.replace(param, read_only=True) for param in OPTION_PARAMETERS)


def option_parameters(joint_names) -> tuple[Param, ...]:
    """OPTION_PARAMETERS for a plant of `joint_names`: several joints are commanded in their own
    order by default (one joint keeps the default of the single link)."""
    if len(joint_names) == 1:
        return OPTION_PARAMETERS
    return tuple(dataclasses.replace(p, default=list(joint_names)) if p.name == "command_joints" else p
                 for p in OPTION_PARAMETERS)


@dataclasses.dataclass(frozen=True)
class PlantOptions:
    """How the node runs the joint (see the module docstring); times [s]. Built by `for_plant`
    (or `for_joint`), which also checks the options against the simulated joints."""

    lockstep: bool
    duration: float
    command_timeout: float
    published_joints: tuple[str, ...]
    command_joints: tuple[str, ...]
    startup_delay: float
    resend_timeout: float
    clock_period: float
    expected_state_subscribers: int
    state_reliability: str
    command_reliability: str
    publish_velocity: bool
    wait_for_controller: bool

    @staticmethod
    def for_joint(joint: PlantConfig):
        """build(values, base) for `ConfigParameters`: the options of a node simulating `joint`."""
        return PlantOptions.for_plant(joint.sample_period, (joint.joint_name,), "joint_name")

    @staticmethod
    def for_plant(sample_period: float, joint_names, names_parameter: str):
        """build(values, base) for `ConfigParameters`: the options of a node simulating the joints
        `joint_names` (named by the parameter `names_parameter`) every `sample_period` [s]."""
        def build(values: dict, base=None) -> PlantOptions:
            options = PlantOptions(**values) if base is None else dataclasses.replace(base, **values)
            options.check_against(sample_period, joint_names, names_parameter)
            return options
        return build

    def __post_init__(self) -> None:
        for name in ("published_joints", "command_joints"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in ("lockstep", "publish_velocity", "wait_for_controller"):
            object.__setattr__(self, name, bool(getattr(self, name)))
        for param in OPTION_PARAMETERS:
            if param.check is not None:
                object.__setattr__(self, param.name, param.checked(getattr(self, param.name)))
        if self.lockstep and self.state_reliability != "reliable":
            raise ConfigError("state_reliability = best_effort cannot run lock-step: a lost state would stall "
                              "the loop; use reliable")

    def check_against(self, sample_period: float, joint_names, names_parameter: str) -> None:
        """ConfigError unless these options fit the simulated joints (their period, each name among
        the published and the commanded joints)."""
        object.__setattr__(self, "command_timeout", check_real("command_timeout", self.command_timeout,
                                                               low=sample_period, low_open=True, high=10.0))
        for name in ("published_joints", "command_joints"):
            for joint in joint_names:
                if joint not in getattr(self, name):
                    raise ConfigError(f"{names_parameter} {joint!r} is not in {name} {list(getattr(self, name))}")


def state_template(published_joints, joint_names, publish_velocity: bool) -> PayloadTemplate:
    """The JointState the node publishes, serialized once: each sample patches the stamp (sec,
    nanosec), then the positions of `joint_names` (a name or a sequence of n names, each in
    `published_joints`; the others stay 0), their velocities (if published) and their efforts, in
    place: payload(sec, nanosec, *position(n), [*velocity(n)], *effort(n))."""
    message = JointState(name=list(published_joints))
    joints = [message.name.index(name) for name in ([joint_names] if isinstance(joint_names, str) else joint_names)]
    published = ("position", "velocity", "effort") if publish_velocity else ("position", "effort")
    for field in published:
        setattr(message, field, [0.0] * len(message.name))
    return PayloadTemplate(message, [
        ("i", lambda m, v: setattr(m.header.stamp, "sec", v)),
        ("I", lambda m, v: setattr(m.header.stamp, "nanosec", v)),
        *[("d", lambda m, v, field=field, joint=joint: getattr(m, field).__setitem__(joint, v))
          for field in published for joint in joints]])


class PlantNode(Node):
    def __init__(self) -> None:
        super().__init__("plant")
        plant = simulated_plant(self, ConfigParameters(self, MODEL_PARAMETERS, PlantModel).config)
        self.config, self.joint, self.joint_names = plant.config, plant.model, plant.joint_names
        self.options = options = ConfigParameters(self, option_parameters(self.joint_names), PlantOptions.for_plant(
            self.config.sample_period, self.joint_names, plant.names_parameter)).config
        self.lockstep, self.duration, self.command_timeout = options.lockstep, options.duration, options.command_timeout
        self.startup_delay, self.resend_timeout = options.startup_delay, options.resend_timeout
        self.clock_period_ns = int(round(1e9 * options.clock_period))
        self.expected_state_subscribers = options.expected_state_subscribers
        self._command_indices = [options.command_joints.index(name) for name in self.joint_names]
        self._command_width = len(options.command_joints)

        self.state = self.joint.initial_state()
        self.step_count = 0
        self.max_steps = int(round(self.duration / self.config.sample_period)) if self.duration else None
        self.done = False
        self.counters = {"commands": 0, "invalid_commands": 0, "on_time": 0, "missed_slot": 0,
                         "command_timeouts": 0, "resends": 0, "lost_samples": 0, "stale_commands": 0}
        self._command_lateness = ArrivalDelay()
        self.realtime = None  # what ros.realtime applied (RealtimeReport), set by the runner before spinning

        self._pwm = np.zeros(len(self.joint_names))
        self._command_received_ns: int | None = None
        self._state_published_ns = 0
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._period_ns = int(round(self.config.sample_period * 1e9))
        self._realtime_origin: tuple[int, int] | None = None  # (steady, ROS) time of sample 0 [ns]

        self._publish_velocity = options.publish_velocity
        self._state_payload = state_template(options.published_joints, self.joint_names, self._publish_velocity)
        self._state_pub, self._diagnostics_pub, self._command_sub = driver_endpoints(
            self, self._on_command, options.state_reliability, options.command_reliability)
        self._commands = CommandValues()
        # Lock-step always waits for its controller; real time only when asked (a trial must not
        # run its first seconds before the controller has discovered the plant).
        self._started = not (self.lockstep or options.wait_for_controller)
        self._ready_since: int | None = None
        if self.lockstep:
            self._clock_pub = self.create_publisher(ClockMessage, "/clock", 10, event_callbacks=QUIET_PUBLISHER)
            self._clock_message = ClockMessage()
            self._last_progress_ns = 0
            self._next_clock_ns = 0
        self.create_timer(0.05, self._housekeeping, clock=self._wall)
        self.create_timer(1.0, self._publish_diagnostics, clock=self._wall)
        self.get_logger().info(
            f"simulating {', '.join(self.joint_names)} ({'lock-step' if self.lockstep else 'real time'}, "
            f"{1 / self.config.sample_period:g} Hz): {self._state_pub.topic_name} ({options.state_reliability}, "
            f"{'with' if self._publish_velocity else 'without'} velocity) for [{', '.join(options.published_joints)}], "
            f"commands on {self._command_sub.topic_name} for [{', '.join(options.command_joints)}]")

    def fast_path(self) -> FastPath:
        """Wait on commands alone; in real time also keep the sample period as an absolute deadline."""
        if self.lockstep:
            return FastPath([self._command_sub])
        self._fast = FastPath([self._command_sub], [(self.config.sample_period, self._realtime_tick)])
        return self._fast

    @property
    def sim_time_ns(self) -> int:
        return int(round(self.step_count * self.config.sample_period * 1e9))

    # -- commands -------------------------------------------------------------------------------

    def _command_values(self, payload: bytes) -> list[float] | None:
        """The simulated joints' duties from a serialized command; None unless it holds one value
        per command joint (decoded here rather than by rclpy: `wire.multiarray_cdr.CommandValues`)."""
        values = self._commands.values(payload)
        if values is None or len(values) != self._command_width:
            return None
        return [values[index] for index in self._command_indices]

    def _on_command(self, payload: bytes, info: dict) -> None:
        self.counters["commands"] += 1
        sent_ns = info.get("source_timestamp", 0)
        if sent_ns and not self.lockstep and (self._command_lateness.lateness(sent_ns, time.time_ns())
                                              > self.command_timeout):
            # Sent before a stall of the controller's process, delivered after it: a command
            # older than the timeout is no command (as if it had never come).
            self.counters["stale_commands"] += 1
            return
        values = self._command_values(payload)
        if values is None or not all(map(math.isfinite, values)):
            self.counters["invalid_commands"] += 1
            self._pwm[:] = 0.0
        else:
            self._pwm[:] = values
        if self.lockstep:
            if self._started and not self.done:
                self._advance()
        else:
            now = time.monotonic_ns()
            if self._command_received_ns is None or self._command_received_ns <= self._state_published_ns:
                self.counters["on_time"] += 1
            self._command_received_ns = now

    # -- time stepping --------------------------------------------------------------------------

    def _advance(self) -> None:
        """Apply the held command for one period, then publish the new time and state."""
        self.state = self.joint.step(self.state, self._pwm)
        self.step_count += 1
        if self.max_steps is not None and self.step_count >= self.max_steps:
            self.done = True
            self.get_logger().info(f"{self.step_count} steps simulated: stopping")
            return
        self._publish_state()

    def _publish_state(self, stamp_ns: int | None = None) -> None:
        """Publish the state, stamped `stamp_ns` (default: the simulated time, in lock-step)."""
        stamp_ns = self.sim_time_ns if stamp_ns is None else stamp_ns
        if self.lockstep:
            if self.clock_period_ns <= 0 or stamp_ns >= self._next_clock_ns:
                set_time(self._clock_message.clock, stamp_ns)
                self._clock_pub.publish(self._clock_message)
                self._next_clock_ns = stamp_ns + self.clock_period_ns
            self._last_progress_ns = time.monotonic_ns()
        measured = self.joint.measure(self.state)
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        if self._publish_velocity:
            payload = self._state_payload.payload(sec, nanosec, *measured.position.tolist(),
                                                  *measured.velocity.tolist(), *measured.effort.tolist())
        else:
            payload = self._state_payload.payload(sec, nanosec, *measured.position.tolist(),
                                                  *measured.effort.tolist())
        self._state_pub.publish(payload)
        self._state_published_ns = time.monotonic_ns()

    def _realtime_tick(self) -> None:
        if not self._started:
            return
        now = time.monotonic_ns()
        if self._realtime_origin is None:
            # sample 0 is due at this call's deadline (its wake-up latency must not shift the grid)
            deadline = self._fast.deadline_ns
            self._realtime_origin = (deadline, self.get_clock().now().nanoseconds - (now - deadline))
        # The joint keeps time with the wall clock, as a real one does: the sample due is the
        # number of whole periods since sample 0 (a call wakes up after its deadline, less than
        # a period late when on time). A late call advances the joint through every period that
        # passed, holding the command, and publishes one state; a catch-up call for a sample
        # already published does nothing.
        wall_origin, ros_origin = self._realtime_origin
        due = (now - wall_origin) // self._period_ns
        if self.max_steps is not None:
            due = min(due, self.max_steps)
        if self.step_count and due < self.step_count:
            return
        if self.step_count and self._command_received_ns is not None:
            if self._command_received_ns <= self._state_published_ns:
                self.counters["missed_slot"] += 1
        # The command is held for the coming period: drop it if it would be older than the
        # timeout before that period ends, so zero torque starts at most command_timeout after
        # the last command arrived (not up to a period later).
        if (self._command_received_ns is None
                or now - self._command_received_ns + self._period_ns > self.command_timeout * 1e9):
            if self._command_received_ns is not None and self._pwm.any():
                self.counters["command_timeouts"] += 1
                self.get_logger().warning("no command within command_timeout: zero torque")
            self._pwm[:] = 0.0
        if self.step_count:
            self.counters["lost_samples"] += due - self.step_count
            for _ in range(due - self.step_count + 1):
                self.state = self.joint.step(self.state, self._pwm)
            self.step_count = due
        self._publish_state(ros_origin + self.step_count * self._period_ns)
        self.step_count += 1
        if self.max_steps is not None and self.step_count > self.max_steps:
            self.done = True
            self.get_logger().info(f"{self.step_count} samples in real time, {self.counters['lost_samples']} lost "
                                   "to late wake-ups: stopping")

    def _housekeeping(self) -> None:
        now = time.monotonic_ns()
        if not self._started:
            if (self._state_pub.get_subscription_count() < self.expected_state_subscribers
                    or self._command_sub.get_publisher_count() == 0):
                self._ready_since = None
                return
            if self._ready_since is None:
                self._ready_since = now
            if (now - self._ready_since) * 1e-9 < self.startup_delay:
                return
            self._started = True
            self.get_logger().info(f"controller found: starting {'lock-step' if self.lockstep else 'real-time'} "
                                   "simulation")
            if self.lockstep:
                self._publish_state()
        elif self.lockstep and self.resend_timeout and not self.done and (now - self._last_progress_ns) * 1e-9 > self.resend_timeout:
            self.counters["resends"] += 1
            self._publish_state()

    # -- diagnostics ----------------------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name=f"{self.get_fully_qualified_name()}: simulated joint",
                                  hardware_id=", ".join(self.joint_names), level=DiagnosticStatus.OK,
                                  message="lock-step" if self.lockstep else "real time")
        if self.counters["invalid_commands"] or self.counters["command_timeouts"]:
            status.level = DiagnosticStatus.WARN
            status.message += ": invalid or missing commands"
        values = {"steps": self.step_count, "sim_time_s": f"{self.step_count * self.config.sample_period:.3f}",
                  **self.counters, **(self.realtime.diagnostic_values() if self.realtime is not None else {})}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        self._diagnostics_pub.publish(DiagnosticArray(status=[status]))


def main(argv: list[str] | None = None) -> int:
    return run("plant", PlantNode, argv, hot_loop_gc=True)


if __name__ == "__main__":
    sys.exit(main())
