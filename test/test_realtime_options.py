"""Real-time options of the nodes (`ros.realtime`): SCHED_FIFO, CPU affinity, locked memory.

The policy is tested through `apply_realtime` with OS calls that refuse as an unprivileged
process would be refused (EPERM, ENOMEM); the real calls through real nodes (these tests run as
root, where SCHED_FIFO and mlockall are allowed, and a CPU that does not exist is refused even
so). ROS domains: this file's row of ros_helpers.DOMAINS.
"""

import errno
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rbf_controller.core.validation import ConfigError
from rbf_controller.ros.realtime import (OsCalls, RealtimeOptions, RealtimeRefused, apply_realtime, enforce)

from ros_helpers import domains_of, ros_env

DOMAIN = domains_of(__file__)

BIN = Path(sys.executable).parent
START_TIMEOUT = 30.0  # [s] for a node to build (imports, DDS) on a busy machine


class FakeOs:
    """OS calls that record what was asked and raise what a test tells them to."""

    def __init__(self, threads=(100, 101, 102), cpus=(0, 1), refuse=None):
        self.calls, self._threads, self._cpus, self._refuse = [], list(threads), set(cpus), refuse or {}
        self.affinity = set(cpus)

    def _maybe_refuse(self, name, tid=None):
        error = self._refuse.get(name)
        if isinstance(error, dict):
            error = error.get(tid)
        if error is not None:
            raise error

    def set_fifo(self, tid, priority):
        self._maybe_refuse("set_fifo", tid)
        self.calls.append(("set_fifo", tid, priority))

    def set_affinity(self, tid, cpus):
        self._maybe_refuse("set_affinity", tid)
        self.calls.append(("set_affinity", tid, tuple(cpus)))
        self.affinity = set(cpus) & self._cpus  # the kernel keeps the CPUs that exist

    def lock_all(self):
        self._maybe_refuse("lock_all")
        self.calls.append(("lock_all",))

    def os_calls(self) -> OsCalls:
        return OsCalls(threads=lambda: list(self._threads), set_fifo=self.set_fifo, set_affinity=self.set_affinity,
                       get_affinity=lambda tid: set(self.affinity), lock_all=self.lock_all,
                       limits=lambda: {"RLIMIT_RTPRIO": "0", "RLIMIT_MEMLOCK": "8192 KiB"})


def test_by_default_nothing_is_asked_of_the_os():
    fake = FakeOs(refuse={name: AssertionError(name) for name in ("set_fifo", "set_affinity", "lock_all")})
    report = apply_realtime(RealtimeOptions(), fake.os_calls())
    assert not report.refusals and fake.calls == []
    assert report.diagnostic_values() == {"realtime_scheduler": "SCHED_OTHER", "realtime_cpus": "all",
                                          "realtime_memory_locked": "false"}


def test_the_options_are_applied_to_every_thread_and_reported():
    fake = FakeOs()
    report = apply_realtime(RealtimeOptions(thread_priority=80, cpu_affinity=(1,), lock_memory=True), fake.os_calls())
    assert not report.refusals
    assert [c for c in fake.calls if c[0] == "set_fifo"] == [("set_fifo", tid, 80) for tid in (100, 101, 102)]
    assert [c for c in fake.calls if c[0] == "set_affinity"] == [("set_affinity", tid, (1,)) for tid in (100, 101, 102)]
    assert ("lock_all",) in fake.calls
    assert report.summary() == "real time: SCHED_FIFO 80, CPUs [1], memory locked"
    assert report.diagnostic_values() == {"realtime_scheduler": "SCHED_FIFO 80", "realtime_cpus": "1",
                                          "realtime_memory_locked": "true"}


def test_a_thread_that_ended_meanwhile_is_skipped():
    fake = FakeOs(refuse={"set_fifo": {101: ProcessLookupError(errno.ESRCH, "No such process")}})
    report = apply_realtime(RealtimeOptions(thread_priority=10), fake.os_calls())
    assert not report.refusals and report.priority == 10
    assert [c[1] for c in fake.calls] == [100, 102]


