"""Figures of the kernel study, as in a controls paper: PNG files readable without zooming.

    reference_figure    one reference: q and q_d [deg], tracking error e = q − q_d [deg] and
                        PWM [-] over the trial, a column per controller on shared axes
    weight_norm_figure  ‖w‖ over time, one line per kernel (its colour and dash), one panel per
                        reference
    step_zoom_figure    one step of a square reference: overshoot and settling into the ±2 % band,
                        annotated with the numbers of `metrics.step_response`
    study_figures       all of them for a study

Input is `core.trace.Trace`, from the offline simulation or from a bag, so live runs and
simulations are drawn by the same code: a trace needs its stamp, reference and position, and is
grouped by its `reference_name`, labelled by its `label` (its `shape`, `pwm_limit` and
`weight_bound` are drawn when known). Without an `error` field e is position − reference,
without `pwm` (a raw trial recorded without its commands) the PWM panel stays empty, and
without `weight_norm` the trace is left out of the weights figure. Signals are SI (s, rad);
angles are drawn in degrees. Each controller keeps its colour in every figure (`controller_color`)
and, where controllers are overlaid, its line style (`controller_linestyle`); controllers are drawn
in the study's order (`core.naming.CONTROLLER_ORDER`). No curve may hide another: the whole-trial
figure gives each controller its own column, the overlaid ones draw broken lines over solid ones.

Long series are decimated for drawing by a min/max envelope (`envelope_indices`): every bucket
of samples keeps its smallest and largest value, so a spike is never lost and a line looks as the
full series would at the figure's resolution. Metrics are always computed on the full series.

matplotlib is used through its object API with the Agg canvas (no pyplot, no global figure
state, no display needed). No ROS import here.
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import os
import re
import threading
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np
# Figures are drawn on an Agg canvas of their own: no pyplot, so no backend is selected and a
# process's interactive backend (if any) is left alone; nothing needs a display.
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from rbf_controller.core import metrics
from rbf_controller.core.naming import BASELINE, controller_rank, kernel_in_label
from rbf_controller.core.trace import Trace

FIGSIZE = (10.0, 7.0)  # [in]
DPI = 120  # 1200 × 840 pixels
DEFAULT_MAX_POINTS = 4000  # drawn points per line, at most
BAND_FRACTION = 0.02  # settling band, as in metrics.step_response

# Fixed colours, the same in every figure: the baseline grey, each kernel its own.
CONTROLLER_COLORS = {
    "none": "#6e6e6e",
    "gaussian": "#1f77b4",
    "laplacian": "#ff7f0e",
    "imq": "#2ca02c",
}
# ... and, where controllers are overlaid (weights, step zoom), a line style each: the baseline
# solid, the kernels drawn over it broken, each with its own dash, so a curve that coincides with
# another still shows through the gaps of the ones drawn over it.
CONTROLLER_LINESTYLES = {
    "none": "-",
    "gaussian": (0, (4.0, 1.5)),
    "laplacian": (0, (8.0, 3.0)),
    "imq": (0, (7.0, 2.0, 1.5, 2.0)),
}
REFERENCE_COLOR = "black"
BASELINE_BEHIND_ALPHA = 0.45  # the baseline's curve drawn pale behind each kernel's column
_EXTRA_COLORS = ("#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf", "#d62728")
_LINESTYLES = ("-", (0, (6.0, 2.5)), (0, (7.0, 2.0, 1.5, 2.0)), (0, (1.5, 1.5)))
_LINEWIDTHS = (2.2, 1.75, 1.35, 1.0, 0.8)

# matplotlib rc parameters of every figure of the package (also `report.tuning_figures`).
STYLE = {
    "font.size": 11,
    "axes.titlesize": 11,
    "axes.labelsize": 11,
    "legend.fontsize": 10,
    "xtick.labelsize": 10,
    "ytick.labelsize": 10,
    "figure.titlesize": 13,
    "axes.grid": True,
    "grid.alpha": 0.35,
    "lines.linewidth": 1.3,
    "savefig.dpi": DPI,
}


# --------------------------------------------------------------------------------------------
# Input


def _error(trace: Trace) -> np.ndarray:
    """e = q − q_d [rad], as recorded or from position and reference."""
    return trace["error"] if "error" in trace else trace["position"] - trace["reference"]


def _pwm(trace: Trace) -> np.ndarray:
    """PWM [-]; NaN (nothing drawn) when it was not recorded, never a made-up 0."""
    return trace["pwm"] if "pwm" in trace else np.full(len(trace), np.nan)


def _duration(trace: Trace) -> float:
    """Record length T = N·dt [s]."""
    return float(len(trace) * np.median(np.diff(trace.time)))


# --------------------------------------------------------------------------------------------
# Colours and decimation


def controller_color(label: str) -> str:
    """The colour of a controller, fixed per kernel; other labels get a stable colour of their own."""
    kernel = kernel_in_label(label)
    if kernel in CONTROLLER_COLORS:
        return CONTROLLER_COLORS[kernel]
    checksum = sum((i + 1) * ord(c) for i, c in enumerate(label))  # stable across runs, unlike hash()
    return _EXTRA_COLORS[checksum % len(_EXTRA_COLORS)]


def in_controller_order(trials: Sequence[Trace]) -> list[Trace]:
    """The trials with the controllers in CONTROLLER_ORDER (other labels last, as given)."""
    return sorted(trials, key=lambda t: controller_rank(t.label))


def controller_linestyle(label: str):
    """The line style of a controller where controllers are overlaid, fixed per kernel (other
    labels solid)."""
    return CONTROLLER_LINESTYLES.get(kernel_in_label(label), "-")


def _styles(labels: Sequence[str]) -> list[dict]:
    """Colour, line style and width per label, for lines overlaid in this order.

    Each kernel has its colour and line style (`controller_linestyle`); each line is thinner than
    the one drawn before it. So a curve that coincides with one drawn over it still shows, in the
    gaps of the broken line on top and at its edges, and the two differ in colour and dash. A
    colour repeated within one figure (two bags of one kernel) takes the next line style.
    """
    seen: dict[str, int] = {}
    styles = []
    for i, label in enumerate(labels):
        color = controller_color(label)
        count = seen.get(color, 0)
        seen[color] = count + 1
        linestyle = controller_linestyle(label) if count == 0 else _LINESTYLES[count % len(_LINESTYLES)]
        styles.append({"color": color, "linestyle": linestyle,
                       "linewidth": _LINEWIDTHS[min(i, len(_LINEWIDTHS) - 1)]})
    return styles


def envelope_indices(values: np.ndarray, max_points: int = DEFAULT_MAX_POINTS) -> np.ndarray:
    """Indices (sorted, unique) of at most `max_points` samples that keep the min/max envelope.

    The series is cut into (max_points − 2) / 2 equal buckets; each keeps the index of its
    smallest and of its largest value, plus the first and last sample. So the drawn line reaches
    every extreme of the full series (a one-sample spike stays), at a fraction of the points.
    """
    values = np.asarray(values, dtype=float)
    n = values.size
    if max_points < 4:
        raise ValueError(f"max_points must be >= 4, got {max_points}")
    if n <= max_points:
        return np.arange(n)
    buckets = (max_points - 2) // 2
    size = math.ceil(n / buckets)
    padded = np.pad(values, (0, buckets * size - n), mode="edge").reshape(buckets, size)
    offsets = np.arange(buckets) * size
    lows = np.minimum(offsets + padded.argmin(axis=1), n - 1)
    highs = np.minimum(offsets + padded.argmax(axis=1), n - 1)
    return np.unique(np.concatenate(([0], lows, highs, [n - 1])))


def decimate(time: np.ndarray, values: np.ndarray,
             max_points: int = DEFAULT_MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(time, values) reduced to their min/max envelope of at most `max_points` samples."""
    keep = envelope_indices(values, max_points)
    return np.asarray(time)[keep], np.asarray(values)[keep]


