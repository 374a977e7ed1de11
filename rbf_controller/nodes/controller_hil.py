"""`controller --ros-args -p hardware:=qarm_hil`: the controller inside the QArm's hardware-clocked loop.

    controller --ros-args -p hardware:=qarm_hil -p pwm_joints:=[shoulder_joint]                # the arm on USB
    controller --ros-args -p hardware:=qarm_hil -p hil:=emulator -p pwm_joints:=[shoulder_joint]

The ROS side of `HilControlLoop` (nodes/hil_loop.py): the controller node opens the qarm_usb card
itself, when it starts spinning (`start`, from the node's fast_path: after the runner applied the
real-time options, so a refused start leaves no card open) (the parameters `hil`, `board_identifier`, `pwm_joints`, `rate_hz`, `command_timeout`,
`temperature_limit` and `emulator.*`, named as `qarm_driver`'s; `limit_margin` is the controller's own), and a thread of
its own runs read -> ControlLoop -> DriverSafety -> write for every sample: no DDS on the control
path. References still arrive on `reference` through the controller's loader. The loop thread
only copies each sample (and each batch of controller_state rows) into preallocated rings; the
main thread publishes `joint_states` (the five QArm names, position, speed as velocity, current
as effort, stamped ROS time of sample 0 + k / rate_hz, as the driver), `controller_state` and
`/diagnostics` from them every PUBLISH_PERIOD, so `recorder`, `metrics` and the study tools see
the topics of a DDS run (no `joint_pwm_cmd`: nothing leaves the process to drive the arm).

Parameter changes (the accepted ones) are handed to the loop thread, which prepares the new core
after a write, between two samples. Stopping: on SIGINT or SIGTERM the loop ends after its
sample and the board's close runs (PWM 0 to every PWM joint first, task stop, task delete, card
close), exit 0; on a HIL error or any fault of the loop thread the same close at once (PWM 0 if
the card still answers) and exit 1; one line on stderr either way.
"""

from __future__ import annotations

import sys
import threading
import traceback

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState

from rbf_controller.core.parameter_table import Param
from rbf_controller.core.state_layout import STATE_FIELDS
from rbf_controller.core.validation import ConfigError
from rbf_controller.hardware.qarm_board import ARM_JOINTS, QArmBoard, check_pwm_joints, error_text
from rbf_controller.hardware.safety import FAULT, LED_FAULT, LED_OFF, RUNNING, SAFETY_LIMITS, DriverSafety
from rbf_controller.nodes.hil_loop import HilControlLoop, TaskEnded
from rbf_controller.nodes.qarm_card import (EMULATOR_PARAMETERS, card_rows, emulator_settings, joint_state_template,
                                            read_only)
from rbf_controller.ros.common import QUIET_PUBLISHER, serialized_float64_data, stream_qos
from rbf_controller.ros.parameters import ConfigParameters
from rbf_controller.ros.runner import StartupError

HARDWARES = ("dds", "qarm_hil")
PUBLISH_PERIOD = 0.01  # [s] the main thread publishes the samples and rows the loop left meanwhile
SAMPLE_RING = 4096  # samples kept for publication (8 s at 500 Hz: a slow executor loses none)
ROW_RING = 256  # batches of controller_state rows kept for publication
LATENCY_WINDOW = 4096  # samples whose sample -> write latency the diagnostics summarise

# The driver's parameters, the same rows (nodes/qarm_card.py), but pwm_joints' default (below) and
# limit_margin: the controller's own (the same meaning and default; DriverSafety takes its smallest
# value over the controlled joints, at the URDF's limits).
_CARD = card_rows("hardware qarm_hil: ")
HARDWARE_PARAMETERS = (
    _CARD["hil"], _CARD["board_identifier"],
    # Not the driver's default (all four): a joint in PWM mode that nobody controls gets PWM 0 and
    # falls under gravity, so by default only the controlled joints leave position mode.
    *read_only((Param("pwm_joints", [""], "hardware qarm_hil: the joints in PWM mode (the controlled joints must be "
                                          "among them; the others get PWM 0); the other arm joints are in position "
                                          "mode, holding the position read at start; [\"\"] (not set): the "
                                          "controlled joints",
                      constraints="distinct, among base_joint, shoulder_joint, arm_joint, wrist_joint"),)),
    _CARD["command_timeout"], _CARD["temperature_limit"], *EMULATOR_PARAMETERS,
)


