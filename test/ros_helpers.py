"""Helpers for tests and benchmarks that run real nodes over real DDS, or need a small disk.

- `ros_env`: the environment of a ROS process: its own domain, discovery kept on this machine.
- `NodeProcess`: an executable of this package started as a subprocess in its own ROS domain,
  with discovery kept on this machine, its output going to a file (shown when a test fails), and
  killed when the test ends, whatever happens.
- `Probe`: the test's own rclpy node, in its own `Context` (so tests do not share DDS state),
  spun by a background thread. It records what arrives (with the monotonic time of arrival) and
  publishes what the test drives the node under test with. benchmarks/kill_matrix.py's probe is
  a subclass (a lean wait-set loop instead of the executor).
- `ros_context`: an rclpy context of its own in a domain, shut down after the block.
- `small_disk`: a tmpfs of a given size, for what a full disk does (test_recorder.py,
  benchmarks/recorder_faults.py).
- `DOMAINS`, `domains_of`: which ROS_DOMAIN_IDs each file may use.

ROS domains. Every file (test or benchmark) that starts ROS processes or contexts has its own
range of ROS_DOMAIN_IDs in `DOMAINS` (the file's name without .py -> range), and takes them from
there: `DOMAIN = domains_of(__file__)`, then `DOMAIN[0]`, `DOMAIN[1]`, ... (or a number written
inside its own range, as test_node_faults.py does). test/test_ros_domains.py fails when two rows
share a domain, when one lies outside 0-232, when a file that uses ROS has no row, or when a
domain number written in a file (`domain=`, `domain_id=`, `ROS_DOMAIN_ID`, `--domain-base`, the
first argument of ros_env, Probe, ...) is outside that file's range. To give a new file domains,
add a row with a free range; to give a file more, widen its row where nothing else lies.

Why this module lives in test/ and how both sides import it: pytest puts test/ on sys.path for
every test file (rootdir is the repository; test/ has no __init__.py), so tests import it as
`ros_helpers` with nothing else. A benchmark is run as `python benchmarks/x.py` (sys.path[0] is
benchmarks/); the few that use it add test/ once, next to the line through which they already
import the package from the checkout (`sys.path.insert(0, str(REPO / "test"))`, as
metrics_hostile.py does for test_bag_fuzz). The other way round (a module in benchmarks/) would
need a path entry in conftest.py for every test run, for helpers that are test instruments first.
Nothing here imports pytest, so a benchmark does not need it.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
PROCESS_TIMEOUT = 10.0  # [s] longest wait for a process to exit after a signal

#: ROS_DOMAIN_IDs per file (name without .py); see the module docstring.
DOMAINS: dict[str, range] = {
    # tests
    "test_node_faults": range(1, 31),
    "test_nodes": range(31, 40),
    "test_recorder": range(40, 60),
    "test_colcon": range(60, 61),
    "test_rclpy_internals": range(61, 62),
    "test_ros_parameters": range(62, 63),
    "test_tune": range(63, 64),
    "test_study": range(64, 65),
    "test_arm_nodes": range(65, 67),
    "test_qarm_recipes": range(67, 70),
    "test_joint_limits": range(70, 73),
    "test_qarm_driver": range(73, 80),
    "test_driver_modes": range(80, 88),
    "test_arm_study": range(88, 90),
    "test_realtime_options": range(91, 95),
    "test_hil_node": range(95, 98),
    "test_metrics_cli": range(112, 120),
    "test_probe_teardown": range(120, 121),
    # the study's default (`experiment --domain-base 100`, 12 trials): no test or benchmark meets
    # a study run by hand
    "experiment": range(100, 112),
    # benchmarks
    "reference_switch": range(121, 122),
    "kill_matrix": range(125, 130),
    "recorder_faults": range(140, 150),
    "realtime": range(150, 160),
    "hil_loop": range(90, 91),
    "lockstep_study": range(160, 200),
}


def domains_of(file: str) -> range:
    """The ROS_DOMAIN_IDs of the test or benchmark `file` (pass `__file__`)."""
    return DOMAINS[Path(file).stem]


def check_domain(domain: int) -> int:
    """`domain`, if some file's row in DOMAINS holds it."""
    assert any(domain in row for row in DOMAINS.values()), f"ROS_DOMAIN_ID {domain} is in no row of DOMAINS"
    return domain


