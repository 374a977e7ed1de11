"""The 4-DOF study (`experiment --model qarm4`): offline and through the nodes, per joint and whole arm.

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

import dataclasses
import math

import numpy as np
import pytest

from rbf_controller.core import metrics
from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.trajectories import sample
from rbf_controller.core.validation import ConfigError
from rbf_controller.study.config import StudyConfig
from rbf_controller.study.experiment import main
from rbf_controller.study.results import WHOLE_ARM, trace_metrics

from conftest import CONFIG
from ros_helpers import domains_of

ARM_JOINTS = ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint")


@pytest.fixture(scope="module")
def arm_study():
    return StudyConfig.from_file(CONFIG / "study_qarm4.yaml")


def test_the_arm_study_is_twelve_trials_of_four_coupled_joints_with_a_payload_the_model_does_not_know(arm_study):
    trials = arm_study.trials()
    assert len(trials) == 12 and arm_study.samples == 31000
    assert all(t.controller.model == "urdf" and t.controller.joints == ARM_JOINTS for t in trials)
    assert arm_study.plant.payload_mass > 0.0  # the twin carries it; the controller's URDF model does not
    baseline = dataclasses.replace(trials[0].controller, kernel="none")
    assert all(dataclasses.replace(t.controller, kernel="none") == baseline for t in trials)
    # each joint its wave: the base's, lagged by its phase
    lags = arm_study.phase_lags
    assert len(lags) == 4 and len(set(lags)) == 4
    trial = trials[-1]
    t = np.arange(0.0, 30.0, 0.002)
    base_wave = sample(trial.joint_references[0], t)[0]
    for joint, lag in enumerate(lags):
        shift = int(round(lag * trial.reference.period / 0.002))
        wave = sample(trial.joint_references[joint], t)[0]
        np.testing.assert_allclose(wave[shift:], base_wave[:wave.size - shift], atol=1e-9)


def test_offline_the_whole_arm_tracks_and_the_estimators_improve_on_the_baseline(arm_study):
    study = arm_study.subset(["none", "imq"], ["sine"], duration=14.0)
    traces = study.simulate()
    assert [(t.label, t.joint) for t in traces] == [(k, j) for k in ("none", "imq") for j in ARM_JOINTS]
    by = {(t.label, t.joint): trace_metrics(t) for t in traces}
    for trace in traces:
        assert np.isfinite(trace.pwm).all() and np.abs(trace.pwm).max() <= 1.0
    # Every joint follows its ±20° wave to within a few degrees, and the estimator, learning the
    # friction, back-EMF and payload the model lacks, does better on every joint than the baseline.
    for joint in ARM_JOINTS:
        assert by[("imq", joint)].rms_error_deg < 3.0
        assert by[("imq", joint)].rms_error_deg < by[("none", joint)].rms_error_deg
    arm = {k: metrics.whole_arm_metrics([by[(k, j)] for j in ARM_JOINTS]) for k in ("none", "imq")}
    assert arm["imq"].rms_error_deg < 0.6 * arm["none"].rms_error_deg


def test_whole_arm_metrics_are_those_of_the_error_vector_and_of_every_joints_duty():
    rng = np.random.default_rng(3)
    t = np.arange(2000) * 0.002
    reference = 0.3 * np.sin(t)[:, None] * np.ones(3)
    position = reference + 0.01 * rng.standard_normal((2000, 3))
    pwm = np.clip(rng.standard_normal((2000, 3)), -1.0, 1.0)
    joints = [metrics.trial_metrics(t, reference[:, i], position[:, i], pwm[:, i]) for i in range(3)]
    arm = metrics.whole_arm_metrics(joints)
    error_norm_deg = np.degrees(np.linalg.norm(reference - position, axis=1))
    assert arm.rms_error_deg == pytest.approx(math.sqrt(np.mean(error_norm_deg**2)), rel=1e-12)
    assert arm.iae_deg_s == pytest.approx(sum(j.iae_deg_s for j in joints), rel=1e-12)
    assert arm.rms_pwm == pytest.approx(math.sqrt(np.mean(pwm**2)), rel=1e-12)
    assert arm.sat_frac == pytest.approx(np.mean(np.abs(pwm) >= 1.0), rel=1e-12)
    with pytest.raises(ValueError):
        metrics.whole_arm_metrics([])


@pytest.mark.parametrize("change, message", [
    (dict(phase_lags=(0.0, 0.5)), "phase_lags = .* one value per controller joint"),
    (dict(phase_lags=(0.0, 0.1, 0.2, 1.5)), r"phase_lags\[3\]"),
])
def test_the_arm_study_refuses_what_it_cannot_run(arm_study, change, message):
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(arm_study, **change)


def test_a_single_link_controller_cannot_run_the_arm(arm_study):
    single_link = ControllerConfig.from_params_file(CONFIG / "controller.yaml")
    with pytest.raises(ConfigError, match="controller's model must be urdf"):
        dataclasses.replace(arm_study, controller=single_link)


def test_phase_lags_are_refused_for_the_single_link():
    single_link = StudyConfig.from_file(CONFIG / "study.yaml")
    with pytest.raises(ConfigError, match="phase_lags = .* apply to model qarm4"):
        dataclasses.replace(single_link, phase_lags=(0.0,))


def test_experiment_refuses_a_model_its_study_file_is_not_of(tmp_path, capsys):
    assert main(["--offline", "--model", "qarm4", "--study", str(CONFIG / "study.yaml"), "--out", str(tmp_path)]) == 2
    assert "is a study of model single_link" in capsys.readouterr().err


def test_the_arm_study_through_the_nodes_writes_the_offline_numbers_naming_each_joint(tmp_path):
    """experiment --model qarm4 in lock-step: controller (Pinocchio model), plant (MuJoCo twin with
    the payload), reference (phase-lagged waves) and recorder as processes over DDS; the tables read
    from the bags equal, to the last digit, those of the offline run."""
    options = ["--model", "qarm4", "--kernels", "none,gaussian", "--references", "square", "--duration", "4",
               "--quiet"]
    assert main([*options, "--offline", "--out", str(tmp_path / "offline")]) == 0
    assert main([*options, "--parallel", "2", "--domain-base", str(domains_of(__file__)[0]), "--out", str(tmp_path / "nodes")]) == 0
    names = [f"square_{joint}.csv" for joint in (WHOLE_ARM, *ARM_JOINTS)]
    for name in names:
        offline, nodes = (tmp_path / run / name for run in ("offline", "nodes"))
        assert nodes.read_text() == offline.read_text(), name
    tables = (tmp_path / "nodes" / "tables.md").read_text()
    assert "square reference, whole arm" in tables and all(f"square reference, {j}" in tables for j in ARM_JOINTS)
    figures = {path.name for path in (tmp_path / "nodes" / "figures").iterdir()}
    assert {f"reference_square_{j}.png" for j in ARM_JOINTS} <= figures
    assert (tmp_path / "nodes" / "report.html").stat().st_size > 0
    assert (tmp_path / "nodes" / "params" / "square_gaussian.arm.yaml").is_file()
