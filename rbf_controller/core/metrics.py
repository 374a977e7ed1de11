"""Tracking metrics of the study: RMS error, IAE, RMS PWM, improvement, and step-response figures.

Pure numpy and no ROS, so live runs, bag replays and offline simulations are scored by the same
code. The tables built from these numbers are in `report.tables`; the definitions below are
those of doc/method.md.

Units. Inputs are SI, as on the wire: time t [s], reference q_d and measured position q [rad], PWM u
as a normalised duty command [-]. Every reported angle is in degrees.

Signals. All series are 1-D arrays of shape (N,), N >= 2, finite, with t strictly increasing and
nominally uniform. The sample period is dt = median(diff(t)), so that timestamp jitter in a log
does not bias the integrals. Integrals use the rectangle rule over the record length T = N·dt.
The tracking error is e = q - q_d, as in the control law (`core.control_law`) and the figures; its
sign never matters to RMS_e, IAE or settling (they use |e| or e²), and overshoot is measured
in the step's own direction.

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

    A step is a sample k >= 1 of the reference with |q_d[k] - q_d[k-1]| > step_threshold. Its
    signed amplitude A = q_d[k] - q_d[k-1] is measured against the reference value before the
    step. The reference must jump within one sample: an edge spread over several samples counts
    as several steps. A step's evaluation window runs from sample k up to, not including, the next step's
    sample, or to the end of the record.

    overshoot [%] = 100 · max(0, max over the window of sign(A)·(q - q_d[k])) / |A|, so a downward
    step is judged by how far q goes below the new reference.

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

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# A command clipped to the limit in floating point can come back a few ulps short of it.
_SATURATION_RELATIVE_TOLERANCE = 1e-9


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
    amplitudes_deg   (K,) signed amplitude q_d[k] - q_d[k-1] [deg]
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
    reference  (N,) reference position q_d [rad]
    position   (N,) measured position q [rad]
    band_fraction   settling band half-width as a fraction of |A| [-] > 0, default 0.02 (2 %)
    step_threshold  smallest |q_d[k] - q_d[k-1]| counted as a step [rad] >= 0, default 1e-6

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
    reference  (N,) reference position q_d [rad]
    position   (N,) measured position q [rad]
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
    error_deg = np.degrees(pos - ref)  # e = q - q_d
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


def whole_arm_metrics(joints: Sequence[TrialMetrics]) -> TrialMetrics:
    """The metrics of an arm over one trial from those of its n joints (scored on the same samples).

    rms_error_deg  sqrt(Σ_i RMS_e,i²): the RMS of the error vector's norm ‖e‖ [deg]
    iae_deg_s      Σ_i IAE_i: the integral of Σ_i |e_i| [deg·s]
    rms_pwm        sqrt(mean_i RMS_PWM,i²): the RMS over every joint's duty samples [-]
    sat_frac       mean_i sat_frac_i: the fraction of joint-samples at the limit [-]
    steps          every joint's steps together (when all have steps), so the mean overshoot and
                   settling time are over all steps of all joints
    A joint scored without its PWM makes rms_pwm and sat_frac NaN. Raises ValueError for no joints.
    """
    joints = list(joints)
    if not joints:
        raise ValueError("whole_arm_metrics needs at least one joint")
    pwm_recorded = all(j.pwm_recorded for j in joints)
    steps = None
    if all(j.steps is not None for j in joints):
        steps = StepResponse(*(np.concatenate([getattr(j.steps, name) for j in joints]) for name in
                               ("step_times_s", "amplitudes_deg", "overshoot_pct", "settling_time_s")))
    return TrialMetrics(
        rms_error_deg=math.sqrt(sum(j.rms_error_deg**2 for j in joints)),
        iae_deg_s=math.fsum(j.iae_deg_s for j in joints),
        rms_pwm=math.sqrt(sum(j.rms_pwm**2 for j in joints) / len(joints)) if pwm_recorded else math.nan,
        sat_frac=math.fsum(j.sat_frac for j in joints) / len(joints) if pwm_recorded else math.nan,
        steps=steps,
        pwm_recorded=pwm_recorded,
    )
