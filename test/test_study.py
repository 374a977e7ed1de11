"""The offline study runs end to end, repeats exactly, and writes its tables."""

import csv
import io
import subprocess
import sys

import numpy as np
import pytest

from rbf_controller.core.state_layout import STATE_FIELDS
from rbf_controller.study.experiment import main
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
from rbf_controller.study.results import trace_metrics
from rbf_controller.core.validation import ConfigError

from conftest import CONFIG
from ros_helpers import domains_of


@pytest.fixture(scope="module")
def short_study():
    return StudyConfig.from_file(CONFIG / "study.yaml").subset(duration=7.0)


def test_the_study_has_twelve_trials_identical_but_for_the_kernel():
    study = StudyConfig.from_file(CONFIG / "study.yaml")
    trials = study.trials()
    assert len(trials) == 12 and study.samples == 31000
    assert {(t.reference_name, t.kernel) for t in trials} == {
        (r, k) for r in ("square", "triangle", "sine") for k in ("none", "gaussian", "laplacian", "imq")}
    import dataclasses
    baseline = dataclasses.replace(trials[0].controller, kernel="gaussian")
    assert all(dataclasses.replace(t.controller, kernel="gaussian") == baseline for t in trials)


def test_trials_side_by_side_give_the_numbers_of_trials_run_alone(short_study):
    trials = short_study.trials()
    together = simulate(trials, short_study.plant, short_study.samples)
    for trial, trace in zip(trials[::5], together[::5]):
        alone = simulate([trial], short_study.plant, short_study.samples)[0]
        np.testing.assert_array_equal(alone["error"], trace["error"])
        np.testing.assert_array_equal(alone["weight_norm"], trace["weight_norm"])


def test_a_simulated_trial_is_a_trace_of_every_state_field_labelled_by_its_trial(short_study):
    trials = short_study.trials()
    traces = simulate(trials, short_study.plant, short_study.samples)
    for trial, trace in zip(trials, traces):
        assert trace.fields == STATE_FIELDS and len(trace) == short_study.samples
        assert trace.origin is trial
        assert (trace.label, trace.reference_name, trace.shape) == (trial.kernel, trial.reference_name,
                                                                     trial.reference.shape)
        assert (trace.pwm_limit, trace.weight_bound) == (trial.controller.pwm_limit[0], trial.controller.mu[0])
        np.testing.assert_array_equal(trace.stamp, np.arange(short_study.samples) * trial.controller.dt)
        np.testing.assert_array_equal(trace["error"], trace["position"] - trace["reference"])
        np.testing.assert_array_equal(trace["error_rate"], trace["velocity"] - trace["reference_velocity"])


def test_the_estimator_beats_the_baseline_on_smooth_references(short_study):
    traces = simulate(short_study.trials(), short_study.plant, short_study.samples)
    rms = {(t.reference_name, t.label): trace_metrics(t).rms_error_deg for t in traces}
    for reference in ("sine", "triangle"):
        for kernel in ("gaussian", "laplacian", "imq"):
            assert rms[reference, kernel] < 0.95 * rms[reference, "none"]


def _read_csv(path):
    return list(csv.DictReader(io.StringIO(path.read_text())))


def test_experiment_offline_writes_the_tables_and_repeats_exactly(tmp_path, capsys):
    arguments = ["--offline", "--duration", "6", "--quiet"]
    assert main(arguments + ["--out", str(tmp_path / "a")]) == 0
    printed = capsys.readouterr().out
    assert main(arguments + ["--out", str(tmp_path / "b")]) == 0
    for reference in ("square", "triangle", "sine"):
        assert f"{reference} reference" in printed
        rows = _read_csv(tmp_path / "a" / f"{reference}.csv")
        assert [row["controller"] for row in rows] == ["none", "gaussian", "laplacian", "imq"]
        assert all(float(row["rms_e_deg"]) > 0 for row in rows)
        assert (tmp_path / "a" / f"{reference}.csv").read_text() == (tmp_path / "b" / f"{reference}.csv").read_text()
    square = _read_csv(tmp_path / "a" / "square.csv")
    assert {"overshoot_pct", "settling_s", "sat_frac"} <= set(square[0])
    tables = (tmp_path / "a" / "tables.md").read_text()
    assert "Metric definitions" in tables and "## Configuration" in tables and "| imq |" in tables


