"""Real-time options of every node: SCHED_FIFO priority, CPU affinity, locked memory.

    controller --ros-args -p thread_priority:=80 -p cpu_affinity:=[1] -p lock_memory:=true

The options robotics users know from ros2_control's realtime_tools, as read-only ROS parameters
of every node of the package (`REALTIME_PARAMETERS`, declared and applied by `ros.runner` once
the node is built and before it spins):

- `thread_priority` (0 = off, 1..99): SCHED_FIFO at that priority (os.sched_setscheduler);
- `cpu_affinity` (CPU numbers; not given or [] = off): the CPUs the process may run on
  (os.sched_setaffinity);
- `lock_memory` (false = off): mlockall(MCL_CURRENT | MCL_FUTURE), so no page of the process is
  ever swapped out or faulted in on the hot path;
- `realtime_required` (default true): when the OS refuses an option asked for (no CAP_SYS_NICE,
  RLIMIT_RTPRIO, RLIMIT_MEMLOCK, a CPU that does not exist) the node refuses to start (exit 2)
  with one line saying what failed and what to change; with false that line is a warning and
  the node starts without the refused option.

Priority and affinity are set on every thread the process has at that moment, not only on the
control thread: the middleware's receive threads hand each JointState to the control thread, so
they are on the latency path too; threads started later (the controller's reference loader, if
not yet running) inherit them from their creator.

The policy (`apply_realtime`) is a plain function over `OsCalls`, so a test can make the OS
refuse; `LINUX` makes the real calls.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import errno
import os
import resource
import threading
from collections.abc import Callable, Iterable

from rbf_controller.core.validation import ConfigError, check_int
from rbf_controller.ros.parameters import Param, Parameter, declare_parameters

PRIORITY_LIMITS = dict(low=0, high=99)  # 0: off; 1..99: SCHED_FIFO priorities (sched_get_priority_max)
MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux

REALTIME_PARAMETERS = (
    Param("thread_priority", 0, "SCHED_FIFO priority of the node's threads; 0 = off (the default scheduler). "
          "Needs CAP_SYS_NICE or RLIMIT_RTPRIO (ulimit -r) at least this high",
          check=check_int, limits=PRIORITY_LIMITS, read_only=True),
    # A typed declaration: an empty list has no ROS type. Not given, it is unset: every CPU.
    Param("cpu_affinity", Parameter.Type.INTEGER_ARRAY, "CPUs the node may run on, e.g. [1]; not given or "
          "empty = off (every CPU)", constraints="each a CPU number of this machine (0 .. nproc - 1)",
          read_only=True),
    Param("lock_memory", False, "lock the node's memory in RAM (mlockall MCL_CURRENT | MCL_FUTURE): no page "
          "fault on the hot path. Needs CAP_IPC_LOCK or RLIMIT_MEMLOCK (ulimit -l) above the node's size",
          read_only=True),
    Param("realtime_required", True, "refuse to start when the OS refuses a real-time option asked for; "
          "false: log the refusal as a warning and start without it", read_only=True),
)


@dataclasses.dataclass(frozen=True)
class RealtimeOptions:
    """What a node was asked for (see the module docstring); all off by default."""

    thread_priority: int = 0
    cpu_affinity: tuple[int, ...] = ()
    lock_memory: bool = False
    realtime_required: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "thread_priority", check_int("thread_priority", self.thread_priority,
                                                              **PRIORITY_LIMITS))
        cpus = tuple(self.cpu_affinity or ())
        for cpu in cpus:
            check_int("cpu_affinity entry", cpu, low=0)
        if len(set(cpus)) != len(cpus):
            raise ConfigError(f"cpu_affinity = {list(cpus)} names a CPU twice")
        object.__setattr__(self, "cpu_affinity", tuple(int(cpu) for cpu in cpus))
        for name in ("lock_memory", "realtime_required"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} = {getattr(self, name)!r} is not a bool; allowed: true, false")

    @property
    def requested(self) -> bool:
        return bool(self.thread_priority or self.cpu_affinity or self.lock_memory)


@dataclasses.dataclass(frozen=True)
class OsCalls:
    """The OS calls `apply_realtime` makes (injected so a test can make them refuse with OSError).

    threads(): the ids of the process's threads, the calling one first; set_fifo(tid, priority);
    set_affinity(tid, cpus); get_affinity(tid): the CPUs a thread may run on (the kernel keeps
    the CPUs of a request that exist and drops the others: read back to tell); lock_all():
    mlockall(MCL_CURRENT | MCL_FUTURE); limits(): the current soft limits as text for the advice,
    by name (RLIMIT_RTPRIO, RLIMIT_MEMLOCK)."""

    threads: Callable[[], list[int]]
    set_fifo: Callable[[int, int], None]
    set_affinity: Callable[[int, Iterable[int]], None]
    get_affinity: Callable[[int], Iterable[int]]
    lock_all: Callable[[], None]
    limits: Callable[[], dict[str, str]]


def _threads() -> list[int]:
    own = threading.get_native_id()
    try:
        others = sorted(int(tid) for tid in os.listdir("/proc/self/task") if int(tid) != own)
    except OSError:
        others = []
    return [own, *others]


def _set_fifo(tid: int, priority: int) -> None:
    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))


def _lock_all() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))


def _limit_text(limit: int, unit: int = 1, suffix: str = "") -> str:
    soft, _ = resource.getrlimit(limit)
    return "unlimited" if soft == resource.RLIM_INFINITY else f"{soft // unit}{suffix}"


def _limits() -> dict[str, str]:
    return {"RLIMIT_RTPRIO": _limit_text(resource.RLIMIT_RTPRIO),
            "RLIMIT_MEMLOCK": _limit_text(resource.RLIMIT_MEMLOCK, 1024, " KiB")}


LINUX = OsCalls(threads=_threads, set_fifo=_set_fifo, set_affinity=os.sched_setaffinity,
                get_affinity=os.sched_getaffinity, lock_all=_lock_all, limits=_limits)


@dataclasses.dataclass(frozen=True)
class RealtimeReport:
    """What was applied: `priority` (SCHED_FIFO priority, 0 = default scheduler), `cpus` (the
    affinity set, () = every CPU), `memory_locked`; `refusals`: one text per refused option,
    saying what failed and what to change."""

    options: RealtimeOptions
    priority: int = 0
    cpus: tuple[int, ...] = ()
    memory_locked: bool = False
    refusals: tuple[str, ...] = ()

    def summary(self) -> str:
        """The log line of what was applied, e.g. `real time: SCHED_FIFO 80, CPUs [1], memory locked`."""
        parts = ([f"SCHED_FIFO {self.priority}"] if self.priority else []) \
            + ([f"CPUs {list(self.cpus)}"] if self.cpus else []) + (["memory locked"] if self.memory_locked else [])
        return "real time: " + (", ".join(parts) if parts else "none applied")

    def refusal(self) -> str:
        """The refusals in one line ("" when none)."""
        return "; ".join(self.refusals)

    def diagnostic_values(self) -> dict[str, str]:
        """Keys for a node's DiagnosticStatus."""
        values = {"realtime_scheduler": f"SCHED_FIFO {self.priority}" if self.priority else "SCHED_OTHER",
                  "realtime_cpus": ",".join(map(str, self.cpus)) if self.cpus else "all",
                  "realtime_memory_locked": "true" if self.memory_locked else "false"}
        if self.refusals:
            values["realtime_refused"] = self.refusal()
        return values


