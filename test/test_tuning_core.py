"""The ROS-free core of kernel tuning: the search space and its refusals, the bank of different
plants, candidate scoring, plant draws and the bootstrap statistics."""

import copy
import dataclasses
import math

import numpy as np
import pytest
import yaml

from rbf_controller.core.validation import ConfigError
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig, Trial
from rbf_controller.study.results import trace_metrics
from rbf_controller.tuning.evaluate import OBJECTIVES, evaluate, evaluate_study_tuning
from rbf_controller.tuning import report as tuning_report
from rbf_controller.tuning.robustness import bootstrap_wins, interval, plant_draws
from rbf_controller.tuning.space import SearchSpace
from sim_plant.joint import SimulatedJoint

from conftest import CONFIG


@pytest.fixture(scope="module")
def tune_document():
    return yaml.safe_load((CONFIG / "tune.yaml").read_text())


@pytest.fixture(scope="module")
def space():
    return SearchSpace.from_file(CONFIG / "tune.yaml")


@pytest.fixture(scope="module")
def study():
    return StudyConfig.from_file(CONFIG / "study.yaml")


def _with(document, path, value):
    changed = copy.deepcopy(document)
    *parents, last = path
    node = changed
    for key in parents:
        node = node[key]
    if value is None:
        del node[last]
    else:
        node[last] = value
    return changed


# --- the search space ---------------------------------------------------------------------------


def test_the_default_file_holds_the_study_tuning_inside_every_range(space, study):
    assert space.names == ("eta", "gamma", "neurons", "mu", "s_scale") and not space.tune_lambda
    values = space.values_of(study.controller)
    assert values == {"eta": 10.0, "gamma": 1.0, "neurons": 6, "mu": 100.0, "s_scale": 1.0}
    assert all(space.variable(name).contains(value) for name, value in values.items())
    assert space.variable("neurons").integer and isinstance(space.variable("neurons").low, int)


@pytest.mark.parametrize("path, value, message", [
    (("space", "eta"), {"low": 5.0, "high": 5.0, "log": True}, r"^space\.eta = \[5\.0, 5\.0\] is empty \(low == high\).*allowed: numbers in \[0, 1e\+06\]$"),
    (("space", "gamma"), {"low": 3.0, "high": 0.5, "log": False}, r"^space\.gamma = \[3\.0, 0\.5\] is reversed \(low > high\); allowed: numbers in \[0\.01, 100\]$"),
    (("space", "neurons"), {"low": 1, "high": 12, "log": False}, r"^space\.neurons = \[1, 12\] is outside what the controller accepts for neurons: integers in \[2, 1000\]$"),
    (("space", "mu"), {"low": 1.0, "high": 1e9, "log": True}, r"^space\.mu = \[1\.0, 1000000000\.0\] is outside what the controller accepts for mu: numbers in \[0\.001, 1e\+06\]$"),
    (("space", "s_scale"), {"low": 0.1, "high": float("nan"), "log": True}, r"^space\.s_scale = \[0\.1, nan\]: low and high must be finite numbers"),
    (("space", "eta"), {"low": 0.0, "high": 10.0, "log": True}, r"^space\.eta = \[0\.0, 10\.0\] with log: true needs low > 0"),
    (("space", "neurons"), {"low": 3.5, "high": 12, "log": False}, r"^space\.neurons = \[3\.5, 12\]: neurons is a count"),
    (("space",), {}, r"^space is empty"),
    (("space", "gamma"), None, r"^space: missing range\(s\) for gamma$"),
    (("space", "etta"), {"low": 1.0, "high": 2.0, "log": False}, r"^space: unknown key\(s\) etta"),
    (("robustness", "friction_scale"), [2.0, 0.5], r"^robustness\.friction_scale = \[2, 0\.5\] is reversed"),
    (("weights",), {"tracking": 0, "overshoot": 0, "settling": 0, "effort": 0}, r"^weights are all 0"),
])
def test_bad_ranges_are_refused_in_one_line_naming_variable_values_and_allowed_range(tune_document, path, value,
                                                                                     message):
    with pytest.raises(ConfigError, match=message) as refused:
        SearchSpace.from_mapping(_with(tune_document, path, value))
    assert "\n" not in str(refused.value)


