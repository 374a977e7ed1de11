"""Reference waves: levels, timing and consistent derivatives."""

import math
import re
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.inputs import InputBounds
from rbf_controller.nodes.reference_loader import ReferenceLoader
from rbf_controller.wire.trajectory_cdr import serialize_trajectory

from rbf_controller.core.trajectories import (
    MAX_POSITION, MAX_POINTS, ReferenceConfig, check_published_reference, phase_lagged, point_count, sample,
    wave_peaks, wave_samples, widest_bounds,
)
from rbf_controller.core.validation import ConfigError

DT = 0.002
T = np.arange(0.0, 25.0, DT)


def _wave(shape, **overrides):
    return ReferenceConfig(**{"shape": shape, "amplitude": 0.35, "period": 10.0, "offset": 0.1,
                              "start_delay": 1.0, **overrides})


@pytest.mark.parametrize("shape", ["square", "triangle", "sine"])
def test_every_wave_holds_the_offset_until_the_start_delay_and_stays_within_its_amplitude(shape):
    position, velocity, acceleration = sample(_wave(shape), T)
    before = T < 1.0
    assert (position[before] == 0.1).all() and not velocity[before].any() and not acceleration[before].any()
    assert position.min() >= 0.1 - 0.35 - 1e-12 and position.max() <= 0.1 + 0.35 + 1e-12
    assert position.max() == pytest.approx(0.45) and position.min() == pytest.approx(-0.25)


@pytest.mark.parametrize("shape", ["triangle", "sine"])
def test_velocity_and_acceleration_are_the_derivatives_of_position(shape):
    position, velocity, acceleration = sample(_wave(shape), T)
    numeric_velocity = np.gradient(position, DT)
    numeric_acceleration = np.gradient(velocity, DT)
    smooth = T > 1.0 + 2 * DT
    if shape == "triangle":  # corners every half period: compare away from them
        phase = np.mod(T - 1.0, 10.0)
        smooth &= np.min(np.abs(phase[:, None] - np.array([0.0, 2.5, 7.5, 10.0])), axis=1) > 2 * DT
    np.testing.assert_allclose(velocity[smooth], numeric_velocity[smooth], atol=1e-4)
    np.testing.assert_allclose(acceleration[smooth], numeric_acceleration[smooth], atol=2e-3)


def test_square_steps_up_first_then_alternates_every_half_period():
    position, velocity, _ = sample(_wave("square"), np.array([0.999, 1.0, 5.999, 6.0, 10.999, 11.0]))
    np.testing.assert_allclose(position, [0.1, 0.45, 0.45, -0.25, -0.25, 0.45])
    assert not velocity.any()


def test_triangle_rises_at_four_amplitudes_per_period():
    _, velocity, _ = sample(_wave("triangle"), np.array([1.5, 4.0, 9.0]))
    np.testing.assert_allclose(velocity, [0.14, -0.14, 0.14])


@pytest.mark.parametrize("field, value", [("amplitude", 0.0), ("amplitude", -1.0), ("period", 0.0),
                                          ("start_delay", -1.0), ("offset", float("nan"))])
def test_bad_wave_parameters_are_refused_with_their_name(field, value):
    with pytest.raises(ConfigError, match=field):
        _wave("sine", **{field: value})


def test_unknown_shape_is_refused_with_the_valid_shapes():
    with pytest.raises(ConfigError, match="square, triangle, sine"):
        _wave("sawtooth")


LAGS = (0.0, 0.25, 0.5, 0.75)


@pytest.mark.parametrize("shape", ["square", "triangle", "sine"])
def test_each_lagged_joint_follows_the_first_joints_wave_delayed_by_its_lag_in_periods(shape):
    wave = _wave(shape)
    lagged = phase_lagged(wave, LAGS)
    assert lagged[0] == wave and [config.start_delay for config in lagged] == [1.0, 3.5, 6.0, 8.5]
    first = sample(lagged[0], T)
    for lag, config in zip(LAGS, lagged):
        delay = lag * wave.period
        started = T >= wave.start_delay + delay
        shifted = sample(lagged[0], T - delay)
        for field, joint_values, expected in zip(("position", "velocity", "acceleration"), sample(config, T), shifted):
            # T - delay is exact on this grid only up to rounding: the square may step one sample
            # apart, so compare the waves where both are a sample or more from a step.
            since_step = np.mod(T - wave.start_delay - delay, wave.period / 2)
            near_step = (shape == "square") & (np.minimum(since_step, wave.period / 2 - since_step) < 1.5 * DT)
            np.testing.assert_allclose(joint_values[started & ~near_step], expected[started & ~near_step],
                                       rtol=0, atol=1e-12, err_msg=f"{field}, lag {lag}")
            # before its own start the joint holds the offset, at rest
            assert (joint_values[~started] == (0.1 if field == "position" else 0.0)).all(), (field, lag)
    assert not np.array_equal(sample(lagged[1], T)[0], first[0])