@dataclass(frozen=True)
class Envelope:
    """A series summarised per bucket of consecutive samples: time [s] at the bucket's mean, and
    the bucket's smallest, largest and mean value, each of shape (buckets,)."""

    time: np.ndarray
    low: np.ndarray
    high: np.ndarray
    mean: np.ndarray


def envelope(time: np.ndarray, values: np.ndarray, max_points: int = DEFAULT_MAX_POINTS) -> Envelope:
    """Per-bucket min, max and mean of `values`, in about max_points / 2 buckets (every sample
    its own bucket if the series is short). The band low..high holds every sample, spikes too."""
    time, values = np.asarray(time, dtype=float), np.asarray(values, dtype=float)
    size = max(1, math.ceil(values.size / max(1, max_points // 2)))
    starts = np.arange(0, values.size, size)
    counts = np.diff(np.append(starts, values.size))
    return Envelope(
        time=np.add.reduceat(time, starts) / counts,
        low=np.minimum.reduceat(values, starts),
        high=np.maximum.reduceat(values, starts),
        mean=np.add.reduceat(values, starts) / counts,
    )


def _draw_band(ax, time: np.ndarray, values: np.ndarray, max_points: int, label: str, style: dict) -> None:
    """A signal that chatters sample to sample (e.g. the error on a quantised encoder): drawn as
    its min/max band, pale, with the bucket mean as a line, so that overlaid controllers stay
    apart. A series short enough to draw whole is drawn as a line."""
    if values.size <= max_points:
        ax.plot(time, values, label=label, **style)
        return
    summary = envelope(time, values, max_points)
    ax.fill_between(summary.time, summary.low, summary.high, color=style["color"], alpha=0.22, linewidth=0,
                    label=f"_{label} min/max")
    ax.plot(summary.time, summary.mean, label=label, **style)


# --------------------------------------------------------------------------------------------
# Figure plumbing


def _new_figure(rows: int, height_ratios: Sequence[float] | None = None) -> tuple[Figure, list]:
    figure = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, 1, sharex=True, squeeze=False,
                           gridspec_kw={"height_ratios": height_ratios} if height_ratios else None)
    return figure, list(axes[:, 0])


def _figure_legend(figure: Figure, handles: list, ncols: int | None = None) -> None:
    figure.legend(handles=handles, loc="outside lower center", ncols=ncols or min(len(handles), 6),
                  frameon=False, handlelength=2.2)


def save_figure(figure: Figure, path: str | Path) -> Path:
    """Write `figure` as PNG at the figure's size (10 × 7 in at 120 dpi); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with matplotlib.rc_context(STYLE):
        figure.savefig(path, format="png", dpi=DPI, metadata={"Software": None})
    return path


def _group(trials: Sequence[Trace]) -> dict[str, list[Trace]]:
    """The trials by reference, named after it ("sine"); when they hold several joints (the whole
    arm), by reference and joint ("sine, base_joint")."""
    several_joints = len({trial.joint for trial in trials}) > 1
    groups: dict[str, list[Trace]] = {}
    for trial in trials:
        name = f"{trial.reference_name}, {trial.joint}" if several_joints else trial.reference_name
        groups.setdefault(name, []).append(trial)
    return groups


def _reference_title(name: str) -> str:
    """"sine reference", or "sine reference, base_joint" for a group of one joint of several."""
    reference, _, joint = name.partition(", ")
    return f"{reference} reference" + (f", {joint}" if joint else "")


def _one_reference(trials: Sequence[Trace]) -> list[Trace]:
    trials = list(trials)
    if not trials:
        raise ValueError("no trials to draw")
    names = sorted({t.reference_name for t in trials})
    if len(names) > 1:
        raise ValueError(f"trials of one reference expected, got {', '.join(names)}")
    labels = [t.label for t in trials]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:
        raise ValueError(f"reference {names[0]}: several trials labelled {', '.join(repeated)}")
    return in_controller_order(trials)


def _bucket_seconds(trials: Sequence[Trace], max_points: int) -> float:
    longest = max(trials, key=lambda t: t.time.size)
    size = math.ceil(longest.time.size / max(1, max_points // 2))
    return size * float(np.median(np.diff(longest.time)))


def _pwm_limit(trials: Sequence[Trace]) -> float | None:
    limits = {t.pwm_limit for t in trials if t.pwm_limit is not None}
    return limits.pop() if len(limits) == 1 else None


# --------------------------------------------------------------------------------------------
# Reference figure


def _is_baseline(trial: Trace) -> bool:
    return kernel_in_label(trial.label) == BASELINE


def _draw_behind(ax, time: np.ndarray, values: np.ndarray, max_points: int) -> None:
    """The baseline's curve, pale and thin under a kernel's: its bucket mean when the series is
    drawn as a band, else the decimated series (so it is the line of the baseline's own column)."""
    if values.size > max_points:
        summary = envelope(time, values, max_points)
        time, values = summary.time, summary.mean
    else:
        time, values = decimate(time, values, max_points)
    ax.plot(time, values, color=controller_color(BASELINE), alpha=BASELINE_BEHIND_ALPHA, linewidth=1.0,
            zorder=1, label=f"_{BASELINE} behind")


def build_reference_figure(trials: Sequence[Trace], title: str, *,
                           max_points: int = DEFAULT_MAX_POINTS) -> Figure:
    """q vs q_d [deg], e = q − q_d [deg] and PWM [-] over time, as small multiples: a column per
    controller (in CONTROLLER_ORDER, titled with its label in its colour), a row per signal, every
    row on one y scale and every column on one time axis. figure.axes is row-major: the q row,
    then the e row, then the PWM row, each left to right.

    Why not one overlaid panel per signal: over a whole trial the controllers differ by less than
    a line width almost everywhere (on the square reference all four make the same ±40° error
    spike at each step and differ only in the tails that follow), so whichever is drawn last hides
    the others, and no line style gives back a curve lying under three. A column per controller
    shows each curve whole; the shared axes keep magnitudes comparable across columns; and the
    baseline `none`'s error and PWM are drawn pale behind each kernel's, so every column reads as
    "this kernel against no estimator", the comparison the study is about. The overlaid
    comparison, where the differences are visible, is the step zoom's (`build_step_zoom_figure`).
    """
    trials = _one_reference(trials)
    baseline = next((t for t in trials if _is_baseline(t)), None)
    banded = max(t.time.size for t in trials) > max_points
    with matplotlib.rc_context(STYLE):
        figure = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
        FigureCanvasAgg(figure)
        grid = figure.subplots(3, len(trials), sharex=True, sharey="row", squeeze=False,
                               gridspec_kw={"height_ratios": (1.4, 1.0, 1.0)})
        limit = _pwm_limit(trials)
        for column, (trial, style) in enumerate(zip(trials, _styles([t.label for t in trials]))):
            ax_q, ax_e, ax_u = grid[:, column]
            style = {**style, "linestyle": "-", "linewidth": 1.3}  # alone in its panel
            t = trial.time
            ax_q.plot(*decimate(t, np.degrees(trial.position), max_points), label=trial.label, zorder=3, **style)
            ax_q.plot(*decimate(t, np.degrees(trial.reference), max_points), color=REFERENCE_COLOR,
                      linestyle=(0, (4, 3)), linewidth=1.2, label="reference $q_d$", zorder=5)
            if baseline is not None and trial is not baseline:
                _draw_behind(ax_e, baseline.time, np.degrees(_error(baseline)), max_points)
                if "pwm" in baseline:
                    _draw_behind(ax_u, baseline.time, _pwm(baseline), max_points)
            _draw_band(ax_e, t, np.degrees(_error(trial)), max_points, trial.label, {**style, "zorder": 3})
            _draw_band(ax_u, t, _pwm(trial), max_points, trial.label, {**style, "zorder": 3})
            if limit is not None:
                for sign in (1, -1):
                    ax_u.axhline(sign * limit, color="0.35", linestyle=":", linewidth=1.0)
            ax_q.set_title(trial.label, color=style["color"], fontweight="bold")
            ax_u.set_xlabel("time $t$ [s]")
        grid[0, 0].set_ylabel("position $q$ [deg]")
        grid[1, 0].set_ylabel("error $e = q - q_d$ [deg]")
        grid[2, 0].set_ylabel("PWM [-]")
        grid[2, 0].set_xlim(min(t.time[0] for t in trials), max(t.time[-1] for t in trials))
        handles = [Line2D([], [], color=REFERENCE_COLOR, linestyle=(0, (4, 3)), linewidth=1.2,
                          label="reference $q_d$")]
        if baseline is not None and len(trials) > 1:
            handles.append(Line2D([], [], color=controller_color(BASELINE), alpha=BASELINE_BEHIND_ALPHA,
                                  linewidth=1.0, label=f"{baseline.label}, pale behind every other column's e and PWM"))
        if banded:
            handles.append(Patch(facecolor="0.55", alpha=0.35,
                                 label=f"e, PWM: min/max band over {_bucket_seconds(trials, max_points) * 1e3:.0f} ms "
                                       "(pale) and its mean (line)"))
        if limit is not None:
            handles.append(Line2D([], [], color="0.35", linestyle=":", linewidth=1.0, label=f"PWM limit ±{limit:g}"))
        figure.suptitle(title)
        _figure_legend(figure, handles, ncols=2)
    return figure


def reference_figure(trials_of_one_reference: Sequence[Trace], path: str | Path, title: str, *,
                     max_points: int = DEFAULT_MAX_POINTS) -> Path:
    """Write the reference figure (see `build_reference_figure`) to `path`; returns the path."""
    return save_figure(build_reference_figure(trials_of_one_reference, title, max_points=max_points), path)


# --------------------------------------------------------------------------------------------
# Weight norm figure


def _adaptive(trial: Trace) -> bool:
    return "weight_norm" in trial and bool(np.any(trial["weight_norm"] != 0.0))


def build_weight_norm_figure(trials: Sequence[Trace], title: str, *,
                             max_points: int = DEFAULT_MAX_POINTS) -> Figure:
    """‖w‖ over time, a panel per reference, a line per controller whose weights moved.

    The baseline (`none`, no estimator) keeps ‖w‖ = 0 and is left out. The bound μ is drawn when
    it is on the scale of the data, else stated in the panel.
    """
    groups = _group(trials)
    if not groups:
        raise ValueError("no trials to draw")
    with matplotlib.rc_context(STYLE):
        figure, axes = _new_figure(len(groups))
        handles: dict[str, Line2D] = {}
        all_labels = list(dict.fromkeys(t.label for t in in_controller_order(trials) if _adaptive(t)))
        style_of = dict(zip(all_labels, _styles(all_labels)))
        for ax, (name, group) in zip(axes, groups.items()):
            drawn = [t for t in in_controller_order(group) if _adaptive(t)]
            for trial in drawn:
                (line,) = ax.plot(*decimate(trial.time, trial.weight_norm, max_points),
                                  label=trial.label, **style_of[trial.label])
                handles.setdefault(trial.label, line)
            if not drawn:
                ax.text(0.5, 0.5, "no adaptive controller on this reference", transform=ax.transAxes,
                        ha="center", va="center", color="0.4")
            bounds = {t.weight_bound for t in drawn if t.weight_bound is not None}
            if len(bounds) == 1:
                bound = bounds.pop()
                peak = max(float(np.max(t.weight_norm)) for t in drawn)
                if peak >= 0.3 * bound:
                    ax.axhline(bound, color="0.3", linestyle="--", linewidth=1.0)
                    ax.text(0.99, bound, f"projection bound μ = {bound:g}", transform=ax.get_yaxis_transform(),
                            ha="right", va="top", color="0.3")
                    ax.set_ylim(top=1.08 * bound)
                else:
                    ax.text(0.99, 0.05, f"projection bound μ = {bound:g} (off scale)", transform=ax.transAxes,
                            ha="right", va="bottom", color="0.3")
            ax.set_ylim(bottom=0.0)
            ax.set_ylabel("‖w‖ [rad/s²]")
            ax.set_title(_reference_title(name), loc="left")
        axes[-1].set_xlabel("time $t$ [s]")
        axes[-1].set_xlim(min(t.time[0] for t in trials), max(t.time[-1] for t in trials))
        figure.suptitle(title)
        if handles:
            _figure_legend(figure, list(handles.values()))
    return figure


def weight_norm_figure(trials: Sequence[Trace], path: str | Path, title: str, *,
                       max_points: int = DEFAULT_MAX_POINTS) -> Path:
    """Write the weight-norm figure (see `build_weight_norm_figure`) to `path`; returns the path."""
    return save_figure(build_weight_norm_figure(trials, title, max_points=max_points), path)


# --------------------------------------------------------------------------------------------
# Step zoom


@dataclass(frozen=True)
class StepAnnotation:
    """What the zoom shows for one controller, from `metrics.step_response` on its whole trial:
    the values of the step shown, and the trial's means over all steps (the table's numbers)."""

    label: str
    overshoot_pct: float  # this step [%]
    settling_time_s: float  # this step [s]; NaN: did not settle before the next step
    peak_time_s: float  # where the overshoot peak is marked [s]
    peak_position_deg: float
    mean_overshoot_pct: float  # over all steps of the trial, as in the table [%]
    mean_settling_time_s: float  # over the steps that settled, as in the table [s]; NaN if none
    unsettled_steps: int

    @property
    def text(self) -> str:
        def settling(value: float) -> str:
            return "not settled" if math.isnan(value) else f"{value:.3f} s"

        unsettled = f", {self.unsettled_steps} unsettled" if self.unsettled_steps else ""
        return (f"{self.label}: overshoot {self.overshoot_pct:.2f} %, settling {settling(self.settling_time_s)}\n"
                f"    trial mean: {self.mean_overshoot_pct:.2f} %, {settling(self.mean_settling_time_s)}{unsettled}")


@dataclass(frozen=True)
class StepZoom:
    """The step shown and its numbers (also drawn in the figure).

    step_index (0-based) of step_count; step_time_s t[k]; amplitude_deg A (signed);
    reference_before_deg / reference_after_deg; band_deg the half-width band_fraction·|A|;
    window_s the x range drawn; annotations one per controller, in CONTROLLER_ORDER (others last).
    """

    reference_name: str
    step_index: int
    step_count: int
    step_time_s: float
    amplitude_deg: float
    reference_before_deg: float
    reference_after_deg: float
    band_fraction: float
    band_deg: float
    window_s: tuple[float, float]
    annotations: tuple[StepAnnotation, ...] = field(default=())


def step_zoom_data(square_trials: Sequence[Trace], step_index: int = 1, *,
                   band_fraction: float = BAND_FRACTION) -> StepZoom:
    """Pick the step and compute what the zoom shows, with `metrics.step_response` on each trial.

    step_index counts from 0; past the last step, the last step is shown. The window runs from a
    little before the step to the latest settling time plus a margin, at most to the next step
    (the step's evaluation window); if a controller does not settle, to the next step.
    Raises ValueError when the reference has no step.
    """
    trials = _one_reference(square_trials)
    responses = [metrics.step_response(t.time, t.reference, t.position, band_fraction=band_fraction)
                 for t in trials]
    count = min(r.step_count for r in responses)
    if count == 0:
        raise ValueError(f"reference {trials[0].reference_name}: no step in the record")
    index = min(max(int(step_index), 0), count - 1)
    first, response = trials[0], responses[0]
    step_time = float(response.step_times_s[index])
    k = int(np.searchsorted(first.time, step_time))
    amplitude = float(response.amplitudes_deg[index])
    after = math.degrees(first.reference[k])
    next_step = float(response.step_times_s[index + 1]) if index + 1 < response.step_count else float(first.time[-1])
    settling = [float(r.settling_time_s[index]) for r in responses]
    if any(math.isnan(s) for s in settling):
        end = next_step
    else:
        latest = max(settling)
        end = min(next_step, step_time + latest + max(0.3, 0.6 * latest))
    start = step_time - max(0.1, 0.08 * (end - step_time))

    annotations = []
    for trial, r in zip(trials, responses):
        k_i = int(np.searchsorted(trial.time, r.step_times_s[index]))
        next_i = (int(np.searchsorted(trial.time, r.step_times_s[index + 1]))
                  if index + 1 < r.step_count else trial.time.size)
        beyond = np.sign(amplitude) * (trial.position[k_i:next_i] - trial.reference[k_i])
        peak = k_i + int(np.argmax(beyond))
        annotations.append(StepAnnotation(
            label=trial.label,
            overshoot_pct=float(r.overshoot_pct[index]),
            settling_time_s=float(r.settling_time_s[index]),
            peak_time_s=float(trial.time[peak]),
            peak_position_deg=math.degrees(trial.position[peak]),
            mean_overshoot_pct=r.mean_overshoot_pct,
            mean_settling_time_s=r.mean_settling_time_s,
            unsettled_steps=r.unsettled_count,
        ))
    return StepZoom(
        reference_name=first.reference_name, step_index=index, step_count=count, step_time_s=step_time,
        amplitude_deg=amplitude, reference_before_deg=after - amplitude, reference_after_deg=after,
        band_fraction=band_fraction, band_deg=band_fraction * abs(amplitude), window_s=(start, end),
        annotations=tuple(annotations),
    )


def build_step_zoom_figure(square_trials: Sequence[Trace], title: str, step_index: int = 1, *,
                           band_fraction: float = BAND_FRACTION,
                           max_points: int = DEFAULT_MAX_POINTS) -> tuple[Figure, StepZoom]:
    """Zoom on one step: q and q_d with the band (top), q − q_d(new) around the band (bottom).

    Each controller's overshoot peak is marked and its settling time drawn as a vertical line;
    the legend states both, as `metrics.step_response` computes them for this step.
    """
    trials = _one_reference(square_trials)
    zoom = step_zoom_data(trials, step_index, band_fraction=band_fraction)
    start, end = zoom.window_s
    after, band = zoom.reference_after_deg, zoom.band_deg
    with matplotlib.rc_context(STYLE):
        figure, (ax_q, ax_d) = _new_figure(2, (1.3, 1.0))
        band_style = {"color": "0.55", "alpha": 0.25, "linewidth": 0}
        band_label = f"±{100 * band_fraction:g} % band (±{band:.2f}°)"
        ax_q.axhspan(after - band, after + band, **band_style)
        ax_d.axhspan(-band, band, **band_style)
        for sign in (1, -1):
            ax_d.axhline(sign * band, color="0.35", linestyle="--", linewidth=0.9)
        styles = _styles([t.label for t in trials])
        handles = []
        peak_deviation = 0.0
        for trial, style, note in zip(trials, styles, zoom.annotations):
            inside = (trial.time >= start) & (trial.time <= end)
            t = trial.time[inside]
            q = np.degrees(trial.position[inside])
            (line,) = ax_q.plot(*decimate(t, q, max_points), label=note.text, **style)
            ax_d.plot(*decimate(t, q - after, max_points), label=trial.label, **style)
            handles.append(line)
            marker = "^" if zoom.amplitude_deg > 0 else "v"
            if note.overshoot_pct > 0:
                for ax, y in ((ax_q, note.peak_position_deg), (ax_d, note.peak_position_deg - after)):
                    ax.plot([note.peak_time_s], [y], marker=marker, color=style["color"], markersize=8,
                            markeredgecolor="black", markeredgewidth=0.6, linestyle="none", zorder=6)
            if not math.isnan(note.settling_time_s):
                for ax in (ax_q, ax_d):
                    ax.axvline(zoom.step_time_s + note.settling_time_s, color=style["color"],
                               linestyle=":", linewidth=1.4)
            peak_deviation = max(peak_deviation, abs(note.peak_position_deg - after))
        inside = (trials[0].time >= start) & (trials[0].time <= end)
        (ref_line,) = ax_q.plot(trials[0].time[inside], np.degrees(trials[0].reference[inside]),
                                color=REFERENCE_COLOR, linestyle=(0, (4, 3)), linewidth=1.2,
                                label="reference $q_d$", zorder=5)
        handles = [ref_line, Patch(facecolor="0.55", alpha=0.4, label=band_label), *handles,
                   Line2D([], [], color="0.3", linestyle=":", linewidth=1.4, label="settling time (per controller)")]
        limit = max(6.0 * band, min(1.2 * peak_deviation, 0.6 * abs(zoom.amplitude_deg)))
        ax_d.set_ylim(-limit, limit)
        ax_d.set_xlim(start, end)
        ax_q.set_ylabel("position $q$ [deg]")
        ax_d.set_ylabel("$q - q_d$ after the step [deg]")
        ax_d.set_xlabel("time $t$ [s]")
        ax_q.set_title(
            f"step {zoom.step_index + 1} of {zoom.step_count} at t = {zoom.step_time_s:g} s: "
            f"{zoom.reference_before_deg:+.1f}° → {zoom.reference_after_deg:+.1f}° "
            f"(A = {zoom.amplitude_deg:+.1f}°)", loc="left")
        ax_d.set_title(f"around the new reference, band ±{100 * band_fraction:g} % of |A|; legend: this step, "
                       "and the mean over the trial's steps (the table)", loc="left")
        figure.suptitle(title)
        _figure_legend(figure, handles, ncols=2)
    return figure, zoom


def step_zoom_figure(square_trials: Sequence[Trace], path: str | Path, title: str, step_index: int = 1, *,
                     band_fraction: float = BAND_FRACTION, max_points: int = DEFAULT_MAX_POINTS) -> Path:
    """Write the step zoom (see `build_step_zoom_figure`) to `path`; returns the path."""
    figure, _ = build_step_zoom_figure(square_trials, title, step_index, band_fraction=band_fraction,
                                       max_points=max_points)
    return save_figure(figure, path)


# --------------------------------------------------------------------------------------------
# The whole study


def _file_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "reference"


def study_figures(trials: Sequence[Trace], out_dir: str | Path, *, step_index: int = 1,
                  max_points: int = DEFAULT_MAX_POINTS) -> list[Path]:
    """Write every figure of a study into out_dir; returns the paths, in report order.

    reference_<name>.png per reference, weight_norm.png (if any controller adapts), and
    step_zoom_<name>.png per square reference that has a step in the record. Traces of several
    joints (the whole arm) get these per joint: reference_<name>_<joint>.png,
    weight_norm_<joint>.png, step_zoom_<name>_<joint>.png.
    """
    out_dir = Path(out_dir)
    # Figures are rendered in worker processes, which get the traces pickled: without their origin
    # (what the bag reader found, or the study's Trial), which is not drawn.
    trials = [trial.labelled(origin=None) for trial in trials]
    groups = _group(trials)
    jobs = []
    for name, group in groups.items():
        labels = ", ".join(t.label for t in in_controller_order(group))
        jobs.append((reference_figure, group, out_dir / f"reference_{_file_name(name)}.png",
                     f"{_reference_title(name)} ({_duration(group[0]):g} s trial): {labels}"))
    joints = list(dict.fromkeys(t.joint for t in trials))
    for joint in joints:
        of_joint = [t for t in trials if t.joint == joint] if len(joints) > 1 else trials
        if any(_adaptive(t) for t in of_joint):
            suffix, which = (f"_{_file_name(joint)}", f" of {joint}") if len(joints) > 1 else ("", "")
            jobs.append((weight_norm_figure, of_joint, out_dir / f"weight_norm{suffix}.png",
                         f"RBF weight norm ‖w‖{which} of each kernel, per reference"))
    for name, group in groups.items():
        if group[0].shape != "square":
            continue
        if min(metrics.step_response(t.time, t.reference, t.position).step_count for t in group) == 0:
            continue
        zoom = step_zoom_data(group, step_index)
        jobs.append((functools.partial(step_zoom_figure, step_index=step_index), group,
                     out_dir / f"step_zoom_{_file_name(name)}.png",
                     f"{_reference_title(name)}: step {zoom.step_index + 1}, overshoot and settling into the "
                     f"±{100 * BAND_FRACTION:g} % band"))
    jobs = [(function, group, path, title, max_points) for function, group, path, title in jobs]
    # Rendering PNGs is most of the cost (about 0.4 s a figure) and the figures are independent:
    # render them on every core. Forked workers start with matplotlib already imported; a process
    # with other threads (a DDS participant, say) is not forked, since fork copies their locks.
    workers = min(len(jobs), os.cpu_count() or 1)
    if workers < 2 or threading.active_count() > 1:
        return [_render(job) for job in jobs]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        return list(pool.map(_render, jobs))


def _render(job) -> Path:
    function, group, path, title, max_points = job
    return function(group, path, title, max_points=max_points)


FIGURE_CAPTIONS = {
    "reference": "{name} reference: joint position q against the reference q_d, tracking error e = q − q_d "
                 "(degrees) and PWM command over the trial, one column per controller on shared axes; the "
                 "baseline's error and PWM drawn pale behind each kernel's.",
    "weight_norm": "Norm ‖w‖ of the RBF weights over time, one line per kernel (its colour and dash), one panel "
                   "per reference (the baseline has no weights).",
    "step_zoom": "{name} reference, zoom on one step: response of every controller with the ±2 % settling "
                 "band around the new reference; markers at the overshoot peaks, dotted lines at the settling "
                 "times, values in the legend as computed by the metrics for this step.",
}


def figure_caption(path: str | Path) -> str:
    """A caption for a figure written by `study_figures`, from its file name."""
    stem = Path(path).stem
    for kind in ("reference", "step_zoom"):
        if stem.startswith(kind + "_"):
            return FIGURE_CAPTIONS[kind].format(name=stem[len(kind) + 1:])
    if stem == "weight_norm" or stem.startswith("weight_norm_"):
        joint = stem[len("weight_norm_"):]
        return FIGURE_CAPTIONS["weight_norm"] + (f" Joint {joint}." if joint else "")
    return stem.replace("_", " ")
