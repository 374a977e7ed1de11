"""Benchmark: a new reference trajectory arriving while the 500 Hz loop runs.

    .venv/bin/python benchmarks/reference_switch.py                      # every section
    .venv/bin/python benchmarks/reference_switch.py --sections decode,gaps --repeat 20

Prints figures, asserting nothing (timing targets live here, not in tests). No DDS: payloads are
serialized in this process, with rclpy's serializer for the current path and with
`trajectory_cdr.serialize_trajectory` (the same bytes up to padding) for the big ones.

Sections:
- `decode`: wall time to turn a serialized JointTrajectory of 31,000 points (62 s at 500 Hz)
  and 300,000 points (600 s) into a SampledTrajectory for one joint: `trajectory_cdr` against
  the current path (rclpy's deserialize_message + trajectory_from_points); best of --repeat.
- `gaps`: the largest interval between two wake-ups of a thread ticking every 2 ms on absolute
  deadlines (as the controller's loop does; it also calls take() every tick and retire()s the
  trajectory it replaces) while the ReferenceLoader decodes each payload, median and worst over
  --repeat loads, at the interpreter's default switch interval (5 ms) and at 0.5 ms. Also:
  the same ticker idle (what the machine gives anyway), while rclpy deserializes in a thread
  (raw subscription plus rclpy off the control thread: not enough), and the control-thread cost
  of take(). Target: no gap above 2 periods (4 ms).
- `close`: how long ReferenceLoader.close() takes while it decodes a 31,000-point payload in
  its per-point loop (about 0.4 s of work): min, median and max over --repeat loads, started
  50 ms into the decode (test_reference_loader checks that close() abandons the decode).
- `memory`: growth of peak resident memory (VmHWM, what ru_maxrss gives for a process started
  from a shell) for the 600 s case, from when the payload has been received, in a fresh process
  per path, and tracemalloc's peak and size of the loader's result. Target: well under 100 MiB.
- `end-to-end`: the controller node against the real-time plant; the largest interval between
  its commands while trajectories of 31,000 and 300,000 points arrive over DDS mid-run, and its
  resident memory. Target: no gap above 2 periods (4 ms); memory under 100 MiB for 600 s.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", "121")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rbf_controller.nodes import reference_loader  # noqa: E402
from rbf_controller.core.inputs import JointSelector, trajectory_from_points  # noqa: E402
from rbf_controller.nodes.reference_loader import ReferenceLoader  # noqa: E402
from rbf_controller.wire.trajectory_cdr import serialize_trajectory, trajectory_from_payload  # noqa: E402

PERIOD_NS = 2_000_000  # the control period, 500 Hz
JOINT = "shoulder_joint"
SIZES = (31_000, 300_000)


def sine_payload(count: int, phase: float = 0.0) -> bytes:
    """A one-joint sine reference sampled at 500 Hz, with positions, velocities and accelerations."""
    angle = np.arange(count) * 0.002 * 2 * np.pi / 10 + phase
    return serialize_trajectory([JOINT], np.arange(count) * PERIOD_NS, 0.35 * np.sin(angle)[:, None],
                                0.22 * np.cos(angle)[:, None], -0.14 * np.sin(angle)[:, None])


def ragged_payload(count: int) -> bytes:
    """The same with one point carrying an effort value: the decoder's per-point loop."""
    from rclpy.serialization import serialize_message

    message = rclpy_message(count)
    message.points[-1].effort = [1.0]
    return bytes(serialize_message(message))


def rclpy_message(count: int):
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    angle = np.arange(count) * 0.002 * 2 * np.pi / 10
    q, v, a = (0.35 * np.sin(angle)).tolist(), (0.22 * np.cos(angle)).tolist(), (-0.14 * np.sin(angle)).tolist()
    message = JointTrajectory(joint_names=[JOINT])
    points = []
    for k in range(count):
        point = JointTrajectoryPoint(positions=[q[k]], velocities=[v[k]], accelerations=[a[k]])
        point.time_from_start.sec, point.time_from_start.nanosec = divmod(k * PERIOD_NS, 1_000_000_000)
        points.append(point)
    message.points = points
    return message


def current_path(payload: bytes):
    """What the controller does today on its own thread."""
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import JointTrajectory

    message = deserialize_message(payload, JointTrajectory)
    points = message.points
    return trajectory_from_points(
        message.joint_names, JointSelector([JOINT]),
        [p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec for p in points],
        [p.positions for p in points], [p.velocities for p in points], [p.accelerations for p in points])