def test_a_refused_priority_stops_the_start_in_one_line_saying_what_to_change():
    fake = FakeOs(refuse={"set_fifo": PermissionError(errno.EPERM, "Operation not permitted")})
    report = apply_realtime(RealtimeOptions(thread_priority=80), fake.os_calls())
    assert report.priority == 0 and report.diagnostic_values()["realtime_scheduler"] == "SCHED_OTHER"
    with pytest.raises(RealtimeRefused) as refused:
        enforce(report, warn=lambda line: pytest.fail(f"warned instead of refusing: {line}"))
    message = str(refused.value)
    assert "\n" not in message
    assert message.startswith("thread_priority 80: sched_setscheduler refused (EPERM): run with CAP_SYS_NICE or "
                              "raise RLIMIT_RTPRIO (ulimit -r, now 0) to at least 80")
    assert "realtime_required:=false" in message


def test_refused_locked_memory_names_the_limit_to_raise():
    fake = FakeOs(refuse={"lock_all": OSError(errno.ENOMEM, "Cannot allocate memory")})
    report = apply_realtime(RealtimeOptions(lock_memory=True), fake.os_calls())
    assert not report.memory_locked
    assert report.refusal() == ("lock_memory: mlockall refused (ENOMEM): raise RLIMIT_MEMLOCK (ulimit -l, now "
                                "8192 KiB) or run with CAP_IPC_LOCK")


def test_with_realtime_not_required_a_refusal_is_a_warning_and_the_rest_applies():
    fake = FakeOs(refuse={"set_fifo": PermissionError(errno.EPERM, "Operation not permitted"),
                          "lock_all": OSError(errno.ENOMEM, "Cannot allocate memory")})
    options = RealtimeOptions(thread_priority=80, cpu_affinity=(1,), lock_memory=True, realtime_required=False)
    report = apply_realtime(options, fake.os_calls())
    warnings = []
    enforce(report, warn=warnings.append)  # does not raise: the node starts
    assert len(warnings) == 1 and "\n" not in warnings[0]
    assert "thread_priority 80: sched_setscheduler refused (EPERM)" in warnings[0]
    assert "lock_memory: mlockall refused (ENOMEM)" in warnings[0]
    assert "starting without it" in warnings[0]
    assert report.summary() == "real time: CPUs [1]"
    assert report.diagnostic_values()["realtime_refused"] == report.refusal()


def test_a_cpu_that_does_not_exist_is_refused_even_beside_one_that_does():
    # The kernel accepts [0, 64] on a 2-CPU machine and keeps CPU 0 only: read back, it is refused.
    fake = FakeOs(cpus=(0, 1))
    report = apply_realtime(RealtimeOptions(cpu_affinity=(0, 64)), fake.os_calls())
    assert report.refusal() == ("cpu_affinity [0, 64]: CPU(s) [64] do not exist here (running on [0]): name "
                                "CPUs this process may use: [0, 1] (nproc; taskset -p <pid>)")


@pytest.mark.parametrize("options, message", [
    (dict(thread_priority=100), "thread_priority = 100 is out of range; allowed: integers [0, 99]"),
    (dict(cpu_affinity=(-1,)), "cpu_affinity entry = -1 is out of range"),
    (dict(cpu_affinity=(1, 1)), "cpu_affinity = [1, 1] names a CPU twice"),
])
def test_bad_option_values_are_refused(options, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        RealtimeOptions(**options)


# -- real nodes -----------------------------------------------------------------------------------

def wait_for_line(log: Path, text: str, process: subprocess.Popen, timeout: float = START_TIMEOUT) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        output = log.read_text()
        if text in output:
            return output
        if process.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"no {text!r} in the node's output (exit code {process.poll()}):\n{log.read_text()}")


