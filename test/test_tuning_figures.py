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


def test_the_importances_legend_is_in_the_first_panel_with_bars_and_absent_without_bars():
    import warnings

    table = {"score": {"eta": 0.7, "gamma": 0.3}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib's "No artists with labels found to put in legend"
        figure = tuning_figures.build_importance_figure({"gaussian": {}, "imq": table}, ["eta", "gamma"],
                                                        {"score": "weighted score"})
        empty = tuning_figures.build_importance_figure({"gaussian": {}, "imq": {}}, ["eta", "gamma"], {})
    gaussian, imq = figure.axes
    assert gaussian.get_legend() is None
    assert [text.get_text() for text in imq.get_legend().get_texts()] == ["weighted score"]
    assert all(ax.get_legend() is None for ax in empty.axes)


def test_the_pareto_axes_zoom_to_the_fronts_and_the_trials_beyond_are_counted(kernels):
    """A trial far off every front (94 % overshoot, 7× the effort) must not set the axes: they
    span the fronts, shared tunings and best points with a margin, and what is left out is said."""
    worst = np.array([[0.9, 94.0, 2.5, 7.0], [0.12, 3.1, 0.31, 7.0]])  # off in all, off in effort only
    kernels[2] = KernelPoints("imq", trials=np.concatenate([kernels[2].trials, worst]), front=kernels[2].front,
                              shared=kernels[2].shared, best=kernels[2].best)
    zoom = tuning_figures.pareto_zoom(4, kernels)
    marked = np.concatenate([*(k.front for k in kernels), *(k.shared[None] for k in kernels),
                             *(k.best[None] for k in kernels)])
    low, high = marked.min(axis=0), marked.max(axis=0)
    margin = tuning_figures.ZOOM_MARGIN * (high - low)
    np.testing.assert_allclose(zoom.limits, np.stack([low - margin, high + margin], axis=1))
    everything = np.concatenate([k.trials for k in kernels])
    expected_outside = int(np.count_nonzero(np.any((everything < zoom.limits[:, 0]) | (everything > zoom.limits[:, 1]),
                                                   axis=1)))
    assert zoom.outside["imq"] >= 2 and zoom.total_outside == expected_outside
    assert zoom.trials == {"gaussian": 40, "laplacian": 40, "imq": 42}
    assert f"{expected_outside} of 122 trials lie beyond the drawn range" in zoom.text
    assert "imq " + str(zoom.outside["imq"]) + " of 42" in zoom.text

    figure = tuning_figures.build_pareto_figure(OBJECTIVES, LABELS, kernels)
    panels = [ax for ax in figure.axes if ax.get_visible()]
    index = {LABELS[o]: k for k, o in enumerate(OBJECTIVES)}
    for ax in panels:
        i, j = index[ax.get_xlabel()], index[ax.get_ylabel()]
        assert ax.get_xlim() == pytest.approx(tuple(zoom.limits[i]))
        assert ax.get_ylim() == pytest.approx(tuple(zoom.limits[j]))
        # every front point is inside the panel, and the panel counts what it leaves out
        for points in kernels:
            front = points.front[:, [i, j]]
            assert np.all((front >= zoom.limits[[i, j], 0]) & (front <= zoom.limits[[i, j], 1]))
        pair = everything[:, [i, j]]
        beyond = int(np.count_nonzero(np.any((pair < zoom.limits[[i, j], 0]) | (pair > zoom.limits[[i, j], 1]), axis=1)))
        notes = [t.get_text() for t in ax.texts if "beyond these axes" in t.get_text()]
        assert notes == ([f"{beyond} of 122 trials beyond these axes"] if beyond else [])
    # the effort axis stops well short of the 7× trial
    effort_panel = next(ax for ax in panels if ax.get_ylabel() == LABELS["effort_ratio"])
    assert effort_panel.get_ylim()[1] < 7.0
    caption = tuning_figures.tuning_caption(tuning_figures.PARETO_FIGURE, zoom)
    assert caption.startswith("Pareto fronts") and zoom.text in caption


def test_with_nothing_off_the_fronts_the_caption_says_every_trial_is_drawn():
    points = np.array([[0.1, 3.0, 0.3, 1.0], [0.2, 2.0, 0.4, 1.1]])
    zoom = tuning_figures.pareto_zoom(4, [KernelPoints("gaussian", trials=points, front=points,
                                                       shared=points[0], best=points[0])])
    assert zoom.total_outside == 0 and zoom.text == "All 2 trials lie inside the drawn range."
