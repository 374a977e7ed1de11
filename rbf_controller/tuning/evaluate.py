"""Score tuning candidates of one kernel: the study's three references, many candidates at once.

A candidate is {variable: value} in a `SearchSpace`'s names (eta, gamma, neurons, mu, s_scale,
and lambda when tuned). `evaluate` runs every candidate on every reference and plant, plus the
baseline `none` controller once per plant and reference, as lanes of ONE `study.closed_loop.simulate`
call (one controller bank and one plant bank), and scores the traces with
`study.results.trace_metrics`, the tables' own metrics. Objectives, all minimised:

    tracking_deg   mean RMS_e over the smooth references (sine, triangle) [deg]
    overshoot_pct  mean overshoot over the square's steps [%]
    settling_s     mean settling time over the square's steps [s]; a step that never settles
                   into its ±2 % band counts as its whole evaluation window (the time to the
                   next step, or to the end of the trial, samples · dt): the tables' NaN would break the
                   optimiser, and dropping the step would reward never settling
    effort_ratio   mean over all references of RMS_PWM / RMS_PWM of the baseline on the same
                   plant and reference [-]

No ROS, no optuna. Lanes do not interact; a lane's plant numbers do not depend on its neighbours
(`SimulatedJoint.bank`), and neither do its controller's while the bank's candidates share one
neuron count. With several neuron counts the bank pads every network to the largest, and numpy's
dot product sums a padded row in another order once it is long enough (16 and more here), so a
lane's numbers can move in the last bits with the bank it is in: rounding, not a change of result.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from sim_plant.joint import PlantConfig

from rbf_controller.core.naming import BASELINE
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig, Trial
from rbf_controller.study.results import trace_metrics
from rbf_controller.tuning.space import SearchSpace

OBJECTIVES = ("tracking_deg", "overshoot_pct", "settling_s", "effort_ratio")
# Plants scored in one bank at most: more (robustness draws) are scored a group after another, so
# the traces held at once, and the memory, do not grow with the number of plants. The groups give
# the same numbers bit for bit: a lane's numbers do not depend on the plants of its neighbours.
PLANTS_PER_BANK = 16
SMOOTH_SHAPES = ("sine", "triangle")
STEP_SHAPE = "square"


def default_space() -> SearchSpace:
    """The package's config/tune.yaml."""
    return SearchSpace.from_file(config_file("tune.yaml"))


def evaluate(study: StudyConfig, kernel: str, candidates: Sequence[Mapping],
             plants: Sequence[PlantConfig] | None = None, space: SearchSpace | None = None,
             duration: float | None = None, *, workers: int = 1) -> np.ndarray:
    """Objectives of each candidate on each plant: shape (len(candidates), len(plants), 4), in
    OBJECTIVES order (module docstring).

    study      the single-link study: its controller is the base every candidate modifies, its
               references are those tracked (at least one sine or triangle, and a square)
    kernel     the kernel of every candidate
    plants     default [study.plant], the nominal one
    space      default config/tune.yaml; checks the candidates' names and values
    duration   trial length [s]; default the study's (62 s)
    workers    processes to split the lanes over (1: this process; 2: one per core): the
               candidates in contiguous groups, each with its own baseline lanes, or, for fewer
               candidates than workers, the plants
    In one process the plants are scored PLANTS_PER_BANK at a time (the same numbers), so the
    memory held is that of at most 16 plants' traces however many are given.
    ConfigError for a candidate the space or the controller refuses, or a study that is not the
    single link's.
    """
    space = space or default_space()
    plants = [study.plant] if plants is None else list(plants)
    if study.model != "single_link":
        raise ConfigError(f"tuning runs on the single-link study (model single_link), not {study.model}")
    if not plants:
        raise ConfigError("evaluate needs at least one plant")
    candidates = list(candidates)
    references = _references(study)
    if not candidates:
        return np.empty((0, len(plants), len(OBJECTIVES)))
    controllers = [space.controller_config(study.controller, kernel, values) for values in candidates]
    baseline = dataclasses.replace(study.controller, kernel=BASELINE)
    samples = int(round((study.duration if duration is None else duration) * study.controller.rate_hz))
    if workers > 1 and len(candidates) >= 2:
        # Candidates split into contiguous groups, each with its own baseline lanes (a baseline
        # lane computes the same numbers in any bank: its activations and weights are zero).
        groups = [g for g in np.array_split(np.arange(len(candidates)), min(workers, len(candidates))) if len(g)]
        jobs = [([controllers[i] for i in g], baseline, references, plants, samples) for g in groups]
        return np.concatenate(_in_workers(jobs), axis=0)
    if workers > 1 and len(plants) >= 2:
        groups = [g for g in np.array_split(np.arange(len(plants)), min(workers, len(plants))) if len(g)]
        jobs = [(controllers, baseline, references, [plants[i] for i in g], samples) for g in groups]
        return np.concatenate(_in_workers(jobs), axis=1)
    groups = [plants[i:i + PLANTS_PER_BANK] for i in range(0, len(plants), PLANTS_PER_BANK)]
    return np.concatenate([_score((controllers, baseline, references, group, samples)) for group in groups], axis=1)


