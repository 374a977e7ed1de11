"""The README's commands, run as a user pastes them, against the plant standing in for a driver.

The bash blocks of README.md marked `<!-- tested: ... -->` are taken from the README itself and
run in bash with only three substitutions (ros_helpers.readme_runnable): `.venv/bin/` and
`config/` become absolute paths (the test runs in a temporary folder) and `sleep N` is shortened. For the real-QArm recipe the
simulated joint stands in for the driver (the README's own stand-in command), in each mode a
real driver may have: 200 or 500 Hz, reliable or best-effort QoS, with or without velocity,
the /qarm topic names, and another joint in another order. The controller's command is the
README's, unchanged, in every mode. Each run must track as well as the offline study run at the
same rate (with the same velocity estimate where the driver sends none).

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from rbf_controller.bags.reader import read_controller_state, read_raw_trial
from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.trajectories import ReferenceConfig
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import Trial
from sim_plant.joint import PlantConfig

from conftest import CONFIG
from ros_helpers import domains_of, readme_block, readme_runnable, run_script

BIN = Path(sys.executable).parent
START_DELAY = 3.0  # [s] of the QArm recipe's sine, in place of the reference node's default 1 s


def rms_deg(values) -> float:
    return float(np.degrees(np.sqrt(np.mean(np.square(values)))))


def tracking_against_offline(bag: Path, controller: ControllerConfig, plant: PlantConfig, reference: ReferenceConfig,
                             velocity_cutoff_hz: float | None) -> tuple[float, float, int]:
    """(RMS error of the run [deg], of its offline twin over the same trajectory times [deg], samples).

    The recorder may join after the first control steps, so the trajectory time of the recorded
    samples is found from the reference itself: it is `offset` until `start_delay`, then moves.
    """
    recorded = read_controller_state(bag)
    stamps, reference_values = recorded["stamp"], recorded["reference"]
    moving = np.flatnonzero(reference_values != reference.offset)
    assert moving.size and moving[0] > 0, "the recording must hold the start of the wave"
    # The first moving sample is the first control step after start_delay.
    start = stamps[moving[0]] - reference.start_delay
    tau = stamps - start
    window = tau >= reference.start_delay  # the wave itself, on both sides
    period = plant.sample_period
    samples = int(np.ceil(tau[-1] / period)) + 1
    twin = simulate([Trial("sine", reference, controller)], plant, samples, velocity_cutoff_hz=velocity_cutoff_hz)[0]
    offline_window = twin.time >= reference.start_delay - 1e-9
    offline_window &= twin.time <= tau[-1] + 1e-9
    return rms_deg(recorded["error"][window]), rms_deg(twin.error[offline_window]), int(window.sum())


def raw_score_against_controller_state(bag: Path, output: str, joint: str = "shoulder_joint") -> tuple[float, float]:
    """(RMS_e the recipe's `metrics` printed from the raw topics [deg], of the bag's controller
    state [deg]), after checking that they agree.

    The raw trial rebuilds the reference the controller used, bit for bit on every state both
    have (its unstamped reference starts where the controller started it). Its score is the
    controller state's within 2 %; the raw topics also hold the states the controller never saw
    (newer ones replaced them: its skipped_states, seen on this shared machine): when they are
    more than 1 %, the 2 % hold over the states it answered.
    """
    table_row = next(line for line in output.splitlines() if line.startswith("qarm_run "))
    printed = float(table_row.split()[1])
    raw = read_raw_trial(bag, state_topic="/qarm/joint_states", reference_topic="/reference",
                         pwm_topic="/qarm/joint_pwm_cmd", joint=joint)
    controller = read_controller_state(bag, joint=joint)
    raw_stamps = raw.origin.stamp_origin_ns * 1e-9 + raw["stamp"]
    nearest = np.clip(np.searchsorted(raw_stamps, controller["stamp"]), 1, raw_stamps.size - 1)
    nearest = np.where(np.abs(raw_stamps[nearest] - controller["stamp"])
                       < np.abs(raw_stamps[nearest - 1] - controller["stamp"]), nearest, nearest - 1)
    both = np.abs(raw_stamps[nearest] - controller["stamp"]) < 1e-6
    assert both.mean() > 0.99, f"only {both.sum()} of {both.size} controller steps are states of the raw topics"
    np.testing.assert_array_equal(raw["reference"][nearest[both]], controller["reference"][both])
    controller_rms = rms_deg(controller["error"])
    assert printed == pytest.approx(rms_deg(raw["error"]), abs=6e-4)  # the table's 3 decimals
    unseen = raw_stamps.size - both.sum()
    scored = rms_deg(raw["error"]) if unseen <= 0.01 * raw_stamps.size else rms_deg(raw["error"][nearest[both]])
    assert scored == pytest.approx(controller_rms, rel=0.02), (
        f"raw {scored:.4f} deg vs controller_state {controller_rms:.4f} deg ({unseen} states unseen)\n{output[-6000:]}")
    return printed, controller_rms


# The README's stand-in makes the hardest driver: 200 Hz, best effort, no velocity. The other modes
# append parameters to the stand-in's command (never to the controller's).
DOMAIN = domains_of(__file__)
DRIVER_MODES = {
    "200Hz-best_effort-no_velocity": [],
    "200Hz-reliable-velocity": ["state_reliability:=reliable", "publish_velocity:=true"],
    "500Hz-best_effort-no_velocity": ["sample_period:=0.002"],
    "500Hz-reliable-velocity": ["sample_period:=0.002", "state_reliability:=reliable", "publish_velocity:=true"],
}


@pytest.mark.parametrize("mode, domain", [(mode, DOMAIN[i]) for i, mode in enumerate(DRIVER_MODES)])
def test_the_readme_qarm_recipe_tracks_against_the_driver_stand_in(tmp_path, mode, domain):
    extra = DRIVER_MODES[mode]
    stand_in = readme_block("driver stand-in").rstrip().removesuffix("&").rstrip()
    stand_in += "".join(f" -p {p}" for p in extra) + " &\n"
    recipe = readme_block("qarm recipe")
    # The wave starts START_DELAY after the controller takes the reference, so that a recorder
    # that meets the controller late (discovery, see ros_helpers.README_SECONDS) still records the wave's start,
    # from which the trajectory time of every sample is found.
    assert "reference --ros-args -p shape:=sine" in recipe
    recipe = recipe.replace("reference --ros-args -p shape:=sine",
                            f"reference --ros-args -p shape:=sine -p start_delay:={START_DELAY}")
    result = run_script(readme_runnable(stand_in + recipe), tmp_path, domain)
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    raw_rms, controller_rms = raw_score_against_controller_state(tmp_path / "qarm_run", output)
    print(f"{mode}: the recipe's raw-topic RMS_e {raw_rms:.4f} deg, its controller_state {controller_rms:.4f} deg")

    plant_parameters = dict(p.split(":=") for p in extra)
    plant = dataclasses.replace(PlantConfig.from_params_file(CONFIG / "plant.yaml"),
                                sample_period=float(plant_parameters.get("sample_period", 0.005)))
    with_velocity = plant_parameters.get("publish_velocity") == "true"
    controller = dataclasses.replace(ControllerConfig.from_params_file(CONFIG / "qarm.yaml"),
                                     rate_hz=1.0 / plant.sample_period)
    reference = ReferenceConfig.from_mapping({"shape": "sine", "amplitude": 0.35, "period": 10.0, "offset": 0.0,
                                              "start_delay": START_DELAY})  # as the script runs it
    node_rms, offline_rms, samples = tracking_against_offline(tmp_path / "qarm_run", controller, plant, reference,
                                                              None if with_velocity else 50.0)
    rate = 1.0 / plant.sample_period
    print(f"{mode}: {samples} samples of the wave, RMS error {node_rms:.4f} deg (offline at {rate:g} Hz: "
          f"{offline_rms:.4f} deg)")
    assert samples >= 2.5 * rate, f"only {samples} samples tracked\n{output[-6000:]}"
    assert node_rms == pytest.approx(offline_rms, rel=0.3), output[-6000:]
    # The controller measured the driver's rate and said how it got its velocity.
    assert re.search(rf"joint_states arrive at {rate:.0f}\.\d Hz", output), output[-6000:]
    assert ("velocity taken from joint_states" if with_velocity else "velocity estimated") in output
    assert "joint_states refused" not in output, output[-6000:]
    # A state timeout is the watchdog doing its job when this shared machine stalls a process for
    # more than 5 periods (seen at start-up, with five processes starting on two cores); more
    # than one would mean the timeout does not follow the driver's rate.
    assert output.count("no joint_states for") <= 1, output[-6000:]


def test_another_joint_in_another_order_is_picked_by_name(tmp_path):
    """The README's commands plus `-p joints:=[arm_joint]` for the controller and the reference (as the
    README says) and metrics' `--joint arm_joint`, against a driver that publishes its joints in another order and wants a value for
    each in its command."""
    order = "[gripper_joint,wrist_joint,arm_joint,shoulder_joint,base_joint]"
    stand_in = readme_block("driver stand-in").rstrip().removesuffix("&").rstrip()
    stand_in += f" -p joint_name:=arm_joint -p published_joints:={order} -p command_joints:={order} &\n"
    recipe = readme_block("qarm recipe").replace("--params-file config/qarm.yaml $qarm",
                                                 f"--params-file config/qarm.yaml $qarm -p joints:=[arm_joint] "
                                                 f"-p command_joints:={order}")
    recipe = recipe.replace("-p shape:=sine", "-p shape:=sine -p joints:=[arm_joint]")
    recipe = recipe.replace("--joint shoulder_joint", "--joint arm_joint")
    assert recipe.count("joints:=[arm_joint]") == 2 and "--joint arm_joint" in recipe
    result = run_script(readme_runnable(stand_in + recipe), tmp_path, 85)
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    recorded = read_controller_state(tmp_path / "qarm_run")
    moving = recorded["reference"] != 0.0
    assert moving.sum() > 500
    error = rms_deg(recorded["error"][moving])
    print(f"arm_joint in another order: RMS error {error:.4f} deg over {moving.sum()} samples")
    assert error < 0.5, output[-6000:]


def test_the_readme_manual_pipeline_runs_as_pasted(tmp_path):
    result = run_script(readme_runnable(readme_block("manual pipeline")), tmp_path, 86)
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    assert "RMS_e" in output and "Overshoot" in output, output[-6000:]
    recorded = read_controller_state(tmp_path / "mybag")
    assert len(recorded) > 2000  # 500 Hz for several seconds


def test_the_readme_whole_arm_block_runs_as_pasted_and_scores_every_joint(tmp_path):
    """The whole-arm block as pasted: it returns (no node left in the foreground), and `metrics`
    without `--joint` scores the whole arm and each of the four joints."""
    result = run_script(readme_runnable(readme_block("whole arm")), tmp_path, 87)
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    rms = {}
    for joint in ("whole arm", "base_joint", "shoulder_joint", "arm_joint", "wrist_joint"):
        table = re.search(rf"smooth reference \(sine or triangle\), {joint},.*?\n.*?\n.*?\narm_run +(\S+)", output)
        assert table, f"no {joint} table in metrics' output:\n{output[-6000:]}"
        rms[joint] = float(table.group(1))
    print("whole arm as pasted, RMS_e [deg]:", rms)
    assert all(math.isfinite(value) for value in rms.values()), rms
    # The base and the wrist carry no gravity torque: they track within degrees even when a loaded
    # machine makes the real-time loop skip states (measured at load 11: 0.45 and 0.21 deg); the
    # shoulder and the elbow fall back on every missed deadline, so only the lock-step tests bound them.
    assert rms["base_joint"] < 3.0 and rms["wrist_joint"] < 3.0, output[-6000:]
    assert (tmp_path / "arm_run_metrics" / "smooth_whole_arm.csv").is_file()