def test_lambda_is_fixed_unless_asked_and_then_a_variable_checked_like_the_others(tune_document, space, study):
    controller = space.controller_config(study.controller, "imq", {"eta": 50.0, "gamma": 0.5, "neurons": 9,
                                                                   "mu": 20.0, "s_scale": 3.0})
    assert (controller.kernel, controller.eta, controller.gamma, controller.neurons, controller.mu,
            controller.s_scale, controller.lam) == ("imq", (50.0,), (0.5,), (9,), (20.0,), (3.0,), study.controller.lam)
    with pytest.raises(ConfigError, match=r"^candidate: unknown key\(s\) lambda"):
        space.controller_config(study.controller, "imq", {**space.values_of(study.controller), "lambda": 40.0})
    tuned = SearchSpace.from_mapping(_with(tune_document, ("tune_lambda",), True))
    assert tuned.names[-1] == "lambda"
    assert tuned.controller_config(study.controller, "imq", {**space.values_of(study.controller),
                                                             "lambda": 40.0}).lam == (40.0,)
    with pytest.raises(ConfigError, match=r"^space\.lambda = \[0\.0, 40\.0\] is outside what the controller "
                                          r"accepts for lambda: numbers in \[0\.1, 10000\]$"):
        SearchSpace.from_mapping(_with(_with(tune_document, ("tune_lambda",), True), ("space", "lambda"),
                                       {"low": 0.0, "high": 40.0, "log": False}))


# --- the bank of different plants -----------------------------------------------------------------


def _different_plants(plant_config):
    return [
        dataclasses.replace(plant_config, position_noise_std=0.0005, velocity_noise_std=0.005, noise_seed=3,
                            payload_mass=0.4),
        dataclasses.replace(plant_config, viscous_friction=1.0, coulomb_friction=2.0),  # no noise
        dataclasses.replace(plant_config, position_noise_std=0.001, noise_seed=3, torque_per_pwm=36.0),
        dataclasses.replace(plant_config, velocity_noise_std=0.01, noise_seed=9, encoder_counts_per_rev=0,
                            home_position=0.1),
        dataclasses.replace(plant_config, position_noise_std=0.0005, velocity_noise_std=0.005, noise_seed=3,
                            payload_mass=0.4),  # the first again: the same noise, drawn from its own stream
    ]


def test_a_bank_of_different_plants_gives_each_lane_the_numbers_of_its_plant_alone(plant_config):
    plants = _different_plants(plant_config)
    rng = np.random.default_rng(1)
    pwm = rng.uniform(-1.5, 1.5, (3000, len(plants)))
    pwm[500:900], pwm[1500:1900] = 1.0, -1.0  # into both stops
    pwm[rng.integers(0, 3000, 10), rng.integers(0, len(plants), 10)] = math.nan
    bank, alone = SimulatedJoint.bank(plants), [SimulatedJoint(p) for p in plants]
    bank_state, states = bank.initial_state(), [a.initial_state() for a in alone]
    for k in range(len(pwm)):
        measured = bank.measure(bank_state)
        for lane, (plant, state) in enumerate(zip(alone, states)):
            single = plant.measure(state)
            assert (measured.position[lane], measured.velocity[lane], measured.effort[lane]) == (
                single.position[0], single.velocity[0], single.effort[0]), (k, lane)
        bank_state = bank.step(bank_state, pwm[k])
        states = [plant.step(state, pwm[k, lane:lane + 1]) for lane, (plant, state) in enumerate(zip(alone, states))]
        assert bank_state.position.tolist() == [s.position[0] for s in states]
        assert bank_state.velocity.tolist() == [s.velocity[0] for s in states]


def test_identical_plants_in_a_bank_keep_the_common_random_numbers(plant_config):
    noisy = dataclasses.replace(plant_config, position_noise_std=0.001, velocity_noise_std=0.01, noise_seed=5)
    bank, copies = SimulatedJoint.bank([noisy] * 3), SimulatedJoint(noisy, lanes=3)
    state = copies.initial_state()
    for _ in range(50):
        a, b = bank.measure(state), copies.measure(state)
        assert a.position.tolist() == b.position.tolist() and a.velocity.tolist() == b.velocity.tolist()


def test_a_bank_refuses_plants_that_cannot_advance_together(plant_config):
    with pytest.raises(ConfigError, match=r"^the lanes of a plant bank advance together: they need one "
                                          r"sample_period and substeps"):
        SimulatedJoint.bank([plant_config, dataclasses.replace(plant_config, substeps=8)])


