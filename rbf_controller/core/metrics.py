"""Tracking metrics of the study: RMS error, IAE, RMS PWM, improvement, and step-response figures.

Pure numpy and no ROS, so live runs, bag replays and offline simulations are scored by the same
code.

Units. Inputs are SI, as on the wire: time t [s], reference r and measured position y [rad], PWM u
as a normalised duty command [-]. Every reported angle is in degrees.

Signals. All series are 1-D arrays of shape (N,), N >= 2, finite, with t strictly increasing and
nominally uniform. The sample period is dt = median(diff(t)), so that timestamp jitter in a log
does not bias the integrals. Integrals use the rectangle rule over the record length T = N·dt.
The tracking error is e = r - y; its sign never matters, every metric uses |e| or e².

Time base. Give t as seconds since the first sample when the stamps are wall-clock times:
float64 seconds near 1.8e9 s (the epoch today) resolve only 2.4e-7 s, so each 2 ms interval is
off by up to 1.2e-7 s and median(diff(t)), hence IAE, by up to 6e-5 relative. `elapsed_seconds`
converts integer nanosecond stamps after subtracting the first, in integers, which keeps the
intervals exact to float64 rounding of a few seconds' value (~1e-16 relative).

Definitions.

    RMS_e    = sqrt((1/T) ∫ e² dt)   = sqrt(mean(e²))     [deg]
    IAE      = ∫ |e| dt              = sum(|e|)·dt        [deg·s]
    RMS_PWM  = sqrt((1/T) ∫ u² dt)   = sqrt(mean(u²))     [-]
    Imp      = 100 (1 - RMS_e / RMS_e(baseline))          [%]
    sat_frac = fraction of samples with |u| >= pwm_limit·(1 - 1e-9)    [-]

A trial recorded without its PWM (a bag without the command topic) has RMS_PWM and sat_frac NaN
(`TrialMetrics.pwm_recorded` False); tables show them as "–" (NaN in CSV), never a made-up 0.

Step metrics (square reference only).

    A step is a sample k >= 1 of the reference with |r[k] - r[k-1]| > step_threshold. Its signed
    amplitude A = r[k] - r[k-1] is measured against the reference value before the step. The
    reference must jump within one sample: an edge spread over several samples counts as several
    steps. A step's evaluation window runs from sample k up to, not including, the next step's
    sample, or to the end of the record.

    overshoot [%] = 100 · max(0, max over the window of sign(A)·(y - r[k])) / |A|, so a downward
    step is judged by how far y goes below the new reference.

    settling time [s] = time from t[k] until |e| enters the band band_fraction·|A| (2 % by
    default) and stays in it for the rest of the window. With `outside` the window samples where
    |e| > band: if there are none, 0; if the last window sample is outside, NaN (the step did not
    settle within its window); otherwise t[last outside + 1] - t[k].

    Per trial, overshoot is the mean over all steps. Settling time is the mean over the steps that
    settled, reported together with the number that did not (NaN if none settled): dropping the
    unsettled steps silently would flatter a controller, and letting one NaN poison the mean would
    hide the steps that did settle.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# A command clipped to the limit in floating point can come back a few ulps short of it.
_SATURATION_RELATIVE_TOLERANCE = 1e-9

REFERENCE_SHAPES = ("sine", "triangle", "square")


# --------------------------------------------------------------------------------------------
# Input checking


def _series(name: str, values: object) -> np.ndarray:
    """Return `values` as a finite 1-D float array, or raise ValueError naming `name`."""
    array = np.asarray(values, dtype=float)
    if array.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {array.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite sample(s), first at index {first} "
            f"({array[first]!r})"
        )
    return array


def _positive(name: str, value: float) -> float:
    number = float(value)
    if not (math.isfinite(number) and number > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return number


def _trial_series(t: object, **named_series: object) -> tuple[np.ndarray, ...]:
    """Check a time vector and the series sampled on it; return them as float arrays, t first."""
    time = _series("t", t)
    if time.size < 2:
        raise ValueError(f"need at least 2 samples, got {time.size}")
    steps = np.diff(time)
    if not (steps > 0.0).all():
        first = int(np.flatnonzero(steps <= 0.0)[0])
        raise ValueError(
            f"t must be strictly increasing; t[{first + 1}] = {time[first + 1]!r} "
            f"follows t[{first}] = {time[first]!r}"
        )
    arrays = [time]
    for name, values in named_series.items():
        array = _series(name, values)
        if array.size != time.size:
            raise ValueError(f"{name} has {array.size} samples but t has {time.size}")
        arrays.append(array)
    return tuple(arrays)


# --------------------------------------------------------------------------------------------
# Elementary metrics


def sample_period(t: object) -> float:
    """Return dt [s] = median(diff(t)) of sample times t, shape (N,) [s], N >= 2, increasing."""
    (time,) = _trial_series(t)
    return float(np.median(np.diff(time)))


def elapsed_seconds(stamps_ns: object) -> np.ndarray:
    """Return (N,) float64 seconds since the first stamp from (N,) integer stamps [ns].

    The first stamp is subtracted in int64, before the conversion to float, so the sample
    intervals keep nanosecond resolution whatever the clock's epoch (see "Time base" above).
    Raises ValueError on anything but a non-empty 1-D integer array.
    """
    stamps = np.asarray(stamps_ns)
    if stamps.ndim != 1 or stamps.size == 0 or not np.issubdtype(stamps.dtype, np.integer):
        raise ValueError(f"stamps_ns must be a non-empty 1-D integer array [ns], got {stamps.dtype} "
                         f"of shape {stamps.shape}")
    stamps = stamps.astype(np.int64)
    return (stamps - stamps[0]) * 1e-9


def rms(samples: object) -> float:
    """Return sqrt(mean(samples²)) of samples, shape (N,), N >= 1, in the units of `samples`.

    This is sqrt((1/T) ∫ x² dt) for uniform sampling with the rectangle rule and T = N·dt: dt
    cancels, so none is asked for.
    """
    array = _series("samples", samples)
    if array.size == 0:
        raise ValueError("samples is empty")
    return float(np.sqrt(np.mean(np.square(array))))


def integral_abs(samples: object, dt: float) -> float:
    """Return ∫ |x| dt = sum(|samples|)·dt for samples (N,) and period dt [s] > 0, in x·s."""
    array = _series("samples", samples)
    return float(np.sum(np.abs(array)) * _positive("dt", dt))


def saturation_fraction(pwm: object, *, pwm_limit: float = 1.0) -> float:
    """Return the fraction in [0, 1] of samples of pwm, shape (N,) [-], at or beyond ±pwm_limit.

    The limit is matched to a relative 1e-9, since a command clipped to the limit in floating
    point can come back a few ulps short of it.
    """
    array = _series("pwm", pwm)
    if array.size == 0:
        raise ValueError("pwm is empty")
    threshold = _positive("pwm_limit", pwm_limit) * (1.0 - _SATURATION_RELATIVE_TOLERANCE)
    return float(np.mean(np.abs(array) >= threshold))


def improvement_pct(rms_error: float, baseline_rms_error: float) -> float:
    """Return Imp = 100 (1 - rms_error / baseline_rms_error) [%], both RMS errors in one unit.

    NaN, never an exception, when either value is NaN or infinite or the baseline is 0: a table
    should show that the comparison is undefined rather than fail. A negative RMS is a caller bug
    and raises ValueError.
    """
    error, baseline = float(rms_error), float(baseline_rms_error)
    if error < 0.0 or baseline < 0.0:
        raise ValueError(
            f"RMS errors cannot be negative, got {rms_error!r} and baseline {baseline_rms_error!r}"
        )
    if not (math.isfinite(error) and math.isfinite(baseline)) or baseline == 0.0:
        return math.nan
    return 100.0 * (1.0 - error / baseline)


# --------------------------------------------------------------------------------------------
# Step response


@dataclass(frozen=True, eq=False)
class StepResponse:
    """Per-step results of a square-reference trial, one entry per detected step (K >= 0).

    step_times_s     (K,) time of the step sample t[k] [s]
    amplitudes_deg   (K,) signed amplitude r[k] - r[k-1] [deg]
    overshoot_pct    (K,) overshoot beyond the new reference, in the step's direction [%] >= 0
    settling_time_s  (K,) settling time into the band [s]; NaN where the step did not settle

    The arrays are read-only. `eq=False` because elementwise array comparison has no single truth
    value; compare the fields with numpy instead.
    """

    step_times_s: np.ndarray
    amplitudes_deg: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_s: np.ndarray

    def __post_init__(self) -> None:
        for name in ("step_times_s", "amplitudes_deg", "overshoot_pct", "settling_time_s"):
            array = np.array(getattr(self, name), dtype=float)
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    @property
    def step_count(self) -> int:
        """Number of detected steps K."""
        return int(self.step_times_s.size)

    @property
    def unsettled_count(self) -> int:
        """Number of steps whose |e| was still outside the band at the end of their window."""
        return int(np.isnan(self.settling_time_s).sum())

    @property
    def mean_overshoot_pct(self) -> float:
        """Mean overshoot over all steps [%]; NaN if there are no steps."""
        if self.step_count == 0:
            return math.nan
        return float(np.mean(self.overshoot_pct))

    @property
    def mean_settling_time_s(self) -> float:
        """Mean settling time over the steps that settled [s]; NaN if none did.

        Read it together with `unsettled_count`: the steps that never settled are not in it.
        """
        settled = self.settling_time_s[~np.isnan(self.settling_time_s)]
        if settled.size == 0:
            return math.nan
        return float(np.mean(settled))


def step_response(
    t: object,
    reference: object,
    position: object,
    *,
    band_fraction: float = 0.02,
    step_threshold: float = 1e-6,
) -> StepResponse:
    """Detect the steps of a square reference and measure overshoot and settling time of each.

    t          (N,) sample times [s], strictly increasing, N >= 2
    reference  (N,) reference position r [rad]
    position   (N,) measured position y [rad]
    band_fraction   settling band half-width as a fraction of |A| [-] > 0, default 0.02 (2 %)
    step_threshold  smallest |r[k] - r[k-1]| counted as a step [rad] >= 0, default 1e-6

    See the module docstring for the definitions. Raises ValueError on invalid input.
    """
    time, ref, pos = _trial_series(t, reference=reference, position=position)
    band_fraction = _positive("band_fraction", band_fraction)
    step_threshold = float(step_threshold)
    if not (math.isfinite(step_threshold) and step_threshold >= 0.0):
        raise ValueError(f"step_threshold must be a finite number >= 0, got {step_threshold!r}")

    jumps = np.diff(ref)
    step_indices = np.flatnonzero(np.abs(jumps) > step_threshold) + 1
    window_ends = np.append(step_indices[1:], time.size)

    overshoot = np.empty(step_indices.size)
    settling = np.empty(step_indices.size)
    for i, (start, end) in enumerate(zip(step_indices, window_ends)):
        amplitude = jumps[start - 1]
        # Projecting on sign(A) makes "beyond the new reference" positive for up and down steps.
        beyond = np.sign(amplitude) * (pos[start:end] - ref[start])
        overshoot[i] = 100.0 * max(0.0, float(beyond.max())) / abs(amplitude)

        abs_error = np.abs(pos[start:end] - ref[start:end])
        outside = np.flatnonzero(abs_error > band_fraction * abs(amplitude))
        if outside.size == 0:
            settling[i] = 0.0
        elif outside[-1] == end - start - 1:
            settling[i] = math.nan
        else:
            settling[i] = time[start + outside[-1] + 1] - time[start]

    return StepResponse(
        step_times_s=time[step_indices],
        amplitudes_deg=np.degrees(jumps[step_indices - 1]),
        overshoot_pct=overshoot,
        settling_time_s=settling,
    )


# --------------------------------------------------------------------------------------------
# Trial metrics


@dataclass(frozen=True)
class TrialMetrics:
    """Metrics of one trial (one controller on one reference).

    rms_error_deg  RMS_e [deg]
    iae_deg_s      IAE [deg·s]
    rms_pwm        RMS_PWM [-]; NaN when the PWM was not recorded
    sat_frac       fraction of samples at the PWM limit [-]; NaN when the PWM was not recorded
    steps          per-step results, only when asked for (square reference), else None
    pwm_recorded   False for a trial scored without its PWM
    """

    rms_error_deg: float
    iae_deg_s: float
    rms_pwm: float
    sat_frac: float
    steps: StepResponse | None = None
    pwm_recorded: bool = True


def trial_metrics(
    t: object,
    reference: object,
    position: object,
    pwm: object,
    *,
    pwm_limit: float = 1.0,
    with_steps: bool = False,
    band_fraction: float = 0.02,
    step_threshold: float = 1e-6,
) -> TrialMetrics:
    """Compute the metrics of one trial.

    t          (N,) sample times [s], strictly increasing, nominally uniform, N >= 2
    reference  (N,) reference position r [rad]
    position   (N,) measured position y [rad]
    pwm        (N,) PWM command u [-], or None when it was not recorded: RMS_PWM and sat_frac
               are then NaN and `pwm_recorded` is False
    pwm_limit  |u| at which the actuator saturates [-] > 0, default 1.0
    with_steps also run `step_response` (square reference); band_fraction and step_threshold
               are passed to it

    Raises ValueError on invalid input.
    """
    if pwm is None:
        time, ref, pos = _trial_series(t, reference=reference, position=position)
        _positive("pwm_limit", pwm_limit)
        rms_pwm = sat_frac = math.nan
    else:
        time, ref, pos, command = _trial_series(t, reference=reference, position=position, pwm=pwm)
        rms_pwm, sat_frac = rms(command), saturation_fraction(command, pwm_limit=pwm_limit)
    error_deg = np.degrees(ref - pos)
    dt = float(np.median(np.diff(time)))
    steps = None
    if with_steps:
        steps = step_response(
            time, ref, pos, band_fraction=band_fraction, step_threshold=step_threshold
        )
    return TrialMetrics(
        rms_error_deg=rms(error_deg),
        iae_deg_s=integral_abs(error_deg, dt),
        rms_pwm=rms_pwm,
        sat_frac=sat_frac,
        steps=steps,
        pwm_recorded=pwm is not None,
    )


# --------------------------------------------------------------------------------------------
# Tables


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
    if reference_shape not in REFERENCE_SHAPES:
        raise ValueError(
            f"reference_shape must be one of {REFERENCE_SHAPES}, got {reference_shape!r}"
        )
    names = [name for name, _ in rows]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"duplicate controller names: {duplicates}")

    table: list[dict[str, str | float | int]] = []
    if reference_shape == "square":
        for name, metrics in rows:
            if metrics.steps is None:
                raise ValueError(f"{name!r}: square table needs step results (with_steps=True)")
            table.append({
                "controller": name,
                "rms_e_deg": metrics.rms_error_deg,
                "iae_deg_s": metrics.iae_deg_s,
                "rms_pwm": metrics.rms_pwm if metrics.pwm_recorded else NOT_RECORDED,
                "overshoot_pct": metrics.steps.mean_overshoot_pct,
                "settling_s": metrics.steps.mean_settling_time_s,
                "sat_frac": metrics.sat_frac if metrics.pwm_recorded else NOT_RECORDED,
                "step_count": metrics.steps.step_count,
                "unsettled_steps": metrics.steps.unsettled_count,
            })
        return table

    by_name = dict(rows)
    baseline_rms = by_name[baseline].rms_error_deg if baseline in by_name else math.nan
    for name, metrics in rows:
        table.append({
            "controller": name,
            "rms_e_deg": metrics.rms_error_deg,
            "imp_pct": improvement_pct(metrics.rms_error_deg, baseline_rms),
            "iae_deg_s": metrics.iae_deg_s,
            "rms_pwm": metrics.rms_pwm if metrics.pwm_recorded else NOT_RECORDED,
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
Tracking error `e = r − y` (reference minus measured position).

- `RMS_e = sqrt((1/T) ∫ e² dt) = sqrt(mean(e²))` [deg]
- `IAE = ∫ |e| dt = sum(|e|)·dt` [deg·s]
- `RMS_PWM = sqrt((1/T) ∫ PWM² dt) = sqrt(mean(PWM²))` [-]
- `Imp = 100 (1 − RMS_e / RMS_e(baseline))` [%]
- `sat_frac`: fraction of samples with `|PWM| ≥ {pwm_limit:g}`, the PWM limit (to a relative
  1e-9) [-]

Square reference only:

- A step is a sample `k` with `|r[k] − r[k−1]| > {step_threshold:g} rad`; its signed amplitude
  `A = r[k] − r[k−1]` is measured against the reference value before the step. Each step is
  evaluated from sample `k` up to the next step, or the end of the record.
- Overshoot [%] = `100 · max(0, max(sign(A)·(y − r[k]))) / |A|` over the step's window, i.e. in
  the direction of the step.
- Settling time [s]: time from the step until `|e|` enters the band
  `{100 * band_fraction:g} % · |A|` and stays inside it up to the next step; a step still outside
  the band at the end of its window has not settled.
- Per trial: overshoot is the mean over all steps; settling time is the mean over the steps that
  settled, reported with the number of steps that did not settle.
"""


DEFINITIONS_MARKDOWN = definitions_markdown()
