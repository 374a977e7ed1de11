"""The HIL emulator (sim_plant.hil_emulator): Quanser's quanser.hardware call shapes for the
QArm's board qarm_usb, on the simulated plants. No ROS, no timing asserts (realtime tests check
the order and the schedule of samples, never how long anything took)."""

import dataclasses
import math
import sys
import time

import numpy as np
import pytest

from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from sim_plant import hil_emulator
from sim_plant.hil_api import HilApiUnavailable, load_hil
from sim_plant.hil_emulator import BoardSettings, parse_fault, register_board
from sim_plant.hil_emulator import errors as qerr
from sim_plant.hil_emulator.enumerations import BufferOverflowMode
from sim_plant.joint import PlantConfig, SimulatedJoint

HIL, HILError, Clock, MAX_STRING_LENGTH = hil_emulator.HIL, hil_emulator.HILError, hil_emulator.Clock, \
    hil_emulator.MAX_STRING_LENGTH
# pal.products.qarm.QArm's channels and buffers.
ANALOG = np.array([5, 6, 7, 8, 9], dtype=np.int32)
OTHER = np.array([1000, 1001, 1002, 1003, 1004, 3000, 3001, 3002, 3003, 3004, 10000, 10001, 10002, 10003, 10004,
                  11000, 11001, 11002, 11003, 11004], dtype=np.int32)
WRITE = np.array([1000, 1001, 1002, 1003, 1004, 11000, 11001, 11002, 11003, 11005, 11006, 11007], dtype=np.int32)
POSITION, SPEED, TEMPERATURE, PWM = slice(0, 5), slice(5, 10), slice(10, 15), slice(15, 20)
HYBRID_SHOULDER = "j0_mode=0;j1_mode=1;j2_mode=0;j3_mode=0;gripper_mode=0;"
NO_PROFILE = "".join(f"j{j}_profile_velocity=0;j{j}_profile_acceleration=0;" for j in range(4))


@pytest.fixture(autouse=True)
def fresh_boards():
    hil_emulator.forget_boards()
    yield
    hil_emulator.forget_boards()


def _card(identifier="t", options=HYBRID_SHOULDER, **settings):
    register_board(identifier, BoardSettings(**{"clock": "lockstep", **settings}))
    card = HIL()
    card.open("qarm_usb", identifier)
    if options:
        card.set_card_specific_options(options, MAX_STRING_LENGTH)
    return card


def _start(card, frequency=500, samples_in_buffer=1000, mode=BufferOverflowMode.OVERWRITE_ON_OVERFLOW,
           num_samples=2**32 - 1):
    task = card.task_create_reader(samples_in_buffer, ANALOG, len(ANALOG), None, 0, None, 0, OTHER, len(OTHER))
    card.task_set_buffer_overflow_mode(task, mode)
    card.task_start(task, Clock.HARDWARE_CLOCK_0, frequency, num_samples)
    return task


def _sample(card, task):
    analog, other = np.zeros(5), np.zeros(20)
    assert card.task_read(task, 1, analog, None, None, other) == 1
    return analog, other


def _write(card, position=(0.0, 0.0, 0.0, 0.0), gripper=0.1, pwm=(0.0, 0.0, 0.0, 0.0), led=(0.0, 1.0, 0.0)):
    values = np.array([*position, gripper, *pwm, *led], dtype=np.float64)
    card.write(None, 0, None, 0, None, 0, WRITE, len(WRITE), None, None, None, values)


def _raises(code, call, *args):
    with pytest.raises(HILError) as caught:
        call(*args)
    assert caught.value.error_code == code, caught.value.get_error_message()
    assert isinstance(caught.value.get_error_message(), str) and "\n" not in caught.value.get_error_message()
    return caught.value


# -- the module ------------------------------------------------------------------------------------