class HilHardware:
    """What `ControllerNode` does with hardware:=qarm_hil (see the module docstring): built by the
    node after its control parameters and options; `control_loop` is the node's `loop`."""

    def __init__(self, node, state_message) -> None:
        self.node = node
        config = node.parameters.config
        values = ConfigParameters(node, HARDWARE_PARAMETERS, lambda values, base=None: values).config
        # ROS cannot declare an empty string array: [""] is its "not set".
        pwm_joints = tuple(values["pwm_joints"])
        pwm_joints = check_pwm_joints(config.joints if pwm_joints in ((), ("",)) else pwm_joints)
        missing = [joint for joint in config.joints if joint not in pwm_joints]
        if missing:
            raise ConfigError(f"joints {list(config.joints)}: {', '.join(missing)} not among pwm_joints "
                              f"{list(pwm_joints)} (hardware qarm_hil drives only joints in PWM mode)")
        if not values["command_timeout"] > config.dt:
            raise ConfigError(f"command_timeout = {values['command_timeout']:g} s is not above one period "
                              f"(1 / rate_hz = {config.dt:g} s)")
        identifier = values["board_identifier"]
        if not isinstance(identifier, str) or not identifier:
            raise ConfigError(f"board_identifier = {identifier!r}; allowed: a non-empty string such as '0'")
        from sim_plant.hil_api import HilApiUnavailable, load_hil

        try:
            self.hil = hil = load_hil(values["hil"])
        except HilApiUnavailable as error:
            raise StartupError(str(error)) from None
        self.lockstep = False
        if values["hil"] == "emulator":
            settings = emulator_settings({k: v for k, v in values.items() if k.startswith("emulator.")})
            hil.register_board(identifier, settings)
            self.lockstep = settings.clock == "lockstep"
        self.identifier = identifier
        self.safety = DriverSafety.for_qarm(pwm_joints, command_timeout=values["command_timeout"],
                                            limit_margin=min(SAFETY_LIMITS["limit_margin"]["high"],
                                                             float(np.min(config.limit_margin))),
                                            temperature_limit=values["temperature_limit"])
        self.board = QArmBoard(hil, identifier, pwm_joints, config.rate_hz)
        options = node.options
        self._samples = np.zeros((SAMPLE_RING, 25))
        self._sample_stamps = np.zeros(SAMPLE_RING, dtype=np.int64)
        self._samples_written = 0  # by the loop thread
        self._samples_published = 0  # by the main thread
        row_shape = (options.state_batch, config.n_joints, len(STATE_FIELDS))
        self._rows = np.zeros((ROW_RING,) + row_shape)
        self._row_counts = np.zeros(ROW_RING, dtype=np.int64)
        self._rows_written = self._rows_published = 0
        self.hil_loop = HilControlLoop(self.board, self.safety, config, options, node.get_logger,
                                       lockstep=self.lockstep, on_sample=self._keep_sample,
                                       on_state_rows=self._keep_rows)
        self.control_loop = self.hil_loop.loop
        self._latency_ns = np.zeros(LATENCY_WINDOW, dtype=np.int64)
        self.latency_max_ns = 0
        self._pending_config = None  # an accepted change, for the loop thread
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.fault: str | None = None
        self.close_failures: list[str] = []
        self.lost = dict(samples=0, rows=0)

        self._joint_state = joint_state_template()
        self._state_payload, self._state_data = serialized_float64_data(state_message(config.joints,
                                                                                      options.state_batch))
        self._state_message = state_message
        quiet = dict(event_callbacks=QUIET_PUBLISHER)
        self.joint_state_pub = node.create_publisher(JointState, "joint_states", stream_qos("reliable"), **quiet)
        # The card is opened by `start`, after the runner's checks (a refused real-time option
        # exits before it: no card is left open without its close).
        self._hil_name = values["hil"]

    # -- the loop thread ----------------------------------------------------------------------

    def _keep_sample(self, k: int, stamp_ns: int, sample, pwm) -> None:
        slot = self._samples_written % SAMPLE_RING
        self._samples[slot] = sample.values
        self._sample_stamps[slot] = stamp_ns
        latency = self.hil_loop.latency_ns
        self._latency_ns[self._samples_written % LATENCY_WINDOW] = latency
        if latency > self.latency_max_ns:
            self.latency_max_ns = latency
        self._samples_written += 1

    def _keep_rows(self, rows: np.ndarray) -> None:
        slot = self._rows_written % ROW_RING
        self._rows[slot, :len(rows)] = rows
        self._row_counts[slot] = len(rows)
        self._rows_written += 1

    def prepare(self, new) -> None:
        """An accepted parameter change (main thread): the loop thread prepares it between samples."""
        self._pending_config = new

    def start(self) -> None:
        """Open and start the card (StartupError if it does not start, closed again), then the
        loop thread. Called by the node's `fast_path`, after the runner applied the real-time
        options."""
        board, node, config = self.board, self.node, self.node.config
        try:
            board.start()
        except self.hil.HILError as error:
            failed = board.close(LED_FAULT)
            self.control_loop.close()
            raise StartupError(f"the qarm_usb card {self.identifier!r} did not start: {error_text(error)}"
                               + (f" (then {'; '.join(failed)})" if failed else "")) from None
        held = [name for name in ARM_JOINTS if name not in board.pwm_joints]
        node.get_logger().info(
            f"hardware qarm_hil: qarm_usb {self.identifier!r} on {self._hil_name}"
            + (" (lock-step clock)" if self.lockstep else "") + f", PWM mode {list(board.pwm_joints)}"
            + (f", holding {held}" if held else "") + f", {config.rate_hz:g} Hz hardware clock; the control step "
            f"runs between task_read and write in this process; {self.joint_state_pub.topic_name} published "
            f"every {PUBLISH_PERIOD * 1e3:g} ms")
        self.hil_loop.stamp_origin_ns = self.node.get_clock().now().nanoseconds  # sample 0's stamp
        self._thread = threading.Thread(target=self._run, name="controller hardware loop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        hil_loop, stop = self.hil_loop, self._stop
        try:
            while not stop.is_set():
                hil_loop.run_sample()
                if self._pending_config is not None:
                    new, self._pending_config = self._pending_config, None
                    self.control_loop.prepare(new)
        except self.hil.HILError as error:
            self.fault = f"HIL error after {hil_loop.counters['samples']} samples: {error_text(error)}"
        except TaskEnded as error:
            self.fault = str(error)
        except Exception:  # a bug: still stop the motors
            self.fault = "unexpected error in the hardware loop: " + traceback.format_exc().strip().splitlines()[-1]
            self.node.get_logger().fatal(traceback.format_exc())
        finally:
            self.close_failures = self.board.close(LED_FAULT if self.fault else LED_OFF)
            if self.fault:
                self.node.exit_code = 1
            self.node.done = True

    # -- publishing (main thread) -------------------------------------------------------------

    def publish(self) -> None:
        """Publish the samples and controller_state rows the loop left since the last call."""
        written = self._samples_written
        if written - self._samples_published > SAMPLE_RING:
            self.lost["samples"] += written - self._samples_published - SAMPLE_RING
            self._samples_published = written - SAMPLE_RING
        payload, publish = self._joint_state.payload, self.joint_state_pub.publish
        while self._samples_published < written:
            slot = self._samples_published % SAMPLE_RING
            v = self._samples[slot]
            stamp = int(self._sample_stamps[slot])
            publish(payload(stamp // 1_000_000_000, stamp % 1_000_000_000, v[5], v[6], v[7], v[8], v[9],
                            v[10], v[11], v[12], v[13], v[14], v[0], v[1], v[2], v[3], v[4]))
            self._samples_published += 1
        written = self._rows_written
        if written - self._rows_published > ROW_RING:
            self.lost["rows"] += written - self._rows_published - ROW_RING
            self._rows_published = written - ROW_RING
        state_pub = self.node._state_pub
        while self._rows_published < written:
            slot = self._rows_published % ROW_RING
            count = int(self._row_counts[slot])
            rows = self._rows[slot, :count]
            if count == self._rows.shape[1]:
                self._state_data[:] = rows.reshape(-1)
                state_pub.publish(bytes(self._state_payload))
            else:
                partial = self._state_message(self.node.config.joints, count)
                partial.data = rows.ravel().tolist()
                state_pub.publish(partial)
            self._rows_published += 1

    def latency_figures(self) -> dict:
        """[µs] p50, p99 and max of sample returned -> write done over the last LATENCY_WINDOW samples."""
        count = min(self._samples_written, LATENCY_WINDOW)
        if not count:
            return {}
        window = self._latency_ns[:count] * 1e-3
        return {"latency_p50_us": f"{np.percentile(window, 50):.1f}",
                "latency_p99_us": f"{np.percentile(window, 99):.1f}",
                "latency_max_us": f"{self.latency_max_ns * 1e-3:.1f}"}

    def diagnostics(self) -> DiagnosticStatus:
        node, loop, safety = self.node, self.control_loop, self.safety
        hil_counters = self.hil_loop.counters
        if safety.state == FAULT:
            level, message = DiagnosticStatus.ERROR, f"hardware fault: {safety.reason}: PWM 0"
        elif self.hil_loop.late:
            level, message = DiagnosticStatus.ERROR, "samples late: PWM 0"
        elif loop.reference.dropped:
            level, message = DiagnosticStatus.ERROR, "reference dropped (outside lowered bounds): PWM 0"
        elif loop.reference.trajectory is None:
            level, message = DiagnosticStatus.WARN, "no reference"
        elif loop.refusing is not None:
            level, message = DiagnosticStatus.ERROR, f"joint_states refused: {loop.refusing}"
        elif safety.state != RUNNING:
            level, message = DiagnosticStatus.WARN, f"{safety.state}: {safety.reason}"
        else:
            level, message = DiagnosticStatus.OK, "controlling (hardware qarm_hil)"
        last = self._samples[(self._samples_written - 1) % SAMPLE_RING]
        mean_s, max_s = loop.take_compute_times()
        values = {"kernel": node.config.kernel, "hardware": "qarm_hil", "board": f"qarm_usb {self.identifier}",
                  "compute_time_us_mean": f"{mean_s * 1e6:.1f}", "compute_time_us_max": f"{max_s * 1e6:.1f}",
                  "weight_norm": ",".join(f"{v:.4g}" for v in np.linalg.norm(loop.weights, axis=1)),
                  "state_timeout_ms": f"{loop.state_timeout() * 1e3:.1f}",
                  "currents_A": str(np.round(last[0:5], 4).tolist()),
                  "temperatures_C": str(np.round(last[15:20], 2).tolist()),
                  "measured_pwm": str(np.round(last[20:25], 4).tolist()),
                  "pwm_written": str(np.round(self.board.pwm_written, 4).tolist()),
                  **{f"unpublished_{k}": str(v) for k, v in self.lost.items()},
                  **self.latency_figures()}
        if node.realtime is not None:
            values.update(node.realtime.diagnostic_values())
        values.update({k: str(v) for k, v in sorted({**loop.counters, **hil_counters, **safety.counters}.items())})
        status = DiagnosticStatus(name=f"{node.get_fully_qualified_name()}: rbf controller", level=level,
                                  message=message, hardware_id=",".join(node.config.joints))
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return status

    # -- the end (main thread, after the spin) ------------------------------------------------

    def shutdown(self) -> None:
        """Stop the loop (the board's close runs on its thread), publish what it left, one line."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._thread is None or self._thread.is_alive():
            self.close_failures = self.board.close(LED_FAULT)  # never started, or hangs in a read
        self.hil_loop.finish()
        self.publish()
        self.control_loop.close()
        failed = f"; close: {'; '.join(self.close_failures)}" if self.close_failures else ""
        samples = self.hil_loop.counters["samples"]
        if self.fault:
            line = f"controller: {self.fault}; PWM 0 written if the card answered, card closed{failed}"
        else:
            line = f"controller: stopped after {samples} samples: PWM 0 written, card closed{failed}"
        print(line, file=sys.stderr, flush=True)


__all__ = ["HilHardware", "HARDWARE_PARAMETERS", "HARDWARES", "emulator_settings"]
