"""Benchmark: speed of the offline closed loop and of the whole 12-trial offline study.

    .venv/bin/python benchmarks/offline_study.py

Prints figures; asserts nothing (timing targets live here, not in the tests). Target of issue 2:
the full study (12 trials x 31,000 control steps = 372,000 steps) in under 5 s on 2 cores.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rbf_controller.study.config import StudyConfig, simulate  # noqa: E402
from rbf_controller.study.results import study_results  # noqa: E402


def best_of(repeats, function):
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - started)
    return min(times), result


def main() -> None:
    study = StudyConfig.from_file(REPO / "config" / "study.yaml")
    trials = study.trials()
    steps = len(trials) * study.samples

    single_seconds, _ = best_of(3, lambda: simulate(trials[1:2], study.plant, 5000))
    print(f"one trial alone:            {5000 / single_seconds:10,.0f} control steps/s "
          f"({1e6 * single_seconds / 5000:.1f} µs per step: controller + plant + logging)")

    bank_seconds, traces = best_of(3, lambda: simulate(trials, study.plant, study.samples))
    print(f"12 trials side by side:     {steps / bank_seconds:10,.0f} control steps/s "
          f"({bank_seconds:.2f} s for {steps:,} steps)")

    metrics_seconds, _ = best_of(3, lambda: study_results(study, traces))
    print(f"metrics and tables of the 12 trials: {metrics_seconds:7.3f} s")

    for label, extra in (("tables only (--no-report)", ["--no-report"]), ("with figures and report", [])):
        with tempfile.TemporaryDirectory() as out:
            started = time.perf_counter()
            subprocess.run([sys.executable, "-m", "rbf_controller.study.experiment", "--offline", "--quiet", "--out", out,
                            *extra], check=True, cwd=REPO, stdout=subprocess.DEVNULL, env=os.environ.copy())
            cli_seconds = time.perf_counter() - started
        print(f"`experiment --offline` end to end, {label}: {cli_seconds:.2f} s"
              + ("  (target < 5 s)" if extra else ""))
    print(f"ratio study / single-trial step cost: {bank_seconds / steps / single_seconds * 5000:.3f} "
          "(cost per trial-step relative to one trial alone)")


if __name__ == "__main__":
    main()
