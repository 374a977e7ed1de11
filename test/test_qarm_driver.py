"""`qarm_driver` over real DDS, on the HIL emulator in real time: the controller drives the single
link in hybrid mode (shoulder in PWM mode, the others held) and the whole arm (the MuJoCo twin,
all four joints in PWM mode) through it, unchanged from how it drives `plant`; and the driver's
faults: the card unplugged mid-run, the controller killed, an implausible reading, a hot motor,
bad commands, and no Quanser API. Bounds are loose (the machine is shared); the timing figures
are printed, not asserted (run with -s to see them).

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

from __future__ import annotations

import math
import os
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from rbf_controller.bags.reader import read_controller_state

from conftest import CONFIG
from ros_helpers import (QARM_JOINTS, NodeProcess, Probe, closed_first, describe, diagnostics_of, domains_of,
                         key_values, reliable, wait_matched, wait_until)

DOMAIN = domains_of(__file__)
EMULATOR = ["hil:=emulator"]
HYBRID = EMULATOR + ["pwm_joints:=[shoulder_joint]"]
LINK_CONTROLLER = dict(parameters=["rate_hz:=500.0"], params_file=CONFIG / "qarm.yaml")
SHOULDER = QARM_JOINTS.index("shoulder_joint")
PERIOD = 0.002  # [s] rate_hz 500
COMMAND_TIMEOUT = 0.02  # [s] the driver's default


def driver_lines(process: NodeProcess) -> list[str]:
    """The driver's own lines (its verdict at exit), not the ROS log's."""
    return [line for line in process.output().splitlines() if line.startswith("qarm_driver:")]


def joint_states(probe: Probe):
    from sensor_msgs.msg import JointState

    return probe.record(JointState, "joint_states", reliable(1000))


def commands(probe: Probe):
    from std_msgs.msg import Float64MultiArray

    return probe.record(Float64MultiArray, "joint_pwm_cmd", reliable(1000))


def tracking_errors_deg(bag: Path, joint: str, after: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps [s] from the first, tracking errors [deg]) of `joint` in the controller_state of
    `bag`, from `after` s on."""
    trace = read_controller_state(bag, joint=joint)
    stamp, error = trace.arrays["stamp"], trace.arrays["error"]
    keep = stamp >= stamp[0] + after
    assert keep.sum() > 500, f"{keep.sum()} controller states after {after} s"
    return stamp[keep] - stamp[0], np.degrees(error[keep])


def tracking_rms_deg(bag: Path, joint: str, after: float) -> float:
    """RMS tracking error [deg] of `joint` in the controller_state of `bag`, from `after` s on."""
    return float(np.sqrt(np.mean(tracking_errors_deg(bag, joint, after)[1] ** 2)))


def per_second(stamps: np.ndarray, errors: np.ndarray) -> str:
    """The RMS error of each second, for a failure's message."""
    return ", ".join(f"{int(k)} s: {np.sqrt(np.mean(errors[(stamps >= k) & (stamps < k + 1)] ** 2)):.2f}"
                     for k in np.unique(np.floor(stamps)))


