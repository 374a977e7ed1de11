"""The study's figures: valid PNGs of the right size, every controller in the legend with its own
colour, a step zoom that shows the numbers of metrics.step_response, decimation that keeps spikes."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.lines import Line2D

from rbf_controller.report import figures
from rbf_controller.bags.reader import read_controller_state
from rbf_controller.core import metrics
from rbf_controller.core import naming
from rbf_controller.core.trace import Trace
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
from rbf_controller.study.results import REPORT_FIELDS

import test_bag_reader as bags
from conftest import CONFIG

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CONTROLLERS = ("none", "gaussian", "laplacian", "imq")


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk, after checking the PNG signature."""
    data = Path(path).read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def trials():
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(duration=4)
    return simulate(study.trials(), study.plant, study.samples)


@pytest.fixture(scope="module")
def square_trials():
    """Square only, 7 s: two steps (up by A at 1 s, down by 2A at 6 s), so step index 1 exists."""
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(references=["square"], duration=7)
    return simulate(study.trials(), study.plant, study.samples)


def trial_metrics(trial: Trace) -> metrics.TrialMetrics:
    """What the study's table is computed from (results.trace_metrics)."""
    return metrics.trial_metrics(trial.time, trial.reference, trial.position, trial.pwm,
                                 pwm_limit=trial.pwm_limit, with_steps=True)


def of_reference(trials, name):
    return [t for t in trials if t.reference_name == name]


def legend_labels(figure) -> list[str]:
    return [text.get_text() for legend in figure.legends for text in legend.get_texts()]


def line_colors(ax) -> dict[str, str]:
    from matplotlib.colors import to_hex
    return {line.get_label(): to_hex(line.get_color()) for line in ax.get_lines()}


def columns(figure) -> dict[str, tuple]:
    """The reference figure's panels by controller: {label: (ax_q, ax_e, ax_pwm)}, from the column
    titles (figure.axes is row-major: the q row, the e row, the PWM row)."""
    count = len(figure.axes) // 3
    rows = [figure.axes[r * count:(r + 1) * count] for r in range(3)]
    return {rows[0][c].get_title(): tuple(row[c] for row in rows) for c in range(count)}


def drawn(ax) -> list:
    """The labelled (legend-worthy) lines of a panel, in drawing order."""
    return [line for line in ax.get_lines() if not line.get_label().startswith("_")]


# --------------------------------------------------------------------------------------------
# The study's set of figures


def test_study_figures_are_one_png_per_reference_plus_weights_and_step_zoom(trials, tmp_path):
    paths = figures.study_figures(trials, tmp_path / "figs")
    assert [p.name for p in paths] == [
        "reference_square.png", "reference_triangle.png", "reference_sine.png",
        "weight_norm.png", "step_zoom_square.png"]
    for path in paths:
        assert path.is_file() and path.parent == tmp_path / "figs"
        assert png_size(path) == (1200, 840)  # 10 × 7 in at 120 dpi


def test_no_square_reference_means_no_step_zoom(trials, tmp_path):
    smooth = [t for t in trials if t.shape != "square"]
    names = [p.name for p in figures.study_figures(smooth, tmp_path)]
    assert names == ["reference_triangle.png", "reference_sine.png", "weight_norm.png"]


def test_reference_figure_has_a_column_per_controller_with_units_and_title(trials, tmp_path):
    sine = of_reference(trials, "sine")
    figure = figures.build_reference_figure(sine, "sine reference, trial X")
    panels = columns(figure)
    assert list(panels) == list(CONTROLLERS)
    assert any("reference" in label for label in legend_labels(figure))
    assert figure._suptitle.get_text() == "sine reference, trial X"
    ax_q, ax_e, ax_u = panels["none"]
    assert "[deg]" in ax_q.get_ylabel() and "e = q - q_d" in ax_e.get_ylabel() and "[deg]" in ax_e.get_ylabel()
    assert "[-]" in ax_u.get_ylabel()
    for column in panels.values():
        assert "[s]" in column[2].get_xlabel()
        for ax in column:
            assert any(line.get_visible() for line in ax.get_xgridlines() + ax.get_ygridlines())
    # Angles drawn in degrees: the reference line's extreme is the amplitude in degrees.
    reference = [line for line in ax_q.get_lines() if "reference" in line.get_label()][0]
    assert np.max(reference.get_ydata()) == pytest.approx(np.degrees(np.max(sine[0].reference)))
    # Every text of the figure is at least 10 pt.
    from matplotlib.text import Text
    sizes = [text.get_fontsize() for text in figure.findobj(Text) if text.get_text()]
    assert sizes and min(sizes) >= 10
    path = figures.reference_figure(sine, tmp_path / "sine.png", "sine")
    assert path == tmp_path / "sine.png" and png_size(path) == (1200, 840)


