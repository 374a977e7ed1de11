"""Benchmark: the nodes in real time at 500 Hz, measured from outside over DDS, and the tail.

    .venv/bin/python benchmarks/realtime.py --cycles 1000000 --out OUT   # ≈ 33 min per condition
    .venv/bin/python benchmarks/realtime.py --cycles 5000 --anchor-cycles 2000 --out /tmp/rt  # a try
    .venv/bin/python benchmarks/realtime.py --conditions quiet-on --seconds 60 --no-recorder
    .venv/bin/python benchmarks/realtime.py --conditions load-on --load 3 \\
        --node-args controller="-p kernel:=imq"

With --cycles 1000000 and the defaults the whole run (four conditions of 2,000 s, each with
≈ 30 s to start and stop, and the anchor's two runs of 200 s) takes ≈ 2 h 25 min; without
--cycles or --seconds the window is 30,000 cycles (60 s), as before.

Run it as root (or with CAP_SYS_NICE and CAP_IPC_LOCK) for the real-time conditions: a node
refuses to start when the OS refuses an option (its log says what to change). Every process is
in its own ROS domain (--domain-id, default: its row of test/ros_helpers.DOMAINS, 150-159), discovery on this
machine only.

What runs, per condition (one after the other, each with fresh processes):
`plant` (real time, defaults), `controller` (kernel gaussian, one step per JointState),
`reference` (sine, published once as one latched trajectory covering warm-up + window + 10 s)
and, unless --no-recorder, `recorder` (joint_states, joint_pwm_cmd, controller_state into an
MCAP bag, deleted after the condition unless --keep-bags: ≈ 0.75 GB per 10⁶ cycles).
For 10⁶ cycles the trajectory is 2,013 s = 1,006,500 points, which the nodes take: the
reference node needs ≈ 13 s of CPU and 1 GiB at its peak to build and publish it (230 MiB kept
afterwards: the latched sample), the controller decodes it in ≈ 130 ms on its loader thread and
holds ≈ 120 MiB more for it (locked, with lock_memory). All of it happens before the first
command, so before the warm-up and the window (hence the --start-timeout of 120 s).

Conditions (--conditions, comma-separated; default all four, in this order):
- `quiet-off`: nothing else started; no real-time option (the nodes' defaults).
- `quiet-on`: the real-time options of the package's nodes (rbf_controller/ros/realtime.py,
  doc/nodes.md "Real-time options"): plant `-p thread_priority:=80 -p cpu_affinity:=[0]
  -p lock_memory:=true`, controller the same on CPU 1; reference and recorder at normal priority,
  any CPU, memory not locked.
- `load-off`, `load-on`: the same under a background load of --load K (default 2) busy
  processes, each `python -c "while True: pass"` (this interpreter; a CPython loop of
  bytecodes, no I/O, no system calls, little memory traffic), nice 0, SCHED_OTHER, no CPU
  affinity (the kernel may put them on any CPU). They start before the nodes and are stopped
  (SIGKILL) after the nodes, also on Ctrl-C, SIGTERM or an error; they die with this process
  (PR_SET_PDEATHSIG) if it is killed. On 2 CPUs, 2 of them want the whole machine.
The load average (1, 5, 15 min) is recorded before each condition: a loaded condition leaves it
high for the next (the kernel's 1-min average decays with a time constant of 1 min); so is the
number of user processes already under SCHED_FIFO/RR (another person's real-time nodes on a
shared machine compete with these at the same priority). "Quiet" means that this benchmark
starts nothing else; the load average says how quiet the machine was.
--node-args NODE=ARGS (repeatable; NODE one of plant, controller, reference, recorder) appends
ROS arguments to that node in every condition (the later of two `-p` of one name wins); the
header of each condition prints every node's arguments.

The anchor: `benchmarks/naive_timer_node.py`, a naive rclpy timer node (create_timer(0.002),
publishing a Float64MultiArray, rclpy.spin on the default SingleThreadedExecutor), run alone (no
package node), once at each load level of the conditions (quiet, and under the same --load K),
for --anchor-cycles (default 100,000 = 200 s; 0: no anchor), measured by the same monitor.

The monitor, in this process, records every `joint_states`, `joint_pwm_cmd` and
`controller_state` message (the anchor: `naive_timer`) with a lean wait-set loop (no executor):
time.monotonic_ns() when the message is taken, plus the middleware's source (publisher) and
reception timestamps, which do not depend on when this loop wakes up. Messages are taken as raw
CDR bytes and only the stamps it needs are read from them; everything goes into preallocated
numpy int64 arrays (40 bytes per message; 10⁶ cycles ≈ 120 MB for the three topics).

After a warm-up (--warmup [s], from the first command) it measures a window of --cycles control
cycles (N × 2 ms; or --seconds) and prints, asserting nothing (timing targets live in
benchmarks, not tests), with the targets beside the figures:

- the monitor's own health: messages per second per topic (must be ~500), gaps in the
  publishers' sequence numbers (messages it lost), and its pickup lag (take time − reception);
- command rate [Hz]; command period deviation |period − 2 ms| [µs] by arrival and by publisher
  stamp; the same for the plant's states; the gaps between published states;
- JointState → command latency: for each command, the time since the latest JointState, by
  monitor arrival and by publisher stamps (plant publishes the state → controller publishes the
  command: the control loop's reaction, free of the monitor's delay); the commands later than
  2 ms; and the same matched exactly, through `controller_state` (its first field is the stamp
  of the JointState the step answered): the reaction time per state, and the share of states
  whose command was published before the plant's next state;
- every distribution as p50, p99, p99.9, p99.99 and max (p99.99 means something from 10⁵
  samples on: below that it is one of the few largest values);
- the cycles on time from the plant's /diagnostics counters (`steps`, `on_time`, `missed_slot`,
  differenced between the first and the last of its 1 Hz diagnostics inside the window: all of
  the window but < 2 s at its edges, nothing outside it; a missed slot is a plant step that found
  no new command since the previous step), with the number of missed slots: 99.999 % over 10⁶
  cycles allows 10;
- steal time: the `steal` column of /proc/stat sampled every second of the window (time the
  hypervisor gave this virtual machine's CPUs to someone else), its total, the seconds that had
  any, and how many of the gaps > 3 ms between published states (the anchor: between its
  messages) start or end in such a second, and how many missed slots fall in one (the plant's
  counter per 1 Hz diagnostic, and an estimate from the streams: state intervals, by publisher
  stamps, with no command published in them), against the share of such seconds: a tail that
  sits in stolen seconds far above their share is the host's, not the loop's;
- CPU of each node (utime + stime from /proc/<pid>/stat over the window, % of one core) and its
  resident memory (VmRSS) every 10 s; the controller's compute time per step (its diagnostics).

For the anchor: its rate, |period − 2 ms| p50/p99/p99.9/max by arrival and by publisher stamp,
and its CPU.

Output in --out (default a temp dir): OUT/summary.md (the markdown table of all conditions and
the anchor, also printed at the end), OUT/<condition>.npz and OUT/anchor-<quiet|load>.npz (the
raw arrays: per topic, rows of [monotonic take time, source stamp, reception stamp (system
clock), publication sequence number, key (the JointState stamp; for controller_state the stamp
it answered)] [ns], and the derived latencies), OUT/realtime_histograms.png (log-count
histograms of the JointState → command latency by publisher stamps, the command and the state
period deviation, and the anchor's period deviation; one colour per condition), and
OUT/<condition>/ with the nodes' logs.

Targets: rate 500 ± 0.5 Hz; JointState → command latency p99 ≤ 300 µs by publisher stamps (max
reported); ≥ 99.999 % of cycles on time (real-time options on, quiet; the figure under load
beside it); controller and plant ≤ 10 % of a core each; RSS flat.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))  # ros_helpers (why there: its docstring)
from ros_helpers import domains_of, ros_env  # noqa: E402
from rbf_controller.study.node_trials import STOP_TIMEOUT, executable  # noqa: E402
from rbf_controller.study.node_trials import stop as stop_process  # noqa: E402

PERIOD_NS = 2_000_000  # the control period, 500 Hz
CLK_TCK = os.sysconf("SC_CLK_TCK")
NODES = ("plant", "controller", "reference", "recorder")
DEFAULT_CONDITIONS = ("quiet-off", "quiet-on", "load-off", "load-on")
# The package's real-time options (doc/nodes.md): the plant on CPU 0, the controller on CPU 1.
REALTIME_ARGUMENTS = {
    "plant": ["-p", "thread_priority:=80", "-p", "cpu_affinity:=[0]", "-p", "lock_memory:=true"],
    "controller": ["-p", "thread_priority:=80", "-p", "cpu_affinity:=[1]", "-p", "lock_memory:=true"],
}
ANCHOR_SCRIPT = Path(__file__).resolve().parent / "naive_timer_node.py"
ANCHOR_TOPIC = "naive_timer"
# One busy process of the background load. It dies with this process (PR_SET_PDEATHSIG = 1,
# SIGKILL), also if that one is killed by SIGKILL; Ctrl-C in a terminal kills it quietly.
BUSY_LOOP = """\
import ctypes, os, signal
ctypes.CDLL(None).prctl(1, signal.SIGKILL)
if os.getppid() != {parent}:
    os._exit(0)
