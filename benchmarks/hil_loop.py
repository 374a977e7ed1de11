"""Benchmark: the controller inside the QArm's hardware-clocked loop (`HilControlLoop`), on the HIL emulator.

    .venv/bin/python benchmarks/hil_loop.py --study                 # the 12-trial study, lock-step (about 90 s)
    .venv/bin/python benchmarks/hil_loop.py --study --duration 10
    .venv/bin/python benchmarks/hil_loop.py --cycles 20000 --out /tmp/hil_bench   # the five conditions, 40 s each
    .venv/bin/python benchmarks/hil_loop.py --cycles 20000 --conditions loop-off,loop-on
    .venv/bin/python benchmarks/hil_loop.py --node 20               # the controller node, hardware:=qarm_hil

The issue's figure over 10^6 cycles (about 33 min per condition, 2 h 50 min in all), as root
(SCHED_FIFO, mlockall), through /work/wt/isolated where other workers share the machine:

    /work/wt/isolated .venv/bin/python benchmarks/hil_loop.py --cycles 1000000 --out /tmp/hil_bench_1e6

Prints, asserting nothing:

- `--study`: the wall time of the 12 trials of `experiment --hardware emulator` (in this
  process, one after the other; target < 10 s), the time per sample, the emulator's physics
  apart (`card.board.stats["physics_ns"]`), whether its CSVs equal `experiment --offline`'s
  byte for byte (against --baseline, default: an offline run made here), and the wall time
  with one worker process per core.
- `--cycles N`: the `--conditions` (default all five, in this order) one after the other on
  this machine, N samples at 500 Hz in real time each, each printed as it ends, then one table
  (also OUT/summary.md; OUT/<condition>.json holds each condition's figures):
  - `loop-off`, `loop-on`: the one-process loop (`HilControlLoop` on the emulator, the
    shoulder in PWM mode, the gaussian controller on the sine; 500 samples of warm-up) in a
    child process, without and with the real-time options of ros/realtime.py (SCHED_FIFO
    `--priority` 80, pinned to `--cpu` 1, mlockall; refused options are reported, not fatal).
    Latency: sample returned -> write done (`HilControlLoop.latency_ns`, the write carrying
    the command computed from that sample). A sample is answered within its own period when a
    command computed from it was written before the next sample was due (the task clock's due
    time + 2 ms). CPU: the process (all its threads) over the window, with the emulator's
    physics (`card.board.stats["physics_ns"]`) apart and the loop alone beside it.
  - `dds-off`, `dds-on`: `qarm_driver -p hil:=emulator -p pwm_joints:=[shoulder_joint]` +
    `controller --params-file config/qarm.yaml -p rate_hz:=500.0 -p kernel:=gaussian` +
    `reference` (sine) over DDS; with the options the driver `thread_priority:=80
    cpu_affinity:=[0] lock_memory:=true`, the controller the same on CPU 1 (as
    benchmarks/realtime.py gives the plant and the controller). Measured by
    benchmarks/realtime.py's Monitor in this process (imported, not copied) from the
    middleware's publisher stamps, after --warmup s: sample -> write of the command that
    answers it, the first command the controller published after the sample's JointState,
    written by the driver at the first sample read after it arrived (dds_condition says how;
    >= one period by construction, since the driver writes only when a sample comes); answered
    within its period = written with the very next sample. Beside it the controller's reaction
    (JointState published -> its answer published, the two DDS-side stamps), the driver's own
    diagnostics (sample -> write of the latest command, p50/p99 of the last 4096 samples, max;
    late and lost samples in the window) and the nodes' stop lines. The emulator's physics runs
    inside the driver's process and is not measured apart there: the loop-* figure is its
    share per sample.
  - `anchor`: benchmarks/naive_timer_node.py alone (realtime.run_anchor, quiet) for N ticks:
    |period - 2 ms| by publisher stamps; a miss is a period over 4 ms (a slot skipped).
  Per condition: samples, p50 / p99 / p99.9 / max latency, % answered within their period
  (target >= 99.999 % over 10^6 cycles with SCHED_FIFO), the misses and how many fall in a
  second in which the hypervisor stole time (/proc/stat sampled each second,
  realtime.steal_coincidence), CPU % of a core per process, RSS at start / middle / end, and
  the load average before it (the machine may be shared: the load average says how quiet it
  was). ROS domain: --domain-id (default this benchmark's row of test/ros_helpers.DOMAINS),
  discovery on this machine only.
- `--node SECONDS`: `controller -p hardware:=qarm_hil -p hil:=emulator` as a process (with the
  reference node), without and with the real-time options (thread_priority 80, cpu_affinity
  [1], lock_memory): its own diagnostics' sample -> write latency (p50 / p99 over the last 4096
  samples, max over the run), late samples, and its CPU share from its exit line: the loop
  thread sharing the interpreter with the executor that publishes joint_states and
  controller_state. ROS domain: this benchmark's row of test/ros_helpers.DOMAINS.

Figures (this 2-core machine, shared with other work: p99s and wall times move by tens of per
cent from run to run). Before: main at ab4eea6; after: the plain-float paths of issue 22's
follow-up (DriverSafety.decide, the emulator's sample and buffer checks, StateBatch.add for one
joint, the measurement's bound check, one copy per message); ControllerCore.step unchanged.

Per sample on the lock-step single-link board, 5000 samples after 200, perf_counter_ns around
each stage, three runs each alternating before and after (µs, p50 / p99, the range of the runs):

    stage                                   before               after
    task_read (emulator, physics in it)     61-67 / 90-111       49-51 / 96-116
    ControlLoop.on_state                    65-71 / 96-118       62-66 / 122-145
      of which ControllerCore.step          37-40 / 58-74        38-40 / 78-92   (the same code)
    DriverSafety.decide                     20-22 / 40-46        5.9-6.3 / 11-12
    QArmBoard.write (emulator)              18-20 / 37-42        13-14 / 33-36
    whole sample                            180-197 / 230-305    144-152 / 256-311
    CPU per sample                          182-204              141-144
      of which the emulator's physics       33-37                25-26

`--cycles 5000` (real time, 500 Hz; before / after): sample -> write p50 244 / 200 µs, p99
363 / 275 µs, max 1.1 / 2.1 ms, none late, the loop alone 17.5 / 14.9 % of a core (physics
4.9 / 3.3 % apart) without the real-time options; with SCHED_FIFO 80, one CPU, locked memory
p50 262 / 192 µs, p99 367 / 290 µs, max 1.1 ms / 442 µs, the loop 18.6 / 14.2 %. After a 2 ms
sleep the same Python costs about twice the lock-step figures (cold caches), so real time stays
above the lock-step's 85 µs p50 from sample to write.

`experiment --hardware emulator` (12 trials x 62 s = 372,000 samples; before / after):
--parallel 2 51.4 / 32.6 s wall (76.2 / 55.8 s CPU); --parallel 1 70.4 / 54.1 s (189 / 145 µs
per sample); CSVs byte-identical to experiment --offline's.

Issue 22's targets are still not met: p99 <= 100 µs, <= 10 % of a core, the study < 10 s. What
is left per sample is the law itself (ControllerCore.step, ~38 µs, numpy on 1-element arrays),
ControlLoop's checks around it (~25 µs) and the emulator's Python (~45 µs with its physics); a
compiled single-sample step (bit-identical, as study/_compiled_kernels.py) would be the next cut.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rbf_controller.hardware.qarm_board import QArmBoard  # noqa: E402
from rbf_controller.hardware.safety import DriverSafety  # noqa: E402
from rbf_controller.nodes.control_loop import LoopOptions  # noqa: E402
from rbf_controller.nodes.hil_loop import HilControlLoop  # noqa: E402
from rbf_controller.paths import config_file  # noqa: E402
from rbf_controller.study.config import StudyConfig  # noqa: E402
from rbf_controller.study.hil_trials import TrialLogger, reference_payload  # noqa: E402


def study_figures(duration: float | None, baseline: Path | None) -> None:
    from rbf_controller.study import experiment, hil_trials

    study = StudyConfig.from_file(config_file("study.yaml")).subset(duration=duration)
    out = Path(tempfile.mkdtemp(prefix="hil_loop_study_"))
    physics = [0]
    original = hil_trials.HilControlLoop.close

    def close(self, *args, **kwargs):  # the emulator's own physics time, trial by trial
        physics[0] += self.board.card.board.stats["physics_ns"]
        return original(self, *args, **kwargs)

    hil_trials.HilControlLoop.close = close
    started = time.perf_counter()
    cpu = time.process_time()
    traces = hil_trials.run_trials(study)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    hil_trials.HilControlLoop.close = original
    results = experiment.study_results(study, traces)
    results.write_tables(out / "hardware", experiment.TABLES_MARKDOWN)
    samples = len(study.trials()) * study.samples
    print(f"study through the hardware loop (emulator, lock-step): {len(study.trials())} trials x "
          f"{study.duration:g} s = {samples} samples in {wall:.1f} s wall, {cpu:.1f} s CPU (target < 10 s)")
    print(f"  per sample {wall / samples * 1e6:.0f} us, of which the emulator's physics "
          f"{physics[0] / samples * 1e-3:.0f} us; the loop alone {(wall * 1e9 - physics[0]) / samples * 1e-3:.0f} us")
    if baseline is None:
        baseline = out / "offline"
        experiment.main(["--offline", "--quiet", "--no-report", "--out", str(baseline)]
                        + (["--duration", str(duration)] if duration is not None else []))
    for csv in sorted(baseline.glob("*.csv")):
        same = filecmp.cmp(csv, out / "hardware" / csv.name, shallow=False)
        print(f"  {csv.name}: {'byte-identical to' if same else 'DIFFERS from'} {csv}")
    workers = os.cpu_count() or 1
    if workers > 1:
        started = time.perf_counter()
        hil_trials.run_trials(study, workers=workers)
        print(f"  the same in {workers} worker processes (experiment --hardware emulator's default here): "
              f"{time.perf_counter() - started:.1f} s wall")


def node_run(seconds: float, realtime: bool, folder: Path) -> None:
    import re
    import signal

    sys.path.insert(0, str(REPO / "test"))  # ros_helpers (why there: its docstring)
    from diagnostic_msgs.msg import DiagnosticArray
    from ros_helpers import NodeProcess, Probe, domains_of, key_values, reliable, wait_until

    domain = domains_of(__file__)[0]
    parameters = ["hardware:=qarm_hil", "hil:=emulator", "pwm_joints:=[shoulder_joint]", "kernel:=gaussian"]
    if realtime:
        parameters += ["thread_priority:=80", "cpu_affinity:=[1]", "lock_memory:=true", "realtime_required:=false"]
    folder.mkdir(parents=True, exist_ok=True)
    with NodeProcess("controller", domain, folder, parameters) as controller, Probe(domain) as probe:
        diagnostics = probe.record(DiagnosticArray, "/diagnostics", reliable())
        with NodeProcess("reference", domain, folder, ["shape:=sine", f"duration:={seconds + 30:g}"]):
            wait_until(lambda: any(int(key_values(m.status[0]).get("computed", 0)) > 0 for m in diagnostics.messages()),
                       30.0, "the controller's first computed commands", controller.output)
            time.sleep(seconds)
            values = key_values(diagnostics.messages()[-1].status[0])
            controller.signal(signal.SIGINT)
            code = controller.wait()
            output = controller.output()
        probe.close()
    cpu = re.search(r"stopping: ([\d.]+) s CPU, peak resident memory ([\d.]+) MiB", output)
    label = "real-time options on" if realtime else "real-time options off"
    print(f"controller hardware:=qarm_hil, {label} ({values.get('realtime_scheduler')}, CPUs "
          f"{values.get('realtime_cpus')}{', refused: ' + values['realtime_refused'] if 'realtime_refused' in values else ''}), "
          f"{seconds:g} s: exit {code}")
    print(f"  sample -> write latency p50 {values.get('latency_p50_us')} us, p99 {values.get('latency_p99_us')} us "
          f"(last 4096 samples), max {values.get('latency_max_us')} us; samples {values.get('samples')}, late "
          f"{values.get('late_samples')}, computed {values.get('computed')}")
    if cpu:
        print(f"  process CPU {float(cpu.group(1)):.1f} s over its life, peak resident memory {cpu.group(2)} MiB")


PERIOD_NS = 2_000_000  # 500 Hz
CONDITIONS = ("loop-off", "loop-on", "dds-off", "dds-on", "anchor")
# The DDS pair's real-time options, as benchmarks/realtime.py gives the plant and the controller.
DDS_REALTIME = {
    "qarm_driver": ["-p", "thread_priority:=80", "-p", "cpu_affinity:=[0]", "-p", "lock_memory:=true"],
    "controller": ["-p", "thread_priority:=80", "-p", "cpu_affinity:=[1]", "-p", "lock_memory:=true"],
}


def realtime_bench():
    """benchmarks/realtime.py as a module: its Monitor, steal-time attribution, anchor and /proc readers."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import realtime as bench

    return bench