def cpu_seconds(process: NodeProcess) -> float:
    """User + system CPU [s] the process has used so far (/proc)."""
    fields = Path(f"/proc/{process.pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def loop_figures(diagnostics, driver: NodeProcess, seconds: float) -> str:
    """The driver's CPU over `seconds` and its latest diagnostics' loop figures, as text."""
    before = cpu_seconds(driver)
    time.sleep(seconds)
    cpu = (cpu_seconds(driver) - before) / seconds
    statuses = diagnostics_of(diagnostics, "qarm_driver")
    values = key_values(statuses[-1][1]) if statuses else {}
    keys = ("samples", "late_samples", "lost_samples", "latency_p50_us", "latency_p99_us", "latency_max_us")
    return f"driver CPU {100 * cpu:.1f} % of a core; " + ", ".join(f"{k} {values.get(k)}" for k in keys)


def stop_all(*processes: NodeProcess, signum: int = signal.SIGINT) -> None:
    for process in processes:
        if process.alive():
            process.signal(signum)
    for process in processes:
        process.wait()


def test_the_controller_tracks_a_sine_with_the_shoulder_in_pwm_mode_the_others_held(tmp_path):
    domain = DOMAIN[0]
    with Probe(domain) as probe, \
            NodeProcess("qarm_driver", domain, tmp_path, HYBRID + ["emulator.initial_position:=[0.2,0.0,-0.3,0.4]"]) \
            as driver, \
            NodeProcess("controller", domain, tmp_path, **LINK_CONTROLLER) as controller, \
            NodeProcess("reference", domain, tmp_path, ["shape:=sine"]) as reference, \
            NodeProcess("recorder", domain, tmp_path, ["topics:=[joint_states,joint_pwm_cmd,reference,"
                                                        "controller_state]", f"output:={tmp_path / 'run'}"]) \
            as recorder, closed_first(probe):
        states = joint_states(probe)
        diagnostics = probe.record(DiagnosticArray, "/diagnostics", reliable())
        wait_until(lambda: len(states) > 500, 30, "joint_states", lambda: describe(driver, controller))
        time.sleep(2.0)
        figures = loop_figures(diagnostics, driver, 10.0)
        held = np.array([[m.position[j] for j in (0, 2, 3)] for m in states.messages()[-500:]])
        names = states.messages()[-1].name
        stop_all(recorder, reference, controller, driver)
    assert driver.process.returncode == 0, describe(driver)
    assert re.fullmatch(r"qarm_driver: stopped after \d+ samples \(.*\): PWM 0 written, card closed",
                        driver_lines(driver)[-1]), describe(driver)
    assert list(names) == QARM_JOINTS
    np.testing.assert_allclose(held, np.tile([0.2, -0.3, 0.4], (len(held), 1)), atol=1e-6)
    stamps, errors = tracking_errors_deg(tmp_path / "run", "shoulder_joint", after=4.0)
    rms, median = np.sqrt(np.mean(errors ** 2)), np.median(np.abs(errors))
    print(f"\nhybrid shoulder through qarm_driver: RMS error {rms:.3f} deg, median |e| {median:.3f} deg; {figures}")
    # Loose, for a shared machine: a stall of the controller's process longer than command_timeout
    # gives PWM 0 and lets the upright link fall until commands come back, so the tracking is
    # judged by its median and by its last seconds, where it must have recovered.
    why = f"RMS per second [deg]: {per_second(stamps, errors)}\n{describe(driver, controller)}"
    assert median < 1.0, why
    assert np.sqrt(np.mean(errors[stamps > stamps[-1] - 2.0] ** 2)) < 3.0, why


def test_the_controller_drives_the_whole_arm_through_the_driver_on_the_twin(tmp_path):
    domain = DOMAIN[1]
    arm = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint"]
    with Probe(domain) as probe, \
            NodeProcess("qarm_driver", domain, tmp_path, EMULATOR + ["emulator.backing:=qarm4"]) as driver, \
            NodeProcess("controller", domain, tmp_path, params_file=CONFIG / "qarm4.yaml") as controller, \
            NodeProcess("reference", domain, tmp_path, [f"joints:=[{','.join(arm)}]",
                                                        "phase_lags:=[0.0,0.125,0.25,0.375]"]) as reference, \
            NodeProcess("recorder", domain, tmp_path, ["topics:=[joint_states,joint_pwm_cmd,controller_state]",
                                                        f"output:={tmp_path / 'arm'}"]) as recorder, \
            closed_first(probe):
        diagnostics = probe.record(DiagnosticArray, "/diagnostics", reliable())
        time.sleep(6.0)
        loop = loop_figures(diagnostics, driver, 12.0)
        assert driver.alive(), describe(driver, controller)
        stop_all(recorder, reference, controller, driver)
    assert driver.process.returncode == 0, describe(driver)
    figures = {joint: tracking_rms_deg(tmp_path / "arm", joint, after=6.0) for joint in arm}
    print("\nwhole arm through qarm_driver: RMS error [deg] "
          + ", ".join(f"{joint} {value:.3f}" for joint, value in figures.items()) + f"; {loop}")
    for joint, value in figures.items():
        assert value < 10.0, f"{joint}: {value:.2f} deg\n{describe(driver, controller)}"


def test_an_unplugged_card_ends_the_driver_with_one_line_and_the_bag_keeps_everything_before(tmp_path):
    domain = DOMAIN[2]
    with Probe(domain) as probe, \
            NodeProcess("qarm_driver", domain, tmp_path, HYBRID + ["emulator.faults:=['unplug time=6']"]) as driver, \
            NodeProcess("controller", domain, tmp_path, **LINK_CONTROLLER) as controller, \
            NodeProcess("recorder", domain, tmp_path, ["topics:=[joint_states,joint_pwm_cmd]",
                                                        f"output:={tmp_path / 'bag'}"]) as recorder, \
            closed_first(probe):
        states = joint_states(probe)
        code = driver.wait(timeout=40)
        time.sleep(1.0)  # what was on its way to the recorder and the probe arrives
        last_seen = states.messages()[-1]
        assert controller.alive()
        stop_all(recorder, controller)
    lines = driver_lines(driver)
    assert code == 1, describe(driver)
    assert len(lines) == 1, describe(driver)
    assert re.fullmatch(r"qarm_driver: HIL error after \d+ samples: .*unplugged.*; PWM 0 written if the card "
                        r"answered, card closed; close: PWM 0: .*", lines[0]), lines[0]
    samples = int(re.search(r"after (\d+) samples", lines[0])[1])
    assert samples == pytest.approx(6.0 / PERIOD, abs=2)  # the emulator's sample at 6 s raised
    # The bag holds every JointState the driver published, up to its last one.
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                  for _, channel, _, m in reader.iter_decoded_messages(topics=["/joint_states"])]
    assert stamps[-1] == last_seen.header.stamp.sec * 10**9 + last_seen.header.stamp.nanosec
    steps = np.diff(stamps)
    assert np.all(np.abs(steps - PERIOD * 1e9) <= 1), "a JointState is missing from the bag"
    assert len(stamps) > 0.5 * samples