def test_a_lane_s_closed_loop_numbers_do_not_depend_on_its_neighbours(study, plant_config):
    short = study.subset(kernels=["imq"], references=["square", "sine"], duration=3.0)
    trials = short.trials()
    plants = _different_plants(plant_config)
    first = simulate(trials, [plants[0], plants[3]], short.samples)
    second = simulate(trials, [plants[0], plants[1]], short.samples)
    alone = simulate(trials[:1], plants[0], short.samples)
    for name in ("position", "velocity", "pwm", "weight_norm"):
        np.testing.assert_array_equal(first[0][name], second[0][name])
        np.testing.assert_array_equal(first[0][name], alone[0][name])
    assert not np.array_equal(first[1]["position"], second[1]["position"])
    with pytest.raises(ConfigError, match=r"^simulate: 3 plant configs for 2 trials"):
        simulate(trials, plants[:3], 10)


# --- evaluate -----------------------------------------------------------------------------------


def _direct_objectives(study, controller, plant, samples):
    """The objectives of one candidate as a reader would compute them from simulate + trace_metrics."""
    names = list(study.references)
    baseline = dataclasses.replace(study.controller, kernel="none")
    trials = [Trial(n, study.references[n], c) for n in names for c in (controller, baseline)]
    traces = simulate(trials, plant, samples)
    metrics = {(t.origin.reference_name, t.origin.kernel == "none"): trace_metrics(t) for t in traces}
    dt, end = study.controller.dt, samples * study.controller.dt
    steps = metrics[("square", False)].steps
    windows = np.diff(np.append(steps.step_times_s, end))
    settling = np.where(np.isnan(steps.settling_time_s), windows, steps.settling_time_s)
    assert dt > 0
    return np.array([
        (metrics[("sine", False)].rms_error_deg + metrics[("triangle", False)].rms_error_deg) / 2,
        steps.mean_overshoot_pct,
        settling.mean(),
        np.mean([metrics[(n, False)].rms_pwm / metrics[(n, True)].rms_pwm for n in names]),
    ]), steps


def test_evaluate_gives_the_objectives_computed_directly_from_simulate_and_the_metrics(study, space, plant_config):
    # The trials end 0.1 s after the square's second step (at 6 s), before it can settle: a step
    # that never settles is counted as its whole window, so settling_s stays finite for the optimiser.
    candidates = [{"eta": 1000.0, "gamma": 0.3, "neurons": 4, "mu": 1000.0, "s_scale": 0.05},
                  {"eta": 30.0, "gamma": 2.0, "neurons": 4, "mu": 50.0, "s_scale": 2.0}]
    plants = [plant_config, dataclasses.replace(plant_config, payload_mass=0.8, position_noise_std=0.0005,
                                                noise_seed=11)]
    scores = evaluate(study, "gaussian", candidates, plants, space, duration=6.1)
    assert scores.shape == (2, 2, len(OBJECTIVES)) and np.isfinite(scores).all()
    samples = 3050
    unsettled = 0
    for c, values in enumerate(candidates):
        controller = space.controller_config(study.controller, "gaussian", values)
        for p, plant in enumerate(plants):
            direct, steps = _direct_objectives(study, controller, plant, samples)
            unsettled += steps.unsettled_count
            np.testing.assert_array_equal(scores[c, p], direct)
    assert unsettled == 4  # the penalty was exercised: the last step of each


def test_evaluate_in_two_workers_gives_the_numbers_of_one(study, space):
    candidates = [{"eta": eta, "gamma": 1.0, "neurons": 6, "mu": 100.0, "s_scale": 1.0} for eta in (3.0, 10.0, 40.0)]
    one = evaluate(study, "laplacian", candidates, space=space, duration=3.0)
    two = evaluate(study, "laplacian", candidates, space=space, duration=3.0, workers=2)
    np.testing.assert_array_equal(one, two)


def test_the_study_s_own_tuning_gives_the_study_s_table_numbers(study, space):
    scores = evaluate_study_tuning(study, "imq", None, space)  # the full 62 s trials
    assert scores.shape == (1, 4)
    traces = study.subset(kernels=["none", "imq"]).simulate()
    metrics = {(t.reference_name, t.label): trace_metrics(t) for t in traces}
    imq, none = (lambda r: metrics[(r, "imq")]), (lambda r: metrics[(r, "none")])
    assert imq("square").steps.unsettled_count == 0
    expected = [(imq("sine").rms_error_deg + imq("triangle").rms_error_deg) / 2,
                imq("square").steps.mean_overshoot_pct, imq("square").steps.mean_settling_time_s,
                np.mean([imq(r).rms_pwm / none(r).rms_pwm for r in ("square", "triangle", "sine")])]
    np.testing.assert_array_equal(scores[0], expected)
    # doc/study.md's tables: imq sine 0.071°, triangle 0.074°, square overshoot 4.50 %, settling 0.384 s
    assert (round(imq("sine").rms_error_deg, 3), round(imq("triangle").rms_error_deg, 3)) == (0.071, 0.074)
    assert (round(scores[0, 1], 2), round(scores[0, 2], 3)) == (4.50, 0.384)


