"""`qarm_driver`: the Quanser QArm in PWM mode on Quanser's HIL API, with the plant's topics.

    qarm_driver                                                  # the arm on USB, all four joints in PWM mode
    qarm_driver --ros-args -p pwm_joints:=[shoulder_joint]       # hybrid: the others hold their start position
    qarm_driver --ros-args -p hil:=emulator -p emulator.backing:=qarm4   # no arm: the HIL emulator

It replaces `plant` with no remap: it publishes `joint_states` (sensor_msgs/JointState, the five
QArm names; position [rad] from channels 1000-1004, velocity [rad/s] from the speed channels
3000-3004, effort = the motor current [A] from analog 5-9, not a torque) and takes
`joint_pwm_cmd` (std_msgs/Float64MultiArray, one duty cycle per `pwm_joints` entry in that order),
both with the plant's QoS (reliable, depth 10, by default).

The loop. The board's hardware clock paces it (`rbf_controller.hardware.QArmBoard`): a thread of
its own blocks in task_read for each sample, decides the PWM by `DriverSafety` (watchdog, invalid
command, limits, temperature, implausible readings) from the latest command, writes it with the
LED, and only then publishes the sample's JointState, so no DDS work lies between a sample and its
write. The commands arrive on the main thread (the runner's fast path waits on that subscription
alone); a lock hands the latest one over. The JointState stamp is the sample's time on the
hardware clock's grid: the ROS time of sample 0 + k / rate_hz (k counts the samples read, plus
those the card's buffer dropped, found once a second).

Stopping. On SIGINT or SIGTERM the loop ends after its current sample and the board's close runs
(PWM 0 to every PWM joint, task stop, task delete, card close), exit code 0. On a HIL error (the
cable pulled, the card gone) the loop thread runs the same close at once (PWM 0 only if the card
still answers) and the node exits with code 1; either way it prints one line saying why. Without
Quanser's Python API (`hil:=quanser` on a machine without it) it refuses to start with exit code
2 and load_hil's line, which names `-p hil:=emulator`.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
import traceback

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from rbf_controller.core.parameter_table import Param
from rbf_controller.core.validation import ConfigError, check_choice, check_real
from rbf_controller.hardware.qarm_board import ARM_JOINTS, QArmBoard, check_pwm_joints, error_text
from rbf_controller.hardware.safety import FAULT, LED_FAULT, LED_OFF, RUNNING, SAFETY_LIMITS, WATCHDOG, DriverSafety
from rbf_controller.nodes.qarm_card import (EMULATOR_PARAMETERS, card_rows, emulator_settings, joint_state_template,
                                            read_only)
from rbf_controller.ros.common import driver_endpoints
from rbf_controller.ros.parameters import ConfigParameters
from rbf_controller.ros.runner import FastPath, StartupError, run
from rbf_controller.wire.multiarray_cdr import CommandValues

NAME = "qarm_driver"
RELIABILITIES = ("reliable", "best_effort")
LATENCY_WINDOW = 4096  # samples whose sample -> write latency the diagnostics summarise

_CARD = card_rows()
DRIVER_PARAMETERS = (
    _CARD["hil"], _CARD["board_identifier"],
    *read_only((
        Param("pwm_joints", list(ARM_JOINTS), "the joints in PWM mode, in the order of joint_pwm_cmd's values; the "
                                              "others are in position mode, holding the position read at start",
              constraints="distinct, among base_joint, shoulder_joint, arm_joint, wrist_joint"),
        Param("rate_hz", 500.0, "[Hz] the hardware clock's sample rate", check=check_real,
              limits=dict(low=1.0, high=2000.0)),
    )),
    _CARD["command_timeout"],
    *read_only((Param("limit_margin", 0.05, "[rad] PWM 0 on a joint this close to its URDF limit (urdf/qarm.urdf) "
                                            "and commanded outward", check=check_real,
                      limits=SAFETY_LIMITS["limit_margin"]),)),
    _CARD["temperature_limit"],
    *read_only((
        Param("state_reliability", "reliable", "QoS reliability of the joint_states publisher (the plant's default)",
              check=check_choice, limits=dict(choices=RELIABILITIES)),
        Param("command_reliability", "reliable", "QoS reliability of the joint_pwm_cmd subscription",
              check=check_choice, limits=dict(choices=RELIABILITIES)),
    )),
)


@dataclasses.dataclass(frozen=True)
class DriverOptions:
    """The driver's parameters (DRIVER_PARAMETERS), checked; times [s], rate [Hz], margin [rad]."""

    hil: str
    board_identifier: str
    pwm_joints: tuple
    rate_hz: float
    command_timeout: float
    limit_margin: float
    temperature_limit: float
    state_reliability: str
    command_reliability: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "pwm_joints", check_pwm_joints(self.pwm_joints))
        if not isinstance(self.board_identifier, str) or not self.board_identifier:
            raise ConfigError(f"board_identifier = {self.board_identifier!r}; allowed: a non-empty string such as '0'")
        for param in DRIVER_PARAMETERS:
            if param.check is not None:
                object.__setattr__(self, param.name, param.checked(getattr(self, param.name)))
        if not self.command_timeout > 1.0 / self.rate_hz:
            raise ConfigError(f"command_timeout = {self.command_timeout:g} s is not above one period "
                              f"(1 / rate_hz = {1.0 / self.rate_hz:g} s): no command would ever be applied")


