"""What `tune` writes after a run, from every complete trial in the store (not only this run's).

    fronts.csv              per kernel, the Pareto-front trials: number, the four objectives,
                            the weighted score, the parameters, and which one is the best
    best_<kernel>.yaml      the front's best point for the weighting, as a ROS parameter file
                            (`controller: ros__parameters: {...}`) for `controller --params-file`
    robustness.csv          with robustness draws: per kernel and tuning (the study's shared one
                            and the tuned best), mean and 95 % interval (`robustness.interval`)
                            of each metric and of the score over the draws
    figures/pareto_fronts.png   the fronts of all kernels, in the six pairwise projections of
                                the four objectives; the study's shared tuning and the best marked
    figures/importances.png     per kernel, the parameters' importance for each objective and for
                                the weighted score (PED-ANOVA, `optuna.importance`)
    figures/robustness.png      per metric, mean and 95 % interval over the plant draws, and
                                the bootstrap win rates between kernels in report.md
    report.md               tables, figures, and how to open the studies in optuna-dashboard

**Ranking the tuned kernels.** A kernel's tuned best is the lowest score among its complete
trials, a minimum over however many trials the sampler has drawn, so its order between kernels is
stated only with its spread: per kernel the number of complete trials, the best score and its
95 % bootstrap interval over the trials (`best_score_bootstrap`: each kernel's trials resampled
with replacement, the best of each resample), and for each pair of neighbours in the order the
share of resamples in which the better one's best is lower (`bootstrap_share_lower`); they are
"<" from RANK_LEVEL = 95 %, "≈" (not separated) below. No order is given at all while a kernel has
fewer than MIN_TRIALS_TO_RANK = 40 complete trials: a resample misses the k best trials with
probability (1 − k/n)^n ≈ e^−k, so the interval's 97.5 % end is about the 4th best trial whatever
n is; only from n = 40 are those four the best 10 % of the kernel's trials, and below that the
interval (and the "best") says more about which trials happened to be drawn than about the
kernel. The shared tuning's scores are single evaluations on the nominal plant (nothing is
sampled), so their order is exact for that plant; the robustness ranking marks "≈" where the
bootstrap over the plant draws does not separate a pair at RANK_LEVEL.

**The weighted score** of a point is Σ_k w_k f_k / f_k^ref, with f_k^ref the study's shared
tuning's objective k on the nominal plant, averaged over the tuned kernels (one reference for all
kernels, so scores compare across kernels; 1 per objective = as good as the shared tuning). An
objective whose reference is not a positive finite number (no overshoot at all, a step that
never settles) is referred to the median over the complete trials instead.

The figures are drawn by `report.tuning_figures`, from the arrays this module computes. No ROS import.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import math
from pathlib import Path

import numpy as np
import yaml
from rbf_controller.report import tuning_figures
from rbf_controller.tuning import robustness
from rbf_controller.tuning.space import SearchSpace, Weights

FIGURES = "figures"
LABELS = {"tracking_deg": "tracking RMS_e [deg]", "overshoot_pct": "overshoot [%]",
          "settling_s": "settling [s]", "effort_ratio": "effort RMS_PWM / baseline [-]"}
SCORE = "score"
ROBUSTNESS_LEVEL = 0.95
MIN_TRIALS_TO_RANK = 40  # complete trials per kernel before the tuned kernels are ranked (module docstring)
RANK_LEVEL = 0.95  # share of bootstrap resamples that separates two kernels ("<"), else "≈"
BEST_LEVEL = 0.95  # the best score's bootstrap interval


def _label(objective: str) -> str:
    return LABELS.get(objective, objective)


# --------------------------------------------------------------------------------------------
# Numbers


def complete_trials(study) -> list:
    from optuna.trial import TrialState

    return study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))


def references(shared: dict[str, np.ndarray], trials_by_kernel: dict[str, list]) -> np.ndarray:
    """f^ref (4,): the shared tuning's objectives averaged over kernels, or the trials' median."""
    mean_shared = np.nanmean(np.stack(list(shared.values())), axis=0)
    values = np.array([t.values for trials in trials_by_kernel.values() for t in trials], float)
    result = np.ones(len(mean_shared))
    for k, value in enumerate(mean_shared):
        if np.isfinite(value) and value > 0:
            result[k] = value
        elif values.size and np.isfinite(np.median(values[:, k])) and np.median(values[:, k]) > 0:
            result[k] = np.median(values[:, k])
    return result


def weighted_score(values, weights: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Σ_k w_k f_k / f_k^ref over the last axis."""
    return np.sum(np.asarray(values, float) * (weights / reference), axis=-1)