def test_a_candidate_the_controller_would_refuse_is_refused(study, space):
    with pytest.raises(ConfigError, match=r"^candidate: missing value\(s\) for s_scale$"):
        evaluate(study, "imq", [{"eta": 1.0, "gamma": 1.0, "neurons": 6, "mu": 10.0}], space=space, duration=2.0)


# --- robustness -----------------------------------------------------------------------------------


def test_plant_draws_stay_in_their_ranges_and_repeat_with_the_seed(space, plant_config):
    spec = space.robustness
    draws = plant_draws(plant_config, spec, 200, seed=4)
    assert len(draws) == 200
    payload = np.array([d.payload_mass for d in draws])
    friction = np.array([d.viscous_friction / plant_config.viscous_friction for d in draws])
    coulomb = np.array([d.coulomb_friction / plant_config.coulomb_friction for d in draws])
    torque = np.array([d.torque_per_pwm / plant_config.torque_per_pwm for d in draws])
    assert spec.payload_mass[0] <= payload.min() and payload.max() <= spec.payload_mass[1]
    assert spec.friction_scale[0] <= friction.min() and friction.max() <= spec.friction_scale[1]
    assert spec.torque_per_pwm_scale[0] <= torque.min() and torque.max() <= spec.torque_per_pwm_scale[1]
    np.testing.assert_allclose(coulomb, friction, rtol=1e-15)  # one factor for both frictions
    assert payload.std() > 0.2 and friction.std() > 0.3  # spread over the ranges, not stuck at one end
    assert all(d.position_noise_std == spec.position_noise_std and d.velocity_noise_std == spec.velocity_noise_std
               for d in draws)
    assert len({d.noise_seed for d in draws}) == 200
    assert plant_draws(plant_config, spec, 200, seed=4) == draws
    assert plant_draws(plant_config, spec, 200, seed=5) != draws
    assert plant_draws(plant_config, spec) == plant_draws(plant_config, spec, spec.draws, spec.seed)


def test_bootstrap_wins_of_a_clearly_better_series_is_one_and_of_equals_one_half():
    rng = np.random.default_rng(0)
    plant_effect = rng.uniform(0.05, 0.2, 32)  # what the draws do to both kernels alike
    better, worse = plant_effect, plant_effect + 0.01 + 0.002 * rng.standard_normal(32)
    assert bootstrap_wins(better, worse) == 1.0
    assert bootstrap_wins(worse, better) == 0.0
    assert bootstrap_wins(better, better) == 0.5
    noisy = plant_effect + 0.05 * rng.standard_normal(32)
    assert bootstrap_wins(noisy, better, seed=3) + bootstrap_wins(better, noisy, seed=3) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="paired by draw"):
        bootstrap_wins(better, worse[:10])


def test_interval_brackets_the_mean_and_narrows_with_more_draws():
    rng = np.random.default_rng(1)
    few, many = rng.normal(2.0, 1.0, 16), rng.normal(2.0, 1.0, 1024)
    mean, low, high = interval(few)
    assert low < mean < high and mean == pytest.approx(few.mean())
    many_mean, many_low, many_high = interval(many)
    assert many_high - many_low < (high - low) / 4 and many_low < 2.0 < many_high
    assert interval(few) == interval(few)  # seeded


def test_the_best_score_s_bootstrap_interval_runs_from_the_best_trial_to_about_the_fourth_best():
    """The reason for MIN_TRIALS_TO_RANK: a resample misses the k best of n trials with
    probability (1 − k/n)^n ≈ e^−k, so the interval's 97.5 % end is about the 4th best trial."""
    scores = np.linspace(1.0, 2.0, 100)[np.random.default_rng(1).permutation(100)]
    bests = tuning_report.best_score_bootstrap(scores, samples=4000, seed=3)
    low, high = tuning_report.bootstrap_interval(bests)
    ordered = np.sort(scores)
    assert low == ordered[0]
    assert ordered[2] <= high <= ordered[4]
    # non-finite scores are never best; none finite gives NaN
    mixed = tuning_report.best_score_bootstrap([np.nan, 2.0, np.inf], seed=0)
    assert set(mixed[np.isfinite(mixed)]) == {2.0} and np.isnan(mixed).any()  # a resample without the 2.0
    assert np.isnan(tuning_report.best_score_bootstrap([np.nan, np.inf])).all()