signal.signal(signal.SIGINT, signal.SIG_DFL)
while True:
    pass
"""
COLUMNS = ("take_monotonic_ns", "source_ns", "received_ns", "sequence", "key_ns")


def cpu_ticks(pid: int) -> int:
    """utime + stime of process `pid` (all its threads) in clock ticks."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "; fields[0] is field 3 (state)
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc(5)


def rss_kib(pid: int) -> int:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    match = re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE)
    return int(match.group(1)) if match else 0


def steal_ticks() -> int:
    """Time the hypervisor ran something else while this machine's CPUs wanted to run, summed over
    CPUs, in clock ticks (the `steal` column of /proc/stat's `cpu` line, proc(5)); 0 where the
    kernel does not count it."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    return int(fields[8]) if len(fields) > 8 else 0


PERCENTILES = (50, 99, 99.9, 99.99)


def percentiles_us(values_ns: np.ndarray) -> dict[str, float]:
    """{'p50', 'p99', 'p99.9', 'p99.99', 'max', 'n'} of `values_ns` [ns] in µs (NaN when empty)."""
    if values_ns.size == 0:
        return {**{f"p{p:g}": float("nan") for p in PERCENTILES}, "max": float("nan"), "n": 0}
    values = np.percentile(values_ns, PERCENTILES) / 1e3
    return {**{f"p{p:g}": float(v) for p, v in zip(PERCENTILES, values)},
            "max": float(values_ns.max()) / 1e3, "n": int(values_ns.size)}


def stats_us(values_ns: np.ndarray) -> str:
    s = percentiles_us(values_ns)
    if not s["n"]:
        return "n/a"
    return (f"p50 {s['p50']:8.1f}  p99 {s['p99']:8.1f}  p99.9 {s['p99.9']:8.1f}  p99.99 {s['p99.99']:8.1f}  "
            f"max {s['max']:8.1f}")


def rate_hz(times_ns: np.ndarray) -> float:
    return (len(times_ns) - 1) / ((times_ns[-1] - times_ns[0]) / 1e9) if len(times_ns) > 1 else float("nan")


# -- reading the stamps out of the CDR bytes (XCDR1 little endian, as rmw_fastrtps writes them) ----

_INT32_UINT32 = struct.Struct("<iI")
_UINT32 = struct.Struct("<I")
_DOUBLE = struct.Struct("<d")


def header_stamp_ns(raw: bytes) -> int:
    """A message whose first field is a std_msgs/Header (JointState): its stamp [ns]."""
    sec, nanosec = _INT32_UINT32.unpack_from(raw, 4)
    return sec * 1_000_000_000 + nanosec


def first_value_ns(raw: bytes) -> int:
    """A std_msgs/Float64MultiArray: data[0] [s] as ns (0 when data is empty).

    CDR after the 4-byte encapsulation header, aligned from there: layout.dim (uint32 count, then
    per dimension a string: uint32 length with the NUL, bytes, and uint32 size, uint32 stride),
    layout.data_offset (uint32), data (uint32 count, then float64 aligned to 8)."""
    offset = 8
    (dims,) = _UINT32.unpack_from(raw, 4)
    for _ in range(dims):
        (length,) = _UINT32.unpack_from(raw, offset)
        offset += 4 + length
        offset = 4 + ((offset - 4 + 3) & ~3)
        offset += 8
    offset += 4
    (count,) = _UINT32.unpack_from(raw, offset)
    if not count:
        return 0
    offset = 4 + ((offset + 4 - 4 + 7) & ~7)
    return int(round(_DOUBLE.unpack_from(raw, offset)[0] * 1e9))


def _check_cdr_readers() -> None:
    """The two readers against rclpy's serializer (the middleware's own bytes): SystemExit if this
    middleware writes them otherwise."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    state = JointState()
    state.header.stamp.sec, state.header.stamp.nanosec = 1_797_000_000, 123_456_789
    answer = Float64MultiArray(data=[1_797_000_000.123456, 2.0])
    answer.layout.dim = [MultiArrayDimension(label="s,e", size=2, stride=2), MultiArrayDimension(label="x")]
    if header_stamp_ns(serialize_message(state)) != 1_797_000_000_123_456_789 or \
            first_value_ns(serialize_message(answer)) != int(round(1_797_000_000.123456 * 1e9)):
        raise SystemExit("this middleware's CDR differs from what the monitor reads; fix header_stamp_ns / "
                         "first_value_ns in benchmarks/realtime.py")


# -- the monitor --------------------------------------------------------------------------------

class Monitor:
    """Raw subscriptions to `topics` ({name: (message type, key reader or None)}) and to
    /diagnostics, served by a lean loop on rclpy's wait set; per topic a preallocated (capacity, 5)
    int64 array of COLUMNS, filled while `recording`; messages beyond the capacity are counted
    in `overflow` (not kept)."""

    def __init__(self, domain_id: int, reliability: str, topics: dict, capacity: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions

        from rbf_controller.ros.rclpy_internals import SubscriptionWaitSet, take

        self._take = take
        self.context = rclpy.Context()
        # Python's own handlers stay: Ctrl-C is a KeyboardInterrupt here, and the finally blocks run.
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("realtime_benchmark_monitor", context=self.context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                         reliability=ReliabilityPolicy.RELIABLE if reliability == "reliable"
                         else ReliabilityPolicy.BEST_EFFORT)
        callback = lambda *_: None  # noqa: E731  (messages are taken by the loop below)
        self.names = list(topics)
        self.subscriptions = [self.node.create_subscription(message_type, name, callback, qos, raw=True)
                              for name, (message_type, _) in topics.items()]
        self.subscriptions.append(self.node.create_subscription(DiagnosticArray, "/diagnostics", callback, 50))
        self._keys = [key for _, key in topics.values()]
        self.data = {name: np.zeros((capacity, len(COLUMNS)), dtype=np.int64) for name in self.names}
        self.count = {name: 0 for name in self.names}  # rows filled
        self.seen = {name: 0 for name in self.names}  # messages taken, recorded or not
        self.overflow = {name: 0 for name in self.names}
        self.capacity = capacity
        self.diagnostics: list[tuple[int, str, dict]] = []  # (monotonic ns, status name, values)
        self._wait_set = SubscriptionWaitSet(len(self.subscriptions), self.context)
        self.recording = True
        self.clock_offset_ns = time.time_ns() - time.monotonic_ns()  # system − monotonic

    def spin_until(self, deadline_ns: int, stop_condition=None) -> None:
        subscriptions = self.subscriptions
        wait_set = self._wait_set
        monotonic_ns = time.monotonic_ns
        while True:
            now = monotonic_ns()
            if now >= deadline_ns or (stop_condition is not None and stop_condition()):
                return
            for index in wait_set.wait(subscriptions, min(deadline_ns - now, 100_000_000)):
                self._take_all(index)

    def _take_all(self, index: int) -> None:
        subscription = self.subscriptions[index]
        if index == len(self.names):
            while (taken := self._take(subscription)) is not None:
                now = time.monotonic_ns()
                for status in taken[0].status:
                    self.diagnostics.append((now, status.name, {kv.key: kv.value for kv in status.values}))
            return
        name, key = self.names[index], self._keys[index]
        rows = self.data[name]
        while (taken := self._take(subscription)) is not None:
            now = time.monotonic_ns()
            self.seen[name] += 1
            if not self.recording:
                continue
            row = self.count[name]
            if row >= self.capacity:
                self.overflow[name] += 1
                continue
            raw, info = taken
            rows[row] = (now, info["source_timestamp"], info["received_timestamp"],
                         info["publication_sequence_number"] or 0, key(raw) if key is not None else 0)
            self.count[name] = row + 1

    def arrays(self, name: str, start_ns: int, end_ns: int) -> np.ndarray:
        """The rows of `name` taken in [start_ns, end_ns) (monotonic), a copy."""
        data = self.data[name][:self.count[name]]
        return data[(data[:, 0] >= start_ns) & (data[:, 0] < end_ns)].copy()

    def last_diagnostics(self, name_part: str, before_ns: int) -> dict | None:
        found = [values for t, name, values in self.diagnostics if name_part in name and t <= before_ns]
        return found[-1] if found else None

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


# -- processes ----------------------------------------------------------------------------------

def start_node(name: str, arguments: list[str], env: dict, logs: Path) -> tuple[subprocess.Popen, Path]:
    log_path = logs / f"{name}.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen([executable(name), "--ros-args", *arguments], stdout=log,
                                   stderr=subprocess.STDOUT, env=env)
    return process, log_path