def test_the_emulator_module_offers_quanser_hardwares_names():
    hil = load_hil("emulator")
    assert hil is hil_emulator
    from sim_plant.hil_emulator import HIL as imported_hil, HILError as imported_error
    from sim_plant.hil_emulator.enumerations import BufferOverflowMode as imported_mode

    assert (imported_hil, imported_error) == (hil.HIL, hil.HILError)

    assert hil.Clock.HARDWARE_CLOCK_0 == 0 and hil.Clock.SYSTEM_CLOCK_1 == -1
    assert hil.MAX_STRING_LENGTH == 2147483647
    assert hil.enumerations.BufferOverflowMode is imported_mode
    assert (imported_mode.ERROR_ON_OVERFLOW, imported_mode.OVERWRITE_ON_OVERFLOW, imported_mode.DISCARD_ON_OVERFLOW,
            imported_mode.WAIT_ON_OVERFLOW, imported_mode.SYNCHRONIZED) == (0, 1, 2, 3, 4)
    error = HILError(qerr.QERR_INVALID_ARGUMENT)
    assert error.error_code == -4 and error.get_error_message() == "One of the arguments is invalid."


def test_load_hil_without_quanser_names_the_api_and_the_emulator_in_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "quanser", None)  # import quanser.hardware then fails, installed or not
    with pytest.raises(HilApiUnavailable) as caught:
        load_hil("quanser")
    message = str(caught.value)
    assert "\n" not in message and "Quanser's Python API" in message and "-p hil:=emulator" in message
    with pytest.raises(ValueError, match="quanser, emulator"):
        load_hil("qarm")


# -- call shapes -----------------------------------------------------------------------------------


def test_pal_qarm_sequence_of_calls_works_as_documented():
    """The calls of Quanser's pal.products.qarm.QArm (task mode), in its order and shapes."""
    register_board("0", BoardSettings(clock="lockstep"))
    card = HIL("qarm_usb", "0")  # the constructor opens
    assert card.is_valid()
    options = "j0_mode=0;j1_mode=0;j2_mode=0;j3_mode=0;gripper_mode=0;" + "".join(
        f"j{j}_profile_config=0;j{j}_profile_velocity=1.5708;j{j}_profile_acceleration=1.0472;" for j in range(4))
    card.set_card_specific_options(options, MAX_STRING_LENGTH)
    assert card.board.modes == [0, 0, 0, 0]
    assert card.board.profile_options[2] == {"config": 0, "velocity": 1.5708, "acceleration": 1.0472}
    task = card.task_create_reader(int(500 * 2), ANALOG, len(ANALOG), None, 0, None, 0, OTHER, len(OTHER))
    card.task_set_buffer_overflow_mode(task, BufferOverflowMode.OVERWRITE_ON_OVERFLOW)
    card.set_double_property(np.array([128, 129, 130, 131, 133, 134, 135, 136, 138, 139, 140, 141]), 12,
                             np.array([8.89] * 4 + [0.012] * 4 + [10.23] * 4))
    assert card.board.double_properties[141] == 10.23
    card.task_start(task, Clock.HARDWARE_CLOCK_0, 500, 2**32 - 1)
    analog, other = _sample(card, task)
    assert list(other[POSITION]) == [0.0, 0.0, 0.0, 0.0, 0.1]  # power-up: home pose, gripper open
    assert list(other[TEMPERATURE]) == [25.0] * 5 and list(analog) == [0.0] * 5
    _write(card, position=(0.1, 0.0, 0.0, 0.0), gripper=0.5, led=(1.0, 0.0, 0.0))
    assert list(card.board.led) == [1.0, 0.0, 0.0]
    for _ in range(10):
        _, other = _sample(card, task)
    assert 0.0 < other[0] < 0.1 and other[4] == 0.5  # the base moves on its profile; the gripper follows
    immediate = np.zeros(20)
    card.read(ANALOG, 5, None, 0, None, 0, OTHER, 20, np.zeros(5), None, None, immediate)
    assert np.array_equal(immediate, other)  # lock-step: no time passed since the sample
    card.task_stop(task)
    assert card.task_read(task, 1, np.zeros(5), None, None, np.zeros(20)) == 0  # stopped: no sample
    card.task_delete(task)
    card.close()
    assert not card.is_valid()
    card.close()  # closing a closed card does nothing, as Quanser's