def test_tuned_kernels_are_ranked_only_from_enough_trials_and_only_where_separated():
    rng = np.random.default_rng(0)
    clear = {"gaussian": 1.0 + rng.uniform(0, 1, 40), "laplacian": 3.0 + rng.uniform(0, 1, 40),
             "imq": 3.0 + rng.uniform(0, 1, 40)}
    rows, sentence = tuning_report.tuned_ranking(clear)
    assert [row[:2] for row in rows] == [["gaussian", "40"], ["laplacian", "40"], ["imq", "40"]]
    assert rows[0][2] == clear["gaussian"].min()
    # gaussian is far below both; laplacian and imq are drawn from one distribution
    assert "gaussian < " in sentence and "≈" in sentence and "Too few" not in sentence
    assert "gaussian lower than" in sentence and "100 % of resamples" in sentence
    few = {**clear, "imq": clear["imq"][:39]}
    rows, sentence = tuning_report.tuned_ranking(few)
    assert rows[2][1] == "39"
    assert sentence.startswith("**Too few trials to rank the tuned kernels**: imq 39 complete trial(s), fewer than 40")
    assert "<" not in sentence and "≈" not in sentence


def test_a_ranking_marks_each_neighbouring_pair_separated_or_not():
    shares = {("a", "b"): 0.99, ("b", "c"): 0.6}
    text, notes = tuning_report.separated_ranking({"c": 3.0, "a": 1.0, "b": 2.0}, lambda x, y: shares[(x, y)])
    assert text == "a < b ≈ c"
    assert notes == ["a lower than b in 99 % of resamples", "b lower than c in 60 % of resamples"]


_MEMORY_PROBE = """
import resource, sys
from rbf_controller.paths import config_file
from rbf_controller.study.config import StudyConfig
from rbf_controller.tuning import evaluate as evaluation
from rbf_controller.tuning.robustness import plant_draws
candidates, draws, duration = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
study = StudyConfig.from_file(config_file("study.yaml")).subset(duration=duration)
space = evaluation.default_space()
tuning = space.values_of(study.controller)
evaluation.evaluate(study, "gaussian", [tuning], None, space, duration=3.0)  # imports and compiling
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
plants = plant_draws(study.plant, space.robustness, draws) if draws else None
evaluation.evaluate(study, "gaussian", [tuning] * candidates, plants, space)
print(1024 * (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before))
"""


@pytest.mark.parametrize("candidates, draws, duration", [(32, 0, 10.0), (1, 10, 40.0)])
def test_tune_s_memory_estimate_covers_what_an_evaluation_takes(candidates, draws, duration):
    """The traces' part of `tune`'s estimate (the nominal batch, or a robustness evaluation of one
    point on `draws` plants) is at least the growth of the peak RSS of that evaluation."""
    import subprocess
    import sys

    from rbf_controller.tuning.cli import TRACE_BYTES_PER_LANE_SAMPLE, memory_estimate

    growth = int(subprocess.run([sys.executable, "-c", _MEMORY_PROBE, str(candidates), str(draws), str(duration)],
                                capture_output=True, text=True, check=True).stdout)
    samples = int(duration * 500)
    # the nominal batch's lanes with no draws; a robustness evaluation (one point, its baseline) with draws
    estimate = memory_estimate(samples, 3, candidates if not draws else 0, 1, draws) - memory_estimate(0, 3, 0, 1, 0)
    lanes = 3 * (candidates + 1) * max(draws, 1)
    assert growth <= estimate
    assert estimate <= 1.5 * lanes * samples * TRACE_BYTES_PER_LANE_SAMPLE  # and not far above it


def test_plants_scored_a_group_at_a_time_give_the_numbers_of_one_bank(study, space, monkeypatch):
    """Robustness draws are scored PLANTS_PER_BANK at a time (memory bounded whatever the
    draws): bit for bit the numbers of all the plants in one bank."""
    from rbf_controller.tuning import evaluate as evaluation

    short = study.subset(duration=4.0)
    plants = plant_draws(short.plant, space.robustness, 5)
    candidates = [space.values_of(short.controller)]
    monkeypatch.setattr(evaluation, "PLANTS_PER_BANK", 5)
    one_bank = evaluate(short, "imq", candidates, plants, space)
    monkeypatch.setattr(evaluation, "PLANTS_PER_BANK", 2)
    assert np.array_equal(evaluate(short, "imq", candidates, plants, space), one_bank)
    assert one_bank.shape == (1, 5, 4)
