"""Helpers for tests that run real nodes over real DDS.

- `NodeProcess`: an executable of this package started as a subprocess in its own ROS domain,
  with discovery kept on this machine, its output going to a file (shown when a test fails), and
  killed when the test ends, whatever happens.
- `Probe`: the test's own rclpy node, in its own `Context` (so tests do not share DDS state),
  spun by a background thread. It records what arrives (with the monotonic time of arrival) and
  publishes what the test drives the node under test with.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

BIN = Path(sys.executable).parent
PROCESS_TIMEOUT = 10.0  # [s] longest wait for a process to exit after a signal


def ros_env(domain: int, log_dir: Path | None = None) -> dict:
    """The environment of a ROS process of a test: its own domain, discovery on localhost,
    unbuffered Python output (a log read while the process runs is up to date), and its ROS logs
    in `log_dir` if given."""
    assert 0 <= domain <= 232, f"ROS_DOMAIN_ID {domain} is outside 0-232"
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONUNBUFFERED"] = "1"
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    return env


class NodeProcess:
    """`name` (an executable in the venv's bin) with `parameters` as `-p key:=value`."""

    def __init__(self, name: str, domain: int, folder: Path, parameters: Sequence[str] = ()) -> None:
        executable = BIN / name
        assert executable.exists(), f"{executable} is missing: install the package (bash scripts/setup.sh test)"
        command = [str(executable)]
        if parameters:
            command.append("--ros-args")
            for parameter in parameters:
                command += ["-p", parameter]
        self.name = name
        self.log_path = folder / f"{name}.log"
        self._log = open(self.log_path, "w")
        self.process = subprocess.Popen(command, env=ros_env(domain, folder / "ros_log"), stdout=self._log,
                                        stderr=subprocess.STDOUT, text=True)

    def __enter__(self) -> "NodeProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process.poll() is None

    def signal(self, signum: int) -> None:
        self.process.send_signal(signum)

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=PROCESS_TIMEOUT)

    def wait(self, timeout: float = PROCESS_TIMEOUT) -> int:
        return self.process.wait(timeout=timeout)

    def stop(self) -> None:
        """Kill the process if it still runs (only this process, by its own handle)."""
        if self.process.poll() is None:
            self.process.kill()
            try:
                self.process.wait(timeout=PROCESS_TIMEOUT)
            except subprocess.TimeoutExpired:
                pass
        if not self._log.closed:
            self._log.close()

    def output(self) -> str:
        self._log.flush()
        try:
            return self.log_path.read_text()
        except OSError:
            return ""


def describe(*processes: NodeProcess) -> str:
    """The output of `processes`, for an assertion message."""
    parts = []
    for p in processes:
        state = "running" if p.alive() else f"exited with {p.process.returncode}"
        parts.append(f"--- {p.name} ({state}) ---\n{p.output()[-4000:]}")
    return "\n".join(parts)


class Recording:
    """Messages of one topic as (monotonic arrival time [s], message), in arrival order."""

    def __init__(self) -> None:
        self.items: list[tuple[float, object]] = []

    def __call__(self, message) -> None:
        self.items.append((time.monotonic(), message))

    def __len__(self) -> int:
        return len(self.items)

    def since(self, t: float) -> list[tuple[float, object]]:
        return [(ti, m) for ti, m in list(self.items) if ti >= t]

    def between(self, t0: float, t1: float) -> list[tuple[float, object]]:
        return [(ti, m) for ti, m in list(self.items) if t0 <= ti < t1]

    def messages(self) -> list:
        return [m for _, m in list(self.items)]