def _errno_name(error: OSError) -> str:
    return errno.errorcode.get(error.errno, str(error.errno)) if error.errno else type(error).__name__


def _on_every_thread(threads: list[int], call: Callable[[int], None]) -> None:
    """`call(tid)` for each thread, the calling one first: its refusal is the process's; a
    thread that ended meanwhile (ESRCH) is skipped."""
    for index, tid in enumerate(threads):
        try:
            call(tid)
        except ProcessLookupError:
            if index == 0:
                raise


def apply_realtime(options: RealtimeOptions, calls: OsCalls = LINUX) -> RealtimeReport:
    """Apply `options` through `calls`; what was applied and what was refused (never raises for
    a refusal: the caller decides with `options.realtime_required`, see `enforce`).

    Order: affinity, memory, priority, so the process is already on its CPUs and resident when
    it starts to preempt others.
    """
    if not options.requested:
        return RealtimeReport(options)
    refusals, cpus, locked, priority = [], (), False, 0
    threads = calls.threads()
    if options.cpu_affinity:
        requested = list(options.cpu_affinity)
        usable = sorted(calls.get_affinity(threads[0]))
        advice = f"name CPUs this process may use: {usable} (nproc; taskset -p <pid>)"
        try:
            _on_every_thread(threads, lambda tid: calls.set_affinity(tid, options.cpu_affinity))
        except (OSError, ValueError, OverflowError) as error:
            reason = _errno_name(error) if isinstance(error, OSError) else "invalid CPU number"
            if isinstance(error, OSError) and error.errno == errno.EPERM:
                advice = "run with CAP_SYS_NICE, or leave cpu_affinity unset"
            refusals.append(f"cpu_affinity {requested}: sched_setaffinity refused ({reason}): {advice}")
        else:
            cpus = tuple(sorted(calls.get_affinity(threads[0])))
            missing = sorted(set(requested) - set(cpus))
            if missing:  # accepted for the CPUs that exist, the others silently dropped
                refusals.append(f"cpu_affinity {requested}: CPU(s) {missing} do not exist here (running on "
                                f"{list(cpus)}): {advice}")
    if options.lock_memory:
        try:
            calls.lock_all()
            locked = True
        except OSError as error:
            limit = calls.limits().get("RLIMIT_MEMLOCK", "?")
            advice = f"raise RLIMIT_MEMLOCK (ulimit -l, now {limit}) or run with CAP_IPC_LOCK" \
                if error.errno in (errno.ENOMEM, errno.EAGAIN) else "run with CAP_IPC_LOCK or raise RLIMIT_MEMLOCK (ulimit -l)"
            refusals.append(f"lock_memory: mlockall refused ({_errno_name(error)}): {advice}")
    if options.thread_priority:
        try:
            _on_every_thread(threads, lambda tid: calls.set_fifo(tid, options.thread_priority))
            priority = options.thread_priority
        except OSError as error:
            limit = calls.limits().get("RLIMIT_RTPRIO", "?")
            advice = f"run with CAP_SYS_NICE or raise RLIMIT_RTPRIO (ulimit -r, now {limit}) to at least " \
                f"{options.thread_priority}"
            if error.errno != errno.EPERM:
                advice = "choose a priority in 1..99 (0 = off)"
            refusals.append(f"thread_priority {options.thread_priority}: sched_setscheduler refused "
                            f"({_errno_name(error)}): {advice}")
    return RealtimeReport(options, priority, cpus, locked, tuple(refusals))