def best_score_bootstrap(scores, samples: int = 2000, seed: int = 0) -> np.ndarray:
    """(samples,) the lowest score of each bootstrap resample of one kernel's trials.

    scores: (n,) the weighted score of each complete trial; non-finite ones (an objective that
    could not be computed) count as never best. Each resample draws n trials with replacement.
    All NaN when no score is finite."""
    values = np.asarray(scores, dtype=float).ravel()
    values = np.where(np.isfinite(values), values, np.inf)
    if values.size == 0 or not np.isfinite(values).any():
        return np.full(int(samples), np.nan)
    rows = np.random.default_rng(seed).integers(0, values.size, size=(int(samples), values.size))
    best = values[rows].min(axis=1)
    return np.where(np.isfinite(best), best, np.nan)


def bootstrap_interval(bests: np.ndarray, level: float = BEST_LEVEL) -> tuple[float, float]:
    """(low, high): the percentile interval at `level` of bootstrap values (NaN ones ignored)."""
    tail = 100.0 * (1.0 - level) / 2.0
    finite = bests[np.isfinite(bests)]
    if finite.size == 0:
        return math.nan, math.nan
    low, high = np.percentile(finite, [tail, 100.0 - tail])
    return float(low), float(high)


def bootstrap_share_lower(bests_a: np.ndarray, bests_b: np.ndarray) -> float:
    """The share of resamples in which a's best is lower than b's (independent resamples of two
    kernels' trials, pairs taken in order), ties counting half; NaN where either is NaN."""
    valid = np.isfinite(bests_a) & np.isfinite(bests_b)
    if not valid.any():
        return math.nan
    a, b = bests_a[valid], bests_b[valid]
    return float(np.mean(a < b) + 0.5 * np.mean(a == b))


def separated_ranking(values: dict[str, float], share_lower) -> tuple[str, list[str]]:
    """The kernels by `values` (lowest first) joined by "<" where `share_lower(a, b)` (the share
    of resamples in which a beats b) reaches RANK_LEVEL and "≈" where it does not, and a note per
    neighbouring pair with its share."""
    order = [k for k, _ in sorted(values.items(), key=lambda item: item[1])]
    text, notes = order[0] if order else "", []
    for better, worse in zip(order, order[1:]):
        share = share_lower(better, worse)
        text += f" {'<' if share >= RANK_LEVEL else '≈'} {worse}"
        notes.append(f"{better} lower than {worse} in {100 * share:.0f} % of resamples")
    return text, notes


def tuned_ranking(scores_by_kernel: dict[str, np.ndarray], samples: int = 2000) -> tuple[list[list], str]:
    """The rows (kernel, complete trials, best score, its interval) and the sentence on the
    ranking of the tuned best points, from each kernel's complete trials' scores (n_k,).

    Too few complete trials (< MIN_TRIALS_TO_RANK for any kernel): no order, and why."""
    bests = {k: best_score_bootstrap(scores, samples, seed=i) for i, (k, scores) in enumerate(scores_by_kernel.items())}
    rows = []
    for kernel, scores in scores_by_kernel.items():
        finite = np.asarray(scores, float)[np.isfinite(np.asarray(scores, float))]
        low, high = bootstrap_interval(bests[kernel])
        rows.append([kernel, str(len(scores)), float(finite.min()) if finite.size else math.nan,
                     f"[{_number(low)}, {_number(high)}]"])
    few = {k: len(s) for k, s in scores_by_kernel.items() if len(s) < MIN_TRIALS_TO_RANK}
    if few:
        counts = ", ".join(f"{k} {n}" for k, n in few.items())
        return rows, (f"**Too few trials to rank the tuned kernels**: {counts} complete trial(s), fewer than "
                      f"{MIN_TRIALS_TO_RANK} per kernel. Their best scores above are the lowest of few random draws; "
                      "the interval's upper end is about the 4th best trial, which with so few trials is not near "
                      "the kernel's best. Run more trials (the same command adds them) before comparing.")
    text, notes = separated_ranking({k: float(np.nanmin(b)) if np.isfinite(b).any() else math.inf
                                     for k, b in bests.items()},
                                    lambda a, b: bootstrap_share_lower(bests[a], bests[b]))
    return rows, (f"Ranking of the tuned best points by score, nominal plant: **{text}** (< separated in at least "
                  f"{100 * RANK_LEVEL:g} % of bootstrap resamples of the trials, ≈ not; " + "; ".join(notes) + ").")


