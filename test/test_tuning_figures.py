"""The figures of a `tune` run (report/tuning_figures.py), from plain arrays: valid PNGs, a panel
per pair of objectives with every kernel's front in its colour, the shared tuning and the best
point marked; importances and robustness intervals as given."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.colors import to_hex

from rbf_controller.report import figures, tuning_figures
from rbf_controller.report.tuning_figures import KernelPoints

from test_figures import legend_labels, png_size

OBJECTIVES = ("tracking_deg", "overshoot_pct", "settling_s", "effort_ratio")
LABELS = {"tracking_deg": "tracking RMS_e [deg]", "overshoot_pct": "overshoot [%]",
          "settling_s": "settling [s]", "effort_ratio": "effort RMS_PWM / baseline [-]"}
KERNELS = ("gaussian", "laplacian", "imq")


def kernel_points(kernel: str, seed: int, trials: int = 40) -> KernelPoints:
    """`trials` points around (0.1 deg, 3 %, 0.3 s, 1.0), the first 5 the front, the shared
    tuning beside it and the best the first point."""
    rng = np.random.default_rng(seed)
    values = np.array([0.1, 3.0, 0.3, 1.0]) * (1.0 + rng.uniform(0.0, 0.5, size=(trials, 4)))
    return KernelPoints(kernel=kernel, trials=values, front=values[:5], shared=values[:5].mean(axis=0),
                        best=values[0])


@pytest.fixture
def kernels():
    return [kernel_points(kernel, seed) for seed, kernel in enumerate(KERNELS)]


def test_the_pareto_figure_has_a_panel_per_pair_of_objectives_with_every_kernel_s_front(kernels, tmp_path):
    figure = tuning_figures.build_pareto_figure(OBJECTIVES, LABELS, kernels)
    panels = [ax for ax in figure.axes if ax.get_visible()]
    assert len(panels) == 6  # 4 objectives, pairwise
    pairs = {(ax.get_xlabel(), ax.get_ylabel()) for ax in panels}
    assert pairs == {(LABELS[a], LABELS[b]) for i, a in enumerate(OBJECTIVES) for b in OBJECTIVES[i + 1:]}
    for ax in panels:
        fronts = {c.get_label(): c for c in ax.collections if c.get_label().endswith(" front")}
        assert list(fronts) == [f"{k} front" for k in KERNELS]
        for kernel in KERNELS:
            assert to_hex(fronts[f"{kernel} front"].get_facecolors()[0]) == figures.CONTROLLER_COLORS[kernel]
            assert len(fronts[f"{kernel} front"].get_offsets()) == 5
    labels = legend_labels(figure)
    assert {"study's shared tuning", "best for the weighting"} <= set(labels)
    path = tuning_figures.pareto_figure(tmp_path / "p.png", OBJECTIVES, LABELS, kernels)
    assert png_size(path) == (1440, 900)  # 12 × 7.5 in at 120 dpi


def test_a_kernel_without_a_best_point_is_drawn_without_its_star(kernels):
    kernels[1] = KernelPoints("laplacian", trials=np.empty((0, 4)), front=np.empty((0, 4)),
                              shared=np.array([0.1, 3.0, 0.3, 1.0]))
    figure = tuning_figures.build_pareto_figure(OBJECTIVES, LABELS, kernels)
    stars = [c for c in figure.axes[0].collections if len(c.get_offsets()) == 1]
    assert len(stars) == 3 + 2  # a shared tuning per kernel, a best for two


def test_importances_and_robustness_draw_what_they_are_given(tmp_path):
    table = {"score": {"eta": 0.7, "gamma": 0.3}, "tracking_deg": {"eta": 0.2, "gamma": 0.8}}
    figure = tuning_figures.build_importance_figure({"gaussian": table, "imq": {}}, ["eta", "gamma"],
                                                    {"score": "score", "tracking_deg": "tracking RMS_e"})
    gaussian, imq = figure.axes
    heights = sorted(round(bar.get_height(), 6) for bar in gaussian.patches)
    assert heights == [0.2, 0.3, 0.7, 0.8]
    assert any(text.get_text() == "too few trials" for text in imq.texts)
    # the bars' colours are not the kernels' (the panels are per kernel, titled in its colour)
    bar_colours = {to_hex(bar.get_facecolor()) for bar in gaussian.patches}
    assert len(bar_colours) == 2 and not bar_colours & set(figures.CONTROLLER_COLORS.values())
    rows = [{"kernel": k, "tuning": t, "score_mean": m, "score_low": m - 0.1, "score_high": m + 0.2}
            for k, m in (("gaussian", 1.0), ("imq", 2.0)) for t in ("shared", "tuned")]
    figure = tuning_figures.build_robustness_figure(rows, ["score"], {"score": "weighted score [-]"}, 0.95)
    (ax,) = figure.axes
    assert ax.get_title() == "weighted score [-]"
    means = sorted(float(line.get_ydata()[0]) for line in ax.get_lines() if line.get_marker() in ("X", "*"))
    assert means == [1.0, 1.0, 2.0, 2.0]
    for name, build in (("i.png", lambda p: tuning_figures.importance_figure(p, {"gaussian": table}, ["eta", "gamma"], {})),
                        ("r.png", lambda p: tuning_figures.robustness_figure(p, rows, ["score"], {}, 0.95))):
        path = build(tmp_path / name)
        assert path.is_file() and png_size(path)[0] > 0
    assert tuning_figures.tuning_caption(tmp_path / "importances.png").startswith("Parameter importances")