def test_task_read_of_several_samples_lays_them_out_sample_after_sample():
    one, many = _card("one"), _card("many")
    task_one, task_many = _start(one), _start(many)
    for card in (one, many):
        _write(card, pwm=(0.0, 0.6, 0.0, 0.0))
    singles = [_sample(one, task_one) for _ in range(3)]
    analog, other = np.zeros(15), np.zeros(60)
    assert many.task_read(task_many, 3, analog, None, None, other) == 3
    for i, (a, o) in enumerate(singles):
        assert np.array_equal(analog[5 * i:5 * i + 5], a) and np.array_equal(other[20 * i:20 * i + 20], o)


def test_a_task_of_num_samples_ends_after_them():
    card = _card()
    task = _start(card, num_samples=3)
    counts = [card.task_read(task, 1, np.zeros(5), None, None, np.zeros(20)) for _ in range(5)]
    assert counts == [1, 1, 1, 0, 0]


def test_array_module_buffers_work_as_in_quanser_examples():
    import array

    card = _card()
    channels, values = array.array("i", [1001, 3001]), array.array("d", [0.0, 0.0])
    card.read_other(channels, 2, values)
    assert list(values) == [0.0, 0.0]
    card.write_other(array.array("I", [11001]), 1, array.array("d", [0.25]))
    assert card.board.pwm_command[1] == 0.25


# -- the plants behind the channels ------------------------------------------------------------------


def test_a_pwm_mode_single_link_moves_as_sim_plants_own_joint(plant_config):
    """The same PWM sequence gives the same numbers: the emulator runs SimulatedJoint itself."""
    card = _card(options=HYBRID_SHOULDER)
    task = _start(card)
    joint = SimulatedJoint(plant_config)
    state = joint.initial_state()
    rng = np.random.default_rng(3)
    sequence = np.concatenate([rng.uniform(-1.3, 1.3, 300), [math.nan, 0.7, -2.0], np.zeros(50)])
    amperes_per_nm = 8.8 / plant_config.torque_per_pwm
    for k, pwm in enumerate(sequence):
        analog, other = _sample(card, task)
        measured = joint.measure(state)
        assert other[1] == measured.position[0] and other[6] == measured.velocity[0], k
        assert analog[1] == measured.effort[0] * amperes_per_nm
        applied = 0.0 if k == 0 or math.isnan(sequence[k - 1]) else min(max(sequence[k - 1], -1.0), 1.0)
        assert other[16] == applied  # the measured PWM is the duty the amplifier applied
        assert list(other[[0, 2, 3]]) == [0.0, 0.0, 0.0]  # the others hold their power-up position
        _write(card, pwm=(0.0, pwm, 0.0, 0.0))
        state = joint.step(state, np.array([pwm]))
    assert abs(other[1]) > 0.1  # it moved


def test_position_mode_joints_follow_their_command_within_the_profile():
    card = _card(options=HYBRID_SHOULDER + "j0_profile_velocity=0.5;j0_profile_acceleration=2.0;"
                 "j2_profile_velocity=0;j2_profile_acceleration=0;j3_profile_velocity=1.0;j3_profile_acceleration=0;")
    task = _start(card)
    _write(card, position=(0.3, 0.0, 3.0, -0.2))  # the elbow asked beyond its +75° limit
    speeds = []
    for _ in range(600):
        _, other = _sample(card, task)
        speeds.append(other[SPEED].copy())
    speeds = np.array(speeds)
    assert other[0] == pytest.approx(0.3, abs=1e-12) and other[3] == pytest.approx(-0.2, abs=1e-12)
    assert other[2] == pytest.approx(math.radians(75.0))  # clipped to Quanser's limit
    assert np.max(np.abs(speeds[:, 0])) <= 0.5 + 1e-9 and np.max(np.abs(speeds[:, 3])) <= 1.0 + 1e-9
    assert np.max(np.abs(np.diff(speeds[:, 0]))) <= 2.0 * 0.002 + 1e-9  # acceleration limit


