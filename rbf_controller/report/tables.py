"""The study's tables: rows built from `core.metrics.TrialMetrics`, rendered as Markdown, CSV and text.

    metrics_table        one row per controller of one reference (RMS_e, Imp, IAE, ..., steps)
    step_table           one row per step of square-reference trials
    metric_columns       the columns of a reference's table
    Table                a titled table with its columns, and its three renderings
    definitions_markdown the metric definitions, with the parameter values used

Numbers are shown to the decimals of their column in Markdown and text and at full (repr)
precision in CSV, so that a CSV cell parses back to the very number computed. The definitions
themselves are in doc/method.md and the docstring of `core.metrics`. No ROS import.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from rbf_controller.core.metrics import StepResponse, TrialMetrics, improvement_pct
from rbf_controller.core.trajectories import SHAPES


@dataclass(frozen=True)
class Column:
    """A table column: row-dict key, header label with units, decimals shown (None: text)."""

    key: str
    header: str
    decimals: int | None = 3


CONTROLLER_COLUMN = Column("controller", "Controller", None)

SINE_TRIANGLE_COLUMNS = (
    CONTROLLER_COLUMN,
    Column("rms_e_deg", "RMS_e [deg]", 3),
    Column("imp_pct", "Imp [%]", 1),
    Column("iae_deg_s", "IAE [deg·s]", 3),
    Column("rms_pwm", "RMS_PWM [-]", 3),
)

SQUARE_COLUMNS = (
    CONTROLLER_COLUMN,
    Column("rms_e_deg", "RMS_e [deg]", 3),
    Column("iae_deg_s", "IAE [deg·s]", 3),
    Column("rms_pwm", "RMS_PWM [-]", 3),
    Column("overshoot_pct", "Overshoot [%]", 2),
    Column("settling_s", "Settling [s]", 3),
    Column("sat_frac", "sat_frac [-]", 3),
)

# Square rows always carry this key: settling_s averages only the settled steps, so append this
# column wherever a reader could otherwise mistake that mean for one over all steps.
UNSETTLED_STEPS_COLUMN = Column("unsettled_steps", "Unsettled steps", 0)

# A cell of this value was not measured (a trial without its PWM): "–" in text and Markdown,
# NaN in CSV. It is not NaN itself, which a table uses for "measured but undefined".
NOT_RECORDED = None


def metric_columns(shape: str | None, row_header: str = "Controller") -> tuple[Column, ...]:
    """The columns of the table of one reference: the square ones with the unsettled-step count
    for shape "square", else the smooth (sine / triangle) ones; the first column headed `row_header`."""
    columns = SQUARE_COLUMNS + (UNSETTLED_STEPS_COLUMN,) if shape == "square" else SINE_TRIANGLE_COLUMNS
    return (Column(CONTROLLER_COLUMN.key, row_header, None), *columns[1:])


STEP_COLUMNS = (
    Column("trial", "Trial", None),
    Column("step", "Step", 0),
    Column("step_time_s", "Step time [s]", 3),
    Column("amplitude_deg", "Amplitude [deg]", 3),
    Column("overshoot_pct", "Overshoot [%]", 2),
    Column("settling_s", "Settling [s]", 3),
)


def metrics_table(
    rows: Sequence[tuple[str, TrialMetrics]],
    *,
    reference_shape: str,
    baseline: str | None = "none",
) -> list[dict[str, str | float | int]]:
    """Build one table row (a dict) per controller from (controller name, TrialMetrics) pairs.

    sine / triangle rows: controller, rms_e_deg, imp_pct, iae_deg_s, rms_pwm. imp_pct is relative
    to the row named `baseline`, NaN for every row if there is no such row or baseline is None.
    square rows: controller, rms_e_deg, iae_deg_s, rms_pwm, overshoot_pct (mean over steps),
    settling_s (mean over settled steps), sat_frac, plus step_count and unsettled_steps; every
    TrialMetrics must then carry steps. `baseline` is not used for square rows.
    rms_pwm and sat_frac are NOT_RECORDED for a trial without its PWM.

    Raises ValueError on an unknown shape, duplicate controller names or missing step results.
    """
    if reference_shape not in SHAPES:
        raise ValueError(
            f"reference_shape must be one of {SHAPES}, got {reference_shape!r}"
        )
    names = [name for name, _ in rows]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"duplicate controller names: {duplicates}")

    table: list[dict[str, str | float | int]] = []
    if reference_shape == "square":
        for name, trial in rows:
            if trial.steps is None:
                raise ValueError(f"{name!r}: square table needs step results (with_steps=True)")
            table.append({
                "controller": name,
                "rms_e_deg": trial.rms_error_deg,
                "iae_deg_s": trial.iae_deg_s,
                "rms_pwm": trial.rms_pwm if trial.pwm_recorded else NOT_RECORDED,
                "overshoot_pct": trial.steps.mean_overshoot_pct,
                "settling_s": trial.steps.mean_settling_time_s,
                "sat_frac": trial.sat_frac if trial.pwm_recorded else NOT_RECORDED,
                "step_count": trial.steps.step_count,
                "unsettled_steps": trial.steps.unsettled_count,
            })
        return table

    by_name = dict(rows)
    baseline_rms = by_name[baseline].rms_error_deg if baseline in by_name else math.nan
    for name, trial in rows:
        table.append({
            "controller": name,
            "rms_e_deg": trial.rms_error_deg,
            "imp_pct": improvement_pct(trial.rms_error_deg, baseline_rms),
            "iae_deg_s": trial.iae_deg_s,
            "rms_pwm": trial.rms_pwm if trial.pwm_recorded else NOT_RECORDED,
        })
    return table


def step_table(trials: Sequence[tuple[str, StepResponse]], *, origins_s: Sequence[float] | None = None
               ) -> list[dict[str, str | float | int]]:
    """One row per step of each trial, for STEP_COLUMNS: trial, step (1-based), step_time_s,
    amplitude_deg, overshoot_pct, settling_s (NaN: the step did not settle).

    trials     (trial name, StepResponse) pairs, in table order
    origins_s  per trial, the time [s] subtracted from its step times (e.g. its first sample),
               so trials stamped on different clocks line up; default 0
    """
    origins = [0.0] * len(trials) if origins_s is None else [float(origin) for origin in origins_s]
    if len(origins) != len(trials):
        raise ValueError(f"{len(origins)} origins for {len(trials)} trials")
    table: list[dict[str, str | float | int]] = []
    for (name, steps), origin in zip(trials, origins):
        for k in range(steps.step_count):
            table.append({
                "trial": name,
                "step": k + 1,
                "step_time_s": float(steps.step_times_s[k]) - origin,
                "amplitude_deg": float(steps.amplitudes_deg[k]),
                "overshoot_pct": float(steps.overshoot_pct[k]),
                "settling_s": float(steps.settling_time_s[k]),
            })
    return table


@dataclass(frozen=True)
class Table:
    """One table: `name` names its CSV file (<name>.csv), `title` heads it, `rows` as built by
    metrics_table or step_table, shown in `columns`."""

    name: str
    title: str
    columns: tuple[Column, ...]
    rows: tuple[Mapping[str, object], ...]

    def markdown(self) -> str:
        return format_markdown(self.rows, self.columns, title=self.title)

    def csv(self) -> str:
        return format_csv(self.rows, self.columns)

    def text(self) -> str:
        return format_text(self.rows, self.columns, title=self.title)


def _format_cell(value: object, decimals: int | None) -> str:
    if value is NOT_RECORDED:
        return "–"
    if isinstance(value, str) or decimals is None:
        return str(value)
    if isinstance(value, numbers.Integral):
        return str(int(value))
    number = float(value)
    if math.isnan(number):
        return "NaN"
    if math.isinf(number):
        return "inf" if number > 0 else "-inf"
    text = f"{number:.{decimals}f}"
    # A tiny negative value rounds to "-0.000", which reads as a sign that is not there.
    return text.lstrip("-") if float(text) == 0.0 else text


def _format_rows(
    rows: Sequence[Mapping[str, object]], columns: Sequence[Column]
) -> list[list[str]]:
    return [[_format_cell(row[column.key], column.decimals) for column in columns] for row in rows]


def format_markdown(
    table_rows: Sequence[Mapping[str, object]],
    columns: Sequence[Column],
    title: str | None = None,
) -> str:
    """Render rows as a GitHub Markdown table under an optional `### title`; NaN shows as NaN,
    NOT_RECORDED as "–"."""
    header = "| " + " | ".join(column.header for column in columns) + " |"
    alignments = (":---" if column.decimals is None else "---:" for column in columns)
    rule = "|" + "|".join(alignments) + "|"
    body = [
        # A "|" in a controller name would otherwise split the cell.
        "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"
        for cells in _format_rows(table_rows, columns)
    ]
    lines = ([f"### {title}", ""] if title else []) + [header, rule, *body]
    return "\n".join(lines) + "\n"


def format_csv(table_rows: Sequence[Mapping[str, object]], columns: Sequence[Column]) -> str:
    """Render rows as CSV with the column keys as header and floats at full (repr) precision;
    NaN and NOT_RECORDED are written NaN."""

    def cell(value: object) -> object:
        if value is NOT_RECORDED or (isinstance(value, float) and math.isnan(value)):
            return "NaN"
        # repr, not a format, so that float(cell) gives back the very same number.
        return repr(float(value)) if isinstance(value, float) else value

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow([column.key for column in columns])
    for row in table_rows:
        writer.writerow([cell(row[column.key]) for column in columns])
    return buffer.getvalue()


def format_text(
    table_rows: Sequence[Mapping[str, object]],
    columns: Sequence[Column],
    title: str | None = None,
) -> str:
    """Render rows as a plain, column-aligned table for a terminal; text left, numbers right."""
    cells = [[column.header for column in columns], *_format_rows(table_rows, columns)]
    widths = [max(len(line[i]) for line in cells) for i in range(len(columns))]

    def line(values: Sequence[str]) -> str:
        return "  ".join(
            value.ljust(width) if column.decimals is None else value.rjust(width)
            for value, width, column in zip(values, widths, columns)
        ).rstrip()

    lines = [title] if title else []
    lines += [line(cells[0]), "  ".join("-" * width for width in widths)]
    lines += [line(values) for values in cells[1:]]
    return "\n".join(lines) + "\n"


def definitions_markdown(
    *, band_fraction: float = 0.02, pwm_limit: float = 1.0, step_threshold: float = 1e-6
) -> str:
    """Return the metric definitions as Markdown, stating the parameter values actually used."""
    return f"""\
