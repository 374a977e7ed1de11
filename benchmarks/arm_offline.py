"""Benchmark: speed of the 4-DOF offline study against the single-link one, measured in one run.

    .venv/bin/python benchmarks/arm_offline.py                 # 4 trials of 10 s each way
    .venv/bin/python benchmarks/arm_offline.py --trials 12 --duration 62   # the whole study

Prints figures; asserts nothing. Per control step the arm costs the coupled controller (Pinocchio
CRBA + RNEA, four estimators) and the MuJoCo twin (4 RK4 steps); neither stacks into the
vectorised lanes the single-link study uses (study.closed_loop), so the arm's trials run one loop each,
in parallel worker processes. Reported: control steps/s (trial-steps per wall second) of the arm
with 1 worker and with one per core, and of the single-link bank on the same trials, and the
ratio.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rbf_controller.study.closed_loop import simulate, simulate_arm  # noqa: E402
from rbf_controller.study.config import StudyConfig  # noqa: E402


def timed(function):
    started = time.perf_counter()
    function()
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=4, help="trials of each study, at most 12 (default 4)")
    parser.add_argument("--duration", type=float, default=10.0, help="trial length [s] (default 10)")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} CPUs, load average before start {os.getloadavg()[0]:.2f}")

    arm = StudyConfig.from_file(REPO / "config" / "study_qarm4.yaml").subset(duration=args.duration)
    link = StudyConfig.from_file(REPO / "config" / "study.yaml").subset(duration=args.duration)
    arm_trials, link_trials = arm.trials()[:args.trials], link.trials()[:args.trials]
    steps = len(arm_trials) * arm.samples
    print(f"{len(arm_trials)} trials x {arm.samples} control steps ({args.duration:g} s at 500 Hz) each way")

    results = {}
    results["single link, lanes"] = timed(lambda: simulate(link_trials, link.plant, link.samples))
    results["4-DOF arm, 1 worker"] = timed(lambda: simulate_arm(arm_trials, arm.plant, arm.samples, workers=1))
    cores = os.cpu_count() or 1
    results[f"4-DOF arm, {cores} workers"] = timed(lambda: simulate_arm(arm_trials, arm.plant, arm.samples))
    for name, seconds in results.items():
        print(f"  {name:24s} {steps / seconds:10,.0f} control steps/s  ({seconds:6.2f} s; "
              f"{1e6 * seconds / steps:6.1f} µs per trial-step)")
    link_rate = steps / results["single link, lanes"]
    for name in list(results)[1:]:
        print(f"  ratio single link / {name}: {link_rate / (steps / results[name]):.1f}x")
    full = 12 * 31000
    best = min(results[name] for name in list(results)[1:])
    print(f"  projected full 4-DOF study (12 x 31,000 steps): {full * best / steps:.0f} s")


if __name__ == "__main__":
    main()