class Probe:
    """The test's node, in its own context and domain, spun by a background thread."""

    def __init__(self, domain: int, name: str = "fault_probe") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        assert 1 <= domain <= 30
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node(name, context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except Exception:
            self.context.try_shutdown()
            raise
        self._parameter_clients = {}  # node name -> AsyncParameterClient, made on first use
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # the context was shut down under us: the test is over
                if self._stop.is_set() or not self.context.ok():
                    return
                raise

    def __enter__(self) -> "Probe":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self.context.try_shutdown()

    def record(self, message_type, topic: str, qos=None) -> Recording:
        recording = Recording()
        recording.subscription = self.node.create_subscription(message_type, topic, recording, qos or reliable())
        return recording

    def publisher(self, message_type, topic: str, qos=None):
        return self.node.create_publisher(message_type, topic, qos or reliable())

    def set_parameters(self, node_name: str, timeout: float = 10.0, **values) -> list:
        """Set parameters of `node_name` as `ros2 param set` does; the SetParametersResult of each."""
        import rclpy.parameter
        from rclpy.parameter_client import AsyncParameterClient

        client = self._parameter_clients.get(node_name)
        if client is None:
            client = self._parameter_clients[node_name] = AsyncParameterClient(self.node, node_name)
        assert client.wait_for_services(timeout_sec=timeout), f"no parameter services of {node_name}"
        future = client.set_parameters([rclpy.parameter.Parameter(k, value=v) for k, v in values.items()])
        wait_until(future.done, timeout, f"the answer to setting {values} on {node_name}")
        return list(future.result().results)


def reliable(depth: int = 100):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def wait_until(condition: Callable[[], object], timeout: float, what: str, details: Callable[[], str] = str,
               period: float = 0.005):
    """Poll `condition` until it returns something true; fail after `timeout` s saying `what`."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}\n{details()}")
        time.sleep(period)


def wait_matched(endpoints: Sequence, timeout: float = 10.0, settle: float = 0.3, details: Callable[[], str] = str):
    """Wait until every publisher has a subscriber and every subscription a publisher, then let
    discovery settle both ways for `settle` s (a match seen here may not be seen there yet)."""

    def matched():
        for endpoint in endpoints:
            count = endpoint.get_subscription_count() if hasattr(endpoint, "get_subscription_count") \
                else endpoint.get_publisher_count()
            if count == 0:
                return False
        return True

    wait_until(matched, timeout, "the node under test to be discovered", details)
    time.sleep(settle)


# -- messages ------------------------------------------------------------------------------------

QARM_JOINTS = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint"]


def joint_state(stamp_ns: int, names, positions, velocities, efforts=()):
    from sensor_msgs.msg import JointState

    message = JointState()
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    message.name = list(names)
    message.position = [float(v) for v in positions]
    message.velocity = [float(v) for v in velocities]
    message.effort = [float(v) for v in efforts]
    return message


def setpoint(names, positions, velocities=(), accelerations=()):
    """A one-point JointTrajectory: a setpoint."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    point = JointTrajectoryPoint(positions=[float(v) for v in positions],
                                 velocities=[float(v) for v in velocities],
                                 accelerations=[float(v) for v in accelerations])
    return JointTrajectory(joint_names=list(names), points=[point])


def values(message) -> list[float]:
    """Float64MultiArray data as a list."""
    return list(message.data)


def all_finite(sequence) -> bool:
    return all(math.isfinite(v) for v in sequence)


def diagnostics_of(recording: Recording, name_part: str) -> list[tuple[float, object]]:
    """(arrival time, DiagnosticStatus) of the statuses whose name contains `name_part`."""
    found = []
    for t, array in list(recording.items):
        for status in array.status:
            if name_part in status.name:
                found.append((t, status))
    return found


def key_values(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def counter(status, key: str) -> int:
    return int(key_values(status).get(key, "0"))


def wait_for_status(recording: Recording, name_part: str, condition: Callable[[object], bool], timeout: float,
                    what: str, since: float = 0.0, details: Callable[[], str] = str):
    """The first DiagnosticStatus (named like `name_part`, arrived after `since`) meeting `condition`."""

    def found():
        for t, status in diagnostics_of(recording, name_part):
            if t >= since and condition(status):
                return status
        return None

    def explain():
        statuses = [s for t, s in diagnostics_of(recording, name_part) if t >= since]
        last = f"last status: level {statuses[-1].level!r}, {statuses[-1].message!r}, {key_values(statuses[-1])}" \
            if statuses else "no status received"
        return f"{last}\n{details()}"

    return wait_until(found, timeout, what, explain, period=0.02)
