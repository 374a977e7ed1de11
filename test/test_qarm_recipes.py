"""The README's QArm recipes, run as pasted on the emulator of the arm's HIL card.

The blocks marked `<!-- tested: qarm ... -->` start `qarm_driver` with `hil="-p hil:=quanser"` on
their first line; the line's own comment gives the alternative without the robot (the
emulator), which is the one substitution made here besides `ros_helpers.readme_runnable`'s
(absolute paths, a shorter `sleep`). The driver, the controller, the reference, the recorder and
`metrics` are the README's commands; each run must track and stop cleanly: the driver's last
line says it wrote PWM 0 and closed the card.

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

from __future__ import annotations

import math
import re

import numpy as np

from rbf_controller.bags.reader import read_controller_state

from ros_helpers import QARM_JOINTS, domains_of, readme_block, readme_runnable, run_script

DOMAIN = domains_of(__file__)
ARM_JOINTS = QARM_JOINTS[:4]
HIL_LINE = re.compile(r'^hil="-p hil:=quanser"\s+# without the robot: (hil=".*")$', re.M)


def on_the_emulator(marker: str) -> str:
    """The README block `marker` with its `hil=` line replaced by the line's own alternative."""
    block = readme_block(marker)
    assert len(HIL_LINE.findall(block)) == 1, f"the block {marker!r} must start the driver from one hil= line"
    return readme_runnable(HIL_LINE.sub(lambda found: found.group(1), block))


def rms_of(output: str, run: str, joint: str | None = None) -> float:
    """RMS_e [deg] in `metrics`' table of the smooth references for the bag `run`: of `joint`
    (a table per joint for a bag of several), or of the bag's one joint."""
    title = "" if joint is None else f"{joint},"
    table = re.search(rf"smooth reference \(sine or triangle\), {title}.*?\n.*?\n.*?\n{run} +(\S+)", output)
    assert table, f"no {joint} table in metrics' output:\n{output[-6000:]}"
    return float(table.group(1))


def assert_driver_stopped_cleanly(output: str) -> None:
    stop = re.search(r"qarm_driver: stopped after (\d+) samples.*PWM 0 written, card closed", output)
    assert stop and int(stop.group(1)) > 2000, output[-6000:]  # 12 s at 500 Hz is 6,000


def test_the_readme_shoulder_recipe_runs_on_the_emulator_in_hybrid_mode(tmp_path):
    result = run_script(on_the_emulator("qarm shoulder"), tmp_path, DOMAIN[0])
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    assert_driver_stopped_cleanly(output)
    rms = rms_of(output, "shoulder_run")
    print(f"shoulder in hybrid mode on the emulator, RMS_e {rms:.3f} deg")
    # Measured 0.08-0.26 deg; a loaded machine that starves the loop past the driver's 20 ms
    # command timeout lets the upright link fall for a moment (10 deg seen once in 12 runs).
    assert math.isfinite(rms) and rms < 3.0, output[-6000:]
    assert (tmp_path / "shoulder_run_metrics").is_dir()


def test_the_readme_arm_recipe_runs_on_the_emulator_with_all_four_joints_in_pwm_mode(tmp_path):
    result = run_script(on_the_emulator("qarm arm"), tmp_path, DOMAIN[1])
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    assert_driver_stopped_cleanly(output)
    rms = {joint: rms_of(output, "arm_hw_run", joint)
           for joint in ("whole arm", "base_joint", "shoulder_joint", "arm_joint", "wrist_joint")}
    settled = {joint: settled_rms(tmp_path / "arm_hw_run", joint) for joint in ARM_JOINTS}
    print("the arm on the emulator, RMS_e [deg]:", rms, "; over the second half:", settled)
    assert all(math.isfinite(value) for value in rms.values()), output[-6000:]
    # The whole run's score holds the sag while discovery delays the first command (the arm
    # unpowered in PWM mode: whole arm 0.5-1.8 deg, 12 deg once on a loaded machine); once the
    # commands flow every joint tracks (measured 0.1-0.6 deg).
    assert all(value < 3.0 for value in settled.values()), output[-6000:]


def settled_rms(bag, joint: str) -> float:
    """RMS error [deg] of `joint` over the second half of the bag's controller_state."""
    error = read_controller_state(bag, joint=joint)["error"]
    return float(np.degrees(np.sqrt(np.mean(np.square(error[len(error) // 2:])))))


def test_the_readme_one_process_recipe_runs_the_controller_inside_the_emulated_card_s_loop(tmp_path):
    result = run_script(on_the_emulator("qarm one process"), tmp_path, DOMAIN[2])
    output = result.stdout
    assert result.returncode == 0, output[-6000:]
    stop = re.search(r"controller: stopped after (\d+) samples.*PWM 0 written, card closed", output)
    assert stop and int(stop.group(1)) > 2000, output[-6000:]
    rms = rms_of(output, "one_process_run")
    print(f"the shoulder with the controller inside the loop, RMS_e {rms:.3f} deg")
    assert math.isfinite(rms) and rms < 3.0, output[-6000:]
