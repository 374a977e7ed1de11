"""The study's tables (report.tables): rows from the metrics, Markdown, CSV and text renderings,
the definitions."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from rbf_controller.core.metrics import TrialMetrics, trial_metrics
from rbf_controller.report.tables import (
    DEFINITIONS_MARKDOWN,
    SINE_TRIANGLE_COLUMNS,
    SQUARE_COLUMNS,
    UNSETTLED_STEPS_COLUMN,
    Table,
    definitions_markdown,
    format_csv,
    format_markdown,
    format_text,
    metric_columns,
    metrics_table,
)

from helpers import square_steps_with_known_answers


def metrics(rms_error_deg: float, steps=None) -> TrialMetrics:
    return TrialMetrics(
        rms_error_deg=rms_error_deg, iae_deg_s=2 * rms_error_deg, rms_pwm=0.25, sat_frac=0.0,
        steps=steps,
    )


def test_sine_table_improvement_is_relative_to_the_baseline_row():
    rows = [("none", metrics(2.0)), ("rbf", metrics(1.0)), ("worse", metrics(2.5))]
    table = metrics_table(rows, reference_shape="sine")
    assert [row["controller"] for row in table] == ["none", "rbf", "worse"]
    assert [row["imp_pct"] for row in table] == [0.0, 50.0, -25.0]
    assert set(table[0]) == {column.key for column in SINE_TRIANGLE_COLUMNS}

    for table in (metrics_table(rows, reference_shape="triangle", baseline="absent"),
                  metrics_table(rows, reference_shape="triangle", baseline=None)):
        assert all(math.isnan(row["imp_pct"]) for row in table)


def test_square_table_reports_step_means_and_unsettled_count():
    t, reference, position, expected = square_steps_with_known_answers()
    position[800:] = reference[800:] + 0.05 * np.cos(np.pi * np.arange(200))
    trial = trial_metrics(t, reference, position, np.zeros_like(t), with_steps=True)
    (row,) = metrics_table([("rbf", trial)], reference_shape="square")
    extra_keys = {"step_count", "unsettled_steps"}
    assert set(row) == {column.key for column in SQUARE_COLUMNS} | extra_keys
    assert row["settling_s"] == pytest.approx(np.mean(expected["settling_time_s"][:3]))
    assert row["unsettled_steps"] == 1
    assert row["step_count"] == 4


def test_table_refuses_ambiguous_or_incomplete_input():
    with pytest.raises(ValueError, match="duplicate"):
        metrics_table([("a", metrics(1.0)), ("a", metrics(2.0))], reference_shape="sine")
    with pytest.raises(ValueError, match="step results"):
        metrics_table([("a", metrics(1.0))], reference_shape="square")
    with pytest.raises(ValueError, match="reference_shape"):
        metrics_table([("a", metrics(1.0))], reference_shape="Sine")


def formatting_table() -> list[dict]:
    rows = [
        ("none", metrics(1.0 / 3.0)), ("rbf|v2", metrics(0.1234567890123)), ("zero", metrics(0.0)),
    ]
    return metrics_table(rows, reference_shape="sine")


def test_csv_parses_back_to_the_same_numbers():
    table = formatting_table()
    parsed = list(csv.DictReader(io.StringIO(format_csv(table, SINE_TRIANGLE_COLUMNS))))
    assert [row["controller"] for row in parsed] == ["none", "rbf|v2", "zero"]
    for original, row in zip(table, parsed):
        for column in SINE_TRIANGLE_COLUMNS[1:]:
            assert float(row[column.key]) == original[column.key]  # exact: repr round-trips
    assert parsed[2]["imp_pct"] == "100.0"

    nan_table = metrics_table([("a", metrics(1.0))], reference_shape="sine", baseline=None)
    (nan_row,) = csv.DictReader(io.StringIO(format_csv(nan_table, SINE_TRIANGLE_COLUMNS)))
    assert nan_row["imp_pct"] == "NaN" and math.isnan(float(nan_row["imp_pct"]))


def test_markdown_table_layout_precision_and_nan():
    table = metrics_table(
        [("none", metrics(1.0 / 3.0)), ("rbf|v2", metrics(0.1234567))], reference_shape="sine",
        baseline="missing",
    )
    text = format_markdown(table, SINE_TRIANGLE_COLUMNS, "Sine reference")
    lines = text.splitlines()
    assert lines[0] == "### Sine reference"
    assert lines[2] == "| Controller | RMS_e [deg] | Imp [%] | IAE [deg·s] | RMS_PWM [-] |"
    assert lines[3] == "|:---|---:|---:|---:|---:|"
    assert lines[4] == "| none | 0.333 | NaN | 0.667 | 0.250 |"
    assert lines[5] == "| rbf\\|v2 | 0.123 | NaN | 0.247 | 0.250 |"
    assert len(lines) == 6


def test_square_markdown_with_unsettled_column_and_text_table():
    t, reference, position, _ = square_steps_with_known_answers()
    trial = trial_metrics(t, reference, position, np.zeros_like(t), with_steps=True)
    table = metrics_table([("rbf", trial)], reference_shape="square")
    columns = SQUARE_COLUMNS + (UNSETTLED_STEPS_COLUMN,)
    row_line = format_markdown(table, columns).splitlines()[2]
    assert row_line.startswith("| rbf |") and row_line.endswith("| 0.000 | 0 |")
    assert "10.00" in row_line and "0.388" in row_line

    lines = format_text(formatting_table(), SINE_TRIANGLE_COLUMNS, "Sine").splitlines()
    assert lines[0] == "Sine"
    assert lines[1].split("  ")[0] == "Controller"
    assert lines[2].startswith("-" * len("Controller"))
    # numbers are right-aligned: every row ends at the same column
    assert len({len(line) for line in lines[1:]}) == 1
    assert lines[-1].split()[:3] == ["zero", "0.000", "100.0"]


def test_definitions_state_the_parameters_used():
    assert "RMS_e" in DEFINITIONS_MARKDOWN and "2 %" in DEFINITIONS_MARKDOWN
    assert "5 %" in definitions_markdown(band_fraction=0.05)
    assert "0.8" in definitions_markdown(pwm_limit=0.8)


def test_metric_columns_are_the_square_or_smooth_set_under_the_row_header():
    assert metric_columns("square") == SQUARE_COLUMNS + (UNSETTLED_STEPS_COLUMN,)
    assert metric_columns("triangle") == metric_columns(None) == SINE_TRIANGLE_COLUMNS
    bag_columns = metric_columns("sine", row_header="Bag")
    assert bag_columns[0].header == "Bag" and bag_columns[1:] == SINE_TRIANGLE_COLUMNS[1:]


def test_a_table_renders_as_its_rows_and_columns_do():
    rows = tuple(formatting_table())
    table = Table("sine", "sine reference", SINE_TRIANGLE_COLUMNS, rows)
    assert table.markdown() == format_markdown(rows, SINE_TRIANGLE_COLUMNS, title="sine reference")
    assert table.csv() == format_csv(rows, SINE_TRIANGLE_COLUMNS)
    assert table.text() == format_text(rows, SINE_TRIANGLE_COLUMNS, title="sine reference")
