"""Benchmark: the nodes in real time at 500 Hz, measured from outside over DDS.

    .venv/bin/python benchmarks/realtime.py                 # 60 s, with a recorder
    .venv/bin/python benchmarks/realtime.py --seconds 20 --no-recorder

Starts `plant` (real time, defaults), `controller` (defaults: kernel gaussian, one step per
JointState), `reference` (sine, published once as a latched trajectory) and, unless
--no-recorder, `recorder` (joint_states, joint_pwm_cmd, controller_state into an MCAP bag) as
separate processes in their own ROS domain (default 150, discovery on this machine). A monitor in
this process records the arrival of every `joint_states` and `joint_pwm_cmd` message with a lean
wait-set loop (no executor): time.monotonic_ns() when the message is taken, plus the
middleware's source and reception timestamps, which do not depend on when this loop wakes up.

After a warm-up (--warmup, from the first command) it measures for --seconds and prints figures,
with the targets beside them; it asserts nothing (timing targets live in benchmarks, not tests):

- the monitor's own health: messages per second per topic (must be ~500), gaps in the
  publishers' sequence numbers (messages it lost), and its pickup lag (take time − reception);
- command rate [Hz]; command period jitter |period − 2 ms| (p50, p99, max) [µs];
- JointState → command latency: for each command, the time since the latest JointState; and
  the same matched exactly, through `controller_state` (whose first field is the stamp of the
  JointState the step answered): the reaction time per state, and the share of states whose
  command was published before the plant's next state (the plant's own counters cannot tell a
  late command from an on-time one: a command is credited to whichever slot it lands in);
- cycles whose command missed its 2 ms slot, from the plant's /diagnostics counters
  (`on_time`, `missed_slot`, differenced over the window);
- CPU of each node (utime + stime from /proc/<pid>/stat over the window, % of one core) and its
  resident memory (VmRSS from /proc/<pid>/status) at the start and end of the window.

Targets: rate 500 ± 0.5 Hz, ≥ 99.9 % of cycles on time, latency p99 < 1 ms, RSS flat.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rbf_controller.study.node_trials import STOP_TIMEOUT, executable  # noqa: E402
from rbf_controller.study.node_trials import stop as stop_process  # noqa: E402

PERIOD_NS = 2_000_000  # the control period, 500 Hz
CLK_TCK = os.sysconf("SC_CLK_TCK")




def cpu_ticks(pid: int) -> int:
    """utime + stime of process `pid` (all its threads) in clock ticks."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "; fields[0] is field 3 (state)
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc(5)


def rss_kib(pid: int) -> int:
    match = re.search(r"^VmRSS:\s+(\d+) kB", Path(f"/proc/{pid}/status").read_text(), re.MULTILINE)
    return int(match.group(1)) if match else 0


def stats_us(values_ns: np.ndarray) -> str:
    if values_ns.size == 0:
        return "n/a"
    p50, p99 = np.percentile(values_ns, [50, 99]) / 1e3
    return f"p50 {p50:8.1f}   p99 {p99:8.1f}   max {values_ns.max() / 1e3:8.1f}"