@pytest.mark.parametrize("shape", ["triangle", "sine"])
def test_a_lagged_joint_starts_without_a_jump(shape):
    lagged = phase_lagged(_wave(shape), LAGS)
    fastest = 2 * np.pi * 0.35 / 10.0  # [rad/s] the sine's steepest slope (the triangle's is 4 A / P)
    for config in lagged:
        position, _, _ = sample(config, T)
        assert np.abs(np.diff(position)).max() <= fastest * DT, config.start_delay


def test_no_lag_is_the_wave_itself():
    wave = _wave("sine")
    assert phase_lagged(wave, [0.0]) == (wave,)
    assert phase_lagged(wave, np.zeros(3)) == (wave,) * 3


@pytest.mark.parametrize("lags, message", [
    ([0.0, 1.0], r"phase_lags\[1\] = 1 is out of range; allowed: \[0, 1\)"),
    ([-0.25], r"phase_lags\[0\] = -0.25 is out of range; allowed: \[0, 1\)"),
    ([0.5, 0.0, float("nan")], r"phase_lags\[2\] = nan is not finite; allowed: \[0, 1\)"),
    ([float("inf")], r"phase_lags\[0\] = inf is not finite"),
    ([True], r"phase_lags\[0\] = True is not a number"),
    ([], "phase_lags is empty; give one lag"),
    (0.25, "phase_lags = 0.25 is not a list"),
])
def test_bad_phase_lags_are_refused_naming_the_entry_its_value_and_the_range(lags, message):
    with pytest.raises(ConfigError, match=message):
        phase_lagged(_wave("sine"), lags)


def test_wave_samples_are_the_waves_at_multiples_of_the_sample_period_in_nanoseconds():
    waves = phase_lagged(_wave("triangle"), [0.0, 0.5])
    times_ns, positions, velocities, accelerations = wave_samples(waves, 2.0, 0.5)
    assert times_ns.tolist() == [0, 500_000_000, 1_000_000_000, 1_500_000_000]
    for joint, wave in enumerate(waves):
        for values, expected in zip((positions, velocities, accelerations), sample(wave, [0.0, 0.5, 1.0, 1.5])):
            np.testing.assert_array_equal(values[:, joint], expected)


def test_the_widest_bounds_are_the_top_of_the_controllers_ranges():
    bounds = widest_bounds()
    assert (bounds.position, bounds.velocity, bounds.acceleration) == (1e3, 1e4, 1e6)
    assert MAX_POSITION == bounds.position  # the waves' amplitude and offset ranges


def _published(joints, **wave):
    check_published_reference(joints, *wave_samples([_wave("sine", **wave)] * len(joints), 4.0, 0.002))


@pytest.mark.parametrize("joints, wave, message", [
    (["a", "a"], {}, re.escape("joints = ['a', 'a'] must be distinct, non-empty names")),
    ([""], {}, re.escape("joints = [''] must be distinct, non-empty names")),
    (["a"], {"amplitude": 999.0, "offset": 1.5}, r"refuse this reference \(out_of_range\)"),
    (["a"], {"amplitude": 500.0, "period": 0.1}, r"refuse this reference \(out_of_range\)"),  # 31,416 rad/s
])
def test_a_published_reference_is_refused_as_the_controller_refuses_it(joints, wave, message):
    with pytest.raises(ConfigError, match=message):
        _published(joints, **wave)


def test_a_published_reference_without_joints_is_refused():
    with pytest.raises(ConfigError, match="joints = \\[\\] must be a non-empty list of joint names"):
        check_published_reference([], np.zeros(1, dtype=np.int64), *np.zeros((3, 1, 0)))


def test_a_published_reference_without_points_is_refused():
    with pytest.raises(ConfigError, match=r"\(empty_reference\): reference has no points"):
        check_published_reference(["a"], np.zeros(0, dtype=np.int64), *np.zeros((3, 0, 1)))


@pytest.mark.parametrize("duration, sample_period, message", [
    (62.0, 1e300, "rounds to 0 points"), (1e-3, 0.002, "rounds to 0 points"),
    (1e9, 1e-12, "more than the 2,000,000"), (1e300, 1e-300, "more than the 2,000,000"),
    (4000.002, 0.002, "more than the 2,000,000"), (float("nan"), 1.0, "more than"), (1.0, 0.0, "more than"),
])
def test_a_point_count_outside_one_to_the_maximum_is_refused_before_sampling(duration, sample_period, message):
    with pytest.raises(ConfigError, match=message):
        point_count(duration, sample_period)
    with pytest.raises(ConfigError, match=message):  # before np.arange: 1e21 points would not fit in memory
        wave_samples([_wave("sine")], duration, sample_period)


def test_the_largest_point_count_is_accepted():
    assert point_count(4000.0, 0.002) == MAX_POINTS and point_count(0.0011, 0.002) == 1


@pytest.mark.parametrize("field, value, allowed", [
    ("amplitude", 1e300, "(0, 1000]"), ("offset", 1e308, "[-1000, 1000]"), ("offset", -1000.5, "[-1000, 1000]"),
    ("period", 1e-300, "[0.001, 1e+06]"), ("period", 2e6, "[0.001, 1e+06]"), ("start_delay", 3e6, "[0, 2e+06]"),
])
def test_wave_parameters_beyond_their_ranges_are_refused_with_the_range(field, value, allowed):
    with pytest.raises(ConfigError, match=re.escape(f"{field} = {value:g} is out of range; allowed: {allowed}")):
        _wave("sine", **{field: value})