def importances(study, objectives, score) -> dict[str, dict[str, float]]:
    """{target: {parameter: importance}} for each objective and the weighted score; {} when the
    study has too few trials.

    PED-ANOVA (Optuna's default evaluator; fANOVA would need scikit-learn): how much each
    parameter's distribution differs between the best 10 % of the trials for the target and all
    of them. A multi-objective study needs a `target`: each objective in turn, then the score."""
    import optuna

    targets = {name: (lambda t, k=k: t.values[k]) for k, name in enumerate(objectives)}
    targets[SCORE] = lambda t: float(score(t.values))
    result = {}
    for name, target in targets.items():
        try:
            evaluator = optuna.importance.PedAnovaImportanceEvaluator()
            result[name] = optuna.importance.get_param_importances(study, evaluator=evaluator, target=target)
        except (ValueError, RuntimeError, ZeroDivisionError):
            return {}
    if not any(result.values()):
        return {}
    return result


def controller_parameters(config) -> dict:
    """A ControllerConfig as a ROS parameter section: dotted names nested (nominal.mass ->
    nominal: {mass}), tuples as lists, numbers as Python int/float (ROS types them by the YAML)."""
    nested: dict = {}
    for name, value in config.as_parameters().items():
        if isinstance(value, tuple):
            value = list(value)
        if isinstance(value, list):
            value = [v.item() if isinstance(v, np.generic) else v for v in value]
        elif isinstance(value, np.generic):
            value = value.item()
        node = nested
        *parents, leaf = name.split(".")
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value
    return nested


# --------------------------------------------------------------------------------------------
# The files


def _number(value) -> str:
    value = float(value)
    if not math.isfinite(value):
        return "NaN"
    return f"{value:.4g}"


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] + ["---:"] * (len(header) - 1)) + " |"]
    lines += ["| " + " | ".join(r if isinstance(r, str) else _number(r) for r in row) + " |" for row in rows]
    return "\n".join(lines)