class QArmDriverNode(Node):
    def __init__(self) -> None:
        super().__init__(NAME)
        self.options = options = ConfigParameters(self, DRIVER_PARAMETERS, DriverOptions).config
        emulator_values = ConfigParameters(self, EMULATOR_PARAMETERS, lambda values, base=None: values).config
        from sim_plant.hil_api import HilApiUnavailable, load_hil

        try:
            self.hil = hil = load_hil(options.hil)
        except HilApiUnavailable as error:
            raise StartupError(str(error)) from None
        if options.hil == "emulator":
            hil.register_board(options.board_identifier, emulator_settings(emulator_values))
        self.safety = DriverSafety.for_qarm(options.pwm_joints, command_timeout=options.command_timeout,
                                            limit_margin=options.limit_margin,
                                            temperature_limit=options.temperature_limit)
        self.board = QArmBoard(hil, options.board_identifier, options.pwm_joints, options.rate_hz)
        try:
            self.board.start()
        except hil.HILError as error:
            failed = self.board.close(LED_FAULT)
            raise StartupError(f"the qarm_usb card {options.board_identifier!r} did not start: {error_text(error)}"
                               + (f" (then {'; '.join(failed)})" if failed else "")) from None

        self.done = False
        self.exit_code = 0
        self.fault: str | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decoder = CommandValues()
        self._period_ns = 1e9 / options.rate_hz
        self.counters = dict(samples=0, late_samples=0, lost_samples=0)
        self._latency_ns = np.zeros(LATENCY_WINDOW, dtype=np.int64)
        self.latency_max_ns = 0
        self.close_failures: list[str] = []
        self._last = np.zeros(25)  # the latest sample's values, for diagnostics (copied under the lock)
        self._stop_reason = ""

        self._state_payload = joint_state_template()
        self._state_pub, self._diagnostics_pub, self._command_sub = driver_endpoints(
            self, self._on_command, options.state_reliability, options.command_reliability)
        self.create_timer(1.0, self._publish_diagnostics)
        held = [name for name in ARM_JOINTS if name not in options.pwm_joints]
        self.get_logger().info(
            f"qarm_usb {options.board_identifier!r} on {options.hil}: PWM mode {list(options.pwm_joints)}"
            + (f", holding {held} at {np.round(self.board.start_position[[ARM_JOINTS.index(n) for n in held]], 4).tolist()} rad"
               if held else "") + f", {options.rate_hz:g} Hz hardware clock; {self._state_pub.topic_name}, commands on "
            f"{self._command_sub.topic_name}")

    def fast_path(self) -> FastPath:
        """Start the sample loop's thread; the main thread waits on the commands alone."""
        self._ros_origin_ns = self.get_clock().now().nanoseconds
        self._thread = threading.Thread(target=self._loop, name="qarm_driver loop", daemon=True)
        self._thread.start()
        return FastPath([self._command_sub])

    # -- commands (main thread) -----------------------------------------------------------------

    def _on_command(self, payload: bytes, info: dict) -> None:
        values = self._decoder.values(payload)
        now = time.monotonic_ns()
        with self._lock:
            accepted = self.safety.accept_command(values, now)
        if not accepted and self.safety.counters["invalid_commands"] == 1:
            self.get_logger().warning(f"invalid command {values}: wanted {self.safety.n} finite values "
                                      f"({', '.join(self.options.pwm_joints)}): PWM 0 until a valid one")

    # -- the sample loop (its own thread) -------------------------------------------------------

    def _loop(self) -> None:
        board, safety, lock = self.board, self.safety, self._lock
        publish, payload = self._state_pub.publish, self._state_payload.payload
        latency, window = self._latency_ns, LATENCY_WINDOW
        period_ns, origin = self._period_ns, self._ros_origin_ns
        counters = self.counters
        rate_samples = max(1, int(round(self.options.rate_hz)))
        state = safety.state
        first_ns = None
        index = 0  # the sample's index on the hardware clock (samples read + samples the card dropped)
        try:
            while not self._stop.is_set():
                sample = board.read_sample()
                read_ns = time.monotonic_ns()
                if sample is None:
                    raise RuntimeError("the reader task delivered no sample (stopped)")
                with lock:
                    pwm = safety.decide(sample, read_ns)
                    board.write(pwm, safety.led)
                done_ns = time.monotonic_ns()
                # After the write: the JointState, then the bookkeeping.
                if first_ns is None:
                    first_ns = read_ns
                p, v, e = sample.position, sample.speed, sample.current
                stamp = origin + round(index * period_ns)
                publish(payload(stamp // 1_000_000_000, stamp % 1_000_000_000, p[0], p[1], p[2], p[3], p[4],
                                v[0], v[1], v[2], v[3], v[4], e[0], e[1], e[2], e[3], e[4]))
                count = counters["samples"]
                latency[count % window] = done_ns - read_ns
                if done_ns - read_ns > self.latency_max_ns:
                    self.latency_max_ns = done_ns - read_ns
                if read_ns - first_ns - index * period_ns > period_ns:
                    counters["late_samples"] += 1  # read more than a period after it was due
                counters["samples"] = count + 1
                index += 1
                if safety.state != state:
                    self._state_changed(state, safety, read_ns)
                    state = safety.state
                if count % rate_samples == 0:
                    self._last[:] = sample.values
                    lost = board.buffer_overflows()
                    if lost != counters["lost_samples"]:
                        index += lost - counters["lost_samples"]
                        counters["lost_samples"] = lost
            self._stop_reason = self._stop_reason or "stopped"
        except self.hil.HILError as error:
            self.fault = f"HIL error after {self.counters['samples']} samples: {error_text(error)}"
        except Exception:  # a bug: still stop the motors
            self.fault = "unexpected error in the sample loop: " + traceback.format_exc().strip().splitlines()[-1]
            self.get_logger().fatal(traceback.format_exc())
        finally:
            self.close_failures = board.close(LED_FAULT if self.fault else LED_OFF)
            if self.fault:
                self.exit_code = 1
            self.done = True

    def _state_changed(self, before: str, safety: DriverSafety, now_ns: int) -> None:
        """Log a change of the safety state (rare: a log line costs the loop microseconds)."""
        age = safety.command_age(now_ns)
        age_text = "" if age is None else f" (command age {age * 1e3:.1f} ms)"
        if safety.state == RUNNING:
            self.get_logger().info(f"running: commands applied{age_text}")
        else:
            log = self.get_logger().error if safety.state == FAULT else self.get_logger().warning
            log(f"{safety.state}: {safety.reason}{age_text}: PWM 0 from sample {self.counters['samples']}")

    # -- the end (main thread, after the spin) --------------------------------------------------

    def shutdown(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._thread is None or self._thread.is_alive():
            self.close_failures = self.board.close(LED_FAULT)  # the loop never ran, or hangs in a read
        failed = f"; close: {'; '.join(self.close_failures)}" if self.close_failures else ""
        if self.fault:
            line = f"{NAME}: {self.fault}; PWM 0 written if the card answered, card closed{failed}"
        else:
            figures = self.latency_figures()
            loop = (f" ({self.counters['late_samples']} late, {self.counters['lost_samples']} lost; sample -> write "
                    f"p50 {figures['latency_p50_us']} us, p99 {figures['latency_p99_us']} us, max "
                    f"{figures['latency_max_us']} us)") if figures else ""
            line = f"{NAME}: stopped after {self.counters['samples']} samples{loop}: PWM 0 written, card closed{failed}"
        print(line, file=sys.stderr, flush=True)

    # -- diagnostics ----------------------------------------------------------------------------

    def latency_figures(self) -> dict:
        """[µs] p50, p99 and max of sample -> write over the last LATENCY_WINDOW samples."""
        count = min(self.counters["samples"], LATENCY_WINDOW)
        if not count:
            return {}
        window = self._latency_ns[:count] * 1e-3
        return {"latency_p50_us": f"{np.percentile(window, 50):.1f}", "latency_p99_us": f"{np.percentile(window, 99):.1f}",
                "latency_max_us": f"{self.latency_max_ns * 1e-3:.1f}"}

    def _publish_diagnostics(self) -> None:
        safety = self.safety
        with self._lock:
            state, reason, age = safety.state, safety.reason, safety.command_age(time.monotonic_ns())
            counters = dict(safety.counters)
        values = self._last
        level = {RUNNING: DiagnosticStatus.OK, WATCHDOG: DiagnosticStatus.WARN, FAULT: DiagnosticStatus.ERROR}[state]
        status = DiagnosticStatus(name=f"{self.get_fully_qualified_name()}: qarm_usb", level=level,
                                  hardware_id=f"qarm_usb {self.options.board_identifier}",
                                  message=state + (f": {reason}" if reason else ""))
        items = {
            "currents_A": np.round(values[0:5], 4).tolist(), "temperatures_C": np.round(values[15:20], 2).tolist(),
            "measured_pwm": np.round(values[20:25], 4).tolist(), "pwm_written": np.round(safety.pwm, 4).tolist(),
            "command_age_s": "none" if age is None else f"{age:.4f}", **self.counters, **counters,
            **self.latency_figures(),
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in items.items()]
        self._diagnostics_pub.publish(DiagnosticArray(status=[status]))


def main(argv: list[str] | None = None) -> int:
    return run(NAME, QArmDriverNode, argv, hot_loop_gc=True)


if __name__ == "__main__":
    sys.exit(main())
