"""The `tune` command with a cheap, deterministic evaluation, for test/test_tune.py.

`install()` replaces `rbf_controller.tuning.evaluate.evaluate` and `.evaluate_study_tuning` by
fakes of the same signature and shapes whose objectives are functions of the candidate's values
(no simulation), so the command's storage, resumption, distribution and output logic runs in
seconds; the search space, the plant draws and the statistics stay the real ones. Run as a script
it is `tune` with that evaluation (the tests start it as a subprocess to kill it or to run two
workers); TUNE_FAKE_DELAY=<s> makes each evaluation sleep, so that a test can kill a run mid-batch.
"""

import math
import os
import sys
import time

import numpy as np

from rbf_controller.tuning import evaluate as evaluation

_KERNEL_OFFSET = {"gaussian": 0.0, "laplacian": 0.3, "imq": 0.6}


def _objectives(kernel: str, values, plant_index: int) -> np.ndarray:
    """(4,) OBJECTIVES of one candidate on plant `plant_index` (-1: the nominal plant)."""
    offset = _KERNEL_OFFSET[kernel]
    eta, gamma = math.log10(values["eta"]), math.log(values["gamma"])
    scale = 1.0 + 0.05 * math.sin(3.0 * plant_index + offset) if plant_index >= 0 else 1.0
    tracking = 0.2 + (eta - 2.0) ** 2 + 0.3 * gamma ** 2 + 0.1 * offset
    overshoot = 1.0 + eta + 0.1 * values["neurons"] + offset
    settling = 0.5 + 0.2 * abs(math.log10(values["mu"]) - 2.0) + 0.05 * values["s_scale"] + 0.1 * offset
    effort = 1.0 + 0.05 * eta + 0.01 * gamma ** 2
    return scale * np.array([tracking, overshoot, settling, effort])


def evaluate(study, kernel, candidates, plants=None, space=None, duration=None, *, workers=1) -> np.ndarray:
    """As `evaluate.evaluate`: (len(candidates), len(plants), 4), plants default the nominal one;
    the space refuses a candidate as the real evaluation's does."""
    space = space or evaluation.default_space()
    for values in candidates:
        space.controller_config(study.controller, kernel, values)
    delay = float(os.environ.get("TUNE_FAKE_DELAY", "0"))
    if delay:
        time.sleep(delay)
    indices = [-1] if plants is None else range(len(plants))
    return np.array([[_objectives(kernel, c, p) for p in indices] for c in candidates]).reshape(
        len(candidates), len(indices), len(evaluation.OBJECTIVES))


def evaluate_study_tuning(study, kernel, plants=None, space=None, duration=None) -> np.ndarray:
    """As `evaluate.evaluate_study_tuning`: (len(plants), 4) of the study's own tuning."""
    space = space or evaluation.default_space()
    return evaluate(study, kernel, [space.values_of(study.controller)], plants, space, duration)[0]


def install(monkeypatch=None) -> None:
    """In this process; with pytest's `monkeypatch`, undone after the test."""
    set_attribute = monkeypatch.setattr if monkeypatch else setattr
    set_attribute(evaluation, "evaluate", evaluate)
    set_attribute(evaluation, "evaluate_study_tuning", evaluate_study_tuning)


if __name__ == "__main__":
    install()
    from rbf_controller.tuning.cli import main

    sys.exit(main(sys.argv[1:]))