def test_the_simulated_joint_in_position_mode_is_held_by_the_servo_against_gravity(plant_config):
    card = _card(options=NO_PROFILE)  # every joint in position mode, the single link's too
    task = _start(card)
    _write(card, position=(0.0, 0.5, 0.0, 0.0))
    for _ in range(1000):
        _, other = _sample(card, task)
    assert other[1] == pytest.approx(0.5, abs=2 * math.pi / 4096)  # within an encoder count
    gravity = (plant_config.mass * plant_config.com_distance * plant_config.gravity * math.sin(0.5))
    assert other[16] == pytest.approx(-gravity / plant_config.torque_per_pwm, rel=0.02)  # the servo's duty


def test_the_arm_twin_in_pwm_mode_gives_the_twins_own_numbers():
    from sim_plant.arm import ArmConfig, ArmTwin

    card = _card(backing="qarm4", options="j0_mode=1;j1_mode=1;j2_mode=1;j3_mode=1;")
    task = _start(card)
    twin = ArmTwin(ArmConfig.from_params_file(config_file("qarm4.yaml")))
    state = twin.initial_state()
    pwm = np.array([0.3, 0.5, -0.4, 0.2])
    for k in range(100):
        analog, other = _sample(card, task)
        measured = twin.measure(state)
        assert np.array_equal(other[0:4], measured.position) and np.array_equal(other[5:9], measured.velocity), k
        _write(card, pwm=tuple(pwm))
        state = twin.step(state, pwm)
    assert np.array_equal(other[15:19], pwm) and np.all(analog[:4] != 0.0)


def test_the_arm_twin_in_hybrid_mode_holds_the_position_joints():
    card = _card(backing="qarm4", options=HYBRID_SHOULDER + NO_PROFILE)
    task = _start(card)
    command = (0.2, 0.0, -0.3, 0.4)
    for k in range(750):  # 1.5 s: the shoulder unpowered (PWM 0), the others servoed
        _write(card, position=command, pwm=(0.0, 0.0, 0.0, 0.0))
        analog, other = _sample(card, task)
    for j in (0, 2, 3):
        assert other[j] == pytest.approx(command[j], abs=0.01), j
    assert other[16] == 0.0 and other[15] != 0.0  # the servo's duty is the measured PWM
    assert abs(other[1]) > 0.05  # the unpowered shoulder fell


def test_a_sustained_current_heats_the_motor_and_it_cools_after():
    card = _card(options=HYBRID_SHOULDER, thermal_time_constant=1.0)
    task = _start(card)
    _write(card, pwm=(0.0, 1.0, 0.0, 0.0))  # stalled against the end stop at full current
    for _ in range(500):
        analog, other = _sample(card, task)
    hot = other[11]
    assert analog[1] == pytest.approx(8.8) and hot > 25.0 + 0.5 * 2.0 * 8.8**2
    _write(card, pwm=(0.0, 0.0, 0.0, 0.0))
    for _ in range(500):
        _, other = _sample(card, task)
    assert 25.0 < other[11] < hot


def test_lockstep_runs_repeat_exactly_noise_included(plant_config):
    noisy = dataclasses.replace(plant_config, position_noise_std=0.001, velocity_noise_std=0.01)
    runs = []
    for name in ("a", "b"):
        card = _card(name, plant=noisy)
        task = _start(card)
        rows = []
        for k in range(200):
            analog, other = _sample(card, task)
            rows.append(np.concatenate([analog, other]))
            _write(card, pwm=(0.0, 0.4 * math.sin(k / 20), 0.0, 0.0))
        runs.append(np.array(rows))
    assert np.array_equal(runs[0], runs[1]) and np.std(runs[0][:, 6]) > 0