def test_experiment_runs_a_chosen_subset(tmp_path, capsys):
    assert main(["--offline", "--duration", "2", "--quiet", "--kernels", "none,imq",
                 "--references", "sine", "--out", str(tmp_path)]) == 0
    assert [row["controller"] for row in _read_csv(tmp_path / "sine.csv")] == ["none", "imq"]
    assert not (tmp_path / "square.csv").exists()


@pytest.mark.parametrize("arguments, message", [
    (["--kernels", "gaussian,cauchy"], "kernel 'cauchy' is not valid"),
    (["--references", "sawtooth"], "sawtooth not in the study"),
    (["--duration", "-1"], "duration = -1 is out of range"),
    # a reference the reference node would refuse (more than MAX_POINTS = 2,000,000 points at 2 ms)
    (["--duration", "4000.002"], "duration = 4000.002 s is 2,000,001 reference points at 2 ms, more than the "
                                 "2,000,000 a reference trajectory may have"),
    (["--duration", "0.0009"], "duration = 0.0009 s is less than one control period (2 ms)"),
])
def test_experiment_refuses_bad_options_with_a_reason(tmp_path, capsys, arguments, message):
    assert main(["--offline", "--out", str(tmp_path)] + arguments) == 2
    assert message in capsys.readouterr().err


def test_a_study_whose_reference_would_exceed_max_points_is_refused_up_front(short_study, tmp_path):
    """The study's trials publish their reference as one trajectory of a point per control
    period, which the reference node bounds at core.trajectories.MAX_POINTS: a longer study is
    refused when it is made (study file, subset, --duration), not when its first trial starts.
    The bound itself (4,000 s at 500 Hz) is a study."""
    from rbf_controller.core.trajectories import MAX_POINTS, point_count

    longest = MAX_POINTS * short_study.controller.dt  # [s] 4,000 s at 2 ms
    assert short_study.subset(duration=longest).samples == MAX_POINTS
    assert point_count(longest, short_study.controller.dt) == MAX_POINTS  # the reference node takes it
    for duration in (longest + 0.002, 1e6):
        with pytest.raises(ConfigError, match=r"reference points at 2 ms, more than the 2,000,000 a reference "
                                              r"trajectory may have .* lower duration"):
            short_study.subset(duration=duration)
    with pytest.raises(ConfigError, match="more than the 2,000,000"):
        StudyConfig.from_file(_study_file(tmp_path, 5000.0))


def _study_file(folder, duration: float):
    """config/study.yaml with another duration in `folder`, beside the controller and plant files it names."""
    import shutil

    import yaml

    from conftest import CONFIG

    for name in ("controller.yaml", "plant.yaml"):
        shutil.copy(CONFIG / name, folder)
    document = yaml.safe_load((CONFIG / "study.yaml").read_text())
    document["duration"] = duration
    (folder / "study.yaml").write_text(yaml.safe_dump(document))
    return folder / "study.yaml"


def test_a_reference_outside_the_joint_limits_is_refused(short_study):
    import dataclasses
    too_wide = dataclasses.replace(short_study.references["sine"], amplitude=2.0)
    with pytest.raises(ConfigError, match="outside the joint limits"):
        dataclasses.replace(short_study, references={"sine": too_wide})