def steal_window(bench, times_ns: list[int], steal: list[int]) -> dict:
    """The `window` dict of realtime.with_window's steal fields, from 1 s samples taken by hand."""
    return dict(start=times_ns[0], end=times_ns[-1], steal_times=np.array(times_ns, dtype=np.int64),
                steal_ticks=np.array(steal, dtype=np.int64))


def loop_condition(cycles: int, realtime: bool, priority: int, cpu: int, warmup: int) -> dict:
    """The one-process loop (HilControlLoop on the emulator, real time, 500 Hz) for `warmup` + `cycles`
    samples, in this process (a child of the benchmark: SCHED_FIFO and mlockall stay with the
    process that set them). Returns the condition's figures (json-able)."""
    from sim_plant.hil_api import load_hil

    bench = realtime_bench()
    options = "off"
    if realtime:
        from rbf_controller.ros.realtime import RealtimeOptions, apply_realtime

        report = apply_realtime(RealtimeOptions(thread_priority=priority, cpu_affinity=(cpu,), lock_memory=True))
        options = "on (" + report.summary() + (f"; refused: {report.refusal()}" if report.refusals else "") + ")"
    study = StudyConfig.from_file(config_file("study.yaml")).subset(duration=(cycles + warmup) / 500.0 + 2.0)
    trial = [t for t in study.trials() if t.reference_name == "sine" and t.kernel == "gaussian"][0]
    hil = load_hil("emulator")
    hil.register_board("bench", hil.BoardSettings(clock="realtime", plant=study.plant))
    board = QArmBoard(hil, "bench", pwm_joints=("shoulder_joint",), rate_hz=500.0)
    safety = DriverSafety.for_qarm(board.pwm_joints, command_timeout=0.02, limit_margin=0.05, temperature_limit=70.0)
    logger = TrialLogger("bench", quiet=True)
    loop = HilControlLoop(board, safety, trial.controller, LoopOptions(), lambda: logger)
    loop.submit_reference(reference_payload(study, trial))
    loop.wait_for_reference()
    latency = np.zeros(cycles, dtype=np.int64)
    returned = np.zeros(cycles, dtype=np.int64)  # [ns] monotonic, the sample's return (its read)
    done = np.zeros(cycles, dtype=np.int64)  # [ns] monotonic, after the write
    due = np.zeros(cycles, dtype=np.int64)  # [ns] monotonic, the sample's due time on the task clock
    answered = np.zeros(cycles, dtype=bool)  # computed from this sample and written
    clock, counters, task_clock = time.monotonic_ns, loop.counters, loop.task_clock
    board.start()
    for _ in range(warmup):
        loop.run_sample()
    pid = os.getpid()
    rss = [bench.rss_kib(pid)]
    steal_times, steal_series, missed_series = [clock()], [bench.steal_ticks()], [0]
    cpu_start, wall_start = time.process_time(), time.perf_counter()
    physics_start = board.card.board.stats["physics_ns"]
    late_start = counters["late_samples"]
    misses = 0
    for i in range(cycles):
        computed = counters["computed"]
        k = loop.index
        loop.run_sample()
        now = clock()
        latency[i] = loop.latency_ns
        done[i], returned[i] = now, now - loop.latency_ns
        due[i] = task_clock.due_ns(k)
        # Answered within its own period: a command computed from this sample was written before
        # the next sample was due.
        answered[i] = counters["computed"] > computed and now - due[i] <= PERIOD_NS
        misses += not answered[i]
        if i % 500 == 499:  # once a second: steal time (a /proc read between two samples, ~30 us)
            steal_times.append(now)
            steal_series.append(bench.steal_ticks())
            missed_series.append(misses)
        if i == cycles // 2:
            rss.append(bench.rss_kib(pid))
    wall, cpu_used = time.perf_counter() - wall_start, time.process_time() - cpu_start
    physics = (board.card.board.stats["physics_ns"] - physics_start) * 1e-9
    rss.append(bench.rss_kib(pid))
    steal_times.append(clock())
    steal_series.append(bench.steal_ticks())
    missed_series.append(misses)
    late = counters["late_samples"] - late_start
    loop.close()
    window = steal_window(bench, steal_times, steal_series)
    states = np.stack([returned, returned], axis=1)  # realtime.steal_coincidence's columns 0 and 1
    steal = bench.steal_coincidence(window, states, plant_missed=np.stack(
        [np.array(steal_times), np.array(missed_series)], axis=1))
    return dict(condition=f"loop-{'on' if realtime else 'off'}", options=options, samples=cycles,
                wall_s=wall, latency=bench.percentiles_us(latency), answered=int(answered.sum()),
                misses=misses, late=late, steal=steal,
                cpu={"loop process": 100 * cpu_used / wall, "  of which the emulator's physics": 100 * physics / wall,
                     "  the loop alone": 100 * (cpu_used - physics) / wall},
                rss_kib={"loop process": rss})