# -- the task clock --------------------------------------------------------------------------------


def test_realtime_delivers_one_sample_per_period_in_order():
    card = _card(clock="realtime")
    task = _start(card, frequency=1000)
    indices, times = [], []
    for _ in range(30):
        _sample(card, task)
        indices.append(card.board.last_sample_index)
        times.append(card.board.last_sample_time_ns)
    assert indices == list(range(30))
    assert set(np.diff(times)) == {1_000_000}  # the schedule: absolute deadlines one period apart
    assert times[-1] <= time.monotonic_ns()  # no sample is returned before its time


def test_realtime_late_reader_overwrite_keeps_the_newest_samples():
    card = _card(clock="realtime")
    task = _start(card, frequency=1000, samples_in_buffer=2)
    _sample(card, task)
    first = card.board.last_sample_index
    time.sleep(0.02)  # 20 periods late: at least 18 samples cannot be kept
    _sample(card, task)
    late = card.board.last_sample_index
    _sample(card, task)
    assert late >= first + 19 and card.board.last_sample_index > late
    assert card.task_get_buffer_overflows(task) >= 18


def test_realtime_late_reader_discard_keeps_the_oldest_and_error_mode_raises():
    card = _card("d", clock="realtime")
    task = _start(card, frequency=1000, samples_in_buffer=2, mode=BufferOverflowMode.DISCARD_ON_OVERFLOW)
    _sample(card, task)
    time.sleep(0.02)
    _sample(card, task)
    assert card.board.last_sample_index == 1 and card.task_get_buffer_overflows(task) >= 18
    card = _card("e", clock="realtime")
    task = _start(card, frequency=1000, samples_in_buffer=2, mode=BufferOverflowMode.ERROR_ON_OVERFLOW)
    _sample(card, task)
    time.sleep(0.02)
    _raises(qerr.QERR_BUFFER_OVERFLOW, card.task_read, task, 1, np.zeros(5), None, None, np.zeros(20))


# -- faults ----------------------------------------------------------------------------------------


def test_unplugged_in_process_every_call_raises_until_closed_and_replugged():
    card = _card()
    task = _start(card)
    _sample(card, task)
    board = card.board
    board.unplug()
    _raises(qerr.QERR_BOARD_NOT_FOUND, card.task_read, task, 1, np.zeros(5), None, None, np.zeros(20))
    _raises(qerr.QERR_BOARD_NOT_FOUND, _write, card)
    _raises(qerr.QERR_BOARD_NOT_FOUND, card.task_stop, task)
    assert card.is_valid()
    card.close()
    assert not card.is_valid()
    _raises(qerr.QERR_BOARD_NOT_FOUND, HIL().open, "qarm_usb", "t")
    board.replug()
    card.open("qarm_usb", "t")
    _write(card)
    stale = HIL("qarm_usb", "t")
    board.unplug()
    board.replug()  # a card opened before the cable was pulled stays dead
    _raises(qerr.QERR_BOARD_NOT_FOUND, stale.read_other, OTHER, 20, np.zeros(20))
    HIL("qarm_usb", "t").read_other(OTHER, 20, np.zeros(20))


def test_scheduled_unplug_raises_at_its_sample():
    card = _card(faults=("unplug at=5",))
    task = _start(card)
    for _ in range(5):
        _sample(card, task)
    _raises(qerr.QERR_BOARD_NOT_FOUND, card.task_read, task, 1, np.zeros(5), None, None, np.zeros(20))


