"""The QArm board session and the driver's safety rules, against the HIL emulator (no ROS)."""

import math
import tracemalloc

import numpy as np
import pytest

from rbf_controller.core.urdf_limits import joint_limits
from rbf_controller.core.validation import ConfigError
from rbf_controller.hardware.qarm_board import ARM_JOINTS, QArmBoard, Sample, card_options
from rbf_controller.hardware.safety import FAULT, LED_FAULT, LED_RUNNING, LED_WATCHDOG, RUNNING, WATCHDOG, \
    DriverSafety
from rbf_controller.paths import urdf_file
from sim_plant import hil_emulator
from sim_plant.hil_api import load_hil
from sim_plant.hil_emulator import BoardSettings, register_board

HIL = load_hil("emulator")
SHOULDER_UPPER = 17 * math.pi / 36  # ±85°, urdf/qarm.urdf


@pytest.fixture(autouse=True)
def fresh_boards():
    hil_emulator.forget_boards()
    yield
    hil_emulator.forget_boards()


def started(pwm_joints=("shoulder_joint",), **settings) -> QArmBoard:
    emulated = register_board("0", BoardSettings(**{"clock": "lockstep", **settings}))
    board = QArmBoard(HIL, "0", pwm_joints=pwm_joints, rate_hz=500.0)
    board.start()
    board.emulated = emulated
    return board


def test_card_options_put_the_pwm_joints_in_mode_1_and_give_quanser_profiles():
    options = card_options(["shoulder_joint", "wrist_joint"])
    assert options.startswith("j0_mode=0;j1_mode=1;j2_mode=0;j3_mode=1;gripper_mode=0;")
    for j in range(4):
        assert f"j{j}_profile_config=0;j{j}_profile_velocity=1.5708;j{j}_profile_acceleration=1.0472;" in options
    with pytest.raises(ConfigError, match="gripper_joint"):
        card_options(["gripper_joint"])
    with pytest.raises(ConfigError, match="twice"):
        card_options(["base_joint", "base_joint"])
    with pytest.raises(ConfigError, match="no joint"):
        card_options([])


def test_start_sets_the_modes_and_holds_the_position_joints_where_they_were():
    start = (0.3, 0.1, -0.4, 0.6)
    board = started(initial_position=start)
    assert board.emulated.modes == [0, 1, 0, 0]
    np.testing.assert_allclose(board.start_position[:4], start, atol=1e-3)  # the link: a measured position
    for _ in range(200):
        sample = board.read_sample()
        board.write([0.0], LED_RUNNING)
    # the held joints stay where they started; the LED shows what was written
    np.testing.assert_allclose(sample.position[[0, 2, 3]], [0.3, -0.4, 0.6], atol=1e-9)
    np.testing.assert_allclose(board.emulated.led, LED_RUNNING)
    assert board.emulated.task.running
    assert board.close() == []


def test_a_pwm_command_moves_the_pwm_joint_and_reads_back_as_measured_pwm():
    board = started()
    first = board.read_sample().position[1]
    for _ in range(100):
        sample = board.read_sample()
        board.write([0.5], LED_RUNNING)
    assert sample.position[1] > first + 0.01
    assert sample.measured_pwm[1] == pytest.approx(0.5)
    assert sample.current[1] != 0.0
    assert np.all(sample.temperature >= 20.0)
    board.close()


def test_the_whole_arm_in_pwm_mode_on_the_twin():
    board = started(pwm_joints=ARM_JOINTS, backing="qarm4")
    assert board.emulated.modes == [1, 1, 1, 1]
    for _ in range(50):
        sample = board.read_sample()
        board.write([0.0, 0.2, 0.0, 0.0], LED_RUNNING)
    assert sample.measured_pwm[1] == pytest.approx(0.2)
    board.close()


def test_read_sample_fills_the_same_preallocated_arrays():
    board = started()
    sample = board.read_sample()
    buffers = sample.values, sample.position
    board.write([0.1], LED_RUNNING)
    board.read_sample()
    for _ in range(200):
        again = board.read_sample()
        board.write([0.1], LED_RUNNING)
    assert again is sample and (again.values, again.position) == buffers
    board.close()


