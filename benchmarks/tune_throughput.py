"""Benchmark: tuning candidates evaluated per minute through the vectorised bank (issue 11).

    .venv/bin/python benchmarks/tune_throughput.py [--batches 8,32,96] [--duration 62] [--workers 1,2]

A candidate trial is one candidate of the search space (config/tune.yaml, drawn at random, seeded)
on the study's three references (sine, triangle, square) for the full trial length, scored
(`tuning.evaluate.evaluate`, which adds the baseline lanes it needs). Prints candidate trials per
minute for each batch size and worker count; the issue's target is >= 200/min on 2 cores. Asserts
nothing.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from rbf_controller.study.config import StudyConfig  # noqa: E402
from rbf_controller.tuning.evaluate import evaluate  # noqa: E402
from rbf_controller.tuning.space import SearchSpace  # noqa: E402


def random_candidates(space: SearchSpace, count: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    candidates = []
    for _ in range(count):
        values = {}
        for v in space.variables:
            if v.integer:
                values[v.name] = int(rng.integers(v.low, v.high + 1))
            elif v.log:
                values[v.name] = float(math.exp(rng.uniform(math.log(v.low), math.log(v.high))))
            else:
                values[v.name] = float(rng.uniform(v.low, v.high))
        candidates.append(values)
    return candidates


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="8,32,96", help="candidates per evaluate call, comma-separated")
    parser.add_argument("--duration", type=float, default=62.0, help="trial length [s] (62: the study's)")
    parser.add_argument("--workers", default="1,2", help="worker processes, comma-separated")
    parser.add_argument("--kernel", default="gaussian")
    args = parser.parse_args(argv)
    study = StudyConfig.from_file(REPO / "config" / "study.yaml")
    space = SearchSpace.from_file(REPO / "config" / "tune.yaml")
    scale = 62.0 / args.duration
    print(f"kernel {args.kernel}, {args.duration:g} s trials"
          + ("" if scale == 1.0 else f" (rates scaled to 62 s trials: x{1 / scale:.3f})"))
    for workers in (int(w) for w in args.workers.split(",")):
        for batch in (int(b) for b in args.batches.split(",")):
            candidates = random_candidates(space, batch, seed=batch)
            started = time.perf_counter()
            scores = evaluate(study, args.kernel, candidates, space=space, duration=args.duration, workers=workers)
            seconds = time.perf_counter() - started
            assert scores.shape == (batch, 1, 4) and np.isfinite(scores).all()
            lanes = 3 * (batch + workers)
            print(f"workers {workers}, batch {batch:4d} ({lanes:4d} lanes): {seconds:7.2f} s, "
                  f"{60.0 * batch / (seconds * scale):7.1f} candidate trials/min (target >= 200)")


if __name__ == "__main__":
    main()
