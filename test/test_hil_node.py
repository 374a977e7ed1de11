"""`controller -p hardware:=qarm_hil` as a user starts it, on the HIL emulator: it refuses joints
that are not in PWM mode, controls with no driver beside it while recorder and the probe see
joint_states, controller_state and /diagnostics as in a DDS run, and stops with the board's
close: exit 0 on SIGINT, exit 1 with one line when the card is unplugged.
ROS domains: this file's row of ros_helpers.DOMAINS."""

from __future__ import annotations

import re
import signal

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from rbf_controller.bags.reader import read_controller_state
from ros_helpers import NodeProcess, Probe, closed_first, describe, domains_of, key_values, reliable, wait_until

DOMAIN = domains_of(__file__)
HIL = ["hardware:=qarm_hil", "hil:=emulator", "pwm_joints:=[shoulder_joint]"]


@pytest.mark.parametrize("parameters, reason", [
    (["hil:=emulator", "pwm_joints:=[base_joint]"], "shoulder_joint not among pwm_joints ['base_joint']"),
    (["pwm_joints:=[shoulder_joint]"], "-p hil:=emulator"),  # hil:=quanser without Quanser's API
])
def test_a_controller_that_cannot_drive_the_card_is_refused_at_start_in_one_line(tmp_path, parameters, reason):
    with NodeProcess("controller", DOMAIN[0], tmp_path, ["hardware:=qarm_hil"] + parameters) as controller:
        assert controller.wait() == 2
        refusal = [line for line in controller.output().splitlines() if "refusing to start" in line]
        assert len(refusal) == 1 and reason in refusal[0], controller.output()


def test_a_refused_real_time_option_stops_the_start_before_the_card_is_opened(tmp_path):
    # The runner's real-time checks come after the node's build: the card must not be open by then,
    # or the exit 2 would leave it without its close.
    with NodeProcess("controller", DOMAIN[0], tmp_path, HIL + ["cpu_affinity:=[64]"]) as controller:
        assert controller.wait() == 2
        output = controller.output()
        refusal = [line for line in output.splitlines() if "refusing to start" in line]
        assert len(refusal) == 1 and "cpu_affinity [64]" in refusal[0], output
        assert "hardware qarm_hil: qarm_usb" not in output, output  # the card's start line: never reached


def test_the_controller_in_the_hardware_loop_is_recorded_as_a_dds_run_and_stops_with_pwm_0(tmp_path):
    bag = tmp_path / "bag"
    with NodeProcess("controller", DOMAIN[1], tmp_path, HIL) as controller, \
            NodeProcess("recorder", DOMAIN[1], tmp_path, [f"output:={bag}", "topics:=[controller_state]",
                                                          "types:=[std_msgs/msg/Float64MultiArray]"]) as recorder, \
            Probe(DOMAIN[1]) as probe, closed_first(probe):
        states = probe.record(JointState, "joint_states", reliable())
        rows = probe.record(Float64MultiArray, "controller_state", reliable(1000))
        diagnostics = probe.record(DiagnosticArray, "/diagnostics", reliable())
        # the recorder and the probe listen before the reference starts the run
        wait_until(lambda: probe.node.count_subscribers("/controller_state") >= 2, 20.0,
                   "the recorder's controller_state subscription", lambda: describe(controller, recorder))
        with NodeProcess("reference", DOMAIN[1], tmp_path, ["shape:=sine", "start_delay:=0.0", "duration:=20.0"]):
            wait_until(lambda: len(rows) > 200 and any(int(key_values(m.status[0]).get("computed", 0)) > 0
                                                       for m in diagnostics.messages()), 30.0,
                       "controller_state and diagnostics from the hardware loop", lambda: describe(controller, recorder))
            controller.signal(signal.SIGINT)
            assert controller.wait() == 0
        output = controller.output()
        assert "controller: stopped after" in output and "PWM 0 written, card closed" in output
        recorder.signal(signal.SIGINT)
        assert recorder.wait() == 0, describe(recorder)
        assert len(states) > 200, (len(states), len(rows), describe(controller))
        last_state = states.messages()[-1]
        assert list(last_state.name) == ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint", "gripper_joint"]
        values = key_values(diagnostics.messages()[-1].status[0])
        assert values["hardware"] == "qarm_hil" and int(values["computed"]) > 0, values
    trace = read_controller_state(bag, joint="shoulder_joint")
    assert len(trace) > 200
    pwm = np.asarray(trace["pwm"])
    assert np.isfinite(pwm).all() and np.abs(pwm).max() > 0.0
    assert np.all(np.diff(np.asarray(trace["stamp"])) > 0)  # stamped on the task clock, in order


def test_unplugged_mid_run_the_controller_exits_1_with_one_line(tmp_path):
    with NodeProcess("controller", DOMAIN[2], tmp_path, HIL + ["emulator.faults:=['unplug at=500']"]) as controller:
        assert controller.wait(timeout=30.0) == 1, controller.output()
        lines = [line for line in controller.output().splitlines() if line.startswith("controller: ")]
        assert len(lines) == 1
        assert re.match(r"controller: HIL error after 49\d samples: .*unplugged", lines[0]), lines[0]
        assert "PWM 0 written if the card answered, card closed" in lines[0]
