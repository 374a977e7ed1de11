"""Helpers shared by several test files, without ROS (the ROS ones are in ros_helpers.py).

Test files import these by name (`from helpers import assert_same_bits`), never from another
test module: a helper has one definition, here, and no test file reaches into another's
private names.

- `assert_same_bits(actual, expected, what)`: two arrays equal bit for bit.
- `assert_same_trace_bits(traces, reference)`: two lists of `core.trace.Trace` equal bit for bit.
- `square_steps_with_known_answers()`: a square reference and a response built so that each
  step's overshoot and settling time are known exactly (for the metrics and the tables).
- `run_metrics(argv, capsys)`, `read_csv(path)`: the `metrics` command in this process, and
  what it wrote.
- `billion_laughs(path)`: a "billion laughs" YAML file (9^9 strings from 600 bytes).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

METRICS_DT = 0.01  # [s] the sample period of `square_steps_with_known_answers`


# -- bit-for-bit comparisons ----------------------------------------------------------------------

def assert_same_bits(actual, expected, what: str) -> None:
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape and actual.dtype == expected.dtype, what
    assert np.array_equal(actual, expected, equal_nan=True), what  # values and NaN positions
    # ... and the bits: the sign of every zero, every NaN's payload.
    if actual.dtype in (np.longdouble, np.clongdouble) and np.finfo(np.longdouble).nmant == 63:
        # x87 extended precision: 10 bytes of value in 16, the rest is padding that holds anything.
        actual, expected = (np.ascontiguousarray(a).view(np.uint8).reshape(-1, 16)[:, :10] for a in (actual, expected))
    assert actual.tobytes() == expected.tobytes(), what


def assert_same_trace_bits(compiled, reference) -> None:
    """Same number of traces, and per lane the same fields, label and float64 bits of every field."""
    assert len(compiled) == len(reference)
    for lane, (ours, theirs) in enumerate(zip(compiled, reference)):
        assert ours.fields == theirs.fields and ours.label == theirs.label
        for name in theirs.fields:
            assert np.array_equal(ours[name].view(np.int64), theirs[name].view(np.int64)), f"lane {lane}: {name}"


# -- metrics inputs with known answers --------------------------------------------------------------

def square_steps_with_known_answers() -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(t [s], reference [rad], position [rad], expected per-step results): a square reference
    0 → a → -a → a → 0 sampled every METRICS_DT, with a constructed response of known answers.

    In each window the error relative to the signed amplitude A is -0.5 (approaching), then the
    overshoot p (or -0.3 when p = 0: still lagging, no overshoot), each for half of n samples,
    then -0.01 (inside the 2 % band on the near side). Settling time is therefore n·dt exactly.
    """
    a, segment = 0.1, 200
    levels = np.array([0.0, a, -a, a, 0.0])
    overshoot_fraction = np.array([0.10, 0.25, 0.0, 0.05])
    outside_samples = np.array([40, 60, 30, 25])
    t = np.arange(segment * levels.size) * METRICS_DT
    reference = np.repeat(levels, segment)
    position = reference.copy()
    for i, (p, n) in enumerate(zip(overshoot_fraction, outside_samples)):
        start = (i + 1) * segment
        amplitude = levels[i + 1] - levels[i]
        relative_error = np.full(segment, -0.01)
        relative_error[: n // 2] = -0.5
        relative_error[n // 2: n] = p if p > 0 else -0.3
        position[start: start + segment] = levels[i + 1] + amplitude * relative_error
    expected = {
        "step_times_s": np.array([2.0, 4.0, 6.0, 8.0]),
        "amplitudes_deg": np.degrees([a, -2 * a, 2 * a, -a]),
        "overshoot_pct": 100 * overshoot_fraction,
        "settling_time_s": outside_samples * METRICS_DT,
    }
    return t, reference, position, expected


# -- the metrics command ----------------------------------------------------------------------------

def run_metrics(argv, capsys) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of the `metrics` command run in this process on `argv`."""
    from rbf_controller.scoring.metrics_cli import main

    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


# -- hostile files ---------------------------------------------------------------------------------

#: A "billion laughs": nine levels of nine aliases of the level below, 9^9 = 387 million strings
#: once expanded, from about 600 bytes; its first anchor is at line 1, column 4.
BILLION_LAUGHS = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]'] + [
    f"{chr(98 + k)}: &{chr(98 + k)} [" + ", ".join([f"*{chr(97 + k)}"] * 9) + "]" for k in range(8)]


def billion_laughs(path: Path, heading: str = "", indent: str = "") -> Path:
    """Write `BILLION_LAUGHS` at `path`, each line after `indent`, after the lines `heading`
    (e.g. a ROS parameter file's `controller:` / `ros__parameters:`). Returns `path`."""
    path.write_text(heading + "".join(f"{indent}{line}\n" for line in BILLION_LAUGHS))
    return path
