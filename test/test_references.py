"""Reference waves: levels, timing and consistent derivatives."""

import numpy as np
import pytest

from rbf_controller.core.trajectories import ReferenceConfig, sample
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