@pytest.mark.parametrize("name", ["square", "sine"])
def test_no_controller_s_curve_lies_under_another_s_in_the_reference_figure(trials, name):
    """Each controller's q, e and PWM are alone in their panels (only the reference, and the
    baseline's e and PWM pale and below, share them), on the y scale of their row."""
    trials_of = {t.label: t for t in of_reference(trials, name)}
    panels = columns(figures.build_reference_figure(list(trials_of.values()), name))
    assert list(panels) == list(CONTROLLERS)
    for label, (ax_q, ax_e, ax_u) in panels.items():
        for ax, alone_with in ((ax_q, ["reference $q_d$"]), (ax_e, []), (ax_u, [])):
            assert sorted(line.get_label() for line in drawn(ax)) == sorted([label, *alone_with])
            (line,) = [line for line in drawn(ax) if line.get_label() == label]
            behind = [other for other in ax.get_lines() if other.get_label() == "_none behind"]
            assert all(other.get_zorder() < line.get_zorder() and other.get_alpha() < 1 for other in behind)
            # any other line is a constant: the PWM limits
            rest = [other for other in ax.get_lines() if other not in (*behind, *drawn(ax))]
            assert all(np.ptp(other.get_ydata()) == 0 for other in rest)
        # e is the controller's, as the study computed it (the bucket means of its samples).
        (e_line,) = [line for line in drawn(ax_e) if line.get_label() == label]
        error = np.degrees(trials_of[label].position - trials_of[label].reference)
        assert np.min(e_line.get_ydata()) >= error.min() and np.max(e_line.get_ydata()) <= error.max()
        assert np.max(np.abs(e_line.get_ydata())) > 0.5 * np.max(np.abs(error))
        if label != "none":  # the baseline is drawn pale behind every kernel's e and PWM
            assert any(other.get_label() == "_none behind" for other in ax_e.get_lines())
            assert any(other.get_label() == "_none behind" for other in ax_u.get_lines())
    # One y scale per row, one time axis for all: the columns compare by eye.
    for row in range(3):
        limits = {tuple(column[row].get_ylim()) for column in panels.values()}
        assert len(limits) == 1
    assert len({tuple(ax.get_xlim()) for column in panels.values() for ax in column}) == 1


def test_each_controller_keeps_its_colour_and_line_style_in_every_figure(trials, square_trials):
    expected = {name: figures.CONTROLLER_COLORS[name] for name in CONTROLLERS}
    for name in ("square", "sine"):
        for label, column in columns(figures.build_reference_figure(of_reference(trials, name), name)).items():
            for ax in column:
                assert line_colors(ax)[label] == expected[label]
    weights = figures.build_weight_norm_figure(trials, "weights")
    zoom, _ = figures.build_step_zoom_figure(square_trials, "zoom")
    overlaid = [*weights.axes, zoom.axes[0]]
    for ax in overlaid:
        colours = line_colors(ax)
        for line in drawn(ax):
            label = line.get_label().split(":")[0]
            if label in CONTROLLERS:
                assert colours[line.get_label()] == expected[label]
                assert line.get_linestyle() == Line2D([], [], linestyle=figures.controller_linestyle(label)).get_linestyle()
    # A bag label naming the kernel gets the kernel's colour and style.
    assert figures.controller_color("run2/square_imq") == expected["imq"]
    assert figures.controller_linestyle("run2/square_imq") == figures.CONTROLLER_LINESTYLES["imq"]
    assert figures.controller_color("my_controller") == figures.controller_color("my_controller")


def _assert_each_overlaid_curve_shows(ax, labels):
    """Lines drawn over others are broken (gaps through which the ones below show) and thinner
    than every line below them (which shows at their edges too), each in a colour of its own."""
    from matplotlib.colors import to_hex
    lines = [line for line in drawn(ax) if line.get_label().split(":")[0] in labels]
    assert [line.get_label().split(":")[0] for line in lines] == list(labels)
    assert len({to_hex(line.get_color()) for line in lines}) == len(lines)
    for below, above in zip(lines, lines[1:]):
        assert above.get_linestyle() not in ("-", "solid"), above.get_label()
        assert above.get_linewidth() < below.get_linewidth()
        assert above.get_zorder() >= below.get_zorder()


