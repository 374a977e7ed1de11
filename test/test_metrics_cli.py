"""The `metrics` command and `bag_metrics`: bag → the study's metrics → tables and files."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import test_bag_reader as bags
from helpers import read_csv, run_metrics
from rbf_controller.bags.reader import BagError
from rbf_controller.core import metrics
from rbf_controller.report.tables import SQUARE_COLUMNS
from rbf_controller.scoring.metrics_cli import bag_metrics, default_out, detect_shape
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig
from rbf_controller.study.experiment import main as experiment

from conftest import CONFIG

# The executable the package installs next to the interpreter running the tests (.venv/bin).
METRICS_EXECUTABLE = Path(sys.executable).parent / "metrics"
FIXTURE_NAMES = ("talker", "wbag", "multiple_files", "cdr_test")


def _assert_same_metrics(got: metrics.TrialMetrics, expected: metrics.TrialMetrics) -> None:
    assert (got.rms_error_deg, got.iae_deg_s, got.rms_pwm, got.sat_frac) == (
        expected.rms_error_deg, expected.iae_deg_s, expected.rms_pwm, expected.sat_frac)
    assert (got.steps is None) == (expected.steps is None)
    if expected.steps is not None:
        for name in ("step_times_s", "amplitudes_deg", "overshoot_pct", "settling_time_s"):
            np.testing.assert_array_equal(getattr(got.steps, name), getattr(expected.steps, name))


def _write(tmp_path, name, signals, **options) -> Path:
    return bags.write_bag(tmp_path, name, bags.as_rows([signals]), **options)


# --------------------------------------------------------------------------------------------
# bag_metrics


@pytest.mark.parametrize("layout", bags.BAG_LAYOUTS)
def test_bag_metrics_equal_trial_metrics_on_the_written_arrays(tmp_path, layout):
    signals = bags.smooth_trial(4.0)
    bag = _write(tmp_path, "sine", signals, layout=layout)
    expected = metrics.trial_metrics(signals["stamp"], signals["reference"], signals["position"], signals["pwm"])
    _assert_same_metrics(bag_metrics(bag, with_steps=False), expected)
    # and against the known error e = 0.01 sin(3πt) + 0.003 rad: RMS = sqrt(0.01²/2 + 0.003²)
    assert bag_metrics(bag, with_steps=False).rms_error_deg == pytest.approx(
        math.degrees(math.sqrt(0.01**2 / 2 + 0.003**2)), rel=1e-3)


def test_square_bag_metrics_reproduce_the_known_step_response(tmp_path):
    signals = bags.square_trial(6.0, zeta=0.5)
    bag = _write(tmp_path, "square", signals, layout="single_file", compression="lz4")
    got = bag_metrics(bag, with_steps=True, pwm_limit=1.0)
    expected = metrics.trial_metrics(signals["stamp"], signals["reference"], signals["position"],
                                     signals["pwm"], with_steps=True)
    _assert_same_metrics(got, expected)
    assert got.steps.step_count == 6  # 0 → +A at 0.5 s, then ±2A every second
    textbook = 100 * math.exp(-0.5 * math.pi / math.sqrt(1 - 0.5**2))  # 16.3 %
    np.testing.assert_allclose(got.steps.overshoot_pct, textbook, atol=0.2)
    assert got.steps.unsettled_count == 0
    assert 0.0 < got.sat_frac < 1.0


def test_bag_metrics_pick_the_joint_and_the_pwm_limit(tmp_path):
    trials = [bags.smooth_trial(2.0, error_scale=1.0), bags.smooth_trial(2.0, error_scale=2.0)]
    path = bags.write_state_mcap(tmp_path / "two.mcap", bags.as_rows(trials), joints=("a", "b"))
    second = trials[1]
    expected = metrics.trial_metrics(second["stamp"], second["reference"], second["position"], second["pwm"],
                                     pwm_limit=0.5)
    _assert_same_metrics(bag_metrics(path, joint="b", pwm_limit=0.5, with_steps=False), expected)
    with pytest.raises(BagError, match="no joint 'c'"):
        bag_metrics(path, joint="c", with_steps=False)


def test_signals_that_cannot_be_scored_give_a_bag_error(tmp_path):
    signals = bags.smooth_trial(0.1)
    signals["stamp"] = np.full_like(signals["stamp"], 5.0)  # a clock that never advanced
    with pytest.raises(BagError, match=r"one\.mcap: /controller_state, joint shoulder_joint: t must be strictly increasing"):
        bag_metrics(_write(tmp_path, "one", signals, layout="single_file"), with_steps=False)


def test_detect_shape_tells_a_square_from_smooth_references():
    assert detect_shape(bags.square_trial(6.0)["reference"]) == "square"
    assert detect_shape(bags.smooth_trial(6.0)["reference"]) == "smooth"
    triangle = 0.35 * (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * np.arange(3000) * bags.DT / 2))
    assert detect_shape(triangle) == "smooth"
    assert detect_shape(np.zeros(100)) == "smooth"  # no steps to score


# --------------------------------------------------------------------------------------------
# The command


def test_several_bags_make_one_table_with_a_row_per_bag_and_imp_relative_to_the_baseline(tmp_path, capsys):
    scales = {"gaussian": 0.5, "none": 1.0, "imq": 2.0}
    paths = [_write(tmp_path, name, bags.smooth_trial(3.0, error_scale=scale)) for name, scale in scales.items()]
    out = tmp_path / "out"

    code, stdout, stderr = run_metrics([*paths, "--out", out], capsys)
    assert code == 0, stderr
    assert "Imp relative to none" in stdout
    rows = read_csv(out / "smooth.csv")
    assert [row["controller"] for row in rows] == list(scales)
    for row, path in zip(rows, paths):
        assert float(row["rms_e_deg"]) == bag_metrics(path, with_steps=False).rms_error_deg
    # RMS_e scales with the error: half the error is +50 %, twice the error -100 %
    assert [float(row["imp_pct"]) for row in rows] == pytest.approx([50.0, 0.0, -100.0])

    code, stdout, _ = run_metrics([*paths, "--out", out, "--baseline", "gaussian", "--force"], capsys)
    assert code == 0 and "Imp relative to gaussian" in stdout
    assert [float(row["imp_pct"]) for row in read_csv(out / "smooth.csv")] == pytest.approx([0.0, -100.0, -300.0])
    markdown = (out / "metrics.md").read_text()
    assert "| gaussian | " in markdown and "**Metric definitions.**" in markdown
    assert "Imp = 100 (1 − RMS_e / RMS_e(baseline))" in markdown


def test_square_and_smooth_bags_get_their_own_tables(tmp_path, capsys):
    square = _write(tmp_path, "square_none", bags.square_trial(6.0), layout="split_without_metadata")
    sine = _write(tmp_path, "sine_none", bags.smooth_trial(3.0), compression="none")
    out = tmp_path / "out"
    code, stdout, stderr = run_metrics([square, sine, "--out", out, "--label", "none", "gaussian"], capsys)
    assert code == 0, stderr
    assert "square reference" in stdout and "smooth reference (sine or triangle)" in stdout
    square_rows = read_csv(out / "square.csv")
    assert [row["controller"] for row in square_rows] == ["none"]
    assert set(square_rows[0]) == {column.key for column in SQUARE_COLUMNS} | {"unsettled_steps"}
    expected = bag_metrics(square, with_steps=True)
    assert float(square_rows[0]["overshoot_pct"]) == expected.steps.mean_overshoot_pct
    assert float(square_rows[0]["sat_frac"]) == expected.sat_frac
    smooth_rows = read_csv(out / "smooth.csv")
    assert [row["controller"] for row in smooth_rows] == ["gaussian"]
    assert float(smooth_rows[0]["imp_pct"]) == 0.0  # the only row is its own baseline

    # an explicit shape puts every bag in one table
    code, _, _ = run_metrics([sine, "--out", out, "--shape", "triangle", "--force"], capsys)
    assert code == 0 and (out / "triangle.csv").is_file()


def test_default_labels_are_the_bag_names(tmp_path, capsys):
    folder = _write(tmp_path, "run_a", bags.smooth_trial(1.0))
    single = _write(tmp_path, "run_b", bags.smooth_trial(1.0), layout="single_file")
    code, _, stderr = run_metrics([folder, single, "--out", tmp_path / "out"], capsys)
    assert code == 0, stderr
    assert [row["controller"] for row in read_csv(tmp_path / "out" / "smooth.csv")] == ["run_a", "run_b"]
    code, _, stderr = run_metrics([folder, single, "--label", "x", "--out", tmp_path / "out"], capsys)
    assert code == 2 and stderr.strip() == "metrics: 1 --label value(s) for 2 bag(s); give one per bag"
    code, _, stderr = run_metrics([folder, single, "--baseline", "nope", "--out", tmp_path / "out"], capsys)
    assert code == 2 and "--baseline nope is not a bag label; labels: run_a, run_b" in stderr


def _assert_one_line_error(code: int, stderr: str, *needles: str) -> None:
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("metrics: "), stderr
    assert "Traceback" not in stderr
    for needle in needles:
        assert needle in lines[0]


def test_bad_input_gives_one_line_and_exit_status_2(tmp_path, capsys):
    def check(argv, *needles):
        code, _, stderr = run_metrics(argv, capsys)
        _assert_one_line_error(code, stderr, *needles)

    check([tmp_path / "missing_bag"], "missing_bag", "no such file or folder")
    (tmp_path / "notes.txt").write_text("not a bag")
    check([tmp_path / "notes.txt"], "notes.txt", "not an MCAP file")
    good = _write(tmp_path, "good", bags.smooth_trial(0.5))
    check([good, "--joint", "wrist_joint"], "no joint 'wrist_joint'", "shoulder_joint")
    check([good, "--topic", "/state"], "no topic /state", "/controller_state")


def test_an_empty_bag_gives_one_line_through_the_installed_executable(tmp_path):
    empty = tmp_path / "empty.mcap"
    with open(empty, "wb") as stream:
        writer = bags.McapWriter(stream)
        writer.start(profile="ros2", library="test")
        writer.finish()
    result = subprocess.run([METRICS_EXECUTABLE, empty], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    _assert_one_line_error(result.returncode, result.stderr, "empty bag: no messages")
    assert result.stdout == "" and sorted(tmp_path.iterdir()) == [empty]  # nothing written


@pytest.mark.parametrize("name", FIXTURE_NAMES)
def test_real_rosbag2_bags_name_the_missing_topic_and_list_theirs(name, tmp_path):
    result = subprocess.run([METRICS_EXECUTABLE, bags.FIXTURES / name], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    listed = bags.topics(bags.FIXTURES / name)
    _assert_one_line_error(result.returncode, result.stderr, "/controller_state", *listed)
    assert not any(tmp_path.iterdir()) and not default_out(bags.FIXTURES / name).exists()


def test_the_installed_executable_writes_the_tables(tmp_path):
    sine = _write(tmp_path, "none", bags.smooth_trial(2.0))
    square = _write(tmp_path, "step", bags.square_trial(3.0), layout="single_file", compression="none")
    result = subprocess.run([METRICS_EXECUTABLE, sine, square], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "RMS_e [deg]" in result.stdout and "Overshoot [%]" in result.stdout
    written = sorted(path.name for path in (tmp_path / "none_metrics").iterdir())
    assert written == ["metrics.md", "smooth.csv", "square.csv"]


def test_the_tables_go_beside_the_first_bag_and_are_not_overwritten_without_force(tmp_path, capsys,
                                                                                  monkeypatch):
    """Without --out the tables go to <first bag>_metrics beside it, not into the current folder;
    a second run refuses to write into it (one line, exit 2, nothing changed), --force does."""
    run_folder = tmp_path / "runs"
    bag = _write(run_folder, "qarm_run", bags.smooth_trial(2.0))
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    code, _, stderr = run_metrics([bag], capsys)
    assert code == 0, stderr
    out = run_folder / "qarm_run_metrics"
    assert default_out(bag) == out and (out / "metrics.md").is_file() and not any(elsewhere.iterdir())
    before = {path: path.read_bytes() for path in out.iterdir()}
    (out / "smooth.csv").write_text("edited by hand\n")
    code, stdout, stderr = run_metrics([bag], capsys)
    _assert_one_line_error(code, stderr, f"{out} (--out) exists and is not empty", "--force")
    assert stdout == "" and (out / "smooth.csv").read_text() == "edited by hand\n"
    report = tmp_path / "report"
    report.mkdir()
    (report / "notes.md").write_text("mine\n")
    code, _, stderr = run_metrics([bag, "--out", tmp_path / "new", "--report", report], capsys)
    _assert_one_line_error(code, stderr, f"{report} (--report) exists and is not empty")
    assert not (tmp_path / "new").exists()
    code, _, stderr = run_metrics([bag, "--force"], capsys)
    assert code == 0, stderr
    assert {path: path.read_bytes() for path in out.iterdir()} == before



def test_bags_named_as_the_study_names_them_give_one_table_per_reference(tmp_path, capsys):
    """bags/<reference>_<kernel> of an `experiment` run: a table per reference, a row per kernel."""
    paths = [_write(tmp_path, f"sine_{kernel}", bags.smooth_trial(3.0, error_scale=scale))
             for kernel, scale in (("none", 1.0), ("imq", 0.5))]
    paths += [_write(tmp_path, f"triangle_{kernel}", bags.smooth_trial(3.0, error_scale=scale))
              for kernel, scale in (("none", 1.0), ("gaussian", 0.25))]
    paths.append(_write(tmp_path, "square_none", bags.square_trial(6.0)))
    out = tmp_path / "out"
    code, stdout, stderr = run_metrics([*paths, "--out", out], capsys)
    assert code == 0, stderr
    assert "sine reference" in stdout and "triangle reference" in stdout and "square reference" in stdout
    sine = read_csv(out / "sine.csv")
    assert [row["controller"] for row in sine] == ["none", "imq"]
    assert [float(row["imp_pct"]) for row in sine] == pytest.approx([0.0, 50.0])
    triangle = read_csv(out / "triangle.csv")
    assert [float(row["imp_pct"]) for row in triangle] == pytest.approx([0.0, 75.0])
    assert [row["controller"] for row in read_csv(out / "square.csv")] == ["none"]


def test_a_cut_bag_warns_how_much_was_lost_and_an_unreadable_one_exits_3(tmp_path, capsys):
    whole = bags.write_state_mcap(tmp_path / "whole.mcap", bags.as_rows([bags.smooth_trial(4.0)])).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    code, stdout, stderr = run_metrics([cut, "--out", tmp_path / "out"], capsys)
    assert code == 0 and stderr.count("metrics: warning:") == 1
    assert "was not closed" in stderr and "bytes of a partial record" in stderr and "cannot be counted" in stderr
    assert "samples of /controller_state kept" in stderr and "0 %" not in stderr
    dead = tmp_path / "dead.mcap"
    dead.write_bytes(whole[:200])
    code, _, stderr = run_metrics([dead, "--out", tmp_path / "out_dead"], capsys)
    assert code == 3 and stderr.count("\n") == 1 and "nothing readable" in stderr


def test_the_bags_of_a_study_give_the_very_tables_of_the_offline_study(tmp_path, capsys):
    """One results pipeline: the study's trials written as bags and scored by `metrics` give the
    CSV tables `experiment --offline` writes for them, to the last digit."""
    options = ["--kernels", "none,imq", "--duration", "3"]
    assert experiment(["--offline", "--quiet", "--no-report", *options, "--out", str(tmp_path / "offline")]) == 0
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(["none", "imq"], duration=3)
    paths = [bags.write_bag(tmp_path / "bags", trace.origin.name, bags.as_rows([{f: trace[f] for f in bags.FIELDS}]))
             for trace in simulate(study.trials(), study.plant, study.samples)]
    code, _, stderr = run_metrics([*paths[::-1], "--out", tmp_path / "metrics"], capsys)  # any order: the study's is restored
    assert code == 0, stderr
    for reference in ("square", "triangle", "sine"):
        offline = read_csv(tmp_path / "offline" / f"{reference}.csv")
        assert [row["controller"] for row in offline] == ["none", "imq"]
        assert read_csv(tmp_path / "metrics" / f"{reference}.csv") == offline


def test_a_bag_of_several_joints_is_scored_on_each_joint_and_the_whole_arm(tmp_path, capsys):
    """Not on its first joint only: a table per joint (its row that joint's controller state),
    the whole arm's before them, and per-step rows that name their joint; --joint: one joint."""
    joints = ("base_joint", "shoulder_joint")
    signals = [bags.square_trial(6.0), bags.square_trial(6.0, amplitude=0.2)]
    bag = bags.write_bag(tmp_path, "arm", bags.as_rows(signals), joints=joints)
    code, stdout, stderr = run_metrics([bag, "--steps", "--out", tmp_path / "out"], capsys)
    assert code == 0, stderr
    assert [line for line in stdout.splitlines() if line.startswith("square reference")] == [
        "square reference, whole arm", "square reference, base_joint", "square reference, shoulder_joint"]
    for joint in joints:
        (row,) = read_csv(tmp_path / "out" / f"square_{joint}.csv")
        assert float(row["rms_e_deg"]) == bag_metrics(bag, joint=joint, with_steps=True).rms_error_deg
    (arm,) = read_csv(tmp_path / "out" / "square_whole_arm.csv")
    each = [bag_metrics(bag, joint=joint, with_steps=True) for joint in joints]
    assert float(arm["rms_e_deg"]) == metrics.whole_arm_metrics(each).rms_error_deg
    steps = read_csv(tmp_path / "out" / "steps.csv")
    assert {row["trial"] for row in steps} == {"arm, base_joint", "arm, shoulder_joint"}
    code, stdout, stderr = run_metrics([bag, "--joint", "shoulder_joint", "--out", tmp_path / "one"], capsys)
    assert code == 0, stderr
    assert sorted(path.name for path in (tmp_path / "one").glob("*.csv")) == ["square.csv"]