class RealtimeRefused(Exception):
    """The OS refused a real-time option a node requires; the message is the one line to print."""


def enforce(report: RealtimeReport, warn: Callable[[str], None]) -> None:
    """RealtimeRefused when an option was refused and `realtime_required` is true; otherwise the
    refusal (if any) is handed to `warn`, and the node starts without that option."""
    if not report.refusals:
        return
    if report.options.realtime_required:
        raise RealtimeRefused(report.refusal() + " (or -p realtime_required:=false to start without it)")
    warn(report.refusal() + "; starting without it (realtime_required is false)")


def configure_realtime(node, calls: OsCalls = LINUX) -> RealtimeReport:
    """Declare `REALTIME_PARAMETERS` on `node`, apply them, and log what was applied (one line,
    only when something was asked for). ConfigError for a bad value; RealtimeRefused when the OS
    refused a required option. The report is also `node.realtime` (for its diagnostics)."""
    values = declare_parameters(node, REALTIME_PARAMETERS)
    options = RealtimeOptions(**{name: value for name, value in values.items() if value is not None})
    report = apply_realtime(options, calls)
    enforce(report, node.get_logger().warning)
    node.realtime = report
    if options.requested:
        node.get_logger().info(report.summary())
    return report


__all__ = ["REALTIME_PARAMETERS", "RealtimeOptions", "RealtimeReport", "RealtimeRefused", "OsCalls", "LINUX",
           "apply_realtime", "enforce", "configure_realtime"]