def write_outputs(out: Path, *, studies: dict, study_config, space: SearchSpace, weights: Weights, objectives,
                  robustness_draws: int, storage_url: str, run: dict) -> list[Path]:
    """Everything under `out`; returns the paths written."""
    # evaluate through its module, so that test/tune_fake.py can replace it by a cheap fake
    from rbf_controller.tuning import evaluate as evaluation

    out.mkdir(parents=True, exist_ok=True)
    kernels = list(studies)
    parameters = list(space.names)
    weight_vector = weights.vector()
    trials_by_kernel = {k: complete_trials(s) for k, s in studies.items()}
    fronts = {k: (s.best_trials if trials_by_kernel[k] else []) for k, s in studies.items()}
    # (4,) each: on the nominal plant, the only one
    shared = {k: evaluation.evaluate_study_tuning(study_config, k, None, space)[0] for k in kernels}
    reference = references(shared, trials_by_kernel)

    def score(values):
        return weighted_score(values, weight_vector, reference)

    best = {k: min(front, key=lambda t: (score(t.values), t.number)) for k, front in fronts.items() if front}
    written = []

    # fronts.csv
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["kernel", "trial", *objectives, SCORE, *parameters, "best"])
    for kernel in kernels:
        for trial in sorted(fronts[kernel], key=lambda t: t.number):
            writer.writerow([kernel, trial.number, *(repr(float(v)) for v in trial.values), repr(float(score(trial.values))),
                             *(trial.params.get(p, "") for p in parameters), int(trial is best.get(kernel))])
    written.append(_write(out / "fronts.csv", buffer.getvalue()))

    # best_<kernel>.yaml
    for kernel, trial in best.items():
        config = space.controller_config(study_config.controller, kernel, dict(trial.params))
        header = (f"# tune: the best Pareto-front point of study {studies[kernel].study_name} (trial {trial.number}) for\n"
                  f"# weights {dataclasses.asdict(weights)}; objectives on the nominal plant: "
                  + ", ".join(f"{o} {_number(v)}" for o, v in zip(objectives, trial.values))
                  + f"\n#   controller --ros-args --params-file best_{kernel}.yaml\n")
        document = {"controller": {"ros__parameters": controller_parameters(config)}}
        written.append(_write(out / f"best_{kernel}.yaml", header + yaml.safe_dump(document, sort_keys=False)))

    # robustness
    robust_rows, wins = [], {}
    if robustness_draws > 0 and best:
        plants = robustness.plant_draws(study_config.plant, space.robustness, robustness_draws)
        per_plant_scores = {}
        for kernel in best:
            tuned = evaluation.evaluate(study_config, kernel, [dict(best[kernel].params)], plants, space)[0]
            base = evaluation.evaluate_study_tuning(study_config, kernel, plants, space)
            for tuning, values in (("shared", base), ("tuned", tuned)):
                row = {"kernel": kernel, "tuning": tuning, "draws": len(plants)}
                scores = score(values)
                per_plant_scores[(kernel, tuning)] = scores
                for k, metric in enumerate([*objectives, SCORE]):
                    column = values[:, k] if metric != SCORE else scores
                    try:
                        row[f"{metric}_mean"], row[f"{metric}_low"], row[f"{metric}_high"] = \
                            robustness.interval(column, ROBUSTNESS_LEVEL)
                    except ValueError:  # a non-finite metric on some draw: no interval, shown as NaN
                        row[f"{metric}_mean"] = row[f"{metric}_low"] = row[f"{metric}_high"] = float("nan")
                robust_rows.append(row)
        for tuning in ("shared", "tuned"):
            for a, b in itertools.permutations(best, 2):
                try:
                    wins[(tuning, a, b)] = robustness.bootstrap_wins(per_plant_scores[(a, tuning)],
                                                                     per_plant_scores[(b, tuning)], seed=0)
                except ValueError:  # non-finite scores on some draw
                    wins[(tuning, a, b)] = float("nan")
        buffer = io.StringIO()
        fields = list(robust_rows[0])
        writer = csv.DictWriter(buffer, fields, lineterminator="\n")
        writer.writeheader()
        writer.writerows(robust_rows)
        written.append(_write(out / "robustness.csv", buffer.getvalue()))

    # figures
    figures = out / FIGURES
    figure_paths = []
    labels = {o: _label(o) for o in objectives}
    zoom = None
    if any(trials_by_kernel.values()):
        points = [tuning_figures.KernelPoints(
            kernel=k, trials=np.array([t.values for t in trials_by_kernel[k]], float),
            front=np.array([t.values for t in fronts[k]], float), shared=np.asarray(shared[k], float),
            best=np.asarray(best[k].values, float) if k in best else None) for k in kernels]
        figure_paths.append(tuning_figures.pareto_figure(figures / tuning_figures.PARETO_FIGURE, objectives, labels,
                                                         points))
        zoom = tuning_figures.pareto_zoom(len(objectives), points)
    importance_tables = {k: importances(s, objectives, score) if len(trials_by_kernel[k]) >= 2 else {}
                         for k, s in studies.items()}
    figure_paths.append(tuning_figures.importance_figure(
        figures / tuning_figures.IMPORTANCE_FIGURE, importance_tables, parameters,
        {target: _label(target).split(" [")[0] for target in [*objectives, SCORE]}))
    if robust_rows:
        figure_paths.append(tuning_figures.robustness_figure(
            figures / tuning_figures.ROBUSTNESS_FIGURE, robust_rows, [*objectives, SCORE],
            {**labels, SCORE: "weighted score [-]"}, ROBUSTNESS_LEVEL))
    written += figure_paths

    written.append(_write(out / "report.md", _report(
        out, studies=studies, kernels=kernels, objectives=objectives, parameters=parameters, weights=weights,
        reference=reference, trials_by_kernel=trials_by_kernel, fronts=fronts, shared=shared, best=best,
        score=score, robust_rows=robust_rows, wins=wins, importance_tables=importance_tables,
        figure_paths=figure_paths, zoom=zoom, storage_url=storage_url, run=run, study_config=study_config)))
    return written