def best_of(repeat: int, work) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        work()
        times.append(time.perf_counter() - started)
    return min(times)


# -- decode ----------------------------------------------------------------------------------------

def section_decode(repeat: int) -> None:
    from rclpy.serialization import serialize_message

    print("decode + check + SampledTrajectory, one joint (best of runs):")
    for count in SIZES:
        started = time.perf_counter()
        rclpy_payload = bytes(serialize_message(rclpy_message(count)))
        build = time.perf_counter() - started
        ours = best_of(repeat, lambda: trajectory_from_payload(rclpy_payload, JointSelector([JOINT])))
        theirs = best_of(1 if count > 100_000 else 3, lambda: current_path(rclpy_payload))
        print(f"  {count:>7,} points ({len(rclpy_payload) / 1e6:5.1f} MB from rclpy's serializer): "
              f"trajectory_cdr {ours * 1e3:7.1f} ms   rclpy deserialize + trajectory_from_points "
              f"{theirs * 1e3:7.0f} ms   ({theirs / ours:.0f}x; building and serializing the message with rclpy "
              f"took {build:.1f} s)")
        del rclpy_payload
    payload = ragged_payload(SIZES[0])
    ours = best_of(3, lambda: trajectory_from_payload(payload, JointSelector([JOINT])))
    print(f"  {SIZES[0]:>7,} points, one point with other lengths (per-point loop): trajectory_cdr {ours * 1e3:.0f} ms")


# -- gaps ------------------------------------------------------------------------------------------

def tick_until(done, on_tick=None) -> np.ndarray:
    """Wake up every 2 ms on absolute deadlines until done() is true; the wake-up intervals [ns]."""
    wakes = []
    deadline = time.monotonic_ns() + PERIOD_NS
    while not done():
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) * 1e-9)
        wakes.append(time.monotonic_ns())
        deadline += PERIOD_NS
        if on_tick is not None:
            on_tick()
    return np.diff(np.array(wakes, dtype=np.int64))


def largest_gap_while_loading(loader: ReferenceLoader, payload: bytes, state: dict,
                              settle_ticks: int = 10) -> tuple[float, float]:
    """([ms] largest tick interval, [ms] the loader's decode time): submit `payload`, tick until
    its result is taken and `settle_ticks` more (the retired trajectory is freed then), as the
    controller would."""
    taken = []

    def on_tick():
        result = loader.take()
        if result is not None:
            loader.retire(state.get("trajectory"))
            state["trajectory"] = result.trajectory
            taken.append(result.decode_seconds)
        elif taken:
            taken.append(0)

    loader.submit(payload)
    return tick_until(lambda: len(taken) > settle_ticks, on_tick).max() / 1e6, taken[0] * 1e3


def summary(gaps_ms: list[float]) -> str:
    return f"median {np.median(gaps_ms):5.2f} ms, worst {max(gaps_ms):5.2f} ms"