def wait_for_recorder(recorder: tuple[subprocess.Popen, Path], topics, deadline_ns: int) -> None:
    """Wait until the recorder's log says it matched a publisher on each of `topics`."""
    process, log_path = recorder
    while not all(f"matched on /{topic}" in log_path.read_text() for topic in topics):
        if process.poll() is not None or time.monotonic_ns() > deadline_ns:
            raise SystemExit(f"the recorder did not match {', '.join(topics)}: "
                             + " | ".join(log_path.read_text().splitlines()[-3:]))
        time.sleep(0.05)


class BackgroundLoad:
    """`count` busy processes (BUSY_LOOP) from `start()` to `stop()`; a context manager."""

    def __init__(self, count: int):
        self.count = count
        self.processes: list[subprocess.Popen] = []

    def start(self) -> "BackgroundLoad":
        code = BUSY_LOOP.format(parent=os.getpid())
        for _ in range(self.count):
            self.processes.append(subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        return self

    def stop(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                process.kill()
        for process in self.processes:
            process.wait()

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.processes]

    def __enter__(self) -> "BackgroundLoad":
        return self.start()

    def __exit__(self, *_) -> None:
        self.stop()


@dataclasses.dataclass(frozen=True)
class Condition:
    name: str
    load: int  # busy processes
    realtime: bool  # the package's real-time options on the plant and the controller

    @staticmethod
    def parse(name: str, load: int) -> "Condition":
        match = re.fullmatch(r"(quiet|load)-(off|on)", name)
        if not match:
            raise SystemExit(f"unknown condition {name!r}; choose from {', '.join(DEFAULT_CONDITIONS)}")
        return Condition(name, load if match.group(1) == "load" else 0, match.group(2) == "on")

    @property
    def load_label(self) -> str:
        return "quiet" if self.load == 0 else f"load {self.load}"


def realtime_processes(exclude: set[int] = frozenset()) -> list[str]:
    """User processes (not kernel threads) with any thread under SCHED_FIFO or SCHED_RR, as
    'pid name FIFO prio': on a shared machine another worker's real-time nodes compete with these."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in exclude:
            continue
        try:
            for task in (entry / "task").iterdir():
                text = (task / "stat").read_text()
                fields = text[text.rindex(")") + 2:].split()  # fields[0] is field 3 of proc(5)
                ppid, priority, policy = int(fields[1]), int(fields[37]), int(fields[38])  # fields 4, 40, 41
                if policy in (1, 2) and ppid != 2 and int(entry.name) != 2:
                    name = text[text.index("(") + 1:text.rindex(")")]
                    found.append(f"{entry.name} {name} {'FIFO' if policy == 1 else 'RR'} {priority}")
                    break
        except (OSError, ValueError, IndexError):
            continue
    return found


def loadavg_text() -> str:
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def with_window(monitor: Monitor, processes: dict[str, subprocess.Popen], extra_pids: dict[str, int],
                window_ns: int, progress: str) -> dict:
    """Measure a window of `window_ns` from now: CPU and RSS of each process, printing a progress
    line every 5 min. Returns the window's bounds and the per-process figures."""
    pids = {name: p.pid for name, p in processes.items()}
    pids.update(extra_pids)
    pids["monitor (this process)"] = os.getpid()
    window_start = time.monotonic_ns()
    cpu_start = {name: cpu_ticks(pid) for name, pid in pids.items()}
    rss_series = {name: [rss_kib(pid)] for name, pid in pids.items()}
    window_end = window_start + window_ns
    # Steal time each second, to tell a stall of the whole (virtual) machine from one of the loop.
    steal_times, steal_series = [window_start], [steal_ticks()]
    next_sample = window_start + 1_000_000_000
    next_progress = window_start + 300_000_000_000
    while True:
        monitor.spin_until(min(next_sample, window_end))
        now = time.monotonic_ns()
        if now >= window_end:
            break
        steal_times.append(now)
        steal_series.append(steal_ticks())
        if len(steal_times) % 10 == 1:
            for name, pid in pids.items():
                rss_series[name].append(rss_kib(pid))
        next_sample += 1_000_000_000
        if now >= next_progress:
            print(f"  ... {progress}: {(now - window_start) / 1e9:.0f} of {window_ns / 1e9:.0f} s, "
                  + ", ".join(f"{n} {monitor.seen[n]}" for n in monitor.names)
                  + (f"; overflow {monitor.overflow}" if any(monitor.overflow.values()) else ""), flush=True)
            next_progress += 300_000_000_000
        dead = [n for n, p in processes.items() if p.poll() is not None]
        if dead:
            raise SystemExit(f"{', '.join(dead)} exited during the window")
    window_end = time.monotonic_ns()
    seconds = (window_end - window_start) / 1e9
    cpu = {name: 100 * (cpu_ticks(pid) - cpu_start[name]) / CLK_TCK / seconds for name, pid in pids.items()}
    for name, pid in pids.items():
        rss_series[name].append(rss_kib(pid))
    steal_times.append(window_end)
    steal_series.append(steal_ticks())
    return dict(start=window_start, end=window_end, seconds=seconds, cpu=cpu, rss=rss_series,
                steal_times=np.array(steal_times, dtype=np.int64), steal_ticks=np.array(steal_series, dtype=np.int64))


def capacity_for(window_ns: int, warmup_s: float) -> int:
    """Rows per topic: the window, the warm-up and 20 s more at 500 Hz, plus 5 %."""
    return int(1.05 * (window_ns / PERIOD_NS + (warmup_s + 20.0) * 500))


# -- one condition ------------------------------------------------------------------------------

def node_arguments(condition: Condition, args, reference_duration: float, bag: Path | None) -> dict[str, list[str]]:
    specs = {
        "plant": [],
        "controller": ["-p", "kernel:=gaussian"],
        "reference": ["-p", "shape:=sine", "-p", f"duration:={reference_duration:g}"],
    }
    if bag is not None:
        specs["recorder"] = ["-p", "topics:=[joint_states,joint_pwm_cmd,controller_state]", "-p", f"output:={bag}"]
    if condition.realtime:
        for name, extra in REALTIME_ARGUMENTS.items():
            specs[name] += extra
    for name, extra in args.node_args:
        if name in specs:
            specs[name] += extra
    return specs


def run_condition(condition: Condition, args, out: Path, env: dict) -> dict:
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    logs = out / condition.name
    logs.mkdir(parents=True, exist_ok=True)
    bag = None if args.no_recorder else logs / "bag"
    if bag is not None and bag.exists():
        shutil.rmtree(bag)
    window_ns = args.window_ns
    reference_duration = args.reference_duration or max(70.0, window_ns / 1e9 + args.warmup + 10.0)
    specs = node_arguments(condition, args, reference_duration, bag)
    loadavg = loadavg_text()
    print(f"\n=== condition {condition.name}: {condition.load_label}, real-time options "
          f"{'on' if condition.realtime else 'off'}; load average before (1, 5, 15 min) {loadavg} ===")
    others = realtime_processes()
    print(f"  real-time processes already running on this machine: {len(others)}"
          + (f" ({'; '.join(others[:6])}{' ...' if len(others) > 6 else ''})" if others else ""))
    if condition.load:
        print(f"  background load: {condition.load} × `{Path(sys.executable).name} -c \"while True: pass\"` "
              "(nice 0, SCHED_OTHER, any CPU)")
    for name, arguments in specs.items():
        print(f"  {name:10s} " + (f"--ros-args {shlex.join(arguments)}" if arguments else "(no arguments: its defaults)"))
    print(f"  window {window_ns / PERIOD_NS:.0f} cycles = {window_ns / 1e9:g} s after {args.warmup:g} s warm-up; "
          f"reference trajectory {reference_duration:g} s; logs in {logs}", flush=True)

    topics = {"joint_states": (JointState, header_stamp_ns), "joint_pwm_cmd": (Float64MultiArray, None),
              "controller_state": (Float64MultiArray, first_value_ns)}
    processes: dict[str, tuple[subprocess.Popen, Path]] = {}
    codes: dict[str, object] = {}
    load = BackgroundLoad(condition.load)
    monitor = None
    try:
        load.start()
        monitor = Monitor(args.domain_id, args.monitor_qos, topics, capacity_for(window_ns, args.warmup))
        started = time.monotonic_ns()
        # The reference last, once the recorder has matched every topic: the controller commands
        # only once it has a reference, so the bag holds every command from the first (its count
        # can then be set against the controller's `steps`).
        for name, arguments in specs.items():
            if name != "reference":
                processes[name] = start_node(name, arguments, env, logs)
        if bag is not None:
            wait_for_recorder(processes["recorder"], ("joint_states", "joint_pwm_cmd", "controller_state"),
                              started + int(args.start_timeout * 1e9))
        processes["reference"] = start_node("reference", specs["reference"], env, logs)
        # Wait for commands to flow (the controller needs the reference), then warm up.
        monitor.spin_until(started + int(args.start_timeout * 1e9),
                           lambda: monitor.seen["joint_pwm_cmd"] > 0
                           or any(p.poll() is not None for p, _ in processes.values()))
        dead = {n: p.returncode for n, (p, _) in processes.items() if p.poll() is not None}
        if dead or not monitor.seen["joint_pwm_cmd"]:
            for name in dead:
                print(f"  {name} log: " + " | ".join(processes[name][1].read_text().splitlines()[-3:]))
            raise SystemExit((f"a node exited before the first command: {dead}" if dead else
                              f"no commands within {args.start_timeout:g} s") + f" (logs in {logs})")
        print(f"  first command {(time.monotonic_ns() - started) / 1e9:.1f} s after start", flush=True)
        monitor.spin_until(time.monotonic_ns() + int(args.warmup * 1e9))
        # Rows from here on (a little before the window: the latest state before its first command).
        for name in monitor.names:
            monitor.count[name] = 0
        monitor.spin_until(time.monotonic_ns() + 100_000_000)
        window = with_window(monitor, {n: p for n, (p, _) in processes.items()},
                             {f"load {i + 1}": pid for i, pid in enumerate(load.pids)}, window_ns, condition.name)
        monitor.recording = False
        # The plant's 1 Hz counters published inside the window, first and last: they cover all of
        # it but < 2 s at its edges, and nothing outside it (the warm-up, the stop).
        inside = [(t, v) for t, n, v in monitor.diagnostics if "simulated joint" in n and window["start"] <= t <= window["end"]]
        plant_start, plant_end = (inside[0][1], inside[-1][1]) if len(inside) >= 2 else (None, None)
        plant_missed = np.array([(t, int(v["missed_slot"])) for t, v in inside], dtype=np.int64).reshape(-1, 2)
        controller_diagnostics = [v for t, n, v in monitor.diagnostics
                                  if "rbf controller" in n and window["start"] <= t <= window["end"]]
        realtime_diagnostics = {part: monitor.last_diagnostics(part, window["end"]) or {}
                                for part in ("simulated joint", "rbf controller")}
    finally:
        for name in ("reference", "controller", "plant", "recorder"):
            if name in processes:
                code = stop_process(processes[name][0])
                codes[name] = f"killed after {STOP_TIMEOUT:g} s" if code is None else code
        load.stop()
        if monitor is not None:
            monitor.close()

    result = dict(condition=condition, loadavg=loadavg, other_realtime=len(others), specs=specs, window=window, codes=codes,
                  overflow=dict(monitor.overflow), clock_offset_ns=monitor.clock_offset_ns,
                  states=monitor.arrays("joint_states", window["start"], window["end"]),
                  commands=monitor.arrays("joint_pwm_cmd", window["start"], window["end"]),
                  answers=monitor.arrays("controller_state", window["start"], window["end"]),
                  # the latest state before the window's first command
                  states_before=monitor.arrays("joint_states", window["start"] - 50_000_000, window["start"]),
                  plant_start=plant_start, plant_end=plant_end, plant_missed=plant_missed, controller_diagnostics=controller_diagnostics,
                  realtime_diagnostics=realtime_diagnostics,
                  exit_lines={name: [line for line in path.read_text().splitlines() if "stopping:" in line][-1:]
                              for name, (_, path) in processes.items()},
                  recorder_lines=[] if bag is None else
                  [line for line in processes["recorder"][1].read_text().splitlines()
                   if "wrote" in line or "closed" in line or "messages" in line][-3:])
    del monitor
    if bag is not None:
        size = sum(f.stat().st_size for f in bag.rglob("*") if f.is_file()) if bag.exists() else 0
        result["bag_mib"] = size / 2**20
        result["kept_bag"] = args.keep_bags
        if not args.keep_bags and bag.exists():
            shutil.rmtree(bag)
    return result


def latest_before(earlier_ns: np.ndarray, later_ns: np.ndarray) -> np.ndarray:
    """For each of `later_ns`, the time since the latest of `earlier_ns` at or before it (those
    with none are left out)."""
    earlier_ns = np.sort(earlier_ns)
    latest = np.searchsorted(earlier_ns, later_ns, side="right") - 1
    valid = latest >= 0
    return later_ns[valid] - earlier_ns[latest[valid]]


def steal_coincidence(window: dict, states: np.ndarray, commands: np.ndarray | None = None,
                      plant_missed: np.ndarray | None = None) -> dict:
    """Steal time over the window, and how many of the gaps > 3 ms between published states and
    of the missed slots fell in a second (of the 1 s samples of /proc/stat) in which the
    hypervisor stole time, against the share of such seconds: far above that share, the tail is
    the host's, not the loop's. A missed slot is estimated from the streams as a state interval
    (by publisher stamps) in which no command was published; the plant's counters say how many
    there were, once a second: `plant_missed` is (n, 2) [monotonic receipt time [ns], missed_slot
    counter] of its diagnostics, and a second's count is attributed to steal if the second of
    /proc/stat at either end of it had any."""
    stolen = np.diff(window["steal_ticks"])  # per interval; the window's start and end are samples
    seconds_with_steal = stolen > 0

    def in_stolen_second(times):
        where = np.clip(np.searchsorted(window["steal_times"], times, side="right") - 1, 0, len(stolen) - 1)
        return seconds_with_steal[where]

    periods = np.diff(states[:, 1]) if len(states) > 1 else np.zeros(0, dtype=np.int64)
    gap_end = states[1:, 0][periods > 3_000_000]  # arrival of the state after the gap (monotonic)
    gap_start = gap_end - periods[periods > 3_000_000]
    # a gap counts if the second holding its start or its end had steal
    gaps_in_steal = in_stolen_second(gap_start) | in_stolen_second(gap_end)
    figures = dict(steal_s=float(stolen.sum()) / CLK_TCK, steal_max_ms=1e3 * float(stolen.max(initial=0)) / CLK_TCK,
                   intervals=len(stolen), intervals_with_steal=int(seconds_with_steal.sum()),
                   gaps=len(gap_end), gaps_in_steal=int(gaps_in_steal.sum()))
    if commands is not None and len(states) > 1:
        published_before = np.searchsorted(np.sort(commands[:, 1]), states[:, 1])
        missed_at = states[1:, 0][np.diff(published_before) == 0]
        figures.update(missed_estimate=len(missed_at), missed_in_steal=int(in_stolen_second(missed_at).sum()))
    if plant_missed is not None and len(plant_missed) > 1:
        per_interval = np.diff(plant_missed[:, 1])
        touches_steal = in_stolen_second(plant_missed[:-1, 0]) | in_stolen_second(plant_missed[1:, 0])
        figures.update(counted_missed=int(per_interval.sum()), counted_in_steal=int(per_interval[touches_steal].sum()),
                       counted_intervals=len(per_interval), counted_intervals_with_steal=int(touches_steal.sum()))
    return figures


def steal_text(steal: dict) -> str:
    share = 100 * steal["intervals_with_steal"] / max(steal["intervals"], 1)
    return (f"{steal['steal_s']:.2f} s in the window, in {steal['intervals_with_steal']} of its {steal['intervals']} "
            f"seconds ({share:.1f} %), at most {steal['steal_max_ms']:.0f} ms in one second; gaps > 3 ms starting "
            f"or ending in such a second: {steal['gaps_in_steal']} of {steal['gaps']}"
            + ("" if "missed_estimate" not in steal else
               f"; missed slots (estimated from the streams) in such a second: {steal['missed_in_steal']} of "
               f"{steal['missed_estimate']}")
            + ("" if "counted_missed" not in steal else
               f"; missed slots the plant counted in its 1 Hz intervals touching such a second: "
               f"{steal['counted_in_steal']} of {steal['counted_missed']} ({steal['counted_intervals_with_steal']} of "
               f"{steal['counted_intervals']} intervals)"))


def analyse_condition(result: dict) -> dict:
    """The figures of one condition (also kept in `result`), printed as they are computed."""
    window, states, commands, answers = result["window"], result["states"], result["commands"], result["answers"]
    seconds = window["seconds"]
    figures: dict = {}
    result["figures"] = figures
    print(f"\n--- {result['condition'].name}: window {seconds:.2f} s; exit codes after SIGINT: "
          + ", ".join(f"{n} {c}" for n, c in result["codes"].items()))

    print("monitor (does it keep up?)")
    for name, data in (("joint_states", states), ("joint_pwm_cmd", commands), ("controller_state", answers)):
        sequence = data[:, 3]
        gaps = int(np.sum(np.clip(np.diff(sequence) - 1, 0, None))) if len(sequence) > 1 else 0
        # reception stamps are system time: moved onto the monotonic clock by the offset of the two
        lag = data[:, 0] - (data[:, 2] - result["clock_offset_ns"])
        figures[f"lost_{name}"] = gaps
        print(f"  {name:16s} {len(data):8d} messages = {len(data) / seconds:7.1f} /s (needs ~500); lost (sequence "
              f"gaps): {gaps}; pickup lag after reception [µs]: {stats_us(lag)}")
    if any(result["overflow"].values()):
        print(f"  not kept (beyond the preallocated rows): {result['overflow']}")

    if len(commands) < 2 or len(states) < 2:
        print("  too few messages in the window for any figure")
        return figures
    command_deviation = np.abs(np.diff(commands[:, 1]) - PERIOD_NS)
    state_deviation = np.abs(np.diff(states[:, 1]) - PERIOD_NS)
    figures.update(rate=rate_hz(commands[:, 0]), command_deviation=command_deviation,
                   state_deviation=state_deviation)
    print("command stream (joint_pwm_cmd)")
    print(f"  rate, monitor arrival times      {figures['rate']:10.3f} Hz    target 500 ± 0.5 Hz")
    print(f"  rate, publisher timestamps       {rate_hz(np.sort(commands[:, 1])):10.3f} Hz")
    print(f"  |period − 2 ms|, arrival [µs]     {stats_us(np.abs(np.diff(commands[:, 0]) - PERIOD_NS))}")
    print(f"  |period − 2 ms|, published [µs]   {stats_us(command_deviation)}")
    print("state stream (joint_states, the plant's clock)")
    print(f"  rate, monitor arrival times      {rate_hz(states[:, 0]):10.3f} Hz")
    print(f"  |period − 2 ms|, arrival [µs]     {stats_us(np.abs(np.diff(states[:, 0]) - PERIOD_NS))}")
    print(f"  |period − 2 ms|, published [µs]   {stats_us(state_deviation)}")
    periods = np.diff(states[:, 1])
    print("  gaps between published states: " + ", ".join(
        f"> {limit} ms: {int(np.sum(periods > limit * 1_000_000))}" for limit in (3, 5, 10, 20, 50))
        + f"; sum of the excess over 2 ms in gaps > 3 ms: "
          f"{np.sum(periods[periods > 3_000_000] - PERIOD_NS) / 1e6:.1f} ms")
    figures["steal"] = steal_coincidence(window, states, commands, result.get("plant_missed"))
    print(f"  steal time (/proc/stat, all CPUs): {steal_text(figures['steal'])}")

    # -- latency: for each command, the time since the latest JointState (from just before the window)
    before = result["states_before"]
    all_states = np.concatenate([before, states]) if len(before) else states
    by_arrival = latest_before(all_states[:, 0], commands[:, 0])
    by_source = latest_before(all_states[:, 1], commands[:, 1])
    figures.update(latency=by_source, latency_by_arrival=by_arrival,
                   late_by_source=int(np.sum(by_source > PERIOD_NS)), late_by_arrival=int(np.sum(by_arrival > PERIOD_NS)))
    print("JointState → command latency (time since the latest JointState)")
    print(f"  monitor arrival times [µs]       {stats_us(by_arrival)}")
    print(f"  publisher timestamps [µs]        {stats_us(by_source)}    target p99 ≤ 300 µs "
          "(plant publish → controller publish)")
    print(f"  commands later than 2 ms after the latest state: {figures['late_by_source']} of {len(by_source)} by "
          f"publisher stamps, {figures['late_by_arrival']} by arrival")

    # -- the same, matched exactly: controller_state carries the stamp of the state it answered
    order = np.argsort(states[:, 4], kind="stable")
    stamps, published = states[order, 4], states[order, 1]
    if len(stamps) > 1 and len(answers):
        where = np.clip(np.searchsorted(stamps, answers[:, 4]), 0, len(stamps) - 1)
        below = np.clip(where - 1, 0, len(stamps) - 1)
        nearest = np.where(np.abs(stamps[below] - answers[:, 4]) < np.abs(stamps[where] - answers[:, 4]), below, where)
        matched = np.abs(stamps[nearest] - answers[:, 4]) <= 2_000  # float64 seconds: ±0.25 µs
        # the command of a step is published just before its controller_state
        command_times = np.sort(commands[:, 1])
        command_before = np.searchsorted(command_times, answers[:, 1], side="right") - 1
        matched &= command_before >= 0
        index = nearest[matched]
        answer_published = command_times[np.clip(command_before, 0, None)][matched]
        slots = len(stamps) - 1  # every state but the last has a next state to beat
        # the first answer per state, in arrival order
        unique, first = np.unique(index, return_index=True)
        keep = unique < slots
        answered = np.full(slots, np.iinfo(np.int64).max, dtype=np.int64)
        answered[unique[keep]] = answer_published[first[keep]]
        has_answer = answered != np.iinfo(np.int64).max
        in_slot = answered < published[1:]
        reaction = answered[has_answer] - published[:-1][has_answer]
        figures.update(reaction=reaction, answered_in_slot=100 * in_slot.mean())
        print("matched by stamp (controller_state names the JointState each step answered; publisher timestamps)")
        print(f"  reaction, state published → its command published [µs]: {stats_us(reaction)}")
        print(f"  (a step's controller_state follows its command by [µs]: "
              f"{stats_us(answers[matched, 1] - answer_published)})")
        print(f"  states answered before the plant published the next one: {int(in_slot.sum())} / {slots} "
              f"= {figures['answered_in_slot']:.4f} %  (unanswered in the window: {slots - int(has_answer.sum())})")

    # -- the plant's slot counters over the window
    print("plant slot counters (/diagnostics, differenced over the window)")
    plant_start, plant_end = result["plant_start"], result["plant_end"]
    if plant_start and plant_end:
        delta = {k: int(plant_end[k]) - int(plant_start[k]) for k in
                 ("steps", "commands", "on_time", "missed_slot", "command_timeouts", "invalid_commands")}
        cycles = max(delta["steps"], 1)
        figures.update(cycles=delta["steps"], missed=delta["missed_slot"],
                       on_time=100 * (1 - delta["missed_slot"] / cycles))
        print(f"  over {float(plant_end['sim_time_s']) - float(plant_start['sim_time_s']):.1f} s of plant time "
              "(the first and last of its 1 Hz diagnostics inside the window): " + ", ".join(f"{k} {v}" for k, v in delta.items()))
        print(f"  on time: {figures['on_time']:.4f} % = {delta['missed_slot']} missed slots in {delta['steps']} "
              f"cycles    target ≥ 99.999 % (at most {delta['steps'] // 100_000} missed)")
        print(f"  (on_time / steps = {100 * delta['on_time'] / cycles:.4f} %; lifetime counters at the end: "
              + ", ".join(f"{k} {v}" for k, v in plant_end.items() if not k.startswith("realtime")) + ")")
    else:
        print("  fewer than two plant diagnostics inside the window (it needs more than 2 s)")
    applied = {{"simulated joint": "plant", "rbf controller": "controller"}[part]: {k: v for k, v in values.items() if k.startswith("realtime")}
               for part, values in result["realtime_diagnostics"].items()}
    print("real-time options as the nodes report them (diagnostics): "
          + "; ".join(f"{n}: " + ", ".join(f"{k.removeprefix('realtime_')} {v}" for k, v in values.items())
                      for n, values in applied.items()))

    if result["controller_diagnostics"]:
        means = [float(v["compute_time_us_mean"]) for v in result["controller_diagnostics"]]
        maxes = [float(v["compute_time_us_max"]) for v in result["controller_diagnostics"]]
        last = result["controller_diagnostics"][-1]
        figures.update(compute_mean=float(np.mean(means)), compute_max=float(np.max(maxes)))
        print(f"controller compute time per step (its diagnostics): mean {figures['compute_mean']:.1f} µs, "
              f"max {figures['compute_max']:.1f} µs; counters: "
              + ", ".join(f"{k} {v}" for k, v in last.items() if not k.startswith(("compute", "weight", "realtime"))))

    print(f"CPU over the window (% of one core; machine has {os.cpu_count()} cores) and resident memory [MiB]")
    print(f"  {'process':24s} {'CPU %':>7s} {'RSS start':>10s} {'RSS end':>9s} {'change':>8s}   every 10 s")
    for name, cpu in window["cpu"].items():
        series = window["rss"][name]
        shown = series if len(series) <= 13 else [series[int(i)] for i in np.linspace(0, len(series) - 1, 13)]
        target = "   target ≤ 10 %" if name in ("controller", "plant") else ""
        print(f"  {name:24s} {cpu:7.1f} {series[0] / 1024:10.1f} {series[-1] / 1024:9.1f} "
              f"{(series[-1] - series[0]) / 1024:+8.1f}   " + " ".join(f"{v / 1024:.1f}" for v in shown)
              + ("" if len(series) <= 13 else " (13 of them)") + target)
    figures["cpu"] = window["cpu"]
    print("at exit, from the nodes' logs:")
    for name, lines in result["exit_lines"].items():
        print(f"  {name:10s} {lines[-1].split(': ', 1)[-1] if lines else '(no stopping line)'}")
    for line in result["recorder_lines"]:
        print(f"  recorder: {line.split(': ', 1)[-1]}")
    if "bag_mib" in result:
        print(f"  bag: {result['bag_mib']:.1f} MiB" + ("" if result.get("kept_bag") else ", deleted (--keep-bags keeps it)"))
    result["figures"] = figures
    return figures


# -- the anchor ---------------------------------------------------------------------------------

def run_anchor(load_count: int, args, out: Path, env: dict) -> dict:
    from std_msgs.msg import Float64MultiArray

    name = "anchor-quiet" if load_count == 0 else "anchor-load"
    logs = out / name
    logs.mkdir(parents=True, exist_ok=True)
    window_ns = args.anchor_cycles * PERIOD_NS
    loadavg = loadavg_text()
    print(f"\n=== {name}: the naive rclpy timer node alone ({ANCHOR_SCRIPT.name}), "
          f"{'quiet' if not load_count else f'load {load_count}'}; load average before {loadavg} ===")
    print(f"  window {args.anchor_cycles} cycles = {window_ns / 1e9:g} s (--anchor-cycles) after {args.warmup:g} s "
          f"warm-up; log in {logs}", flush=True)
    load = BackgroundLoad(load_count)
    process, monitor, code = None, None, None
    try:
        load.start()
        monitor = Monitor(args.domain_id, args.monitor_qos, {ANCHOR_TOPIC: (Float64MultiArray, None)},
                          capacity_for(window_ns, args.warmup))
        with open(logs / "naive_timer.log", "w") as log:
            process = subprocess.Popen([sys.executable, str(ANCHOR_SCRIPT)], stdout=log, stderr=subprocess.STDOUT,
                                       env=env)
        started = time.monotonic_ns()
        monitor.spin_until(started + int(args.start_timeout * 1e9),
                           lambda: monitor.seen[ANCHOR_TOPIC] > 0 or process.poll() is not None)
        if not monitor.seen[ANCHOR_TOPIC]:
            raise SystemExit(f"no message from the naive timer node within {args.start_timeout:g} s "
                             f"(exit code {process.poll()}; log in {logs})")
        monitor.spin_until(time.monotonic_ns() + int(args.warmup * 1e9))
        monitor.count[ANCHOR_TOPIC] = 0
        window = with_window(monitor, {"naive timer": process},
                             {f"load {i + 1}": pid for i, pid in enumerate(load.pids)}, window_ns, name)
        monitor.recording = False
    finally:
        if process is not None:
            code = stop_process(process)
        load.stop()
        if monitor is not None:
            monitor.close()
    messages = monitor.arrays(ANCHOR_TOPIC, window["start"], window["end"])
    by_arrival = np.abs(np.diff(messages[:, 0]) - PERIOD_NS)
    by_source = np.abs(np.diff(messages[:, 1]) - PERIOD_NS)
    sequence = messages[:, 3]
    lost = int(np.sum(np.clip(np.diff(sequence) - 1, 0, None))) if len(sequence) > 1 else 0
    figures = dict(rate=rate_hz(messages[:, 0]), rate_source=rate_hz(np.sort(messages[:, 1])),
                   deviation=by_source, deviation_by_arrival=by_arrival, cpu=window["cpu"], lost=lost,
                   late=int(np.sum(np.diff(messages[:, 1]) > 2 * PERIOD_NS)),
                   steal=steal_coincidence(window, messages))
    print(f"--- {name}: window {window['seconds']:.2f} s; exit code after SIGINT: "
          f"{f'killed after {STOP_TIMEOUT:g} s' if code is None else code}")
    print(f"  {len(messages)} messages, lost (sequence gaps) {lost}")
    print(f"  rate, monitor arrival times      {figures['rate']:10.3f} Hz; publisher timestamps "
          f"{figures['rate_source']:.3f} Hz")
    print(f"  |period − 2 ms|, arrival [µs]     {stats_us(by_arrival)}")
    print(f"  |period − 2 ms|, published [µs]   {stats_us(by_source)}")
    print(f"  periods over 4 ms (a slot skipped), published: {figures['late']}")
    print(f"  steal time: {steal_text(figures['steal'])}")
    print("  CPU (% of one core): " + ", ".join(f"{n} {c:.1f}" for n, c in window["cpu"].items())
          + f"; naive timer RSS {window['rss']['naive timer'][-1] / 1024:.1f} MiB")
    np.savez_compressed(out / f"{name}.npz", messages=messages, columns=np.array(COLUMNS),
                        deviation_by_source_ns=by_source, deviation_by_arrival_ns=by_arrival,
                        cpu=json.dumps(window["cpu"]), loadavg_before=loadavg, load=load_count,
                        steal_sample_ns=window["steal_times"], steal_ticks=window["steal_ticks"])
    return dict(name=name, load=load_count, loadavg=loadavg, figures=figures, window=window)


# -- summary and figure -------------------------------------------------------------------------

def steal_cell(steal: dict | None) -> str:
    return "–" if not steal else (f"{steal['steal_s']:.2f} ({steal['intervals_with_steal']} of {steal['intervals']}; "
                                  f"{steal['gaps_in_steal']} / {steal['gaps']}"
                                  + ("" if "missed_estimate" not in steal else
                                     f"; missed {steal['missed_in_steal']} / {steal['missed_estimate']}")
                                  + ("" if "counted_missed" not in steal else
                                     f"; counted {steal['counted_in_steal']} / {steal['counted_missed']}") + ")")


def fmt(value, digits: int = 1) -> str:
    return "–" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:,.{digits}f}"