def _write(path: Path, text: str) -> Path:
    """Whole or not at all: written beside, then renamed over the old file."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    partial.replace(path)
    return path


def _ranking(values: dict[str, float]) -> str:
    return " < ".join(k for k, _ in sorted(values.items(), key=lambda item: item[1]))


def _report(out: Path, *, studies, kernels, objectives, parameters, weights, reference, trials_by_kernel, fronts,
            shared, best, score, robust_rows, wins, importance_tables, figure_paths, zoom, storage_url, run,
            study_config) -> str:
    from optuna.trial import TrialState

    lines = ["# Kernel tuning", ""]
    lines.append(f"Studies {', '.join(s.study_name for s in studies.values())} in `{storage_url}`: multi-objective "
                 f"(NSGA-II), all four objectives minimised, on the nominal plant with {len(study_config.references)} "
                 f"references of {study_config.duration:g} s. This run: {run['trials']} trial(s) per kernel in batches of "
                 f"{run['batch']}, {run['seconds']:.1f} s, **{run['trials_per_minute']:.0f} trials per minute**. "
                 "Everything below is computed from every complete trial in the store.")
    lines += ["", "## Trials", ""]
    rows = []
    for kernel, study in studies.items():
        states = [t.state for t in study.get_trials(deepcopy=False)]
        rows.append([kernel, str(states.count(TrialState.COMPLETE)), str(states.count(TrialState.FAIL)),
                     str(sum(s in (TrialState.RUNNING, TrialState.WAITING) for s in states)), str(len(fronts[kernel]))])
    lines.append(_table(["kernel", "complete", "failed", "running or queued", "Pareto front"], rows))
    lines += ["", "## The study's shared tuning and the best point per kernel", ""]
    weight_text = ", ".join(f"{k} = {v:g}" for k, v in dataclasses.asdict(weights).items())
    lines.append(f"Weighting: {weight_text}. The score is Σ w_k f_k / f_k^ref with f^ref = "
                 + ", ".join(f"{o} {_number(r)}" for o, r in zip(objectives, reference))
                 + " (the shared tuning's objectives averaged over the kernels): the shared tuning of an average kernel "
                   "scores the sum of the weights; lower is better.")
    lines.append("")
    rows = []
    for kernel in kernels:
        rows.append([kernel, "shared", *shared[kernel], float(score(shared[kernel])), *["" for _ in parameters]])
        if kernel in best:
            trial = best[kernel]
            rows.append([kernel, f"tuned (trial {trial.number})", *trial.values, float(score(trial.values)),
                         *(_number(trial.params[p]) if p in trial.params else "" for p in parameters)])
    lines.append(_table(["kernel", "tuning", *objectives, SCORE, *parameters], rows))
    rankable = bool(best)
    if best:
        scores_by_kernel = {k: np.array([float(score(t.values)) for t in trials_by_kernel[k]]) for k in best}
        rows, sentence = tuned_ranking(scores_by_kernel)
        rankable = all(len(s) >= MIN_TRIALS_TO_RANK for s in scores_by_kernel.values())
        lines += ["", f"Ranking by score, nominal plant, of the shared tuning (one evaluation per kernel, exact for "
                      f"this plant): {_ranking({k: float(score(shared[k])) for k in kernels})}.", "",
                  f"The tuned best points: each kernel's best score over its complete trials, and its "
                  f"{100 * BEST_LEVEL:g} % bootstrap interval (each kernel's trials resampled with replacement, the "
                  "best of each resample; its lower end is the best trial itself):", "",
                  _table(["kernel", "complete trials", "best score", f"{100 * BEST_LEVEL:g} % interval"], rows), "",
                  sentence,
                  "", "The best points are written as ROS parameter files: "
                  + ", ".join(f"`best_{k}.yaml`" for k in best)
                  + " (`controller --ros-args --params-file best_<kernel>.yaml`); every front point is in `fronts.csv`."]
    if robust_rows:
        draws = robust_rows[0]["draws"]
        lines += ["", "## Robustness", "",
                  f"The shared tuning and the tuned best of each kernel, re-evaluated on {draws} plants drawn from the "
                  "space's robustness ranges (payload, friction, torque per PWM, sensor noise; seeded): per metric the "
                  f"mean over the draws and its {ROBUSTNESS_LEVEL:.0%} interval (`tuning.robustness.interval`; "
                  "`robustness.csv`).", ""]
        rows = [[r["kernel"], r["tuning"], *(f"{_number(r[f'{m}_mean'])} [{_number(r[f'{m}_low'])}, {_number(r[f'{m}_high'])}]"
                                              for m in [*objectives, SCORE])] for r in robust_rows]
        lines.append(_table(["kernel", "tuning", *objectives, SCORE], rows))
        lines += ["", "How often the row's kernel has the lower mean score than the column's, over bootstrap resamples "
                      "of the plant draws (paired: every kernel sees the same plants):", ""]
        for tuning in ("shared", "tuned"):
            names = list(best)
            rows = [[a, *("—" if a == b else f"{wins[(tuning, a, b)]:.2f}" for b in names)] for a in names]
            title = "*the study's shared tuning*" if tuning == "shared" else "*the tuned best points*"
            lines += [title, "", _table(["beats →", *names], rows), ""]
        means = {(r["kernel"], r["tuning"]): r[f"{SCORE}_mean"] for r in robust_rows}
        robust_shared = _ranking({k: means[(k, "shared")] for k in best})
        robust_tuned = _ranking({k: means[(k, "tuned")] for k in best})
        nominal_shared = _ranking({k: float(score(shared[k])) for k in best})
        nominal_tuned = _ranking({k: float(score(best[k].values)) for k in best})
        verdict = {True: "holds", False: "does **not** hold"}

        def separated(tuning):
            text, _ = separated_ranking({k: means[(k, tuning)] for k in best},
                                        lambda a, b: wins.get((tuning, a, b), math.nan))
            return text

        lines.append(f"Ranking by mean score over the {draws} draws (< where the bootstrap over the draws separates "
                     f"the pair in at least {100 * RANK_LEVEL:g} % of resamples, ≈ where it does not): shared tuning "
                     f"{separated('shared')}; tuned {separated('tuned')}. The shared tuning's nominal ranking "
                     f"({nominal_shared}) {verdict[nominal_shared == robust_shared]} under uncertainty at the shared "
                     "tuning" + (
                         f", {verdict[nominal_shared == nominal_tuned]} after tuning, and "
                         f"{verdict[nominal_shared == robust_tuned]} for the tuned points under uncertainty."
                         if rankable else
                         f"; whether it holds after tuning is not judged: too few trials to rank the tuned points "
                         f"(fewer than {MIN_TRIALS_TO_RANK} per kernel)."))
    lines += ["", "## Figures", ""]
    for path in figure_paths:  # the image, then its caption (the Pareto figure's says what its zoom left out)
        caption = tuning_figures.tuning_caption(path, zoom)
        lines += [f"![{tuning_figures.tuning_caption(path)}]({path.relative_to(out).as_posix()})", "",
                  f"*{caption if caption.endswith('.') else caption + '.'}*", ""]
    if any(importance_tables.values()):
        lines += ["Importances for the weighted score:", ""]
        rows = [[k, *(f"{t[SCORE].get(p, 0.0):.2f}" for p in parameters)] for k, t in importance_tables.items() if t]
        lines += [_table(["kernel", *parameters], rows), ""]
    lines += ["## Open the studies in optuna-dashboard", "",
              "optuna-dashboard (installed with the package) serves the store as a web page: the trials, the "
              "Pareto fronts, the parameter importances and the history of every study.", "", "```",
              f"optuna-dashboard {storage_url}", "```", "",
              "then open http://127.0.0.1:8080/ (`--port` and `--host` choose another address). The dashboard reads "
              "the store while workers write to it, so a running tuning can be watched.", ""]
    return "\n".join(lines)