**Metric definitions.** Inputs are SI (s, rad); angles are reported in degrees. Samples are
uniform with period `dt = median(diff(t))`; integrals use the rectangle rule over `T = N·dt`.
Tracking error `e = q − q_d` (measured position minus reference, as in the control law).

- `RMS_e = sqrt((1/T) ∫ e² dt) = sqrt(mean(e²))` [deg]
- `IAE = ∫ |e| dt = sum(|e|)·dt` [deg·s]
- `RMS_PWM = sqrt((1/T) ∫ PWM² dt) = sqrt(mean(PWM²))` [-]
- `Imp = 100 (1 − RMS_e / RMS_e(baseline))` [%]
- `sat_frac`: fraction of samples with `|PWM| ≥ {pwm_limit:g}`, the PWM limit (to a relative
  1e-9) [-]

Square reference only:

- A step is a sample `k` with `|q_d[k] − q_d[k−1]| > {step_threshold:g} rad`; its signed
  amplitude `A = q_d[k] − q_d[k−1]` is measured against the reference value before the step. Each step is
  evaluated from sample `k` up to the next step, or the end of the record.
- Overshoot [%] = `100 · max(0, max(sign(A)·(q − q_d[k]))) / |A|` over the step's window, i.e. in
  the direction of the step.
- Settling time [s]: time from the step until `|e|` enters the band
  `{100 * band_fraction:g} % · |A|` and stays inside it up to the next step; a step still outside
  the band at the end of its window has not settled.
- Per trial: overshoot is the mean over all steps; settling time is the mean over the steps that
  settled, reported with the number of steps that did not settle.
"""


DEFINITIONS_MARKDOWN = definitions_markdown()
