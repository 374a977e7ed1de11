"""The compiled offline loop gives the numpy bank's traces, bit for bit (no ROS).

The node runs equal the offline study (test_nodes' lock-step tests), which is the numpy bank;
the study itself runs compiled (rbf_controller.study.compiled_loop). So every recorded field of
every lane must carry the same bits both ways: same NaN, same signed zeros, same last digit.
"""

import dataclasses

import numpy as np
import pytest

from rbf_controller.core.validation import ConfigError
from rbf_controller.study import compiled_loop
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig

from conftest import CONFIG
from helpers import assert_same_trace_bits as assert_same_bits


@pytest.fixture(scope="module")
def study():
    assert compiled_loop.available(), compiled_loop.unavailable_reason()
    return StudyConfig.from_file(CONFIG / "study.yaml").subset(duration=3.0)


def both_ways(trials, plant, samples, **options):
    return simulate(trials, plant, samples, compiled=True, **options), simulate(trials, plant, samples,
                                                                                compiled=False, **options)


def test_the_study_compiled_is_the_numpy_study_bit_for_bit(study):
    compiled, reference = both_ways(study.trials(), study.plant, study.samples)
    assert_same_bits(compiled, reference)
    assert max(np.abs(t.weight_norm).max() for t in reference) > 0


def test_one_trial_alone_compiled_is_the_numpy_trial(study):
    # one lane: the plant's Python-float path, the one the plant node runs
    assert_same_bits(*both_ways(study.trials()[2:3], study.plant, study.samples))


def test_a_bank_of_different_noisy_plants_compiled_is_the_numpy_bank(study):
    trials = study.trials()
    plants = [dataclasses.replace(study.plant, payload_mass=0.3 * (i % 3), coulomb_friction=1.0 + 0.1 * i,
                                  position_noise_std=1e-4 if i % 2 else 0.0, velocity_noise_std=2e-3 if i % 3 else 0.0,
                                  noise_seed=i % 4, encoder_counts_per_rev=0 if i == 5 else 4096)
              for i in range(len(trials))]
    assert_same_bits(*both_ways(trials, plants, study.samples))
    noisy = dataclasses.replace(study.plant, position_noise_std=2e-4, velocity_noise_std=5e-3, noise_seed=3)
    assert_same_bits(*both_ways(trials, noisy, study.samples))


def test_saturation_projection_end_stops_padding_and_the_velocity_filter_compiled_are_numpy_s(study):
    replace = dataclasses.replace
    trials = [replace(t, controller=replace(t.controller, pwm_limit=(0.35,), mu=(0.5,) if i % 2 else (3.0,),
                                            eta=(40.0,), neurons=(4 + i % 4,), lam=(20.0 + i,)))
              for i, t in enumerate(study.trials())]
    heavy = replace(study.plant, payload_mass=4.0)  # falls onto its end stop
    compiled, reference = both_ways(trials, heavy, study.samples)
    assert_same_bits(compiled, reference)
    count = 2 * np.pi / heavy.encoder_counts_per_rev  # the position is measured through the encoder
    assert max(t.position.max() for t in reference) == pytest.approx(heavy.position_max, abs=count)
    assert any(t.weight_norm.max() == pytest.approx(0.5) for t in reference)  # on the ball
    slow = replace(study, controller=replace(study.controller, rate_hz=200.0),
                   plant=replace(study.plant, sample_period=0.005))
    assert_same_bits(*both_ways(slow.trials(), slow.plant, slow.samples, velocity_cutoff_hz=50.0))


def test_networks_of_any_width_compiled_are_numpy_s(study):
    # 16 neurons and more: numpy's vecdot sums in OpenBLAS's blocked order, which the loop gets by
    # calling numpy's own vecdot loop (tuning explores up to 24 neurons)
    trials = [dataclasses.replace(t, controller=dataclasses.replace(t.controller, neurons=(14 + i,)))
              for i, t in enumerate(study.trials())]
    assert_same_bits(*both_ways(trials, study.plant, study.samples))


def test_without_the_compiled_loop_the_study_runs_in_numpy(study, monkeypatch):
    trials = study.trials()[:4]
    expected = simulate(trials, study.plant, 200, compiled=False)
    monkeypatch.setitem(compiled_loop._state, "available", False)
    monkeypatch.setitem(compiled_loop._state, "reason", "numba is not installed")
    assert_same_bits(simulate(trials, study.plant, 200), expected)
    with pytest.raises(ConfigError, match="compiled loop is not available"):
        simulate(trials, study.plant, 200, compiled=True)


def test_numpys_loops_are_taken_through_its_documented_access_and_a_wrong_object_raises(monkeypatch):
    # The loops' addresses come from the capsule numpy documents for this (ufunc._get_strided_loop);
    # its name is checked before it is read, so a wrong object is an exception, not a crash.
    _, capsule = np.tanh._resolve_dtypes_and_context((np.dtype(np.float64),) * 2)
    for wrong in (object(), capsule):
        with pytest.raises(ValueError):
            compiled_loop._capsule_pointer(wrong, b"numpy_0.0_not_this_struct")
    with pytest.raises((AttributeError, TypeError)):
        compiled_loop.numpy_float64_loop(np.linalg.norm)  # not a ufunc
    # A numpy whose capsule is not the documented one: the loop is refused with the reason.
    monkeypatch.setattr(compiled_loop, "_CALL_INFO_CAPSULE", b"numpy_0.0_not_this_struct")
    assert "tanh or vecdot loop is not available as documented" in compiled_loop._load()