def section_gaps(repeat: int) -> None:
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import JointTrajectory

    print(f"largest interval between wake-ups of a 500 Hz thread (2.00 ms when nothing delays it), "
          f"{repeat} loads each:")
    idle = [tick_until(lambda started=time.monotonic(): time.monotonic() - started > 0.05).max() / 1e6
            for _ in range(repeat)]
    print(f"  idle (nothing loading), 50 ms windows:                          {summary(idle)}")
    cases = [(f"{count:,} points", [sine_payload(count, 0.0), sine_payload(count, 1.0)], repeat) for count in SIZES]
    cases.append((f"{SIZES[0]:,} points, per-point loop", [ragged_payload(SIZES[0])] * 2, max(3, repeat // 4)))
    default_interval = sys.getswitchinterval()
    for interval in (default_interval, 0.0005):
        sys.setswitchinterval(interval)
        for label, payloads, runs in cases:
            loader, state = ReferenceLoader([JOINT]), {}
            gaps, decode_ms = zip(*[largest_gap_while_loading(loader, payloads[k % 2], state) for k in range(runs)])
            loader.close()
            print(f"  loader, {label:<27} switch interval {interval * 1e3:3.1f} ms: {summary(gaps)}"
                  f"   (decode {np.median(decode_ms):5.1f} ms)")
    sys.setswitchinterval(default_interval)

    payload = sine_payload(SIZES[0])
    gaps = []
    for _ in range(3):
        worker = threading.Thread(target=deserialize_message, args=(payload, JointTrajectory))
        worker.start()
        gaps.append(tick_until(lambda: not worker.is_alive()).max() / 1e6)
    print(f"  rclpy deserialize_message of {SIZES[0]:,} points on another thread:           {summary(gaps)}")

    loader = ReferenceLoader([JOINT])
    calls = 1_000_000
    started = time.perf_counter_ns()
    for _ in range(calls):
        loader.take()
    print(f"  take() with nothing ready, on the control thread: {(time.perf_counter_ns() - started) / calls:.0f} ns")
    big = sine_payload(SIZES[1])
    started = time.perf_counter_ns()
    copy = bytes(bytearray(big))
    print(f"  for scale: copying a {len(big) / 1e6:.1f} MB payload into a new bytes object (what rclpy's raw take "
          f"does on the taking thread): {(time.perf_counter_ns() - started) / 1e6:.1f} ms")
    del copy
    loader.close()


def section_close(repeat: int) -> None:
    payload = ragged_payload(SIZES[0])
    times_ms = []
    for _ in range(repeat):
        loader = ReferenceLoader([JOINT])
        loader.submit(payload)
        time.sleep(0.05)
        started = time.perf_counter()
        stopped = loader.close()
        times_ms.append((time.perf_counter() - started) * 1e3)
        if not stopped:
            print("  close() returned False: the loader's thread did not stop")
    print(f"close() 50 ms into the per-point decode of {SIZES[0]:,} points, {repeat} loads: "
          f"min {min(times_ms):.2f} ms, median {np.median(times_ms):.2f} ms, max {max(times_ms):.2f} ms")


# -- memory ----------------------------------------------------------------------------------------

def peak_rss_kib() -> int:
    """Peak resident memory of this process [KiB]: VmHWM, which is ru_maxrss for a process
    started from a shell. (ru_maxrss of a child of a big Python process starts at the parent's
    resident size, which Linux carries over the fork and exec: it read +0 MiB here.)"""
    status = Path("/proc/self/status").read_text()
    return int(status.split("VmHWM:")[1].split()[0])


def memory_case(path: str, payload_file: Path) -> None:
    """In a fresh process, for the 600 s case: prints the growth of peak resident memory
    [KiB] through `path`, and, for the loader, tracemalloc's peak and the size of
    the result [bytes] (measured in a second load: tracemalloc's own bookkeeping of 300,000
    ints would inflate the resident figure)."""
    from rclpy.serialization import deserialize_message  # noqa: F401  (imported before the baseline)
    from trajectory_msgs.msg import JointTrajectory  # noqa: F401

    count = SIZES[1]
    # What the subscription hands over, read from a file: building it here would raise the peak
    # above what the loading reaches.
    payload = payload_file.read_bytes()
    baseline = peak_rss_kib()
    if path == "rclpy":
        trajectory = current_path(payload)
        print(peak_rss_kib() - baseline, len(payload), 0, len(trajectory))
        return
    loader = ReferenceLoader([JOINT])

    def load(payload: bytes):
        loader.submit(payload)
        del payload  # the subscription callback's reference ends when it returns
        result = None
        while result is None:
            time.sleep(0.002)
            result = loader.take()
        return result.trajectory

    trajectory = load(payload)
    del payload
    rss = peak_rss_kib() - baseline
    assert len(trajectory) == count
    payload = sine_payload(count, 1.0)
    tracemalloc.start()
    second = load(payload)
    del payload
    peak = tracemalloc.get_traced_memory()[1]
    loader.retire(trajectory)
    del trajectory
    time.sleep(0.1)  # the loader frees the first one
    held = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    loader.close()
    print(rss, peak, held, len(second))


def section_memory() -> None:
    print(f"memory, {SIZES[1]:,} points (600 s at 500 Hz), one joint, growth from when the "
          f"{len(sine_payload(SIZES[1])) / 1e6:.1f} MB payload has been received, fresh process per path:")
    with tempfile.TemporaryDirectory() as scratch:
        payload_file = Path(scratch) / "payload.cdr"
        payload_file.write_bytes(sine_payload(SIZES[1]))
        results = {path: subprocess.run([sys.executable, str(Path(__file__).resolve()), "--memory-case", path,
                                         "--payload-file", str(payload_file)],
                                        capture_output=True, text=True, env=os.environ.copy())
                   for path in ("loader", "rclpy")}
    for path, result in results.items():
        if result.returncode:
            raise SystemExit(result.stderr)
        rss_kib, second, held, _ = (int(x) for x in result.stdout.split())
        if path == "loader":
            print(f"  loader: peak resident memory +{rss_kib / 1024:.0f} MiB (target: well under 100 MiB); "
                  f"tracemalloc: peak {second / 2**20:.0f} MiB while loading, the trajectory it gives "
                  f"{held / 2**20:.1f} MiB")
        else:
            print(f"  rclpy deserialize + trajectory_from_points: peak resident memory +{rss_kib / 1024:.0f} MiB")


# -- end to end ------------------------------------------------------------------------------------

def _memory_mib(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of process `pid` [MiB]."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return tuple(int(fields[key].split()[0]) / 1024 for key in ("VmRSS", "VmHWM"))


def section_end_to_end() -> None:
    """The controller node against the real-time plant (500 Hz); trajectories of 31,000 and
    300,000 points published over DDS mid-run (as serialized bytes: building a 300,000-point
    message in rclpy takes seconds in this process, not in the controller). Figures: the
    largest interval between joint_pwm_cmd messages around each arrival, against the same run
    before it, and the controller's resident memory. ROS_DOMAIN_ID from the environment."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory

    from rbf_controller.study.node_trials import executable

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    folder = Path(tempfile.mkdtemp(prefix="reference_switch_"))
    processes = [subprocess.Popen([executable(name)], env=env, stdout=open(folder / f"{name}.log", "w"),
                                  stderr=subprocess.STDOUT) for name in ("plant", "controller")]
    rclpy.init()
    node = rclpy.create_node("reference_switch_probe")
    arrivals: list[int] = []
    node.create_subscription(Float64MultiArray, "joint_pwm_cmd", lambda _: arrivals.append(time.monotonic_ns()),
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    reference = node.create_publisher(JointTrajectory, "reference", latched)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.01)

    def largest_gap_ms(since: int, until: int) -> float:
        window = [t for t in arrivals if since <= t < until]
        return max(np.diff(window)) * 1e-6 if len(window) > 1 else float("nan")

    try:
        reference.publish(sine_payload(500))  # a first, short reference: control starts
        spin(4.0)
        controller_pid = processes[1].pid
        print(f"end to end: controller at rest with a 500-point reference: RSS {_memory_mib(controller_pid)[0]:.0f} MiB")
        for count in SIZES:
            payload = sine_payload(count, phase=0.5)
            before = time.monotonic_ns()
            spin(2.0)
            published = time.monotonic_ns()
            reference.publish(payload)
            spin(3.0)
            after = time.monotonic_ns()
            rss, peak = _memory_mib(controller_pid)
            print(f"  {count:7d} points ({len(payload) / 1e6:.1f} MB): largest command gap "
                  f"{largest_gap_ms(published, after):.2f} ms in the 3 s after publishing, "
                  f"{largest_gap_ms(before, published):.2f} ms in the 2 s before; controller RSS {rss:.0f} MiB, "
                  f"peak {peak:.0f} MiB")
        log = (folder / "controller.log").read_text()
        print("  controller log: " + " | ".join(line.split("]: ", 1)[-1] for line in log.splitlines()
                                               if "new reference" in line))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for process in processes:
            process.send_signal(2)
        for process in processes:
            process.wait(timeout=10)


SECTIONS = {"decode": section_decode, "gaps": section_gaps, "close": section_close, "memory": section_memory,
            "end-to-end": section_end_to_end}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated, of {', '.join(SECTIONS)}")
    parser.add_argument("--repeat", type=int, default=12, help="runs per figure (default 12)")
    parser.add_argument("--memory-case", choices=("loader", "rclpy"), help=argparse.SUPPRESS)
    parser.add_argument("--payload-file", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_case:
        memory_case(args.memory_case, args.payload_file)
        return
    print(f"GIL_YIELD_SECONDS = {reference_loader.GIL_YIELD_SECONDS * 1e6:.0f} us, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    for name in args.sections.split(","):
        section = SECTIONS[name]
        section(args.repeat) if name in ("decode", "gaps", "close") else section()


if __name__ == "__main__":
    main()
