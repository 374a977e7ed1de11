"""Benchmark: speed of the offline closed loop and of the whole 12-trial offline study.

    .venv/bin/python benchmarks/offline_study.py

Prints figures; asserts nothing (timing targets live here, not in the tests). Target of issue 2:
the full study (12 trials x 31,000 control steps = 372,000 steps) in under 5 s on 2 cores; of
issue 12: under 1 s. The study runs compiled (rbf_controller.study.compiled_loop) where numba is;
the numpy bank's figures are printed beside it, and what the compiled loop costs once per
process: importing numba, loading the loop from numba's cache, compiling it into an empty cache.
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

from rbf_controller.study import compiled_loop  # noqa: E402
from rbf_controller.study.closed_loop import simulate  # noqa: E402
from rbf_controller.study.config import StudyConfig  # noqa: E402
from rbf_controller.study.results import study_results  # noqa: E402


def best_of(repeats, function):
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - started)
    return min(times), result


FIRST_RUN = """
import sys, time
started = time.perf_counter()
import numba
imported = time.perf_counter()
sys.path.insert(0, sys.argv[1])
from rbf_controller.study import compiled_loop
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
study = StudyConfig.from_file(sys.argv[1] + "/config/study.yaml")
trials = study.trials()
loaded = time.perf_counter()
assert compiled_loop.available(), compiled_loop.unavailable_reason()
simulate(trials, study.plant, 10)
ready = time.perf_counter()
print(imported - started, ready - loaded)
"""


def first_run(cache_dir: str | None) -> tuple[float, float]:
    """(numba import [s], compiled loop ready [s]) in a new process; cache_dir: numba's cache
    directory (an empty one: compile), None: its default (loaded from the cache)."""
    env = os.environ.copy()
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    result = subprocess.run([sys.executable, "-c", FIRST_RUN, str(REPO)], check=True, capture_output=True, text=True,
                            env=env)
    numba_import, ready = (float(v) for v in result.stdout.split())
    return numba_import, ready


def main() -> None:
    study = StudyConfig.from_file(REPO / "config" / "study.yaml")
    trials = study.trials()
    steps = len(trials) * study.samples
    compiled = compiled_loop.available()
    if not compiled:
        print(f"compiled loop not available: {compiled_loop.unavailable_reason()}; numpy only")
    engines = (("compiled", True), ("numpy", False)) if compiled else (("numpy", False),)

    bank_seconds = {}
    for engine, flag in engines:
        single_seconds, _ = best_of(3, lambda: simulate(trials[1:2], study.plant, 5000, compiled=flag))
        print(f"{engine:8s} one trial alone:        {5000 / single_seconds:10,.0f} control steps/s "
              f"({1e6 * single_seconds / 5000:.1f} µs per step: controller + plant + logging)")
        bank_seconds[engine], traces = best_of(3, lambda: simulate(trials, study.plant, study.samples, compiled=flag))
        print(f"{engine:8s} 12 trials side by side: {steps / bank_seconds[engine]:10,.0f} control steps/s "
              f"({bank_seconds[engine]:.2f} s for {steps:,} steps; {1e6 * bank_seconds[engine] / study.samples:.1f} µs "
              f"per bank step)" + ("  (target < 1 s)" if flag else ""))
    if compiled:
        print(f"compiled / numpy: {bank_seconds['numpy'] / bank_seconds['compiled']:.0f}x faster")
        with tempfile.TemporaryDirectory() as cache:
            numba_import, compile_seconds = first_run(cache)
        _, load_seconds = first_run(None)
        print(f"once per process: numba import {numba_import:.2f} s; compiled loop ready {load_seconds:.2f} s from "
              f"numba's cache, {compile_seconds:.2f} s compiling into an empty one")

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


if __name__ == "__main__":
    main()