def dds_condition(bench, realtime: bool, cycles: int, warmup_s: float, domain: int, out: Path) -> dict:
    """`qarm_driver -p hil:=emulator` + `controller` (+ `reference`) over DDS, measured by
    realtime.Monitor in this process for a window of `cycles` samples after `warmup_s`.

    Sample -> write of the command that answers it, from the middleware's publisher stamps (the
    monitor's rows, as realtime.py reads them): the driver reads sample k, writes, then publishes
    its JointState (source stamp s_k); the command answering k is the first joint_pwm_cmd the
    controller published after s_k (source stamp c); the driver writes it at the first sample j
    it reads after receiving it, and publishes that sample's JointState at s_j, the first state
    stamped after c. The latency is s_j - s_k: both stamps lie the same few µs after their read
    (the driver's own sample -> write, its diagnostics), so it is read -> read of the writing
    sample, >= one period by construction (the driver writes only when a sample comes). Sample k
    is answered within its period when j = k + 1: the answer arrived before the next sample and
    was written with it, the earliest a DDS answer can be written (the plant's `on_time`). The
    DDS transit of c to the driver (tens of µs) is not seen: a command published just before a
    read but received after it counts as answered one sample early, so the misses are a lower
    bound by those cases.
    """
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    name = f"dds-{'on' if realtime else 'off'}"
    logs = out / name
    logs.mkdir(parents=True, exist_ok=True)
    env = bench.ros_env(domain)
    window_ns = cycles * PERIOD_NS
    specs = {
        "qarm_driver": ["-p", "hil:=emulator", "-p", "pwm_joints:=[shoulder_joint]"],
        "controller": ["--params-file", str(config_file("qarm.yaml")), "-p", "rate_hz:=500.0", "-p", "kernel:=gaussian"],
        "reference": ["-p", "shape:=sine", "-p", f"duration:={window_ns / 1e9 + warmup_s + 30:g}"],
    }
    if realtime:
        for node, extra in DDS_REALTIME.items():
            specs[node] += extra
    for node, arguments in specs.items():
        print(f"  {node:11s} --ros-args {' '.join(arguments)}", flush=True)
    topics = {"joint_states": (JointState, bench.header_stamp_ns), "joint_pwm_cmd": (Float64MultiArray, None)}
    processes: dict = {}
    codes: dict = {}
    monitor = None
    try:
        monitor = bench.Monitor(domain, "best_effort", topics, bench.capacity_for(window_ns, warmup_s))
        started = time.monotonic_ns()
        for node in ("qarm_driver", "controller", "reference"):
            processes[node] = bench.start_node(node, specs[node], env, logs)
        monitor.spin_until(started + 120_000_000_000, lambda: monitor.seen["joint_pwm_cmd"] > 0
                           or any(p.poll() is not None for p, _ in processes.values()))
        dead = {n: p.returncode for n, (p, _) in processes.items() if p.poll() is not None}
        if dead or not monitor.seen["joint_pwm_cmd"]:
            raise SystemExit(f"{name}: no command (exited: {dead}; logs in {logs})")
        monitor.spin_until(time.monotonic_ns() + int(warmup_s * 1e9))
        for topic in monitor.names:
            monitor.count[topic] = 0
        monitor.spin_until(time.monotonic_ns() + 100_000_000)
        window = bench.with_window(monitor, {n: p for n, (p, _) in processes.items()}, {}, window_ns, name)
        monitor.recording = False
        driver = [(t, v) for t, n, v in monitor.diagnostics if "qarm_usb" in n and window["start"] <= t <= window["end"]]
    finally:
        for node in ("reference", "controller", "qarm_driver"):
            if node in processes:
                code = bench.stop_process(processes[node][0])
                codes[node] = "killed" if code is None else code
        if monitor is not None:
            monitor.close()
    states = monitor.arrays("joint_states", window["start"], window["end"])
    commands = monitor.arrays("joint_pwm_cmd", window["start"] - 50_000_000, window["end"] + 50_000_000)
    states = states[np.argsort(states[:, 4])]  # by sample stamp (the hardware clock's grid)
    source = states[:, 1]
    command_source = np.sort(commands[:, 1])
    # per sample k: the first command published after its state, then the first state after that
    answer = np.searchsorted(command_source, source, side="right")
    has_answer = answer < len(command_source)
    writer = np.full(len(states), len(states))
    writer[has_answer] = np.searchsorted(source, command_source[answer[has_answer]], side="right")
    written = writer < len(states)
    latency = source[writer[written]] - source[written]
    # the grid index of the writing sample, by stamp: j = k + 1 is one period later
    step = np.zeros(len(states), dtype=np.int64)
    step[written] = np.round((states[writer[written], 4] - states[written, 4]) / PERIOD_NS).astype(np.int64)
    answered = written & (step == 1)
    # the controller's reaction: JointState published -> its answer published (the DDS hop and the step)
    reaction = command_source[answer[has_answer]] - source[has_answer]
    measured = written | ~has_answer  # the window's last samples (answer after its end) are left out
    measured[-3:] = False
    misses_at = states[measured & ~answered, 0]
    # the misses counted per second of the steal samples, for steal_coincidence's plant_missed
    cumulative = np.searchsorted(np.sort(misses_at), window["steal_times"], side="right")
    steal = bench.steal_coincidence(window, states, plant_missed=np.stack([window["steal_times"], cumulative], axis=1))
    last = driver[-1][1] if driver else {}
    first = driver[0][1] if driver else {}
    rss = {n: [s[0], s[len(s) // 2], s[-1]] for n, s in window["rss"].items()}
    return dict(condition=name, samples=int(measured.sum()), latency=bench.percentiles_us(latency),
                reaction=bench.percentiles_us(reaction),
                answered=int(answered[measured].sum()), misses=int((measured & ~answered).sum()),
                steal=steal, cpu=window["cpu"], rss_kib=rss, codes=codes, wall_s=window["seconds"],
                driver={key: last.get(key) for key in ("latency_p50_us", "latency_p99_us", "latency_max_us", "samples")}
                | {key: int(last.get(key, 0)) - int(first.get(key, 0)) for key in ("late_samples", "lost_samples")},
                stop_lines={n: [line for line in path.read_text().splitlines() if "stop" in line][-1:]
                            for n, (_, path) in processes.items()})


def anchor_condition(bench, cycles: int, warmup_s: float, domain: int, out: Path) -> dict:
    """The naive rclpy timer node alone (realtime.run_anchor, quiet): its publish period."""
    settings = argparse.Namespace(domain_id=domain, monitor_qos="best_effort", anchor_cycles=cycles,
                                  warmup=warmup_s, start_timeout=60.0)
    result = bench.run_anchor(0, settings, out, bench.ros_env(domain))
    figures, window = result["figures"], result["window"]
    deviation = figures["deviation"]
    # a miss: a period over 4 ms by publisher stamps (a slot skipped), counted per steal second
    messages = np.load(out / "anchor-quiet.npz")["messages"]
    periods = np.diff(messages[:, 1])
    misses_at = np.sort(messages[1:, 0][periods > 2 * PERIOD_NS])
    misses = len(misses_at)
    steal = bench.steal_coincidence(window, messages, plant_missed=np.stack(
        [window["steal_times"], np.searchsorted(misses_at, window["steal_times"], side="right")], axis=1))
    return dict(condition="anchor", samples=int(deviation.size + 1), latency=None,
                deviation=bench.percentiles_us(deviation), answered=int(deviation.size + 1 - misses),
                misses=misses, steal=steal, cpu=window["cpu"], wall_s=window["seconds"],
                rss_kib={n: [s[0], s[len(s) // 2], s[-1]] for n, s in window["rss"].items()})


def print_condition(result: dict, loadavg: str) -> None:
    s = result["steal"]
    print(f"--- {result['condition']}: {result['samples']} samples in {result['wall_s']:.1f} s; load average before "
          f"(1, 5, 15 min) {loadavg}" + (f"; real-time options {result['options']}" if "options" in result else ""))
    if result.get("latency"):
        lat = result["latency"]
        print(f"  sample -> write of its answer [us]: p50 {lat['p50']:.1f}, p99 {lat['p99']:.1f}, p99.9 {lat['p99.9']:.1f}, "
              f"max {lat['max']:.1f} (target p99 <= 100 us)")
    if result.get("reaction"):
        r = result["reaction"]
        print(f"  JointState published -> its answer published (the controller's reaction) [us]: p50 {r['p50']:.1f}, "
              f"p99 {r['p99']:.1f}, p99.9 {r['p99.9']:.1f}, max {r['max']:.1f}")
    if result.get("deviation"):
        dev = result["deviation"]
        print(f"  |period - 2 ms| by publisher stamps [us]: p50 {dev['p50']:.1f}, p99 {dev['p99']:.1f}, "
              f"p99.9 {dev['p99.9']:.1f}, max {dev['max']:.1f}")
    share = 100 * result["answered"] / max(result["samples"], 1)
    what = "ticks within their period (no period over 4 ms)" if result["condition"] == "anchor" else \
        "samples answered within their own period"
    print(f"  {what}: {share:.4f} % (target >= 99.999 %); misses {result['misses']}"
          + (f", of which in a second with steal time: {s['counted_in_steal']}" if "counted_in_steal" in s else ""))
    print(f"  steal time: {bench_steal_text(s)}")
    if "driver" in result:
        d = result["driver"]
        print(f"  qarm_driver's diagnostics: sample -> write (its own, the previous command) p50 {d['latency_p50_us']}, "
              f"p99 {d['latency_p99_us']} (last 4096 samples), max {d['latency_max_us']} us; late {d['late_samples']}, "
              f"lost {d['lost_samples']} in the window; exit codes {result['codes']}")
        for node, lines in result["stop_lines"].items():
            if lines:
                print(f"  {node}: {lines[0].strip()[:300]}")
    print("  CPU, % of one core: " + ", ".join(f"{n.strip()} {c:.1f}" for n, c in result["cpu"].items()))
    print("  RSS start / middle / end [MiB]: " + "; ".join(
        f"{n} {' / '.join(f'{v / 1024:.1f}' for v in r)}" for n, r in result["rss_kib"].items()), flush=True)


def bench_steal_text(steal: dict) -> str:
    return realtime_bench().steal_text(steal)


def summary_table(rows: list[tuple[dict, str]]) -> str:
    lines = ["| condition | samples | p50 | p99 | p99.9 | max [µs] | within period | misses (in steal s) | "
             "CPU % of a core | RSS start/mid/end [MiB] | load avg before |", "|" + " --- |" * 11]
    for result, loadavg in rows:
        lat = result.get("latency") or result.get("deviation")
        cells = [f"{lat[p]:.1f}" for p in ("p50", "p99", "p99.9", "max")]
        if result["condition"] == "anchor":
            cells[0] = "(period dev.) " + cells[0]
        cpu = ", ".join(f"{n.strip()} {c:.1f}" for n, c in result["cpu"].items())
        rss = "; ".join(f"{n} " + "/".join(f"{v / 1024:.0f}" for v in r) for n, r in result["rss_kib"].items()
                        if not n.startswith("monitor"))
        steal = result["steal"].get("counted_in_steal", "?")
        lines.append(f"| {result['condition']} | {result['samples']} | " + " | ".join(cells)
                     + f" | {100 * result['answered'] / max(result['samples'], 1):.4f} % | {result['misses']} ({steal}) "
                     f"| {cpu} | {rss} | {loadavg} |")
    return "\n".join(lines)


def run_conditions(args) -> None:
    """--cycles N: the --conditions one after the other, each printed as it ends, then the table."""
    import json
    import subprocess

    bench = realtime_bench()
    names = [n.strip() for n in args.conditions.split(",") if n.strip()]
    unknown = set(names) - set(CONDITIONS)
    if unknown:
        raise SystemExit(f"unknown condition(s) {', '.join(sorted(unknown))}; choose from {', '.join(CONDITIONS)}")
    out = args.out or Path(tempfile.mkdtemp(prefix="hil_loop_bench_"))
    out.mkdir(parents=True, exist_ok=True)
    domain = args.domain_id
    print(f"hil_loop benchmark: {args.cycles} cycles per condition at 500 Hz ({args.cycles * 2e-3:g} s), "
          f"conditions {', '.join(names)}; ROS domain {domain}, discovery LOCALHOST; logs in {out}", flush=True)
    rows = []
    started = time.monotonic()
    for name in names:
        loadavg = bench.loadavg_text()
        others = bench.realtime_processes()
        print(f"\n=== {name}; load average before {loadavg}; real-time processes already running: {len(others)}",
              flush=True)
        if name.startswith("loop-"):
            # A child process: SCHED_FIFO, the affinity and mlockall stay with the process that set them.
            child = subprocess.run([sys.executable, __file__, "--loop-child", name[5:], "--cycles", str(args.cycles),
                                    "--priority", str(args.priority), "--cpu", str(args.cpu)],
                                   capture_output=True, text=True)
            found = [line for line in child.stdout.splitlines() if line.startswith("RESULT ")]
            if child.returncode or not found:
                raise SystemExit(f"{name} failed (exit {child.returncode}): {child.stderr.strip()[-2000:]}")
            result = json.loads(found[-1][7:])
        elif name.startswith("dds-"):
            result = dds_condition(bench, name == "dds-on", args.cycles, args.warmup, domain, out)
        else:
            result = anchor_condition(bench, args.cycles, args.warmup, domain, out)
        print_condition(result, loadavg)
        rows.append((result, loadavg))
        with open(out / f"{name}.json", "w") as file:
            json.dump(result, file, indent=1, default=str)
    table = summary_table(rows)
    print(f"\nall conditions in {time.monotonic() - started:.0f} s; load average after {bench.loadavg_text()}\n")
    print(table)
    (out / "summary.md").write_text(table + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", action="store_true", help="the 12-trial study on the lock-step clock")
    parser.add_argument("--duration", type=float, default=None, help="--study: trial length [s] (default 62)")
    parser.add_argument("--baseline", type=Path, default=None, help="--study: a folder of offline CSVs to cmp against")
    parser.add_argument("--cycles", type=int, default=0, help="real-time samples per condition (0: none; "
                                                                   "10^6 = 33 min per condition)")
    parser.add_argument("--conditions", default=",".join(CONDITIONS),
                        help=f"--cycles: comma-separated, run in this order (default {','.join(CONDITIONS)})")
    parser.add_argument("--warmup", type=float, default=3.0, help="--cycles, DDS and anchor: [s] before the window")
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID (default: the first of this benchmark's row of test/ros_helpers.DOMAINS)")
    parser.add_argument("--out", type=Path, default=None, help="--cycles: folder for the JSON figures, the table "
                                                                "and the nodes' logs (default: a temp dir)")
    parser.add_argument("--node", type=float, default=0.0, help="seconds of the controller node on the emulator "
                                                                  "per condition (0: none)")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority with the real-time options")
    parser.add_argument("--cpu", type=int, default=1, help="CPU the loop is pinned to with the real-time options")
    parser.add_argument("--loop-child", choices=("off", "on"), help=argparse.SUPPRESS)  # one loop-* condition
    args = parser.parse_args()
    if args.loop_child:
        import json

        result = loop_condition(args.cycles, args.loop_child == "on", args.priority, args.cpu, warmup=500)
        print("RESULT " + json.dumps(result), flush=True)
        return
    if args.domain_id is None:
        sys.path.insert(0, str(REPO / "test"))  # ros_helpers (why there: its docstring)
        from ros_helpers import domains_of

        args.domain_id = domains_of(__file__)[0]
    if args.study:
        study_figures(args.duration, args.baseline)
    if args.cycles:
        run_conditions(args)
    if args.node:
        folder = Path(tempfile.mkdtemp(prefix="hil_loop_node_"))
        node_run(args.node, False, folder / "off")
        node_run(args.node, True, folder / "on")
    if not args.study and not args.cycles and not args.node:
        parser.print_help()


if __name__ == "__main__":
    main()
