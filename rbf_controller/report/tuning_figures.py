"""Figures of a `tune` run, in the study figures' style (`report.figures`: DPI, colours per kernel,
fonts, `save_figure`), from plain arrays and records, so report/ imports nothing from tuning/.

    pareto_figure      the fronts of all kernels, in the pairwise projections of the objectives;
                       the study's shared tuning (x) and the best point for the weighting (star),
                       zoomed to the fronts (`pareto_zoom`), the trials beyond counted
    importance_figure  per kernel, the parameters' importance for each target (grouped bars)
    robustness_figure  per metric, mean and interval over the plant draws, shared and tuned
    tuning_caption     the caption of each, by file name

Objectives are given by name with an axis label each (`labels`, e.g. "overshoot [%]"); values
are in the objectives' own units. matplotlib through its object API on an Agg canvas, no ROS.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from rbf_controller.report.figures import DPI, STYLE, controller_color, save_figure

# The importance bars' colours, one per target, away from the kernels' (`controller_color`): the
# panels are per kernel, titled in its colour, so a blue bar must not read as "gaussian".
TARGET_COLORS = ("#5e3c99", "#b2abd2", "#8c510a", "#dfc27d", "#404040", "#80cdc1")

PARETO_FIGURE = "pareto_fronts.png"
IMPORTANCE_FIGURE = "importances.png"
ROBUSTNESS_FIGURE = "robustness.png"


@dataclass(frozen=True)
class KernelPoints:
    """One kernel's trials in objective space, each row one point of len(objectives) values.

    trials (n, k) every complete trial; front (m, k) its Pareto front; shared (k,) the study's
    shared tuning on the nominal plant; best (k,) the front's best point for the weighting, or
    None (no complete trial).
    """

    kernel: str
    trials: np.ndarray
    front: np.ndarray
    shared: np.ndarray
    best: np.ndarray | None = None


def _new_figure(rows: int, cols: int, size=(12.0, 7.5)):
    figure = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.subplots(rows, cols, squeeze=False)


def _points(values, count: int) -> np.ndarray:
    return np.asarray(values, float).reshape(-1, count)


ZOOM_MARGIN = 0.08  # the drawn range is the fronts' span widened by this fraction of it, each side


@dataclass(frozen=True)
class ParetoZoom:
    """What the Pareto figure draws: limits (k, 2) the low and high of each objective's axis;
    per kernel its complete trials and those beyond the drawn range in at least one objective
    (or not finite), which no panel can show whole."""

    limits: np.ndarray
    trials: dict[str, int]
    outside: dict[str, int]

    @property
    def total_outside(self) -> int:
        return sum(self.outside.values())

    @property
    def text(self) -> str:
        """The sentence a caption or report gives: what was left out."""
        total = sum(self.trials.values())
        if not self.total_outside:
            return f"All {total} trials lie inside the drawn range."
        per_kernel = ", ".join(f"{kernel} {self.outside[kernel]} of {self.trials[kernel]}" for kernel in self.trials)
        return (f"Axes zoomed to the fronts (their span + {100 * ZOOM_MARGIN:g} % each side, the shared tuning and "
                f"the best points included): {self.total_outside} of {total} trials lie beyond the drawn range in at "
                f"least one objective and are not drawn in full ({per_kernel}); each panel states how many it "
                "leaves out. fronts.csv has every front point.")


def pareto_zoom(count: int, kernels: Sequence[KernelPoints]) -> ParetoZoom:
    """The axes' limits from the fronts, the shared tunings and the best points (every trial
    else is dominated by a front point, so the fronts are what the figure is about), and the
    trials beyond them.

    A trial far off the fronts (94 % overshoot, 7× the baseline's effort) would otherwise set the
    axes, and the fronts would lie squashed in a corner. Log axes would not help an objective that
    is 0 (no overshoot). An objective whose points all agree gets ±5 % of its value (±1 at 0).
    """
    marked = [_points(p.front, count) for p in kernels]
    marked += [_points(p.shared, count) for p in kernels]
    marked += [_points(p.best, count) for p in kernels if p.best is not None]
    points = np.concatenate(marked) if marked else np.empty((0, count))
    limits = np.empty((count, 2))
    for k in range(count):
        column = points[:, k][np.isfinite(points[:, k])]
        if column.size == 0:
            limits[k] = (0.0, 1.0)
            continue
        low, high = float(column.min()), float(column.max())
        pad = ZOOM_MARGIN * (high - low) if high > low else (0.05 * abs(high) or 1.0)
        limits[k] = (low - pad, high + pad)
    trials, outside = {}, {}
    for p in kernels:
        values = _points(p.trials, count)
        inside = np.all(np.isfinite(values) & (values >= limits[:, 0]) & (values <= limits[:, 1]), axis=1)
        trials[p.kernel], outside[p.kernel] = int(values.shape[0]), int(np.count_nonzero(~inside))
    return ParetoZoom(limits=limits, trials=trials, outside=outside)


def build_pareto_figure(objectives: Sequence[str], labels: Mapping[str, str],
                        kernels: Sequence[KernelPoints]) -> Figure:
    """One panel per pair of objectives: every complete trial faint, the Pareto front of each
    kernel solid, the shared tuning (x) and the best point for the weighting (star), on axes
    zoomed to the fronts (`pareto_zoom`); each panel states how many trials lie beyond it."""
    count = len(objectives)
    zoom = pareto_zoom(count, kernels)
    pairs = list(itertools.combinations(range(count), 2))
    cols = 3
    rows = math.ceil(len(pairs) / cols)
    total = sum(zoom.trials.values())
    with matplotlib.rc_context(STYLE):
        figure, axes = _new_figure(rows, cols)
        for (i, j), ax in zip(pairs, axes.flat):
            beyond = 0
            for points in kernels:
                values = _points(points.trials, count)[:, [i, j]]
                low, high = zoom.limits[[i, j], 0], zoom.limits[[i, j], 1]
                beyond += int(np.count_nonzero(~np.all(np.isfinite(values) & (values >= low) & (values <= high),
                                                       axis=1)))
            ax.set_xlim(*zoom.limits[i])
            ax.set_ylim(*zoom.limits[j])
            if beyond:
                ax.text(0.98, 0.98, f"{beyond} of {total} trials beyond these axes", transform=ax.transAxes,
                        ha="right", va="top", fontsize=10, color="0.3")
            for points in kernels:
                color = controller_color(points.kernel)
                everything, front = _points(points.trials, count), _points(points.front, count)
                ax.scatter(everything[:, i], everything[:, j], s=8, color=color, alpha=0.18, linewidths=0)
                ax.scatter(front[:, i], front[:, j], s=22, color=color, alpha=0.9, linewidths=0,
                           label=f"{points.kernel} front")
                ax.scatter(*np.asarray(points.shared)[[i, j]], marker="X", s=110, color=color, edgecolors="black",
                           linewidths=0.8)
                if points.best is not None:
                    ax.scatter(*np.asarray(points.best)[[i, j]], marker="*", s=220, color=color,
                               edgecolors="black", linewidths=0.8)
            ax.set_xlabel(labels.get(objectives[i], objectives[i]))
            ax.set_ylabel(labels.get(objectives[j], objectives[j]))
        for ax in list(axes.flat)[len(pairs):]:
            ax.set_visible(False)
        handles = [Line2D([], [], marker="o", linestyle="", color=controller_color(p.kernel), label=f"{p.kernel} front")
                   for p in kernels]
        handles += [Line2D([], [], marker="X", linestyle="", color="grey", markeredgecolor="black", markersize=10,
                           label="study's shared tuning"),
                    Line2D([], [], marker="*", linestyle="", color="grey", markeredgecolor="black", markersize=14,
                           label="best for the weighting"),
                    Line2D([], [], marker="o", linestyle="", color="grey", alpha=0.3, label="other trials")]
        figure.legend(handles=handles, loc="outside lower center", ncols=len(handles), frameon=False)
        figure.suptitle("Pareto fronts per kernel (nominal plant), pairwise projections of the objectives, "
                        "zoomed to the fronts")
    return figure


def pareto_figure(path: str | Path, objectives: Sequence[str], labels: Mapping[str, str],
                  kernels: Sequence[KernelPoints]) -> Path:
    """Write the Pareto figure (see `build_pareto_figure`) to `path`; returns the path."""
    return save_figure(build_pareto_figure(objectives, labels, kernels), path)


def build_importance_figure(by_kernel: Mapping[str, Mapping[str, Mapping[str, float]]], parameters: Sequence[str],
                            target_labels: Mapping[str, str]) -> Figure:
    """One panel per kernel: grouped bars, a group per parameter, a bar per target.

    by_kernel: {kernel: {target: {parameter: importance in [0, 1]}}}, {} for a kernel with too few
    trials (stated in its panel); target_labels: the legend's name of each target."""
    kernels = list(by_kernel)
    with matplotlib.rc_context(STYLE):
        figure, axes = _new_figure(1, max(1, len(kernels)), size=(4.5 * max(1, len(kernels)), 5.0))
        for ax, kernel in zip(axes[0], kernels):
            table = by_kernel[kernel]
            if not table:
                ax.text(0.5, 0.5, "too few trials", ha="center", va="center", transform=ax.transAxes)
                ax.set_title(kernel, color=controller_color(kernel))
                continue
            targets = list(table)
            width = 0.8 / len(targets)
            x = np.arange(len(parameters))
            for t, target in enumerate(targets):
                ax.bar(x + (t - (len(targets) - 1) / 2) * width, [table[target].get(p, 0.0) for p in parameters],
                       width, label=target_labels.get(target, target), color=TARGET_COLORS[t % len(TARGET_COLORS)])
            ax.set_xticks(x, parameters)
            ax.set_ylim(0, 1)
            ax.set_title(kernel, color=controller_color(kernel))
            ax.set_ylabel("importance (PED-ANOVA) [-]")
        # The legend in the first panel with bars: one with "too few trials" has nothing to name
        # (matplotlib warns "No artists with labels"), and with no bars at all there is none.
        drawn = [ax for ax, kernel in zip(axes[0], kernels) if by_kernel[kernel]]
        if drawn:
            drawn[0].legend(loc="upper right", fontsize=10)
        figure.suptitle("Parameter importances per kernel, per objective and for the weighted score")
    return figure


def importance_figure(path: str | Path, by_kernel, parameters: Sequence[str],
                      target_labels: Mapping[str, str]) -> Path:
    """Write the importance figure (see `build_importance_figure`) to `path`; returns the path."""
    return save_figure(build_importance_figure(by_kernel, parameters, target_labels), path)


def build_robustness_figure(rows: Sequence[Mapping], metrics: Sequence[str], labels: Mapping[str, str],
                            level: float) -> Figure:
    """One panel per metric: per kernel, mean and `level` interval over the plant draws, the
    shared tuning (x) beside the tuned best (star).

    rows: one record per kernel and tuning ("shared", "tuned") with `kernel`, `tuning` and, per
    metric m, `m_mean`, `m_low`, `m_high` (as robustness.csv)."""
    kernels = list(dict.fromkeys(r["kernel"] for r in rows))
    with matplotlib.rc_context(STYLE):
        figure, axes = _new_figure(1, len(metrics), size=(3.2 * len(metrics), 4.8))
        for ax, metric in zip(axes[0], metrics):
            for k, kernel in enumerate(kernels):
                for offset, tuning, marker in ((-0.15, "shared", "X"), (0.15, "tuned", "*")):
                    row = next(r for r in rows if r["kernel"] == kernel and r["tuning"] == tuning)
                    mean, low, high = row[f"{metric}_mean"], row[f"{metric}_low"], row[f"{metric}_high"]
                    ax.errorbar(k + offset, mean, yerr=[[mean - low], [high - mean]], marker=marker, markersize=10,
                                color=controller_color(kernel), capsize=4, linestyle="")
            ax.set_xticks(range(len(kernels)), kernels)
            ax.set_title(labels.get(metric, metric), fontsize=10)
        handles = [Line2D([], [], marker="X", linestyle="", color="grey", label="study's shared tuning"),
                   Line2D([], [], marker="*", linestyle="", color="grey", markersize=12, label="tuned best")]
        figure.legend(handles=handles, loc="outside lower center", ncols=2, frameon=False)
        figure.suptitle(f"Robustness: mean and {level:.0%} interval over the plant draws")
    return figure


def robustness_figure(path: str | Path, rows: Sequence[Mapping], metrics: Sequence[str], labels: Mapping[str, str],
                      level: float) -> Path:
    """Write the robustness figure (see `build_robustness_figure`) to `path`; returns the path."""
    return save_figure(build_robustness_figure(rows, metrics, labels, level), path)


TUNING_CAPTIONS = {
    PARETO_FIGURE: "Pareto fronts, pairwise projections (x: shared tuning, star: best for the weighting)",
    IMPORTANCE_FIGURE: "Parameter importances (PED-ANOVA) per kernel",
    ROBUSTNESS_FIGURE: "Robustness intervals over the plant draws",
}


def tuning_caption(path: str | Path, zoom: ParetoZoom | None = None) -> str:
    """The caption of a figure written by this module, from its file name; the Pareto figure's
    says what its zoom left out (`zoom`, from `pareto_zoom` on the figure's points)."""
    name = Path(path).name
    caption = TUNING_CAPTIONS.get(name, Path(path).stem.replace("_", " "))
    if name == PARETO_FIGURE and zoom is not None:
        caption += ". " + zoom.text
    return caption