def ros_env(domain: int, log_dir: Path | None = None) -> dict:
    """The environment of a ROS process of a test: its own domain, discovery on localhost,
    unbuffered Python output (a log read while the process runs is up to date), and its ROS logs
    in `log_dir` if given."""
    check_domain(domain)
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain)
    env["PYTHONUNBUFFERED"] = "1"
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    return env


class NodeProcess:
    """`name` (an executable in the venv's bin) with `parameters` as `-p key:=value`, after the
    `--params-file` `params_file` if given."""

    def __init__(self, name: str, domain: int, folder: Path, parameters: Sequence[str] = (),
                 params_file: Path | None = None) -> None:
        executable = BIN / name
        assert executable.exists(), f"{executable} is missing: install the package (bash scripts/setup.sh test)"
        command = [str(executable)]
        if parameters or params_file is not None:
            command.append("--ros-args")
            if params_file is not None:
                command += ["--params-file", str(params_file)]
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
        if not self._log.closed:  # after stop() the file is complete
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
    """The test's node, in its own context and domain, spun by a background thread.

    Teardown, and why in this order. close() stops the thread and joins it (bounded by
    JOIN_TIMEOUT; a thread still running is left with everything it uses, never freed under it:
    rclpy crashes when a node is destroyed while another thread waits on it), then frees the
    executor, the node and the context. Close a probe *before* stopping the node processes it
    talks to (`closed_first`, or a bench's close() that does so). The segfault seen in
    `Probe.close` -> `destroy_node` (a test teardown, a kill-matrix worker) was not the thread:
    reproduced (a probe recording a plant, the plant SIGKILLed, the probe closed at once, two busy
    processes beside: 2 crashes in ~160 rounds), the spin thread had been joined, and the core
    dump shows the main thread alone in rclpy: destroy_node of the context's last node deletes
    the DDS participant, whose shared-memory input channel, on release, locks the port's mutex
    in a shared segment (Fast DDS 2.14 SharedMemChannelResource::release) and faults there: the
    segment's state was left behind by the peer killed mid-write a few ms before. With the probe
    closed first and the plant killed after it, 300 rounds ran without a crash.

    Subclasses (the kill-matrix benchmark's lean probe) replace how the thread serves the node:
    `_prepare` makes what it waits on (here an executor), `_spin_once` waits once (at most
    SPIN_PERIOD), `_release` frees what `_prepare` made once the thread has stopped.
    """

    SPIN_PERIOD = 0.05  # [s] longest wait of the thread before it checks whether to stop
    JOIN_TIMEOUT = 5.0  # [s] longest wait in close() for the thread to stop

    def __init__(self, domain: int, name: str = "fault_probe") -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        check_domain(domain)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node(name, context=self.context)
            self._prepare()
        except Exception:
            self.context.try_shutdown()
            raise
        self._parameter_clients = {}  # node name -> AsyncParameterClient, made on first use
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"{name} spin", daemon=True)
        self._thread.start()

    def _prepare(self) -> None:
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _spin_once(self) -> None:
        self.executor.spin_once(timeout_sec=self.SPIN_PERIOD)

    def _release(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self._spin_once()
            except Exception:  # the context was shut down under us: the test is over
                if self._stop.is_set() or not self.context.ok():
                    return
                raise

    def __enter__(self) -> "Probe":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread, then free the executor, the node and the context, in that order
        (once: later calls do nothing)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=self.JOIN_TIMEOUT)
        if self._thread.is_alive():  # never free what a running wait still uses: leak it instead
            warnings.warn(f"{self._thread.name} still runs {self.JOIN_TIMEOUT:g} s after close(); its node and "
                          "context are left as they are", RuntimeWarning, stacklevel=2)
            return
        try:
            self._release()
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