def test_close_writes_pwm_0_then_stops_deletes_and_closes():
    board = started()
    for _ in range(10):
        board.read_sample()
        board.write([0.7], LED_RUNNING)
    emulated = board.emulated
    assert emulated.pwm_command[1] == pytest.approx(0.7)
    assert board.close(LED_FAULT) == []
    assert emulated.pwm_command[1] == 0.0
    np.testing.assert_allclose(emulated.led, LED_FAULT)
    assert emulated.task is None  # the task was deleted
    assert not board.card.is_valid()
    assert board.close() == []  # a second close does nothing


def test_close_on_an_unplugged_card_reports_each_failed_step_and_still_closes():
    board = started()
    board.read_sample()
    board.write([0.7], LED_RUNNING)
    board.emulated.unplug()
    with pytest.raises(HIL.HILError):
        board.read_sample()
    failed = board.close()
    assert [line.split(":")[0] for line in failed] == ["PWM 0", "task_stop", "task_delete"]
    assert not board.card.is_valid()


def test_an_unregistered_identifier_is_refused_by_the_card():
    with pytest.raises(HIL.HILError):
        QArmBoard(HIL, "7", pwm_joints=("shoulder_joint",)).start()


# -- the safety rules -------------------------------------------------------------------------------

MS = 1_000_000


def rules(pwm_joints=("shoulder_joint",), **overrides) -> DriverSafety:
    return DriverSafety.for_qarm(pwm_joints, **{"command_timeout": 0.02, "limit_margin": 0.05,
                                                "temperature_limit": 70.0, **overrides})


def resting_sample(position=(0.0, 0.0, 0.0, 0.0, 0.1), temperature=25.0) -> Sample:
    sample = Sample()
    sample.position[:] = position
    sample.temperature[:] = temperature
    return sample


def test_the_urdf_limits_are_quanser_s():
    lower, upper, velocity = joint_limits(urdf_file("qarm.urdf"), ARM_JOINTS)
    np.testing.assert_allclose(np.degrees(lower), [-170, -85, -95, -160])
    np.testing.assert_allclose(np.degrees(upper), [170, 85, 75, 160])
    assert np.all(velocity > 0)
    with pytest.raises(ConfigError, match="no joint 'elbow'"):
        joint_limits(urdf_file("qarm.urdf"), ["elbow"])


def test_a_fresh_command_passes_and_a_stale_one_gives_pwm_0_with_the_watchdog_led():
    safety = rules()
    sample = resting_sample()
    assert safety.decide(sample, 0).tolist() == [0.0] and safety.state == WATCHDOG  # no command yet
    assert safety.accept_command([0.4], 1 * MS)
    assert safety.decide(sample, 2 * MS).tolist() == [0.4]
    assert safety.state == RUNNING and safety.led == LED_RUNNING
    assert safety.decide(sample, 21 * MS).tolist() == [0.4]  # 20 ms old: still within the timeout
    assert safety.decide(sample, 22 * MS).tolist() == [0.0]
    assert safety.state == WATCHDOG and safety.led == LED_WATCHDOG
    assert safety.counters["command_timeouts"] == 1
    safety.accept_command([0.3], 23 * MS)
    assert safety.decide(sample, 24 * MS).tolist() == [0.3]


@pytest.mark.parametrize("command", [[0.1, 0.2], [], [math.nan], [math.inf], None])
def test_a_command_of_the_wrong_length_or_non_finite_gives_pwm_0_until_a_valid_one(command):
    safety = rules()
    sample = resting_sample()
    safety.accept_command([0.4], 0)
    assert not safety.accept_command(command, 1 * MS)
    assert safety.decide(sample, 2 * MS).tolist() == [0.0]
    assert safety.state == WATCHDOG and safety.reason == "invalid command"
    assert safety.accept_command([0.2], 3 * MS)
    assert safety.decide(sample, 4 * MS).tolist() == [0.2]