class Monitor:
    """Subscriptions to joint_states, joint_pwm_cmd (raw bytes: only its times matter) and
    controller_state (its first field is the stamp of the JointState the step answered), and to
    /diagnostics, served by a lean loop on rclpy's wait set."""

    def __init__(self, domain_id: int, reliability: str):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from rbf_controller.ros.rclpy_internals import SubscriptionWaitSet, take

        self._take = take
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("realtime_benchmark_monitor", context=self.context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                         reliability=ReliabilityPolicy.RELIABLE if reliability == "reliable"
                         else ReliabilityPolicy.BEST_EFFORT)
        callback = lambda *_: None  # noqa: E731  (messages are taken by the loop below)
        self.subscriptions = [
            self.node.create_subscription(JointState, "joint_states", callback, qos),
            self.node.create_subscription(Float64MultiArray, "joint_pwm_cmd", callback, qos, raw=True),
            self.node.create_subscription(Float64MultiArray, "controller_state", callback, qos),
            self.node.create_subscription(DiagnosticArray, "/diagnostics", callback, 50),
        ]
        self.names = ["joint_states", "joint_pwm_cmd", "controller_state"]
        # what identifies the sample: the JointState's stamp, and for the controller's state the
        # stamp of the JointState it answered (its field 0, in seconds)
        self._keys = [lambda m: m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                      lambda m: 0, lambda m: int(round(m.data[0] * 1e9)) if len(m.data) else 0]
        # per topic: [monotonic take time, source timestamp, reception timestamp, publication seq, key]
        self.records = {name: [] for name in self.names}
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
        while True:
            taken = self._take(subscription)
            if taken is None:
                return
            now = time.monotonic_ns()
            message, info = taken
            if index < 3:
                if self.recording:
                    self.records[self.names[index]].append(
                        (now, info["source_timestamp"], info["received_timestamp"],
                         info["publication_sequence_number"] or 0, self._keys[index](message)))
            else:
                for status in message.status:
                    self.diagnostics.append((now, status.name, {kv.key: kv.value for kv in status.values}))

    def arrays(self, name: str, start_ns: int, end_ns: int) -> np.ndarray:
        data = np.array(self.records[name], dtype=np.int64).reshape(-1, 5)
        return data[(data[:, 0] >= start_ns) & (data[:, 0] < end_ns)]

    def last_diagnostics(self, name_part: str, before_ns: int) -> dict | None:
        found = [values for t, name, values in self.diagnostics if name_part in name and t <= before_ns]
        return found[-1] if found else None

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def start(name: str, arguments: list[str], env: dict, logs: Path) -> tuple[subprocess.Popen, Path]:
    log_path = logs / f"{name}.log"
    with open(log_path, "w") as log:
        process = subprocess.Popen([executable(name), "--ros-args", *arguments], stdout=log,
                                   stderr=subprocess.STDOUT, env=env)
    return process, log_path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measurement window [s] (default 60)")
    parser.add_argument("--warmup", type=float, default=3.0, help="[s] from the first command to the window")
    parser.add_argument("--domain-id", type=int, default=150, help="ROS_DOMAIN_ID (benchmarks: 150-199)")
    parser.add_argument("--no-recorder", action="store_true", help="do not run a recorder")
    parser.add_argument("--monitor-qos", choices=("best_effort", "reliable"), default="best_effort",
                        help="reliability of the monitor's subscriptions (best_effort: no acknowledgements "
                             "asked of the publishers; losses show as sequence gaps)")
    parser.add_argument("--out", type=Path, default=None, help="folder for the logs (and bag); default: a temp dir")
    args = parser.parse_args()

    out = args.out or Path(tempfile.mkdtemp(prefix="rbf_realtime_"))
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(args.domain_id),
               PYTHONUNBUFFERED="1")
    reference_duration = max(70.0, args.seconds + args.warmup + 10.0)
    specs = {
        "plant": [],
        "controller": ["-p", "kernel:=gaussian"],
        "reference": ["-p", "shape:=sine", "-p", f"duration:={reference_duration}"],
    }
    if not args.no_recorder:
        bag = out / "bag"
        if bag.exists():
            shutil.rmtree(bag)
        specs["recorder"] = ["-p", "topics:=[joint_states,joint_pwm_cmd,controller_state]", "-p", f"output:={bag}"]

    print(f"real-time benchmark: plant + controller (gaussian) + reference (sine)"
          f"{'' if args.no_recorder else ' + recorder'}, ROS_DOMAIN_ID {args.domain_id}, "
          f"{args.seconds:g} s window after {args.warmup:g} s warm-up; logs in {out}", flush=True)
    print(f"machine: {os.cpu_count()} CPUs, load average before start {os.getloadavg()[0]:.2f}", flush=True)

    monitor = Monitor(args.domain_id, args.monitor_qos)
    processes: dict[str, tuple[subprocess.Popen, Path]] = {}
    try:
        for name, arguments in specs.items():
            processes[name] = start(name, arguments, env, out)
        # Wait for commands to flow (the controller needs the reference), then warm up.
        started = time.monotonic_ns()
        monitor.spin_until(started + 60_000_000_000,
                           lambda: bool(monitor.records["joint_pwm_cmd"])
                           or any(p.poll() is not None for p, _ in processes.values()))
        dead = {n: p.returncode for n, (p, _) in processes.items() if p.poll() is not None}
        if dead or not monitor.records["joint_pwm_cmd"]:
            raise SystemExit(f"no commands within 60 s; exited: {dead} (logs in {out})")
        print(f"first command {(time.monotonic_ns() - started) / 1e9:.1f} s after start", flush=True)
        monitor.spin_until(time.monotonic_ns() + int(args.warmup * 1e9))

        pids = {name: p.pid for name, (p, _) in processes.items()}
        pids["monitor (this process)"] = os.getpid()
        window_start = time.monotonic_ns()
        cpu_start = {name: cpu_ticks(pid) for name, pid in pids.items()}
        rss_series = {name: [rss_kib(pid)] for name, pid in pids.items()}
        plant_start = monitor.last_diagnostics("simulated joint", window_start)
        window_end = window_start + int(args.seconds * 1e9)
        next_sample = window_start + 10_000_000_000
        while True:
            monitor.spin_until(min(next_sample, window_end))
            now = time.monotonic_ns()
            if now >= window_end:
                break
            for name, pid in pids.items():
                rss_series[name].append(rss_kib(pid))
            next_sample += 10_000_000_000
        window_end = time.monotonic_ns()
        cpu_end = {name: cpu_ticks(pid) for name, pid in pids.items()}
        for name, pid in pids.items():
            rss_series[name].append(rss_kib(pid))
        window_seconds = (window_end - window_start) / 1e9
        # one more second so the plant's diagnostics of the window's end arrive
        monitor.recording = False
        monitor.spin_until(time.monotonic_ns() + 1_200_000_000)
        after = [(t, v) for t, n, v in monitor.diagnostics if "simulated joint" in n and t >= window_end]
        plant_end = after[0][1] if after else monitor.last_diagnostics("simulated joint", window_end)
        controller_diagnostics = [v for t, n, v in monitor.diagnostics
                                  if "rbf controller" in n and window_start <= t <= window_end]
    finally:
        codes = {}
        for name in ("reference", "controller", "plant", "recorder"):
            if name in processes:
                code = stop_process(processes[name][0])
                codes[name] = f"killed after {STOP_TIMEOUT:g} s" if code is None else code
        monitor.close()

    states = monitor.arrays("joint_states", window_start, window_end)
    commands = monitor.arrays("joint_pwm_cmd", window_start, window_end)
    answers = monitor.arrays("controller_state", window_start, window_end)
    print()
    print(f"window: {window_seconds:.2f} s; exit codes after SIGINT: "
          + ", ".join(f"{n} {c}" for n, c in codes.items()))

    # -- the monitor's own health
    print("\nmonitor (does it keep up?)")
    for name, data in (("joint_states", states), ("joint_pwm_cmd", commands), ("controller_state", answers)):
        sequence = data[:, 3]
        gaps = int(np.sum(np.clip(np.diff(sequence) - 1, 0, None))) if len(sequence) > 1 else 0
        # reception stamps are system time: moved onto the monotonic clock by the offset of the two
        lag = data[:, 0] - (data[:, 2] - monitor.clock_offset_ns)
        print(f"  {name:14s} {len(data):7d} messages = {len(data) / window_seconds:7.1f} /s (needs ~500); "
              f"lost (sequence gaps): {gaps}; pickup lag after reception [µs]: {stats_us(lag)}")
    print(f"  (the monitor's RSS below grows with the arrival times it keeps: {3 * 5 * 8} bytes of data per "
          "message in Python tuples)")

    # -- rate and jitter
    def rate(times_ns: np.ndarray) -> float:
        return (len(times_ns) - 1) / ((times_ns[-1] - times_ns[0]) / 1e9) if len(times_ns) > 1 else float("nan")

    print("\ncommand stream (joint_pwm_cmd)")
    print(f"  rate, monitor arrival times      {rate(commands[:, 0]):10.3f} Hz    target 500 ± 0.5 Hz")
    print(f"  rate, publisher timestamps       {rate(np.sort(commands[:, 1])):10.3f} Hz")
    print(f"  |period − 2 ms|, arrival [µs]      {stats_us(np.abs(np.diff(commands[:, 0]) - PERIOD_NS))}")
    print(f"  |period − 2 ms|, published [µs]    {stats_us(np.abs(np.diff(commands[:, 1]) - PERIOD_NS))}")
    print("state stream (joint_states, the plant's clock)")
    print(f"  rate, monitor arrival times      {rate(states[:, 0]):10.3f} Hz")
    print(f"  |period − 2 ms|, arrival [µs]      {stats_us(np.abs(np.diff(states[:, 0]) - PERIOD_NS))}")
    print(f"  |period − 2 ms|, published [µs]    {stats_us(np.abs(np.diff(states[:, 1]) - PERIOD_NS))}")
    periods = np.diff(states[:, 1])
    print("  gaps between published states: " + ", ".join(
        f"> {limit} ms: {int(np.sum(periods > limit * 1_000_000))}" for limit in (3, 5, 10, 20, 50))
        + f"; sum of the excess over 2 ms in gaps > 3 ms: "
          f"{np.sum(periods[periods > 3_000_000] - PERIOD_NS) / 1e6:.1f} ms")

    # -- latency: for each command, the time since the latest JointState
    def latency(state_times: np.ndarray, command_times: np.ndarray) -> np.ndarray:
        state_times = np.sort(state_times)
        latest = np.searchsorted(state_times, command_times, side="right") - 1
        valid = latest >= 0
        return command_times[valid] - state_times[latest[valid]]

    by_arrival = latency(states[:, 0], commands[:, 0])
    by_source = latency(states[:, 1], commands[:, 1])
    print("\nJointState → command latency (time since the latest JointState)")
    print(f"  monitor arrival times [µs]       {stats_us(by_arrival)}    target p99 < 1000 µs")
    print(f"  publisher timestamps [µs]        {stats_us(by_source)}    (plant publish → controller publish)")
    print(f"  commands later than 2 ms (arrival): {int(np.sum(by_arrival > PERIOD_NS))}")

    # -- the same, matched exactly: controller_state carries the stamp of the state it answered
    order = np.argsort(states[:, 4])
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
        # first answer per state
        first = {}
        for i, t in zip(index.tolist(), answer_published.tolist()):
            first.setdefault(i, t)
        slots = len(stamps) - 1  # every state but the last has a next state to beat
        answered = np.array([first.get(i, np.iinfo(np.int64).max) for i in range(slots)], dtype=np.int64)
        in_slot = answered < published[1:]
        reaction = np.array([first[i] - published[i] for i in range(slots) if i in first], dtype=np.int64)
        print("matched by stamp (controller_state names the JointState each step answered; "
              "publisher timestamps)")
        print(f"  reaction, state published → its command published [µs]: {stats_us(reaction)}"
              "    target p99 < 1000 µs")
        print(f"  (a step's controller_state follows its command by [µs]: "
              f"{stats_us(answers[matched, 1] - answer_published)})")
        print(f"  states answered before the plant published the next one: {int(in_slot.sum())} / {slots} "
              f"= {100 * in_slot.mean():.3f} %  (unanswered in the window: {slots - len(reaction)})")

    # -- the plant's slot counters over the window
    print("\nplant slot counters (/diagnostics, differenced over the window)")
    if plant_start and plant_end:
        delta = {k: int(plant_end[k]) - int(plant_start[k]) for k in
                 ("steps", "commands", "on_time", "missed_slot", "command_timeouts", "invalid_commands")}
        cycles = max(delta["steps"], 1)
        print(f"  over {float(plant_end['sim_time_s']) - float(plant_start['sim_time_s']):.1f} s of plant time "
              "(the 1 Hz diagnostics nearest the window's ends): " + ", ".join(f"{k} {v}" for k, v in delta.items()))
        print(f"  missed its slot: {100 * delta['missed_slot'] / cycles:.3f} % of cycles; "
              f"on time: {100 * (1 - delta['missed_slot'] / cycles):.3f} %    target ≥ 99.9 % on time")
        print(f"  (on_time / steps = {100 * delta['on_time'] / cycles:.3f} %; lifetime counters at the end: "
              + ", ".join(f"{k} {v}" for k, v in plant_end.items()) + ")")
    else:
        print("  no plant diagnostics received")

    if controller_diagnostics:
        means = [float(v["compute_time_us_mean"]) for v in controller_diagnostics]
        maxes = [float(v["compute_time_us_max"]) for v in controller_diagnostics]
        last = controller_diagnostics[-1]
        print(f"\ncontroller compute time per step (its diagnostics): mean {np.mean(means):.1f} µs, "
              f"max {np.max(maxes):.1f} µs; counters: "
              + ", ".join(f"{k} {v}" for k, v in last.items() if not k.startswith(("compute", "weight"))))

    # -- CPU and memory
    print(f"CPU over the window (% of one core; machine has {os.cpu_count()} cores) and resident memory [MiB]")
    print(f"  {'process':24s} {'CPU %':>7s} {'RSS start':>10s} {'RSS end':>9s} {'change':>8s}   every 10 s")
    for name in pids:
        cpu = 100 * (cpu_end[name] - cpu_start[name]) / CLK_TCK / window_seconds
        series = rss_series[name]
        print(f"  {name:24s} {cpu:7.1f} {series[0] / 1024:10.1f} {series[-1] / 1024:9.1f} "
              f"{(series[-1] - series[0]) / 1024:+8.1f}   " + " ".join(f"{v / 1024:.1f}" for v in series)
              + ("   target: flat" if name != "monitor (this process)" else ""))
    print("\nat exit, from the nodes' logs:")
    for name, (_, log_path) in processes.items():
        lines = [line for line in log_path.read_text().splitlines() if "stopping:" in line]
        print(f"  {name:10s} {lines[-1].split(': ', 1)[-1] if lines else '(no stopping line)'}")
    if not args.no_recorder:
        lines = [line for line in processes["recorder"][1].read_text().splitlines()
                 if "wrote" in line or "closed" in line or "messages" in line]
        for line in lines[-3:]:
            print(f"  recorder: {line.split(': ', 1)[-1]}")


if __name__ == "__main__":
    main()