def summary_markdown(results: list[dict], anchors: list[dict], args, wall_seconds: float,
                     interrupted: str | None = None) -> str:
    commit = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), "describe", "--always", "--dirty"],
                            capture_output=True, text=True).stdout.strip() or "?"
    lines = [
        f"Real-time benchmark ({Path(__file__).name}, commit {commit}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}): "
        f"{os.cpu_count()} CPUs; conditions {args.window_ns // PERIOD_NS:,} cycles each, the anchor "
        f"{args.anchor_cycles:,} cycles (--anchor-cycles); load = {args.load} busy processes "
        f"(python `while True: pass`, nice 0, any CPU); recorder {'off' if args.no_recorder else 'on'}; "
        f"total wall time {wall_seconds:.0f} s" + (f" (interrupted: {interrupted})." if interrupted else "."),
        "",
        "| condition | load avg before (other RT processes) | commands in the window | rate [Hz] | on time [%] (missed slots of plant steps) | latency p50 / p99 / p99.9 / p99.99 / max [µs] "
        "| commands > 2 ms | command period dev. p99 / p99.9 / max [µs] | state period dev. p99 / p99.9 / max [µs] "
        "| CPU controller / plant [%] | steal [s] (seconds with steal; gaps > 3 ms there / all; missed slots there / all, estimated; counted) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    def triple(values):
        s = percentiles_us(values) if values is not None else None
        return "–" if s is None or not s["n"] else f"{s['p99']:,.0f} / {s['p99.9']:,.0f} / {s['max']:,.0f}"

    for result in results:
        f = result.get("figures", {})
        lat = percentiles_us(f["latency"]) if "latency" in f else None
        latency = "–" if not lat or not lat["n"] else \
            f"{lat['p50']:,.0f} / {lat['p99']:,.0f} / {lat['p99.9']:,.0f} / {lat['p99.99']:,.0f} / {lat['max']:,.0f}"
        on_time = "–" if "on_time" not in f else f"{f['on_time']:.4f} ({f['missed']} of {f['cycles']:,})"
        cpu = f.get("cpu", {})
        lines.append(f"| {result['condition'].name} | {result['loadavg'].split()[0]} ({result['other_realtime']}) | "
                     f"{len(result['commands']):,} | "
                     f"{fmt(f.get('rate'), 2)} | {on_time} | {latency} | {f.get('late_by_source', '–')} | "
                     f"{triple(f.get('command_deviation'))} | {triple(f.get('state_deviation'))} | "
                     f"{fmt(cpu.get('controller'))} / {fmt(cpu.get('plant'))} | {steal_cell(f.get('steal'))} |")
    for anchor in anchors:
        f = anchor["figures"]
        lines.append(f"| {anchor['name']} (naive rclpy timer) | {anchor['loadavg'].split()[0]} | "
                     f"{len(f['deviation']) + 1:,} messages | {fmt(f['rate'], 2)} | – | – | – | {triple(f['deviation'])} | – | "
                     f"{fmt(f['cpu'].get('naive timer'))} (its node) | {steal_cell(f.get('steal'))} |")
    lines += [
        "",
        "Latency: JointState → command, for each command the time since the latest JointState, by publisher "
        "(source) timestamps. Period deviation: |period − 2 ms| between consecutive messages by publisher "
        "timestamps (the anchor: its own messages). On time: from the plant's counters over the window "
        "(a missed slot is a plant step without a new command). CPU: utime + stime over the window, % of one core.",
        "Targets: rate 500 ± 0.5 Hz; latency p99 ≤ 300 µs; ≥ 99.999 % on time (quiet, options on); controller and "
        "plant ≤ 10 % of a core each.",
        "",
        "Anchor, |period − 2 ms| p50 / p99 / p99.9 / max [µs], by arrival and by publisher stamp:",
        "",
    ]
    for anchor in anchors:
        f = anchor["figures"]
        a, s = percentiles_us(f["deviation_by_arrival"]), percentiles_us(f["deviation"])
        lines.append(f"- {anchor['name']}: {fmt(f['rate'], 2)} Hz; arrival {a['p50']:,.1f} / {a['p99']:,.1f} / "
                     f"{a['p99.9']:,.1f} / {a['max']:,.1f}; published {s['p50']:,.1f} / {s['p99']:,.1f} / "
                     f"{s['p99.9']:,.1f} / {s['max']:,.1f}; periods over 4 ms (a tick skipped) {f['late']}; "
                     f"CPU {fmt(f['cpu'].get('naive timer'))} %")
    if not anchors:
        lines.append("- (no anchor run)")
    return "\n".join(lines) + "\n"


def plot_histograms(results: list[dict], anchors: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("JointState → command latency, publisher stamps", "latency", 300.0, "target p99 ≤ 300 µs"),
              ("command period |period − 2 ms|, publisher stamps", "command_deviation", None, None),
              ("state period |period − 2 ms|, publisher stamps (plant)", "state_deviation", None, None),
              ("naive rclpy timer (anchor) |period − 2 ms|, publisher stamps", "deviation", None, None)]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colour_of = {r["condition"].name: colours[i % len(colours)] for i, r in enumerate(results)}
    for i, anchor in enumerate(anchors):
        colour_of[anchor["name"]] = colours[(len(results) + i) % len(colours)]
    figure, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    for axis, (title, key, target, target_label) in zip(axes.flat, panels):
        series = [(a["name"], a["figures"].get(key)) for a in anchors] if key == "deviation" else \
            [(r["condition"].name, r.get("figures", {}).get(key)) for r in results]
        series = [(n, v / 1e3) for n, v in series if v is not None and len(v)]
        if not series:
            axis.set_title(title + " (no data)", fontsize=10)
            continue
        top = max(float(v.max()) for _, v in series)
        bins = np.geomspace(1.0, max(top, 10.0) * 1.05, 120)
        for name, values in series:
            # below 1 µs counted in the first bin (log x axis)
            axis.hist(np.clip(values, 1.0, None), bins=bins, histtype="step", log=True, color=colour_of[name],
                      label=f"{name} (n {len(values):,}, p99 {np.percentile(values, 99):,.0f}, max {values.max():,.0f} µs)")
        if target is not None:
            axis.axvline(target, color="k", linestyle="--", linewidth=1, label=target_label)
        axis.axvline(2000.0, color="grey", linestyle=":", linewidth=1, label="2 ms (one period)")
        axis.set_xscale("log")
        axis.set_xlabel("µs (values below 1 µs in the first bin)")
        axis.set_ylabel("count (log)")
        axis.set_title(title, fontsize=10)
        axis.legend(fontsize=7)
        axis.grid(True, which="both", alpha=0.2)
    figure.suptitle("500 Hz loop over DDS: latency and period, per condition (targets: latency p99 ≤ 300 µs, "
                    "≥ 99.999 % on time)", fontsize=11)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def save_condition(result: dict, out: Path) -> None:
    f = result.get("figures", {})
    empty = np.zeros(0, dtype=np.int64)
    np.savez_compressed(
        out / f"{result['condition'].name}.npz", columns=np.array(COLUMNS),
        joint_states=result["states"], joint_pwm_cmd=result["commands"], controller_state=result["answers"],
        latency_by_source_ns=f.get("latency", empty), latency_by_arrival_ns=f.get("latency_by_arrival", empty),
        reaction_ns=f.get("reaction", empty), command_deviation_ns=f.get("command_deviation", empty),
        state_deviation_ns=f.get("state_deviation", empty), clock_offset_ns=result["clock_offset_ns"],
        window_start_ns=result["window"]["start"], window_end_ns=result["window"]["end"],
        cpu=json.dumps(result["window"]["cpu"]), loadavg_before=result["loadavg"],
        steal_sample_ns=result["window"]["steal_times"], steal_ticks=result["window"]["steal_ticks"],
        plant_missed_slots=result["plant_missed"], node_arguments=json.dumps(result["specs"]),
        plant_counters=json.dumps({"start": result["plant_start"], "end": result["plant_end"]}))


# -- main ---------------------------------------------------------------------------------------

def parse_node_args(text: str) -> tuple[str, list[str]]:
    name, separator, arguments = text.partition("=")
    if not separator or name not in NODES:
        raise argparse.ArgumentTypeError(f"{text!r}: give NODE=ARGS with NODE one of {', '.join(NODES)}, e.g. "
                                         "controller=\"-p kernel:=imq\"")
    return name, shlex.split(arguments)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    window = parser.add_mutually_exclusive_group()
    window.add_argument("--cycles", type=int, default=None,
                        help="measurement window in control cycles of 2 ms (10^6 ≈ 33 min); default 30000 (60 s)")
    window.add_argument("--seconds", type=float, default=None, help="measurement window [s] instead of --cycles")
    parser.add_argument("--conditions", default=",".join(DEFAULT_CONDITIONS),
                        help=f"comma-separated, run in this order (default {','.join(DEFAULT_CONDITIONS)})")
    parser.add_argument("--load", type=int, default=2, metavar="K",
                        help="busy processes of the load-* conditions and the loaded anchor (default 2)")
    parser.add_argument("--anchor-cycles", type=int, default=100_000,
                        help="window of the naive timer node in cycles, at each load level of the conditions "
                             "(default 100000 = 200 s; 0: no anchor)")
    parser.add_argument("--node-args", type=parse_node_args, action="append", default=[], metavar="NODE=ARGS",
                        help="ROS arguments appended to NODE in every condition (repeatable)")
    parser.add_argument("--warmup", type=float, default=3.0, help="[s] from the first message to the window")
    parser.add_argument("--pause", type=float, default=2.0, help="[s] between two conditions (default 2)")
    parser.add_argument("--start-timeout", type=float, default=120.0,
                        help="[s] for the first command (a 2,000 s reference takes ≈ 15 s to build)")
    parser.add_argument("--reference-duration", type=float, default=None,
                        help="[s] of the reference trajectory (default warm-up + window + 10 s, at least 70)")
    parser.add_argument("--domain-id", type=int, default=domains_of(__file__)[0],
                        help="ROS_DOMAIN_ID (default: the first of this benchmark's row of test/ros_helpers.DOMAINS)")
    parser.add_argument("--no-recorder", action="store_true", help="do not run a recorder")
    parser.add_argument("--keep-bags", action="store_true", help="keep each condition's bag (≈ 0.75 GB per 10^6 cycles)")
    parser.add_argument("--monitor-qos", choices=("best_effort", "reliable"), default="best_effort",
                        help="reliability of the monitor's subscriptions (best_effort: no acknowledgements "
                             "asked of the publishers; losses show as sequence gaps)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the results and logs; default: a temp dir")
    args = parser.parse_args()
    if args.seconds is not None:
        args.window_ns = int(args.seconds * 1e9)
    else:
        args.window_ns = (args.cycles if args.cycles is not None else 30_000) * PERIOD_NS
    conditions = [Condition.parse(name.strip(), args.load) for name in args.conditions.split(",") if name.strip()]
    if args.load < 1 and any(c.name.startswith("load") for c in conditions):
        raise SystemExit("--load must be at least 1 for the load-* conditions")

    # SIGTERM as Ctrl-C: the finally blocks stop the nodes and the load.
    def terminate(signum, _frame):
        raise KeyboardInterrupt(f"signal {signum}")
    signal.signal(signal.SIGTERM, terminate)
    # Also when started in the background of a script, which leaves SIGINT ignored: kill -INT stops it.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    _check_cdr_readers()
    out = args.out or Path(tempfile.mkdtemp(prefix="rbf_realtime_"))
    out.mkdir(parents=True, exist_ok=True)
    env = ros_env(args.domain_id)
    began = time.monotonic()
    print(f"real-time benchmark: plant + controller (gaussian) + reference (sine)"
          f"{'' if args.no_recorder else ' + recorder'}, ROS_DOMAIN_ID {args.domain_id}; conditions "
          f"{', '.join(c.name for c in conditions)}, {args.window_ns / PERIOD_NS:,.0f} cycles "
          f"({args.window_ns / 1e9:g} s) each; anchor {args.anchor_cycles:,} cycles; results in {out}", flush=True)
    print(f"machine: {os.cpu_count()} CPUs, load average (1, 5, 15 min) {loadavg_text()}; uid {os.getuid()}", flush=True)

    results, anchors = [], []
    anchor_loads = [] if args.anchor_cycles <= 0 else list(dict.fromkeys(c.load for c in conditions))
    interrupted = None
    failures: list[tuple[str, str]] = []
    try:
        # Each anchor just before the first condition of its load level.
        for index, condition in enumerate(conditions):
            if condition.load in anchor_loads:
                anchor_loads.remove(condition.load)
                anchors.append(run_anchor(condition.load, args, out, env))
                time.sleep(args.pause)
            try:
                result = run_condition(condition, args, out, env)
            except (Exception, SystemExit) as error:  # the next conditions still run (a long run unattended)
                print(f"\ncondition {condition.name} failed: {error}", flush=True)
                failures.append((condition.name, str(error).splitlines()[0] if str(error) else type(error).__name__))
            else:
                analyse_condition(result)
                save_condition(result, out)
                results.append(result)
            if index + 1 < len(conditions):
                time.sleep(args.pause)
    except KeyboardInterrupt as error:  # Ctrl-C or SIGTERM: the nodes and the load are stopped by now
        interrupted = str(error) or "Ctrl-C"
        print(f"\ninterrupted ({interrupted}): nodes and background load stopped; the summary covers the "
              f"{len(results)} condition(s) and {len(anchors)} anchor run(s) finished", flush=True)
        if not results and not anchors and not failures:
            sys.exit(130)
    wall = time.monotonic() - began
    summary = summary_markdown(results, anchors, args, wall, interrupted)
    if failures:
        summary += "\nFailed conditions:\n\n" + "".join(f"- {name}: {reason}\n" for name, reason in failures)
    (out / "summary.md").write_text(summary)
    plot_histograms(results, anchors, out / "realtime_histograms.png")
    print("\n" + summary)
    print(f"written: {out / 'summary.md'}, {out / 'realtime_histograms.png'}, "
          + ", ".join(f"{r['condition'].name}.npz" for r in results)
          + "".join(f", {a['name']}.npz" for a in anchors) + f" (in {out})")
    if interrupted:
        sys.exit(130)
    if failures:
        sys.exit(1)


if __name__ == "__main__":
    main()