def evaluate_study_tuning(study: StudyConfig, kernel: str, plants: Sequence[PlantConfig] | None = None,
                          space: SearchSpace | None = None, duration: float | None = None) -> np.ndarray:
    """Objectives of the study's shared tuning (its controller as configured) with `kernel`, to
    mark on that kernel's front: shape (len(plants), 4), OBJECTIVES order; `evaluate` of that
    one candidate."""
    space = space or default_space()
    return evaluate(study, kernel, [space.values_of(study.controller)], plants, space, duration)[0]


def _references(study: StudyConfig) -> dict:
    references = dict(study.references)
    shapes = {r.shape for r in references.values()}
    if not shapes & set(SMOOTH_SHAPES) or STEP_SHAPE not in shapes:
        raise ConfigError(f"tuning needs a smooth reference (sine or triangle) and a square one; the study has "
                          f"{', '.join(f'{n} ({r.shape})' for n, r in references.items())}")
    return references


def _score(job) -> np.ndarray:
    """One bank: every controller and the baseline on every reference and plant, lanes
    plant-major, then reference, then candidate (the baseline last); (candidates, plants, 4)."""
    controllers, baseline, references, plants, samples = job
    trials, lane_plants = [], []
    for plant in plants:
        for name, reference in references.items():
            for controller in (*controllers, baseline):
                trials.append(Trial(name, reference, controller))
                lane_plants.append(plant)
    traces = simulate(trials, lane_plants, samples)
    metrics = [trace_metrics(trace) for trace in traces]
    per_plant = len(references) * (len(controllers) + 1)
    scores = np.empty((len(controllers), len(plants), len(OBJECTIVES)))
    for p in range(len(plants)):
        lanes = iter(range(p * per_plant, (p + 1) * per_plant))
        per_reference = {name: [metrics[next(lanes)] for _ in range(len(controllers) + 1)] for name in references}
        # A last step's window runs to the end of the trial: the stamp the next sample would have.
        end = samples * baseline.dt
        scores[:, p] = _objectives(references, per_reference, end, len(controllers))
    return scores


def _objectives(references, per_reference, end: float, candidates: int) -> np.ndarray:
    """(candidates, 4) from each reference's TrialMetrics (candidates, then the baseline); `end`
    [s] the end of the trials (samples · dt)."""
    smooth = [n for n, r in references.items() if r.shape in SMOOTH_SHAPES]
    square = [n for n, r in references.items() if r.shape == STEP_SHAPE]
    out = np.empty((candidates, len(OBJECTIVES)))
    for c in range(candidates):
        tracking = np.mean([per_reference[n][c].rms_error_deg for n in smooth])
        overshoot, settling = [], []
        for n in square:
            steps = per_reference[n][c].steps
            if steps.step_count == 0:
                raise ConfigError(f"the trials are too short to hold a step of reference {n} "
                                  f"(the first comes at {references[n].start_delay:g} s)")
            overshoot.append(steps.mean_overshoot_pct)
            settling.append(penalised_settling_s(steps, end))
        effort = np.mean([per_reference[n][c].rms_pwm / per_reference[n][-1].rms_pwm for n in references])
        out[c] = (tracking, np.mean(overshoot), np.mean(settling), effort)
    return out


def penalised_settling_s(steps, end_s: float) -> float:
    """Mean settling time [s] of a StepResponse with each unsettled step counted as its whole
    evaluation window: from its step to the next step, or to `end_s` (the end of the trial,
    samples · dt: where the next sample would be) for the last one."""
    window = np.diff(np.append(steps.step_times_s, end_s))
    settling = np.where(np.isnan(steps.settling_time_s), window, steps.settling_time_s)
    return float(np.mean(settling)) if settling.size else math.nan


def _in_workers(jobs) -> list[np.ndarray]:
    """_score of each job in its own process, results in order."""
    # Forked workers start at once with everything imported; a process with other threads is
    # not forked (fork copies their locks), as study.closed_loop.simulate_arm.
    start = "fork" if threading.active_count() == 1 else "spawn"
    with ProcessPoolExecutor(len(jobs), mp_context=multiprocessing.get_context(start)) as pool:
        return list(pool.map(_score, jobs))