def test_the_longest_period_lagged_by_almost_one_period_after_the_longest_delay_is_a_wave():
    (lagged,) = phase_lagged(_wave("sine", period=1e6, start_delay=1e6), [0.999])
    assert lagged.start_delay == 1e6 + 0.999e6


def test_a_reference_the_controller_takes_is_published():
    _published(["a", "b"], amplitude=999.0, offset=-1.0, period=100.0)


# The reference node's check and the controller's acceptance, compared without ROS: what the node
# would publish (check_published_reference) against what a controller of the same joints does with
# the payload on the wire (ControllerConfig's joints rule, then its ReferenceLoader), that
# controller's bounds at the tops of their ranges: all that the node can know of them.
DISTINCT_NAMES = st.lists(st.sampled_from(["a", "b", "shoulder_joint"]), min_size=1, max_size=3, unique=True)
ANY_NAMES = st.lists(st.sampled_from(["a", "b", ""]), min_size=0, max_size=3)  # duplicates, "" and none
NAMES = st.one_of(DISTINCT_NAMES, DISTINCT_NAMES, ANY_NAMES)
# Beyond one of the widest bounds (1e3 rad, 1e4 rad/s, 1e6 rad/s²) or not finite, or inside them all.
SPOILERS = st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1.5e3, 2e4, -2e6, 999.0])


def _controller_accepts(joints, times_ns, positions, velocities, accelerations) -> bool:
    try:
        config = ControllerConfig(joints=tuple(joints), max_position=1e3, max_velocity=1e4, max_acceleration=1e6)
    except ConfigError:
        return False  # no controller drives these joints
    ready = threading.Event()
    loader = ReferenceLoader(config.joints, InputBounds.of(config), on_ready=ready.set)
    try:
        points = (positions, velocities, accelerations) if len(times_ns) else (None,)  # (0, -1) does not reshape
        loader.submit(serialize_trajectory(joints, times_ns, *points))
        assert ready.wait(10.0), "the controller's loader gave no result"
        result = loader.take()
    finally:
        loader.close()
    assert result.rejection is None or result.rejection.reason not in ("malformed", "decoder_error"), \
        result.rejection
    return result.trajectory is not None


def _node_accepts(joints, *points) -> bool:
    try:
        check_published_reference(joints, *points)
    except ConfigError:
        return False
    return True


@st.composite
def _trajectories(draw):
    """(joints, times [ns] (M,), positions, velocities, accelerations (M, len(joints))): mostly
    valid, each with a chance of one spoilt value, times out of order, no points or bad names."""
    joints = draw(NAMES)
    count = draw(st.integers(0, 4))
    times = draw(st.lists(st.integers(0, 10**10), min_size=count, max_size=count))
    if draw(st.integers(0, 3)):
        times.sort()
    values = []
    for _ in range(3):
        array = np.array(draw(st.lists(st.floats(-900.0, 900.0), min_size=count * len(joints),
                                       max_size=count * len(joints)))).reshape(count, len(joints))
        if array.size and not draw(st.integers(0, 3)):
            array.flat[draw(st.integers(0, array.size - 1))] = draw(SPOILERS)
        values.append(array)
    return joints, np.array(times, dtype=np.int64), *values


@settings(max_examples=300, deadline=None, derandomize=True)
@given(_trajectories())
def test_the_reference_node_and_the_controller_accept_the_same_trajectories(trajectory):
    assert _node_accepts(*trajectory) == _controller_accepts(*trajectory)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(shape=st.sampled_from(["square", "triangle", "sine"]), amplitude=st.floats(1e-3, 1e3),
       offset=st.floats(-1e3, 1e3), period=st.floats(1e-3, 100.0),
       joints=st.one_of(DISTINCT_NAMES, ANY_NAMES.filter(len)),  # none: refused by the node's joints row first
       duration=st.floats(1e-3, 0.2), sample_period=st.floats(1e-3, 0.1))
def test_the_waves_the_reference_node_publishes_are_those_the_controller_accepts(
        shape, amplitude, offset, period, joints, duration, sample_period):
    wave = ReferenceConfig(shape, amplitude, period, offset, start_delay=0.0)
    try:
        samples = wave_samples([wave] * len(joints), duration, sample_period)
    except ConfigError:  # a count of 0 points (this draws no count beyond MAX_POINTS)
        return
    assert _node_accepts(joints, *samples) == _controller_accepts(joints, *samples)


@pytest.mark.parametrize("shape", ["square", "triangle", "sine"])
def test_wave_peaks_bound_the_samples_and_are_reached(shape):
    wave = _wave(shape, offset=-0.1, period=2.0)
    peaks = wave_peaks(wave)
    sampled = [np.abs(values).max() for values in sample(wave, np.arange(0.0, 10.0, 1e-4))]
    for peak, value in zip(peaks, sampled):
        assert value <= peak * (1 + 1e-12) and value == pytest.approx(peak, rel=1e-6)
