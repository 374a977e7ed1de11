"""Known-answer tests of rbf_controller.core.metrics (pure numpy, no ROS)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rbf_controller.core.metrics import (
    improvement_pct,
    integral_abs,
    rms,
    sample_period,
    saturation_fraction,
    step_response,
    trial_metrics,
)

from helpers import square_steps_with_known_answers

DT = 0.01  # s


def sample_times(count: int, dt: float = DT) -> np.ndarray:
    return np.arange(count) * dt


# --------------------------------------------------------------------------------------------
# RMS, IAE, PWM


def test_rms_of_sine_is_amplitude_over_root_two_in_degrees():
    amplitude, period, periods, per_period = 0.3, 2.0, 5, 400  # rad, s, -, samples
    t = sample_times(periods * per_period, period / per_period)
    reference = amplitude * np.sin(2 * np.pi * t / period)
    metrics = trial_metrics(t, reference, np.zeros_like(t), np.zeros_like(t))
    assert metrics.rms_error_deg == pytest.approx(math.degrees(amplitude) / math.sqrt(2), rel=1e-6)


def test_iae_of_constant_error_is_error_times_duration():
    error, count = -0.02, 500  # rad, samples; T = N·dt = 5 s
    t = sample_times(count)
    reference = np.full(count, 0.4)
    metrics = trial_metrics(t, reference, reference - error, np.zeros(count))
    assert metrics.iae_deg_s == pytest.approx(abs(math.degrees(error)) * count * DT, rel=1e-12)
    assert metrics.rms_error_deg == pytest.approx(abs(math.degrees(error)), rel=1e-12)


def test_sample_period_is_robust_to_timestamp_jitter():
    t = sample_times(1000)
    t[1::2] += 0.2 * DT  # odd stamps late, so intervals alternate 1.2·dt and 0.8·dt
    t[500] += 0.4 * DT  # one outlier
    assert sample_period(t) == pytest.approx(DT, rel=0.25)
    assert sample_period(sample_times(1000)) == pytest.approx(DT, rel=1e-12)


def test_rms_pwm_of_constant_command():
    t = sample_times(300)
    metrics = trial_metrics(t, np.zeros(300), np.zeros(300), np.full(300, -0.35))
    assert metrics.rms_pwm == pytest.approx(0.35, rel=1e-12)
    assert metrics.sat_frac == 0.0


def test_sat_frac_counts_both_limits_and_tolerates_rounding_only():
    pwm = np.zeros(200)
    pwm[:30] = 1.0
    pwm[30:50] = -1.0
    pwm[50:60] = 1.0 - 1e-12  # clipped to the limit but a few ulps short: saturated
    pwm[60:70] = 1.0 - 1e-6  # genuinely below the limit: not saturated
    pwm[70:80] = 1.5  # beyond the limit
    assert saturation_fraction(pwm) == pytest.approx(70 / 200)
    zeros = np.zeros(200)
    metrics = trial_metrics(sample_times(200), zeros, zeros, 0.8 * pwm, pwm_limit=0.8)
    assert metrics.sat_frac == pytest.approx(70 / 200)


def test_helpers_state_their_units_by_value():
    assert rms([3.0, -3.0, 3.0, -3.0]) == 3.0
    assert integral_abs([1.0, -2.0, 3.0], 0.5) == 3.0


# --------------------------------------------------------------------------------------------
# Step response


def second_order_step(tau: np.ndarray, amplitude: float, zeta: float, omega_n: float):
    """y(τ) = A (1 - exp(-ζω_n τ) (cos ω_d τ + ζ/sqrt(1-ζ²) sin ω_d τ)), τ >= 0."""
    sigma, omega_d = zeta * omega_n, omega_n * math.sqrt(1 - zeta**2)
    oscillation = np.cos(omega_d * tau) + sigma / omega_d * np.sin(omega_d * tau)
    return amplitude * (1 - np.exp(-sigma * tau) * oscillation)


def second_order_settling_time(zeta: float, omega_n: float, band_fraction: float) -> float:
    """Continuous-time last exit of |e| from the band, from the closed-form response.

    The extrema of e = y - A sit at t_n = nπ/ω_d with |e(t_n)| = A exp(-σ t_n), and e is
    monotonic between consecutive extrema. So the last exit lies between the last extremum outside
    the band and the next one, where it is the unique root of |e| = band; found by bisection.
    """
    sigma, omega_d = zeta * omega_n, omega_n * math.sqrt(1 - zeta**2)
    last_outside = math.floor(-math.log(band_fraction) * omega_d / (sigma * math.pi))
    low, high = last_outside * math.pi / omega_d, (last_outside + 1) * math.pi / omega_d
    direction = (-1) ** (last_outside + 1)  # sign of e at the extremum t_N

    def above_band(tau: float) -> bool:
        error = second_order_step(np.array([tau]), 1.0, zeta, omega_n)[0] - 1.0
        return direction * error > band_fraction

    assert above_band(low) and not above_band(high)
    for _ in range(200):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if above_band(middle) else (low, middle)
    return high


def test_second_order_underdamped_step_matches_analytic_overshoot_and_settling():
    amplitude, zeta, omega_n, dt = 0.2, 0.3, 8.0, 1e-3
    t = sample_times(6000, dt)
    step_index = 500
    tau = np.clip(t - t[step_index], 0.0, None)
    reference = np.where(t >= t[step_index], amplitude, 0.0)
    position = np.where(t >= t[step_index], second_order_step(tau, amplitude, zeta, omega_n), 0.0)

    result = step_response(t, reference, position)

    assert result.step_count == 1
    assert result.step_times_s[0] == pytest.approx(t[step_index])
    assert result.amplitudes_deg[0] == pytest.approx(math.degrees(amplitude))
    analytic_overshoot = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    # The sampled peak is at most dt/2 from the true one, where |ÿ| <= A ω_n².
    resolution = 100 * 0.5 * omega_n**2 * (dt / 2) ** 2
    assert analytic_overshoot - resolution <= result.overshoot_pct[0] <= analytic_overshoot + 1e-9
    analytic_settling = second_order_settling_time(zeta, omega_n, 0.02)
    assert 0.0 <= result.settling_time_s[0] - analytic_settling < dt + 1e-12
    assert result.unsettled_count == 0


def test_settling_time_is_exact_for_a_signal_that_leaves_the_band_last_at_a_known_sample():
    amplitude, step_index, outside_samples = 0.5, 100, 73
    t = sample_times(400)
    reference = np.where(np.arange(400) >= step_index, amplitude, 0.0)
    position = reference.copy()
    window = slice(step_index, step_index + outside_samples)
    position[window] = amplitude * (1 - 0.021)  # just outside the 2 % band
    position[step_index + outside_samples:] = amplitude * (1 + 0.019)  # just inside

    result = step_response(t, reference, position)

    assert result.settling_time_s[0] == pytest.approx(outside_samples * DT, abs=1e-12)
    assert result.overshoot_pct[0] == pytest.approx(1.9)


def test_square_reference_per_step_results_and_means():
    t, reference, position, expected = square_steps_with_known_answers()
    result = step_response(t, reference, position)
    for name, values in expected.items():
        np.testing.assert_allclose(getattr(result, name), values, rtol=1e-12, atol=1e-12)
    assert result.mean_overshoot_pct == pytest.approx(np.mean(expected["overshoot_pct"]))
    assert result.mean_settling_time_s == pytest.approx(np.mean(expected["settling_time_s"]))
    assert result.unsettled_count == 0


def test_downward_step_overshoot_is_measured_downwards():
    t = sample_times(300)
    reference = np.where(np.arange(300) >= 100, -0.2, 0.0)  # A = -0.2 rad
    below = reference.copy()
    below[150:160] = -0.23  # beyond the new reference in the step's direction: 15 %
    above = reference.copy()
    above[150:160] = -0.17  # short of it: not overshoot
    assert step_response(t, reference, below).overshoot_pct[0] == pytest.approx(15.0)
    assert step_response(t, reference, above).overshoot_pct[0] == 0.0


def test_perfect_tracking_settles_at_once():
    t, reference, _, _ = square_steps_with_known_answers()
    result = step_response(t, reference, reference)
    np.testing.assert_array_equal(result.settling_time_s, 0.0)
    np.testing.assert_array_equal(result.overshoot_pct, 0.0)


def test_sustained_oscillation_never_settles():
    amplitude = 0.3
    t = sample_times(500)
    reference = np.where(np.arange(500) >= 100, amplitude, 0.0)
    limit_cycle = 0.05 * amplitude * np.cos(2 * np.pi * 2.0 * (t - t[100]))  # 5 % > 2 % band
    position = reference + np.where(np.arange(500) >= 100, limit_cycle, 0.0)
    assert abs(position[-1] - reference[-1]) > 0.02 * amplitude

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = step_response(t, reference, position)
        assert np.isnan(result.settling_time_s[0])
        assert result.unsettled_count == 1
        assert math.isnan(result.mean_settling_time_s)
    assert result.overshoot_pct[0] == pytest.approx(5.0)


def test_mean_settling_uses_settled_steps_and_counts_the_others():
    t, reference, position, expected = square_steps_with_known_answers()
    last_window = slice(800, None)
    position[last_window] = reference[last_window] + 0.05 * np.cos(np.pi * np.arange(200))
    result = step_response(t, reference, position)
    assert result.unsettled_count == 1
    np.testing.assert_allclose(result.settling_time_s[:3], expected["settling_time_s"][:3])
    assert np.isnan(result.settling_time_s[3])
    assert result.mean_settling_time_s == pytest.approx(np.mean(expected["settling_time_s"][:3]))


def test_constant_reference_has_no_steps_and_no_warnings():
    t = sample_times(100)
    reference = 0.1 + 1e-9 * np.sin(t)  # numerical noise below step_threshold
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = step_response(t, reference, reference)
        assert result.step_count == 0
        assert math.isnan(result.mean_overshoot_pct)
        assert math.isnan(result.mean_settling_time_s)
    assert step_response(t, reference, reference, step_threshold=0.0).step_count > 0


def test_band_fraction_sets_the_band():
    t = sample_times(300)
    reference = np.where(np.arange(300) >= 100, 1.0, 0.0)
    position = reference.copy()
    position[100:130] = 0.96  # 4 % short
    assert step_response(t, reference, position).settling_time_s[0] == pytest.approx(0.30)
    assert step_response(t, reference, position, band_fraction=0.05).settling_time_s[0] == 0.0


def test_step_arrays_are_read_only():
    t, reference, position, _ = square_steps_with_known_answers()
    result = step_response(t, reference, position)
    with pytest.raises(ValueError):
        result.overshoot_pct[0] = 0.0


def test_trial_metrics_attaches_steps_only_when_asked():
    t, reference, position, expected = square_steps_with_known_answers()
    pwm = np.zeros_like(t)
    assert trial_metrics(t, reference, position, pwm).steps is None
    steps = trial_metrics(t, reference, position, pwm, with_steps=True).steps
    assert steps is not None
    np.testing.assert_allclose(steps.settling_time_s, expected["settling_time_s"])


# --------------------------------------------------------------------------------------------
# Improvement


def test_improvement_pct():
    assert improvement_pct(2.0, 2.0) == 0.0
    assert improvement_pct(1.0, 2.0) == 50.0
    assert improvement_pct(3.0, 2.0) == -50.0
    assert math.isnan(improvement_pct(1.0, 0.0))
    assert math.isnan(improvement_pct(1.0, math.nan))
    assert math.isnan(improvement_pct(math.nan, 1.0))
    with pytest.raises(ValueError):
        improvement_pct(-1.0, 2.0)


# --------------------------------------------------------------------------------------------
# Input validation


@pytest.mark.parametrize(
    ("t", "reference", "position", "pwm", "message"),
    [
        (sample_times(10), np.zeros(9), np.zeros(10), np.zeros(10), "reference has 9 samples"),
        (sample_times(10), np.zeros(10), np.zeros(10), np.zeros(11), "pwm has 11 samples"),
        (sample_times(1), np.zeros(1), np.zeros(1), np.zeros(1), "at least 2 samples"),
        (sample_times(10), np.zeros(10), np.r_[np.zeros(9), np.nan], np.zeros(10), "position"),
        (sample_times(10), np.zeros(10), np.zeros(10), np.r_[np.inf, np.zeros(9)], "pwm"),
        (sample_times(10)[::-1], np.zeros(10), np.zeros(10), np.zeros(10), "strictly increasing"),
        (np.zeros((2, 5)), np.zeros(10), np.zeros(10), np.zeros(10), "1-D"),
    ],
)
def test_invalid_series_raise_value_error(t, reference, position, pwm, message):
    with pytest.raises(ValueError, match=message):
        trial_metrics(t, reference, position, pwm)


def test_invalid_parameters_raise_value_error():
    t, reference = sample_times(10), np.zeros(10)
    with pytest.raises(ValueError, match="pwm_limit"):
        trial_metrics(t, reference, reference, reference, pwm_limit=0.0)
    with pytest.raises(ValueError, match="band_fraction"):
        step_response(t, reference, reference, band_fraction=-0.02)
    with pytest.raises(ValueError, match="step_threshold"):
        step_response(t, reference, reference, step_threshold=math.nan)
    with pytest.raises(ValueError, match="dt"):
        integral_abs(reference, 0.0)


# --------------------------------------------------------------------------------------------
# Properties

# Physical magnitudes only: below ~1e-150 squaring underflows, which no angle in degrees reaches.
magnitude = st.one_of(st.just(0.0), st.floats(min_value=1e-6, max_value=1e3))
finite = st.builds(lambda value, negative: -value if negative else value, magnitude, st.booleans())


@given(st.lists(finite, min_size=1, max_size=50), finite, st.floats(min_value=1e-4, max_value=1.0))
def test_rms_and_iae_are_nonnegative_and_scale_linearly(samples, scale, dt):
    x = np.array(samples)
    assert rms(x) >= 0.0 and integral_abs(x, dt) >= 0.0
    assert rms(scale * x) == pytest.approx(abs(scale) * rms(x), rel=1e-9, abs=1e-300)
    assert integral_abs(scale * x, dt) == pytest.approx(
        abs(scale) * integral_abs(x, dt), rel=1e-9, abs=1e-300
    )
    assert rms(x) <= np.max(np.abs(x)) * (1 + 1e-12)
