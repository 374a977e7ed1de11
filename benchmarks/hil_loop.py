"""Benchmark: the controller inside the QArm's hardware-clocked loop (`HilControlLoop`), on the HIL emulator.

    .venv/bin/python benchmarks/hil_loop.py --study                 # the 12-trial study, lock-step (about 90 s)
    .venv/bin/python benchmarks/hil_loop.py --study --duration 10
    .venv/bin/python benchmarks/hil_loop.py --cycles 5000           # real time at 500 Hz, RT options off and on
    .venv/bin/python benchmarks/hil_loop.py --node 20               # the controller node, hardware:=qarm_hil

Prints, asserting nothing:

- `--study`: the wall time of the 12 trials of `experiment --hardware emulator` (in this
  process, one after the other; target < 10 s), the time per sample, the emulator's physics
  apart (`card.board.stats["physics_ns"]`), whether its CSVs equal `experiment --offline`'s
  byte for byte (against --baseline, default: an offline run made here), and the wall time
  with one worker process per core.
- `--cycles N`: N samples at 500 Hz in real time (the shoulder in PWM mode, the gaussian
  controller on the sine), without and with the real-time options of ros/realtime.py
  (SCHED_FIFO `--priority`, `--cpu`, mlockall; refused options are reported, not fatal):
  sample returned -> write done latency p50 / p99 / p99.9 / max, samples late (returned more
  than one period after due), the loop's CPU share of a core with the emulator's own physics
  reported apart, and the peak resident memory.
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
import resource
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


def realtime_run(cycles: int, realtime: bool, priority: int, cpu: int) -> None:
    from sim_plant.hil_api import load_hil

    label = "real-time options off"
    if realtime:
        from rbf_controller.ros.realtime import RealtimeOptions, apply_realtime

        report = apply_realtime(RealtimeOptions(thread_priority=priority, cpu_affinity=(cpu,), lock_memory=True))
        label = "real-time options on (ros/realtime.py: " + report.summary() + \
            (f"; refused: {report.refusal()}" if report.refusals else "") + ")"
    study = StudyConfig.from_file(config_file("study.yaml")).subset(duration=cycles / 500.0 + 1.0)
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
    board.start()
    cpu_start, wall_start = time.process_time(), time.perf_counter()
    physics_start = board.card.board.stats["physics_ns"]
    for i in range(cycles):
        loop.run_sample()
        latency[i] = loop.latency_ns
    wall, cpu_used = time.perf_counter() - wall_start, time.process_time() - cpu_start
    physics = (board.card.board.stats["physics_ns"] - physics_start) * 1e-9
    late = loop.counters["late_samples"]
    loop.close()
    us = latency * 1e-3
    print(f"{label}: {cycles} samples at 500 Hz in {wall:.2f} s")
    print(f"  sample -> write latency p50 {np.percentile(us, 50):.1f} us, p99 {np.percentile(us, 99):.1f} us, "
          f"p99.9 {np.percentile(us, 99.9):.1f} us, max {us.max():.1f} us")
    print(f"  samples late beyond the state timeout: {late}; CPU {cpu_used / wall * 100:.1f} % of a core, of which "
          f"the emulator's physics {physics / wall * 100:.1f} %: the loop alone {(cpu_used - physics) / wall * 100:.1f} %")
    print(f"  peak resident memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", action="store_true", help="the 12-trial study on the lock-step clock")
    parser.add_argument("--duration", type=float, default=None, help="--study: trial length [s] (default 62)")
    parser.add_argument("--baseline", type=Path, default=None, help="--study: a folder of offline CSVs to cmp against")
    parser.add_argument("--cycles", type=int, default=0, help="real-time samples per condition (0: none)")
    parser.add_argument("--node", type=float, default=0.0, help="seconds of the controller node on the emulator "
                                                                  "per condition (0: none)")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority with the real-time options")
    parser.add_argument("--cpu", type=int, default=1, help="CPU the loop is pinned to with the real-time options")
    args = parser.parse_args()
    if args.study:
        study_figures(args.duration, args.baseline)
    if args.cycles:
        # The options off first: once SCHED_FIFO is set this process keeps it.
        realtime_run(args.cycles, False, args.priority, args.cpu)
        realtime_run(args.cycles, True, args.priority, args.cpu)
    if args.node:
        folder = Path(tempfile.mkdtemp(prefix="hil_loop_node_"))
        node_run(args.node, False, folder / "off")
        node_run(args.node, True, folder / "on")
    if not args.study and not args.cycles and not args.node:
        parser.print_help()


if __name__ == "__main__":
    main()