def test_stalled_clock_delays_one_sample_and_the_plant_keeps_moving():
    card = _card(faults=("stall delay=0.05 at=10",))
    task = _start(card)
    times = []
    for _ in range(13):
        _sample(card, task)
        times.append(card.board.last_sample_time_ns)
    assert list(np.diff(times)) == [2_000_000] * 9 + [52_000_000, 2_000_000, 2_000_000]
    assert card.board.stats["physics_periods"] == 12 + 25  # the 50 ms of the stall simulated too
    realtime = _card("rt", clock="realtime")
    task = _start(realtime, frequency=1000)
    _sample(realtime, task)
    realtime.board.stall_clock(0.03)  # the next sample not yet taken (which one depends on the load)
    times = [realtime.board.last_sample_time_ns]
    for _ in range(4):
        _sample(realtime, task)
        times.append(realtime.board.last_sample_time_ns)
    assert sorted(np.diff(times)) == [1_000_000] * 3 + [31_000_000]
    assert time.monotonic_ns() >= times[-1]


def test_dropped_samples_are_never_delivered():
    card = _card(faults=("drop count=3 at=4",))
    task = _start(card)
    indices = []
    for _ in range(6):
        _sample(card, task)
        indices.append(card.board.last_sample_index)
    assert indices == [0, 1, 2, 3, 7, 8] and card.board.stats["samples_dropped"] == 3
    card.board.drop_samples(2)
    _sample(card, task)
    assert card.board.last_sample_index == 11


def test_an_implausible_reading_on_any_channel():
    card = _card(faults=("corrupt channel=6 value=1e300 count=2 at=2",))
    task = _start(card)
    currents = [_sample(card, task)[0][1] for _ in range(5)]
    assert currents[2:4] == [1e300, 1e300] and 1e300 not in currents[:2] + currents[4:]
    card.board.corrupt(1001)  # NaN by default, the next sample only
    _, other = _sample(card, task)
    assert math.isnan(other[1]) and not np.isnan(np.delete(other, 1)).any()
    _, other = _sample(card, task)
    assert not np.isnan(other).any()


def test_a_hot_motor_reads_on_its_temperature_channel():
    card = _card(faults=("hot joint=1 temperature=90 time=0.01",))  # sample 5 at 500 Hz
    task = _start(card)
    temperatures = [_sample(card, task)[1][11] for _ in range(7)]
    assert temperatures[:5] == [25.0] * 5 and all(89.9 < t <= 90.0 for t in temperatures[5:])
    card.board.heat(3, 120.0)
    assert _sample(card, task)[1][13] == pytest.approx(120.0, abs=0.01)


# -- refusals --------------------------------------------------------------------------------------


def test_unknown_board_type_and_identifier_are_refused():
    _raises(qerr.QERR_UNRECOGNIZED_BOARD_TYPE, HIL().open, "q8_usb", "0")
    _raises(qerr.QERR_BOARD_NOT_FOUND, HIL().open, "qarm_usb", "0@tcpip://localhost:18900?nagle='off'")
    HIL().open("qarm_usb", "0")  # the default board exists without registering


def test_channels_not_in_the_map_are_refused():
    card = _card()
    buffer = np.zeros(1)
    _raises(qerr.QERR_INVALID_OTHER_INPUT_CHANNEL, card.read_other, np.array([2000], dtype=np.int32), 1, buffer)
    _raises(qerr.QERR_INVALID_ANALOG_INPUT_CHANNEL, card.read_analog, np.array([4], dtype=np.int32), 1, buffer)
    for channel in (1005, 3000, 11004, 11008):
        _raises(qerr.QERR_INVALID_OTHER_OUTPUT_CHANNEL, card.write_other, np.array([channel], dtype=np.int32), 1,
                buffer)
    _raises(qerr.QERR_INVALID_ENCODER_INPUT_CHANNEL, card.read, None, 0, np.array([0], dtype=np.int32), 1,
            None, 0, None, 0, None, np.zeros(1, dtype=np.int32), None, None)
    _raises(qerr.QERR_INVALID_PWM_OUTPUT_CHANNEL, card.write, None, 0, np.array([0], dtype=np.int32), 1,
            None, 0, None, 0, None, buffer, None, None)
    _raises(qerr.QERR_INVALID_OTHER_INPUT_CHANNEL, card.task_create_reader, 10, None, 0, None, 0, None, 0,
            np.array([1000, 9999], dtype=np.int32), 2)
    _raises(qerr.QERR_MISSING_OTHER_INPUTS, card.read_other, None, 1, buffer)


