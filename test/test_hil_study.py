"""`experiment --hardware emulator`: the study through the one-process hardware loop gives the
offline study's tables to the last digit, for the single link and the whole arm (no DDS, no ROS)."""

from __future__ import annotations

import pytest

from rbf_controller.study.experiment import main


@pytest.mark.parametrize("processes", [["--parallel", "1"], []])  # in this process; worker processes
def test_the_hardware_loop_study_writes_the_offline_study_s_tables_byte_for_byte(tmp_path, capsys, processes):
    common = ["--duration", "3", "--quiet", "--no-report"]
    assert main(["--offline", "--out", str(tmp_path / "offline")] + common) == 0
    assert main(["--hardware", "emulator", "--out", str(tmp_path / "hardware")] + common + processes) == 0
    offline = sorted(path.name for path in (tmp_path / "offline").glob("*.csv"))
    assert offline == ["sine.csv", "square.csv", "triangle.csv"]
    for name in offline + ["tables.md"]:
        assert (tmp_path / "hardware" / name).read_bytes() == (tmp_path / "offline" / name).read_bytes(), name


def test_the_whole_arm_study_through_the_hardware_loop_gives_the_offline_tables_byte_for_byte(tmp_path):
    common = ["--model", "qarm4", "--duration", "2", "--quiet", "--no-report", "--kernels", "none,imq"]
    assert main(["--offline", "--out", str(tmp_path / "offline")] + common) == 0
    assert main(["--hardware", "emulator", "--out", str(tmp_path / "hardware")] + common) == 0
    offline = sorted(path.name for path in (tmp_path / "offline").glob("*.csv"))
    assert "sine_whole_arm.csv" in offline and "square_shoulder_joint.csv" in offline
    for name in offline:
        assert (tmp_path / "hardware" / name).read_bytes() == (tmp_path / "offline" / name).read_bytes(), name


@pytest.mark.parametrize("arguments, message", [
    (["--hardware", "emulator", "--offline"], "excludes --offline and --realtime"),
    (["--hardware", "emulator", "--realtime"], "excludes --offline and --realtime"),
])
def test_experiment_refuses_what_the_hardware_loop_does_not_run(tmp_path, capsys, arguments, message):
    assert main(arguments + ["--out", str(tmp_path), "--duration", "1"]) == 2
    assert message in capsys.readouterr().err