def test_a_killed_controller_gets_pwm_0_within_the_command_timeout(tmp_path):
    domain = DOMAIN[3]
    with Probe(domain) as probe, NodeProcess("qarm_driver", domain, tmp_path, HYBRID) as driver, \
            NodeProcess("controller", domain, tmp_path, **LINK_CONTROLLER) as controller, \
            NodeProcess("reference", domain, tmp_path, ["shape:=sine"]) as reference, closed_first(probe):
        states, sent = joint_states(probe), commands(probe)
        wait_until(lambda: len(sent) > 2000, 40, "the controller's commands", lambda: describe(driver, controller))
        controller.kill()
        time.sleep(1.0)
        last_command_at = sent.items[-1][0]
        after = states.since(last_command_at)
        assert driver.alive(), describe(driver)
        stop_all(reference, driver)
    efforts = [m.effort[SHOULDER] for _, m in after]
    zero = next(i for i, effort in enumerate(efforts) if effort == 0.0)  # PWM 0 gives the link no current
    assert all(effort == 0.0 for effort in efforts[zero:])
    assert driver.process.returncode == 0
    log = driver.output()
    ages = [float(a) for a in re.findall(r"watchdog: command older than command_timeout \(command age ([\d.]+) ms\)",
                                         log)]
    assert ages, log[-3000:]
    # the driver's own figure: the command's age at the sample PWM 0 was written (generous bound)
    assert COMMAND_TIMEOUT * 1e3 < ages[-1] < 200.0
    print(f"\ncontroller killed: PWM 0 written at command age {ages[-1]:.1f} ms (timeout {COMMAND_TIMEOUT * 1e3:g} "
          f"ms + one period {PERIOD * 1e3:g} ms); first zero-current JointState {after[zero][0] - last_command_at:.4f}"
          " s after the last command arrived at the probe")


def test_an_implausible_reading_stops_the_motor_until_valid_and_a_hot_motor_latches(tmp_path):
    domain = DOMAIN[4]
    faults = "emulator.faults:=['corrupt channel=1001 value=nan count=50 time=4', " \
             "'corrupt channel=3001 value=1e300 count=50 time=5', 'hot joint=1 temperature=95 time=7']"
    with Probe(domain) as probe, NodeProcess("qarm_driver", domain, tmp_path, HYBRID + [faults]) as driver, \
            NodeProcess("controller", domain, tmp_path, **LINK_CONTROLLER) as controller, \
            NodeProcess("reference", domain, tmp_path, ["shape:=sine"]) as reference, closed_first(probe):
        states = joint_states(probe)
        wait_until(lambda: "motor 1 above temperature_limit" in driver.output(), 40, "the hot-motor fault",
                   lambda: describe(driver, controller))
        time.sleep(1.5)
        stop_all(reference, controller, driver)
        messages = states.messages()
    assert driver.process.returncode == 0, describe(driver)
    log = driver.output()
    faults_logged = re.findall(r"fault: (implausible reading|motor 1 above temperature_limit 70 \(latched until "
                               r"restart\))", log)
    assert faults_logged == ["implausible reading", "implausible reading", "motor 1 above temperature_limit 70 "
                             "(latched until restart)"], log[-4000:]
    # The readings as published: the NaN and the huge speed are there (the driver refused them).
    bad = [i for i, m in enumerate(messages) if not math.isfinite(m.position[SHOULDER]) or abs(m.velocity[SHOULDER]) > 1e299]
    assert len(bad) == 100
    efforts = np.array([m.effort[SHOULDER] for m in messages])
    # PWM 0 from the sample after a bad one was read; a sample the card took while the loop was
    # late still shows the previous PWM's current, so the check starts 25 samples (50 ms) in ...
    lags = []
    for run in (bad[:50], bad[50:]):
        assert run == list(range(run[0], run[0] + 50))
        assert np.all(efforts[run[0] + 25:run[-1] + 2] == 0.0)
        lags.append(int(np.argmax(efforts[run[0]:] == 0.0)))
        assert np.any(efforts[run[-1] + 3:run[-1] + 200] != 0.0)  # ... then control resumes
    print(f"\nimplausible reading: zero current {lags} samples after the first bad one (1 = the next sample)")
    hot = log.index("motor 1 above temperature_limit")
    assert "running: commands applied" not in log[hot:]
    assert np.all(efforts[-400:] == 0.0)  # latched: no current since, though the motor cooled