def test_buffers_of_the_wrong_length_or_type_are_refused():
    card = _card()
    read = card.read
    _raises(qerr.QERR_MISSING_OTHER_INPUT_BUFFER, read, None, 0, None, 0, None, 0, OTHER, 20, None, None, None,
            np.zeros(19))
    _raises(qerr.QERR_INVALID_ARGUMENT, read, None, 0, None, 0, None, 0, OTHER, 20, None, None, None, np.zeros(21))
    _raises(qerr.QERR_INVALID_ARGUMENT, read, None, 0, None, 0, None, 0, OTHER, 20, None, None, None,
            np.zeros(20, dtype=np.float32))
    _raises(qerr.QERR_MISSING_ANALOG_INPUT_BUFFER, read, ANALOG, 5, None, 0, None, 0, None, 0, None, None, None,
            None)
    _raises(qerr.QERR_INVALID_ARGUMENT, card.read_other, OTHER.astype(np.int64), 20, np.zeros(20))
    _raises(qerr.QERR_INVALID_ARGUMENT, card.read_other, OTHER, 20, np.zeros(20)[::-1][::1].reshape(4, 5))
    _raises(qerr.QERR_INVALID_ARGUMENT, card.write_other, WRITE, 12, np.zeros(24)[::2])  # not contiguous
    with pytest.raises(TypeError):  # no buffer protocol, as cffi's from_buffer in Quanser's wrapper
        card.read_other(OTHER, 20, [0.0] * 20)
    task = _start(card)
    _raises(qerr.QERR_MISSING_OTHER_INPUT_BUFFER, card.task_read, task, 2, np.zeros(10), None, None, np.zeros(20))
    _raises(qerr.QERR_TOO_MANY_SAMPLES_FOR_BUFFER, card.task_read, task, 1001, None, None, None, None)
    _raises(qerr.QERR_INVALID_ARGUMENT, card.task_read, task, 1, np.zeros(5), np.zeros(1), None, np.zeros(20))


def test_a_read_before_the_task_is_started_is_refused():
    card = _card()
    task = card.task_create_reader(10, ANALOG, 5, None, 0, None, 0, OTHER, 20)
    _raises(qerr.QERR_INVALID_OPERATION_HANDLE, card.task_read, task, 1, np.zeros(5), None, None, np.zeros(20))


def test_calls_on_a_closed_card_or_a_deleted_task_are_refused():
    card = _card()
    task = _start(card)
    card.task_delete(task)
    _raises(qerr.QERR_INVALID_TASK_HANDLE, card.task_read, task, 1, np.zeros(5), None, None, np.zeros(20))
    task = _start(card)
    card.close()
    for call, args in ((card.read_other, (OTHER, 20, np.zeros(20))), (_write, ()),
                       (card.set_card_specific_options, ("j1_mode=1", MAX_STRING_LENGTH)),
                       (card.task_create_reader, (10, ANALOG, 5, None, 0, None, 0, None, 0)),
                       (card.task_read, (task, 1, np.zeros(5), None, None, np.zeros(20)))):
        _raises(qerr.QERR_INVALID_CARD_HANDLE, call, *((card,) if call is _write else args))


