"""Benchmark: the 12-trial study through the ROS nodes in lock-step (`experiment`, no --offline).

    .venv/bin/python benchmarks/lockstep_study.py                    # full study: 12 trials x 62 s
    .venv/bin/python benchmarks/lockstep_study.py --duration 10 --parallel 2
    .venv/bin/python benchmarks/lockstep_study.py --model qarm4       # the 4-DOF study

Runs the package's `experiment` command as a user would (recorder, reference, controller and
plant as separate processes per trial, `--parallel` trials at a time, each trial in its own ROS
domain from --domain-base, default 160), then prints, asserting nothing:

- the wall time of the whole command (process start to tables written), target: < 120 s for the
  full study;
- aggregate control steps/s (all trials' steps / wall time) and the CPU the run used;
- per trial: steps, wall time and steps/s as `experiment` reports them (from process start to
  the plant's exit), and the stepping rate alone (from the plant's "starting lock-step" log line
  to its "steps simulated" line, i.e. without process start-up and discovery);
- per node: CPU seconds and peak resident memory, from the line every node logs at exit
  (`stopping: X s CPU, peak resident memory Y MiB`, in <out>/logs/).
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rbf_controller.study.node_trials import executable  # noqa: E402

NODES = ("plant", "controller", "recorder", "reference")
TRIAL_LINE = re.compile(r"\[\s*(\d+)/(\d+)\]\s+(\S+)\s+(\d+) steps in\s+([\d.]+) s")
STOPPING = re.compile(r"stopping: ([\d.]+) s CPU, peak resident memory ([\d.]+) MiB")
LOG_TIME = re.compile(r"^\[\w+\] \[(\d+\.\d+)\]")




def log_time(log: str, marker: str) -> float | None:
    for line in log.splitlines():
        if marker in line:
            match = LOG_TIME.match(line)
            if match:
                return float(match.group(1))
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=None, help="trial length [s] (default: the study's, 62 s)")
    parser.add_argument("--parallel", type=int, default=None, help="trials at a time (default: experiment's, 3)")
    parser.add_argument("--domain-base", type=int, default=160,
                        help="ROS_DOMAIN_ID of the first trial; trial i uses base + i (this benchmark: 160-199, its row of test/ros_helpers.DOMAINS)")
    parser.add_argument("--model", default=None, help="passed to experiment: single_link (default) or qarm4")
    parser.add_argument("--kernels", default=None, help="passed to experiment (default: all four)")
    parser.add_argument("--references", default=None, help="passed to experiment (default: all three)")
    parser.add_argument("--print-tables", action="store_true", help="also print the study's tables")
    parser.add_argument("--out", type=Path, default=None, help="experiment's output folder (default: a temp dir)")
    args = parser.parse_args()

    out = args.out or Path(tempfile.mkdtemp(prefix="rbf_lockstep_"))
    command = [executable("experiment"), "--out", str(out), "--domain-base", str(args.domain_base)]
    for option, value in (("--model", args.model), ("--duration", args.duration), ("--parallel", args.parallel),
                          ("--kernels", args.kernels), ("--references", args.references)):
        if value is not None:
            command += [option, str(value)]
    trials_count = 12 if args.kernels is None and args.references is None else None
    if trials_count is not None and args.domain_base + trials_count - 1 > 199:
        print(f"note: domains {args.domain_base}..{args.domain_base + trials_count - 1} leave the "
              "benchmark's range 160-199 (test/ros_helpers.DOMAINS)", file=sys.stderr)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    print("lock-step study through the nodes: " + " ".join(command[1:]), flush=True)
    print(f"machine: {os.cpu_count()} CPUs, load average before start {os.getloadavg()[0]:.2f}", flush=True)

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    # experiment's progress (stderr, a line per trial) is shown as it comes and kept for parsing
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "experiment.stdout", "w+") as stdout:
        process = subprocess.Popen(command, env=env, stdout=stdout, stderr=subprocess.PIPE, text=True)
        stderr_lines = []
        for line in process.stderr:
            stderr_lines.append(line)
            print("  | " + line, end="", flush=True)
        returncode = process.wait()
        wall = time.perf_counter() - started
        stdout.seek(0)
        tables_text = stdout.read()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    stderr_text = "".join(stderr_lines)
    (out / "experiment.stderr").write_text(stderr_text)
    if returncode != 0:  # still report what the trials did: the failure may be in the scoring
        print(f"\nEXPERIMENT FAILED: exit code {returncode}; the figures below are of the trials that ran")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    trials = []
    for match in TRIAL_LINE.finditer(stderr_text):
        trials.append((match.group(3), int(match.group(4)), float(match.group(5))))
    total_steps = sum(steps for _, steps, _ in trials)

    per_node = defaultdict(dict)  # trial -> node -> (cpu s, peak MiB)
    stepping = {}
    for log_path in sorted((out / "logs").glob("*.log")):
        trial, node = log_path.stem.rsplit(".", 1)
        text = log_path.read_text()
        found = STOPPING.findall(text)
        if found:
            per_node[trial][node] = (float(found[-1][0]), float(found[-1][1]))
        if node == "plant":
            begin, end = log_time(text, "starting lock-step"), log_time(text, "steps simulated")
            if begin is not None and end is not None and end > begin:
                stepping[trial] = end - begin

    print()
    print(f"wall time, whole command:     {wall:8.1f} s    target: full study < 120 s"
          + ("" if len(trials) == 12 and args.duration is None else "  (not the full study)"))
    print(f"trials: {len(trials)}, control steps: {total_steps:,}")
    print(f"aggregate:                    {total_steps / wall:8.0f} control steps/s (all trials' steps / wall time)")
    print(f"CPU used by the run:          {cpu:8.1f} s = {cpu / wall:.2f} cores on average "
          f"(of {os.cpu_count()})")
    print()
    header = (f"  {'trial':20s} {'steps':>6s} {'wall s':>7s} {'steps/s':>8s} {'stepping':>9s} "
              + " ".join(f"{n + ' CPU s':>15s}" for n in NODES) + "  peak RSS MiB (" + ", ".join(NODES) + ")")
    print("per trial (wall and steps/s as experiment reports them; 'stepping': steps/s between the plant's "
          "first and last step)")
    print(header)
    for name, steps, trial_wall in trials:
        nodes = per_node.get(name, {})
        step_rate = f"{steps / stepping[name]:9.0f}" if name in stepping else f"{'n/a':>9s}"
        print(f"  {name:20s} {steps:6d} {trial_wall:7.1f} {steps / trial_wall:8.0f} {step_rate} "
              + " ".join(f"{nodes[n][0]:15.2f}" if n in nodes else f"{'n/a':>15s}" for n in NODES) + "  "
              + ", ".join(f"{nodes[n][1]:.0f}" if n in nodes else "n/a" for n in NODES))
    print()
    print("per node over all trials: CPU s total (mean per trial), peak RSS MiB mean / max")
    for node in NODES:
        values = [per_node[t][node] for t in per_node if node in per_node[t]]
        if not values:
            print(f"  {node:10s} no stopping lines")
            continue
        cpus = [v[0] for v in values]
        peaks = [v[1] for v in values]
        print(f"  {node:10s} {sum(cpus):8.1f} s ({sum(cpus) / len(cpus):6.2f} s per trial)   "
              f"peak RSS {sum(peaks) / len(peaks):5.0f} / {max(peaks):5.0f} MiB   ({len(values)} logs)")
    if stepping:
        rates = [steps / stepping[name] for name, steps, _ in trials if name in stepping]
        print(f"\nstepping rate per trial: min {min(rates):.0f}, mean {sum(rates) / len(rates):.0f}, "
              f"max {max(rates):.0f} steps/s ({len(rates)} trials, {args.parallel or 3} at a time)")
    print(f"\noutput (tables, bags, params, logs): {out}")
    if returncode != 0:
        print("experiment's last words:\n" + stderr_text.split("scoring the bags")[-1].strip()[-2500:])
        sys.exit(1)
    if args.print_tables:
        print("\n" + tables_text)


if __name__ == "__main__":
    main()