def test_a_command_of_the_wrong_length_or_non_finite_gives_pwm_0(tmp_path):
    from std_msgs.msg import Float64MultiArray

    domain = DOMAIN[5]
    # A long command_timeout: the test's Python thread is no steady 250 Hz source on a loaded machine.
    with Probe(domain) as probe, NodeProcess("qarm_driver", domain, tmp_path, HYBRID + ["command_timeout:=0.2"]) \
            as driver, closed_first(probe):
        states = joint_states(probe)
        publisher = probe.publisher(Float64MultiArray, "joint_pwm_cmd", reliable(10))
        wait_matched([publisher], details=lambda: describe(driver))
        phase = {"data": None}
        stop = threading.Event()

        def command_stream():  # 250 Hz: a stiff PD around upright (never exactly 0), or the phase's bad command
            while not stop.is_set():
                data = phase["data"]
                if data is None:
                    latest = states.items[-1][1] if states.items else None
                    q, v = (latest.position[SHOULDER], latest.velocity[SHOULDER]) if latest else (0.0, 0.0)
                    data = [min(max(0.05 - 3.0 * q - 0.3 * v, -0.5), 0.5)]
                publisher.publish(Float64MultiArray(data=data))
                time.sleep(0.004)

        streamer = threading.Thread(target=command_stream, daemon=True)
        streamer.start()
        windows = {}
        try:
            for name, data in (("valid", None), ("wrong length", [0.15, 0.15]), ("valid again", None),
                               ("NaN", [math.nan]), ("inf", [math.inf]), ("valid at the end", None)):
                phase["data"] = data
                time.sleep(0.2)  # settle: the commands of the previous phase have been applied
                t0 = time.monotonic()
                time.sleep(0.5)
                windows[name] = [m.effort[SHOULDER] for _, m in states.between(t0, time.monotonic())]
        finally:
            stop.set()
            streamer.join()
        stop_all(driver, signum=signal.SIGTERM)
    assert driver.process.returncode == 0, describe(driver)
    assert re.fullmatch(r"qarm_driver: stopped after \d+ samples \(.*\): PWM 0 written, card closed",
                        driver_lines(driver)[-1]), describe(driver)
    for name, efforts in windows.items():
        assert len(efforts) > 100, (name, len(efforts))
        if name.startswith("valid"):
            assert np.mean(np.array(efforts) != 0.0) > 0.9, name
        else:
            assert all(effort == 0.0 for effort in efforts), name
    assert "invalid command" in driver.output()


def test_without_quanser_s_api_the_driver_exits_2_with_one_line_naming_the_emulator(tmp_path):
    domain = DOMAIN[6]
    with NodeProcess("qarm_driver", domain, tmp_path) as driver:
        code = driver.wait(timeout=30)
    lines = [line for line in driver.output().splitlines() if line.strip()]
    assert code == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith("qarm_driver: refusing to start: Quanser's Python API")
    assert "-p hil:=emulator" in lines[0]


# -- the options, without ROS processes ----------------------------------------------------------

def test_the_driver_refuses_options_that_cannot_work():
    from rbf_controller.core.validation import ConfigError
    from rbf_controller.nodes.qarm_card import emulator_settings
    from rbf_controller.nodes.qarm_driver import DriverOptions

    good = dict(hil="emulator", board_identifier="0", pwm_joints=["shoulder_joint"], rate_hz=500.0,
                command_timeout=0.02, limit_margin=0.05, temperature_limit=70.0, state_reliability="reliable",
                command_reliability="reliable")
    assert DriverOptions(**good).pwm_joints == ("shoulder_joint",)
    for change, words in ((dict(command_timeout=0.002), "not above one period"),
                          (dict(pwm_joints=["gripper_joint"]), "gripper_joint"),
                          (dict(hil="usb"), "hil"), (dict(rate_hz=0.0), "rate_hz"),
                          (dict(board_identifier=""), "board_identifier"), (dict(limit_margin=-0.1), "limit_margin")):
        with pytest.raises(ConfigError, match=words):
            DriverOptions(**{**good, **change})
    settings = emulator_settings({"emulator.backing": "qarm4", "emulator.clock": "lockstep", "emulator.plant_file": "",
                                  "emulator.single_link_joint": "", "emulator.initial_position": None,
                                  "emulator.faults": ["unplug at=10"]})
    assert (settings.backing, settings.clock, settings.initial_position) == ("qarm4", "lockstep", None)
    assert settings.faults[0].kind == "unplug"
    with pytest.raises(ConfigError, match="fault"):
        emulator_settings({"emulator.faults": ["explode at=1"]})