def test_bad_options_clocks_and_modes_are_refused():
    card = _card(options="")
    options = card.set_card_specific_options
    _raises(qerr.QERR_INVALID_ARGUMENT, options, "j1_mod=1", MAX_STRING_LENGTH)
    _raises(qerr.QERR_INVALID_ARGUMENT, options, "j1_mode=2", MAX_STRING_LENGTH)
    _raises(qerr.QERR_INVALID_ARGUMENT, options, "j0_profile_velocity=-1", MAX_STRING_LENGTH)
    error = _raises(qerr.QERR_NOT_SUPPORTED, options, "j0_mode=1;j1_mode=1", MAX_STRING_LENGTH)
    assert "qarm4" in error.get_error_message()
    assert card.board.modes == [0, 0, 0, 0]  # a refused string changes nothing
    options("j1_mode=1,j2_mode=0", 9)  # ',' separated, and only `size` characters used
    assert card.board.modes == [0, 1, 0, 0]
    task = card.task_create_reader(10, ANALOG, 5, None, 0, None, 0, OTHER, 20)
    _raises(qerr.QERR_NOT_SUPPORTED, card.task_set_buffer_overflow_mode, task, BufferOverflowMode.WAIT_ON_OVERFLOW)
    _raises(qerr.QERR_CLOCK_NOT_SUPPORTED, card.task_start, task, Clock.HARDWARE_CLOCK_1, 500, 10)
    _raises(qerr.QERR_CLOCK_FREQUENCY_NOT_POSITIVE, card.task_start, task, Clock.HARDWARE_CLOCK_0, 0, 10)
    _raises(qerr.QERR_CLOCK_FREQUENCY_TOO_HIGH, card.task_start, task, Clock.HARDWARE_CLOCK_0, 1e6, 10)
    _raises(qerr.QERR_CLOCK_FREQUENCY_TOO_LOW, card.task_start, task, Clock.HARDWARE_CLOCK_0, 0.5, 10)
    card.task_start(task, Clock.HARDWARE_CLOCK_0, 500, 10)
    other = card.task_create_reader(10, ANALOG, 5, None, 0, None, 0, OTHER, 20)
    _raises(qerr.QERR_HARDWARE_CLOCK_IN_USE, card.task_start, other, Clock.HARDWARE_CLOCK_0, 500, 10)


# -- settings from plain values --------------------------------------------------------------------


def test_settings_build_from_plain_values_and_refuse_unknown_ones():
    settings = BoardSettings.from_mapping({"backing": "single_link", "clock": "lockstep", "initial_position": [],
                                           "faults": ["unplug at=3", "stall delay=0.05 time=1.0"]})
    assert settings.initial_position is None and settings.faults[0] == hil_emulator.Fault("unplug", at_sample=3)
    assert settings.faults[1].sample_index(500.0) == 500
    with pytest.raises(ConfigError, match="unknown"):
        BoardSettings.from_mapping({"clok": "lockstep"})
    with pytest.raises(ConfigError, match="clock"):
        BoardSettings(clock="fast")
    for text in ("explode at=1", "unplug", "stall at=1", "drop cnt=2 at=1", "corrupt channel=2000 at=1",
                 "unplug at=1 time=2"):
        with pytest.raises(ConfigError):
            parse_fault(text)
    card = _card(initial_position=(0.1, 0.2, 0.3, 0.4))
    values = np.zeros(4)
    card.read_other(np.array([1000, 1001, 1002, 1003], dtype=np.int32), 4, values)
    assert values == pytest.approx([0.1, 0.2, 0.3, 0.4], abs=math.pi / 4096)  # the shoulder: its encoder


def test_the_plant_config_can_be_given_directly(plant_config):
    light = dataclasses.replace(plant_config, joint_name="wrist_joint", torque_per_pwm=5.0)
    card = _card(plant=light, options="j3_mode=1")
    assert card.board.backing.joint_index == 3
    with pytest.raises(ConfigError, match="PlantConfig"):
        register_board("x", BoardSettings(plant=object()))
    assert isinstance(PlantConfig.from_params_file(config_file("plant.yaml")), PlantConfig)