def test_the_installed_experiment_executable_runs(tmp_path):
    executable = [sys.executable, "-m", "rbf_controller.study.experiment"]
    result = subprocess.run(executable + ["--offline", "--duration", "1", "--kernels", "none",
                                          "--references", "sine", "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "sine reference" in result.stdout and (tmp_path / "tables.md").is_file()


# ---------------------------------------------------------------------------------------------
# Through the nodes: a trial whose recorder failed is a failed trial, said in one line


RECORDER_LOG = """[INFO] [1712345678.100000000] [recorder]: recording /controller_state into /tmp/x/bags/sine_imq
[ERROR] [1712345679.200000000] [recorder]: cannot write /tmp/x/bags/sine_imq/sine_imq_0.mcap: [Errno 28] No space left on device; stopped after 812 messages, 800 of them in the file
[ERROR] [1712345679.300000000] [recorder]: bag /tmp/x/bags/sine_imq is incomplete: 800 messages kept, the file ends without summary (no room for it), no metadata.yaml
[INFO] [1712345679.400000000] [recorder]: stopping: 0.50 s CPU, peak resident memory 70 MiB
"""


def _trial_files(tmp_path, log_text: str, finished: bool):
    bag = tmp_path / "bags" / "sine_imq"
    bag.mkdir(parents=True)
    (bag / "sine_imq_0.mcap").write_bytes(b"\x89MCAP0\r\n")
    if finished:
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    log = tmp_path / "sine_imq.recorder.log"
    log.write_text(log_text)
    return bag, log


def test_a_recorder_that_failed_fails_its_trial_with_the_recorder_s_reason(tmp_path):
    from rbf_controller.study.node_trials import TrialFailed, check_recorder

    bag, log = _trial_files(tmp_path, RECORDER_LOG, finished=False)
    with pytest.raises(TrialFailed) as failed:
        check_recorder("sine_imq", 3, bag, log)
    message = str(failed.value)
    assert "\n" not in message
    # The cause, not the consequence, is quoted.
    assert message.startswith("trial sine_imq: recorder exited with code 3: cannot write "
                              "/tmp/x/bags/sine_imq/sine_imq_0.mcap: [Errno 28] No space left on device; stopped")
    assert message.endswith(f"(see {log})")
    with pytest.raises(TrialFailed, match="recorder did not stop within"):
        check_recorder("sine_imq", None, bag, log)


def test_a_bag_without_metadata_fails_its_trial_even_after_a_clean_exit(tmp_path):
    from rbf_controller.study.node_trials import TrialFailed, check_recorder

    bag, log = _trial_files(tmp_path, "[INFO] [1.0] [recorder]: recording\n", finished=False)
    with pytest.raises(TrialFailed, match=r"^trial sine_imq: the recorder did not finish its bag \(.*sine_imq has no "
                                          r"metadata.yaml\) \(see .*recorder.log\)$"):
        check_recorder("sine_imq", 0, bag, log)


def test_a_finished_bag_and_a_clean_exit_pass(tmp_path):
    from rbf_controller.study.node_trials import check_recorder

    bag, log = _trial_files(tmp_path, "[INFO] [1.0] [recorder]: recorded 10 messages\n", finished=True)
    check_recorder("sine_imq", 0, bag, log)


def test_the_first_failed_trial_stops_the_study(tmp_path, short_study, monkeypatch):
    from rbf_controller.study import node_trials

    started = []

    def failing_trial(study, trial, out, domain_id, realtime=False):
        started.append(trial.name)
        raise node_trials.TrialFailed(f"trial {trial.name}: recorder exited with code 3: disk full")

    monkeypatch.setattr(node_trials, "run_trial", failing_trial)
    with pytest.raises(node_trials.TrialFailed, match="recorder exited with code 3"):
        node_trials.run_trials(short_study, tmp_path, parallel=1)
    assert 1 <= len(started) <= 2 < len(short_study.trials())  # the rest were cancelled


def test_experiment_reports_a_failed_trial_in_one_line_and_exits_nonzero(tmp_path, capsys, monkeypatch):
    from rbf_controller.study import experiment
    from rbf_controller.study.node_trials import TrialFailed

    reason = "trial sine_imq: recorder exited with code 3: cannot write x_0.mcap: [Errno 28] No space left on device"

    def failing_study(*_args, **_kwargs):
        raise TrialFailed(reason)

    monkeypatch.setattr(experiment, "run_nodes", failing_study)
    assert main(["--duration", "2", "--quiet", "--out", str(tmp_path)]) == 1
    assert capsys.readouterr().err == f"experiment: {reason}\n"


def test_trial_nodes_get_the_discovery_profile_unless_the_user_chose_one(monkeypatch):
    import xml.etree.ElementTree as ElementTree

    from rbf_controller.paths import config_file
    from rbf_controller.ros.environment import FASTDDS_PROFILE_VARIABLES as PROFILE_VARIABLES
    from rbf_controller.study.node_trials import DISCOVERY_PROFILE, ros_environment

    for name in PROFILE_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    domain = domains_of(__file__)[0]
    env = ros_environment(domain)
    assert env["ROS_DOMAIN_ID"] == str(domain) and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    profile = config_file(DISCOVERY_PROFILE)
    assert all(env[name] == str(profile) for name in PROFILE_VARIABLES)
    namespace = {"dds": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    participant = ElementTree.parse(profile).getroot().find("dds:participant", namespace)
    assert participant.get("is_default_profile") == "true"
    assert participant.find(".//dds:initialAnnouncements/dds:count", namespace).text == "20"
    monkeypatch.setenv("FASTDDS_DEFAULT_PROFILES_FILE", "/etc/my_profiles.xml")  # the user's own
    env = ros_environment(domain)
    assert env["FASTDDS_DEFAULT_PROFILES_FILE"] == "/etc/my_profiles.xml" and "FASTRTPS_DEFAULT_PROFILES_FILE" not in env