def thread_policies(pid: int) -> dict[int, tuple[int, int, set]]:
    """(scheduling policy, priority, affinity) of each thread of process `pid`."""
    found = {}
    for tid in map(int, os.listdir(f"/proc/{pid}/task")):
        try:
            found[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority, os.sched_getaffinity(tid))
        except ProcessLookupError:
            pass
    return found


def test_a_controller_started_with_the_options_runs_sched_fifo_pinned_and_locked(tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    domain_id = DOMAIN[0]
    log = tmp_path / "controller.log"
    with open(log, "w") as output:
        process = subprocess.Popen([str(BIN / "controller"), "--ros-args", "-p", "thread_priority:=10",
                                    "-p", "cpu_affinity:=[0]", "-p", "lock_memory:=true"],
                                   env=ros_env(domain_id), stdout=output, stderr=subprocess.STDOUT)
    context = rclpy.Context()
    try:
        wait_for_line(log, "real time: SCHED_FIFO 10, CPUs [0], memory locked", process)
        assert os.sched_getscheduler(process.pid) == os.SCHED_FIFO
        assert os.sched_getparam(process.pid).sched_priority == 10
        assert os.sched_getaffinity(process.pid) == {0}
        policies = thread_policies(process.pid)
        assert len(policies) > 1  # the middleware's threads too, not only the control thread
        assert all(p == (os.SCHED_FIFO, 10, {0}) for p in policies.values()), policies
        status = Path(f"/proc/{process.pid}/status").read_text()
        locked_kib = int(next(line for line in status.splitlines() if line.startswith("VmLck:")).split()[1])
        assert locked_kib > 10_000, status  # the interpreter, numpy, rclpy: tens of MiB resident for good
        print(f"controller: {len(policies)} threads SCHED_FIFO 10 on CPU 0, {locked_kib / 1024:.0f} MiB locked")

        received = []
        rclpy.init(context=context, domain_id=domain_id)
        node = rclpy.create_node("test_realtime_listener", context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        node.create_subscription(DiagnosticArray, "/diagnostics", received.append, 10)
        deadline = time.monotonic() + 15.0
        while not received and time.monotonic() < deadline and process.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
        assert received, f"no diagnostics from the controller:\n{log.read_text()}"
        values = {kv.key: kv.value for kv in received[0].status[0].values}
        assert (values["realtime_scheduler"], values["realtime_cpus"], values["realtime_memory_locked"]) == \
            ("SCHED_FIFO 10", "0", "true"), values
    finally:
        context.try_shutdown()
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)


def test_a_cpu_that_does_not_exist_stops_the_node_in_one_line():
    result = subprocess.run([str(BIN / "plant"), "--ros-args", "-p", "cpu_affinity:=[64]"], capture_output=True,
                            text=True, timeout=60, env=ros_env(DOMAIN[1]))
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if "refusing to start" in line]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "cpu_affinity [64]: sched_setaffinity refused (EINVAL): name CPUs this process may use" in lines[0]


def test_a_node_not_requiring_real_time_starts_without_the_refused_option(tmp_path):
    log = tmp_path / "reference.log"
    with open(log, "w") as output:
        process = subprocess.Popen([str(BIN / "reference"), "--ros-args", "-p", "cpu_affinity:=[64]",
                                    "-p", "realtime_required:=false", "-p", "duration:=1.0"],
                                   env=ros_env(DOMAIN[2]), stdout=output, stderr=subprocess.STDOUT)
    try:
        text = wait_for_line(log, "real time: none applied", process)
        warnings = [line for line in text.splitlines() if "WARN" in line]
        assert len(warnings) == 1, text
        assert "cpu_affinity [64]: sched_setaffinity refused (EINVAL)" in warnings[0]
        assert "starting without it" in warnings[0]
        time.sleep(0.5)
        assert process.poll() is None, text  # running
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)