def test_the_weights_figure_shows_kernels_whose_weights_coincide(trials):
    """gaussian's and laplacian's ‖w‖ coincide on the square reference (both at the bound μ): the
    one drawn over the other must leave it visible."""
    square = of_reference(trials, "square")
    gaussian = next(t for t in square if t.label == "gaussian")
    twin = gaussian.labelled(label="laplacian")  # exactly the same curve
    figure = figures.build_weight_norm_figure([gaussian, twin], "weights")
    (ax,) = figure.axes
    _assert_each_overlaid_curve_shows(ax, ("gaussian", "laplacian"))
    for ax in figures.build_weight_norm_figure(trials, "weights").axes:
        _assert_each_overlaid_curve_shows(ax, ("gaussian", "laplacian", "imq"))


def test_the_step_zoom_shows_every_controller_s_curve(square_trials):
    figure, _ = figures.build_step_zoom_figure(square_trials, "zoom")
    for ax in figure.axes:
        _assert_each_overlaid_curve_shows(ax, CONTROLLERS)


def test_weight_figure_has_a_panel_per_reference_and_a_line_per_kernel(trials):
    figure = figures.build_weight_norm_figure(trials, "weights of trial X")
    assert len(figure.axes) == 3
    assert [ax.get_title(loc="left") for ax in figure.axes] == [
        "square reference", "triangle reference", "sine reference"]
    assert legend_labels(figure) == ["gaussian", "laplacian", "imq"]  # the baseline has no weights
    for ax, name in zip(figure.axes, ("square", "triangle", "sine")):
        assert "‖w‖" in ax.get_ylabel()
        drawn = {line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")}
        for trial in of_reference(trials, name):
            if trial.label == "none":
                continue
            assert np.max(drawn[trial.label].get_ydata()) == np.max(trial.weight_norm)
    assert "[s]" in figure.axes[-1].get_xlabel()


# --------------------------------------------------------------------------------------------
# Step zoom


def test_step_zoom_draws_the_band_and_annotates_the_numbers_of_step_response(square_trials):
    figure, zoom = figures.build_step_zoom_figure(square_trials, "square, step 2", step_index=1)
    first = square_trials[0]
    response = metrics.step_response(first.time, first.reference, first.position)
    assert response.step_count == 2 and zoom.step_index == 1 and zoom.step_count == 2
    assert zoom.step_time_s == response.step_times_s[1]
    assert zoom.amplitude_deg == response.amplitudes_deg[1]
    k = int(np.searchsorted(first.time, zoom.step_time_s))
    new_reference = math.degrees(first.reference[k])
    band = 0.02 * abs(response.amplitudes_deg[1])
    assert zoom.reference_after_deg == pytest.approx(new_reference, abs=1e-12)
    assert zoom.band_deg == pytest.approx(band, rel=1e-12)

    ax_q, ax_d = figure.axes
    spans = [patch for patch in ax_q.patches]
    assert len(spans) == 1
    y0, y1 = spans[0].get_y(), spans[0].get_y() + spans[0].get_height()
    assert (y0, y1) == (pytest.approx(new_reference - band), pytest.approx(new_reference + band))
    dashed = sorted(line.get_ydata()[0] for line in ax_d.get_lines()
                    if line.get_linestyle() == "--" and line.get_label().startswith("_"))
    assert dashed == [pytest.approx(-band), pytest.approx(band)]

    labels = legend_labels(figure)
    for trial, note in zip(square_trials, zoom.annotations):
        expected = metrics.step_response(trial.time, trial.reference, trial.position)
        assert note.label == trial.label
        assert note.overshoot_pct == expected.overshoot_pct[1]
        assert note.settling_time_s == expected.settling_time_s[1] or (
            math.isnan(note.settling_time_s) and math.isnan(expected.settling_time_s[1]))
        legend = [label for label in labels if label.startswith(trial.label + ":")]
        assert len(legend) == 1
        assert f"{expected.overshoot_pct[1]:.2f} %" in legend[0]
        if not math.isnan(expected.settling_time_s[1]):
            assert f"{expected.settling_time_s[1]:.3f} s" in legend[0]
        # ... and the trial's means, the numbers of the square table.
        table = trial_metrics(trial)
        assert note.mean_overshoot_pct == table.steps.mean_overshoot_pct
        assert note.unsettled_steps == table.steps.unsettled_count
        assert f"trial mean: {table.steps.mean_overshoot_pct:.2f} %" in legend[0]
        if not math.isnan(table.steps.mean_settling_time_s):
            assert note.mean_settling_time_s == table.steps.mean_settling_time_s
            assert f"{table.steps.mean_settling_time_s:.3f} s" in legend[0].split("trial mean")[1]
    # The window starts before the step and ends at or before the next step (the metric's window).
    start, end = zoom.window_s
    assert start < zoom.step_time_s < end <= first.time[-1]
    assert ax_d.get_xlim() == pytest.approx((start, end))
    assert "[deg]" in ax_q.get_ylabel() and "[s]" in ax_d.get_xlabel()


def test_step_zoom_past_the_last_step_shows_the_last_and_no_step_is_an_error(square_trials, trials):
    _, zoom = figures.build_step_zoom_figure(square_trials, "last", step_index=9)
    assert zoom.step_index == zoom.step_count - 1 == 1
    flat = [t.with_fields(reference=np.zeros(len(t))).labelled(reference_name="flat") for t in square_trials]
    with pytest.raises(ValueError, match="no step"):
        figures.step_zoom_data(flat)


def test_step_zoom_file(square_trials, tmp_path):
    path = figures.step_zoom_figure(square_trials, tmp_path / "zoom.png", "zoom")
    assert png_size(path) == (1200, 840)


# --------------------------------------------------------------------------------------------
# Decimation


def test_decimation_keeps_the_min_max_envelope_and_a_single_spike():
    rng = np.random.default_rng(3)
    values = rng.normal(0.0, 0.01, 31000)
    values[12345] = 5.0
    values[23456] = -3.0
    keep = figures.envelope_indices(values, 4000)
    assert keep.size <= 4000
    assert np.all(np.diff(keep) > 0) and keep[0] == 0 and keep[-1] == values.size - 1
    assert 12345 in keep and 23456 in keep
    # A sample that is the extreme of its ±32-sample neighbourhood (wider than a bucket of
    # 31000 / 1999 samples) is its bucket's extreme, so it is kept: the envelope is the data's.
    radius = 32
    windows = np.lib.stride_tricks.sliding_window_view(values, 2 * radius + 1)
    centre = np.arange(radius, values.size - radius)
    local_max = centre[windows.max(axis=1) == values[centre]]
    local_min = centre[windows.min(axis=1) == values[centre]]
    assert local_max.size > 100 and local_min.size > 100
    assert np.isin(local_max, keep).all() and np.isin(local_min, keep).all()
    assert np.array_equal(figures.envelope_indices(values[:3000], 4000), np.arange(3000))


def test_a_pwm_spike_is_still_drawn_in_a_long_trial():
    n = 31000
    time = np.arange(n) * 0.002
    pwm = np.zeros(n)
    pwm[17777] = 0.9
    long = _trace(time, np.zeros(n), np.zeros(n), pwm, weight_norm=np.zeros(n))
    pwm_long = pwm.copy()
    figure = figures.build_reference_figure([long], "spike")
    ax_q, ax_e, ax_u = figure.axes
    # The PWM chatters in a long trial, so it is drawn as its min/max band (which reaches the
    # spike) around the bucket mean.
    (band,) = ax_u.collections
    vertices = np.concatenate([path.vertices for path in band.get_paths()])
    assert vertices[:, 1].max() == 0.9 and vertices[:, 1].min() == 0.0
    assert len(vertices) <= 2 * figures.DEFAULT_MAX_POINTS + 10
    spike_time = vertices[np.argmax(vertices[:, 1]), 0]
    assert abs(spike_time - time[17777]) < 0.05
    (line,) = [line for line in ax_u.get_lines() if line.get_label() == "gaussian"]
    assert len(line.get_xdata()) <= figures.DEFAULT_MAX_POINTS
    # The position is drawn as a decimated line, which keeps the spike itself.
    position = np.zeros(n)
    position[4321] = -0.5
    spiky = _trace(time, np.zeros(n), position, pwm_long)
    (q_line,) = [line for line in figures.build_reference_figure([spiky], "q").axes[0].get_lines()
                 if line.get_label() == "gaussian"]
    assert len(q_line.get_xdata()) <= figures.DEFAULT_MAX_POINTS
    assert np.min(q_line.get_ydata()) == np.degrees(-0.5) and time[4321] in q_line.get_xdata()


def _trace(stamp, reference, position, pwm, **more) -> Trace:
    return Trace({"stamp": stamp, "reference": reference, "position": position, "pwm": pwm, **more},
                 label="gaussian", reference_name="sine", shape="sine")


def test_envelope_band_holds_every_sample_and_the_mean_is_the_bucket_mean():
    rng = np.random.default_rng(5)
    time = np.arange(31001) * 0.002
    values = rng.normal(size=time.size)
    summary = figures.envelope(time, values, 4000)
    assert summary.low.size <= 2000
    size = math.ceil(time.size / 2000)
    assert summary.high.max() == values.max() and summary.low.min() == values.min()
    np.testing.assert_allclose(summary.mean[0], values[:size].mean())
    np.testing.assert_allclose(summary.mean[-1], values[(summary.mean.size - 1) * size:].mean())


# --------------------------------------------------------------------------------------------
# Inputs


FULL_FIELDS = bags.FIELDS


def _rows_of(record) -> np.ndarray:
    signals = {name: np.zeros_like(record.time) for name in FULL_FIELDS}
    signals.update(stamp=record.time, reference=record.reference, position=record.position,
                   velocity=record.velocity, error=record.error, combined_error=record.combined_error,
                   disturbance_estimate=record.disturbance_estimate, weight_norm=record.weight_norm,
                   torque=record.torque, pwm=record.pwm)
    return bags.as_rows([signals])


def test_a_trial_read_from_a_bag_is_the_trial_simulated(trials, tmp_path):
    simulated = next(t for t in trials if t.origin.name == "square_imq")
    bag = bags.write_bag(tmp_path, "square_imq", _rows_of(simulated))
    from_bag = read_controller_state(bag, fields=REPORT_FIELDS).labelled(label="imq", reference_name="square",
                                                                         shape="square")
    np.testing.assert_array_equal(from_bag.time, simulated.time)
    for name in REPORT_FIELDS:
        np.testing.assert_array_equal(from_bag[name], simulated[name])
    assert (from_bag.label, from_bag.reference_name, from_bag.shape) == ("imq", "square", "square")
    figure = figures.build_reference_figure([from_bag], "from the bag")
    np.testing.assert_array_equal(figure.axes[0].get_lines()[0].get_ydata(),
                                  figures.decimate(simulated.time, np.degrees(simulated.position))[1])


def test_a_trace_without_error_pwm_or_weights_and_with_wall_clock_stamps_is_drawn():
    n = 500
    stamp = 1.7e9 + np.arange(n) * 0.002
    reference = np.full(n, 0.1)
    position = np.linspace(0.0, 0.1, n)
    trace = Trace({"stamp": stamp, "reference": reference, "position": position}, label="bag",
                  reference_name="step", shape="square")
    assert trace.time[0] == 0.0 and trace.time[-1] == pytest.approx((n - 1) * 0.002)
    ax_q, ax_e, ax_u = figures.build_reference_figure([trace], "step").axes
    (error_line,) = [line for line in ax_e.get_lines() if line.get_label() == "bag"]
    np.testing.assert_array_equal(error_line.get_xdata(), trace.time)
    np.testing.assert_array_equal(error_line.get_ydata(), np.degrees(position - reference))  # e = q − q_d
    (pwm_line,) = [line for line in ax_u.get_lines() if line.get_label() == "bag"]
    assert np.isnan(pwm_line.get_ydata()).all()  # not recorded: nothing drawn, never a made-up 0
    figure = figures.build_weight_norm_figure([trace], "weights")
    assert legend_labels(figure) == []  # nothing to draw, and no failure


def test_traces_of_mismatched_lengths_and_mixed_references_are_refused(trials):
    t = trials[0]
    with pytest.raises(ValueError, match="samples"):
        t.with_fields(reference=t.reference[:-1])
    with pytest.raises(ValueError, match="one reference"):
        figures.build_reference_figure(trials, "mixed")


def test_bag_labels_of_the_study_are_split_into_reference_and_controller():
    labels = ["square_none", "square_imq", "sine_laplacian"]
    assert naming.split_trial_names(labels) == [("square", "none"), ("square", "imq"), ("sine", "laplacian")]
    assert naming.split_trial_names(["r1/square_imq", "r1/step_none"]) == [("square", "imq"), ("step", "none")]
    assert [naming.trial_name(*pair) for pair in naming.split_trial_names(labels)] == labels
    # Other names, or names that would collide once split, are not split at all.
    assert naming.split_trial_names(["a", "square_imq"]) is None
    assert naming.split_trial_names(["r1/square_imq", "r2/square_imq"]) is None


def test_controllers_are_drawn_in_study_order_whatever_the_input_order(trials):
    sine = of_reference(trials, "sine")[::-1]
    figure = figures.build_reference_figure(sine, "sine")
    assert list(columns(figure)) == list(CONTROLLERS)
    shuffled = sorted(trials, key=lambda t: (t.label, t.reference_name))
    assert [(t.reference_name, t.label) for t in naming.in_study_order(shuffled)] == [
        (r, k) for r in ("square", "triangle", "sine") for k in CONTROLLERS]