@contextmanager
def closed_first(probe: Probe) -> Iterator[Probe]:
    """Close `probe` when the block ends, before the processes entered earlier in the same `with`
    are stopped: `with Probe(d) as probe, NodeProcess(...) as node, closed_first(probe):` (see
    Probe: its participant is deleted while its peers still run, not just after one was killed)."""
    try:
        yield probe
    finally:
        probe.close()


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


# -- contexts and disks ----------------------------------------------------------------------------

@contextmanager
def ros_context(domain: int):
    """An rclpy Context of its own on `domain`, shut down when the block ends."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


class DiskUnavailable(RuntimeError):
    """A tmpfs could not be mounted (needs root or CAP_SYS_ADMIN)."""


@contextmanager
def small_disk(mount_point: Path, size: str) -> Iterator[Path]:
    """A tmpfs of `size` (mount's syntax, e.g. 3m) at `mount_point`, unmounted after the block
    (lazily if still busy). Raises DiskUnavailable, with mount's reason, if it cannot be mounted:
    in a test that is a failure, not a skip, so the full-disk behaviour never goes untested unseen."""
    mount_point.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount_point)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        raise DiskUnavailable(f"cannot mount a {size} tmpfs at {mount_point} (needs root or CAP_SYS_ADMIN, as "
                              f"in CI): {mounted.stderr.strip() or mounted.returncode}")
    try:
        yield mount_point
    finally:
        if subprocess.run(["umount", str(mount_point)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mount_point)], capture_output=True)


# -- the README's commands -----------------------------------------------------------------------

# In place of the README's `sleep`: process start-up, discovery and at least 2.5 s of tracking.
# Discovery is usually done in a second, but a participant whose initial announcements were
# missed is found at the next periodic one, up to 3 s later (seen in CI: the recorder and the
# reference met the controller 3 s after it started, leaving 2.2 s of tracking out of 8).
README_SECONDS = 12


def readme_block(marker: str) -> str:
    """The bash block of README.md that follows `<!-- tested: marker -->`."""
    text = (REPO / "README.md").read_text()
    found = re.search(rf"<!-- tested: {re.escape(marker)} -->\s*```bash\n(.*?)```", text, re.S)
    assert found, f"README.md has no bash block marked 'tested: {marker}'"
    return found.group(1)


def readme_runnable(script: str, seconds: int = README_SECONDS) -> str:
    """A README block as it runs here: `.venv/bin/` and `config/` made absolute (the test runs in
    a temporary folder), `sleep N` shortened to `seconds`."""
    script = script.replace(".venv/bin/", f"{BIN}/").replace(" config/", f" {REPO / 'config'}/")
    return re.sub(r"\bsleep \d+", f"sleep {seconds}", script)


def run_script(script: str, folder: Path, domain: int, timeout: float = 90.0) -> subprocess.CompletedProcess:
    """Run `script` in bash in `folder`, in its own process group and ROS domain; its output in
    the result's stdout (also kept in folder/script.log while it runs)."""
    env = ros_env(domain, folder / "ros_log")
    log_path = folder / "script.log"
    # Its own process group, so a failed run leaves no node behind; output to a file, so that a
    # run that hangs still shows what it printed.
    with open(log_path, "w") as log:
        process = subprocess.Popen(["bash", "-c", script], cwd=folder, env=env, stdout=log,
                                   stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            left = subprocess.run(["ps", "-o", "pid,args", "--no-headers", "-g", str(process.pid)],
                                  capture_output=True, text=True).stdout
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            raise AssertionError(f"the README's commands did not finish within {timeout:g} s; still running:\n"
                                 f"{left}\n{log_path.read_text()[-6000:]}") from None
    return subprocess.CompletedProcess(process.args, process.returncode, log_path.read_text(), "")