def test_at_a_limit_a_joint_is_stopped_outward_only():
    safety = rules(pwm_joints=("base_joint", "shoulder_joint"))
    near_upper = resting_sample(position=(0.0, SHOULDER_UPPER - 0.04, 0.0, 0.0, 0.1))
    safety.accept_command([0.3, 0.5], 0)
    assert safety.decide(near_upper, 1 * MS).tolist() == [0.3, 0.0]  # outward: stopped; the base runs on
    safety.accept_command([0.3, -0.5], 1 * MS)
    assert safety.decide(near_upper, 2 * MS).tolist() == [0.3, -0.5]  # back inward: allowed
    near_lower = resting_sample(position=(0.0, -SHOULDER_UPPER + 0.04, 0.0, 0.0, 0.1))
    assert safety.decide(near_lower, 3 * MS).tolist() == [0.3, 0.0]
    outside_margin = resting_sample(position=(0.0, SHOULDER_UPPER - 0.06, 0.0, 0.0, 0.1))
    safety.accept_command([0.3, 0.5], 3 * MS)
    assert safety.decide(outside_margin, 4 * MS).tolist() == [0.3, 0.5]
    assert safety.counters["limit_stops"] == 2


@pytest.mark.parametrize("where, value", [("position", math.nan), ("position", 1e300), ("speed", math.inf),
                                          ("current", math.nan), ("temperature", math.nan),
                                          ("measured_pwm", 1e9)])
def test_an_implausible_reading_gives_pwm_0_until_the_readings_are_valid_again(where, value):
    safety = rules()
    sample = resting_sample()
    safety.accept_command([0.4], 0)
    getattr(sample, where)[1] = value
    assert safety.decide(sample, 1 * MS).tolist() == [0.0]
    assert safety.state == FAULT and safety.led == LED_FAULT
    getattr(sample, where)[1] = 25.0 if where == "temperature" else 0.0
    assert safety.decide(sample, 2 * MS).tolist() == [0.4] and safety.state == RUNNING


def test_a_position_just_past_the_limit_is_plausible_but_far_past_is_not():
    safety = rules()
    safety.accept_command([-0.4], 0)
    assert safety.decide(resting_sample(position=(0, SHOULDER_UPPER + 0.2, 0, 0, 0.1)), 1 * MS).tolist() == [-0.4]
    assert safety.decide(resting_sample(position=(0, SHOULDER_UPPER + 0.6, 0, 0, 0.1)), 2 * MS).tolist() == [0.0]


def test_a_hot_motor_latches_pwm_0_until_restart():
    safety = rules()
    sample = resting_sample()
    safety.accept_command([0.4], 0)
    sample.temperature[2] = 71.0  # another joint's motor: the arm stops
    assert safety.decide(sample, 1 * MS).tolist() == [0.0]
    assert safety.state == FAULT and safety.hot_joint == 2
    sample.temperature[2] = 25.0
    safety.accept_command([0.4], 2 * MS)
    assert safety.decide(sample, 3 * MS).tolist() == [0.0] and safety.state == FAULT
    assert safety.counters["hot_faults"] == 1


def test_the_rules_with_the_board_on_the_emulator_hot_motor_and_nan_reading():
    board = started()
    safety = rules()
    now = 0
    written = []
    for k in range(300):
        sample = board.read_sample()
        now += 2 * MS
        if k == 100:
            board.emulated.corrupt(1001, math.nan, count=3)
        if k == 200:
            board.emulated.heat(1, 90.0)
        safety.accept_command([0.2], now)
        pwm = safety.decide(sample, now)
        board.write(pwm, safety.led)
        written.append((k, float(pwm[0]), safety.state))
    states = {k: state for k, _, state in written}
    # the NaN reaches the sample after it was injected, for 3 samples; then control resumes
    assert [states[k] for k in range(100, 106)] == [RUNNING, FAULT, FAULT, FAULT, RUNNING, RUNNING]
    assert all(pwm == 0.0 for k, pwm, _ in written if k >= 201)
    assert board.emulated.pwm_command[1] == 0.0
    np.testing.assert_allclose(board.emulated.led, LED_FAULT)
    board.close()


def test_decide_allocates_nothing_per_sample():
    safety = rules(pwm_joints=ARM_JOINTS)
    sample = resting_sample()
    safety.accept_command([0.1, 0.2, 0.3, 0.4], 0)
    safety.decide(sample, 1)
    first = safety.decide(sample, 2)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(1000):
        out = safety.decide(sample, 3 + k)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(stat.size_diff for stat in after.compare_to(before, "filename") if stat.size_diff > 0)
    assert out is first
    assert grown < 4096
