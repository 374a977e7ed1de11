"""The controller's joint limits: where they come from, the references they refuse, and the limit
guard that never drives a joint within the margin further outward.

The pure half (no ROS) checks the rules on the configs, the core and the compiled loop; the node
half runs the controller over real DDS: the single link and the 4-DOF arm against a test node
that plays the driver, and the arm's issue case (a shoulder setpoint of 3.4 rad, which used to
drive the MuJoCo twin into its stop at PWM 1.0) against the twin in lock-step.

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from rbf_controller.core.config import ControllerConfig, build_controller
from rbf_controller.core.inputs import InputBounds, InputRejected, JointSelector, checked_reference
from rbf_controller.core.validation import ConfigError
from rbf_controller.paths import config_file
from rbf_controller.study import compiled_loop
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig

from conftest import CONFIG
from helpers import assert_same_trace_bits
from ros_helpers import (BIN, QARM_JOINTS, Probe, closed_first, counter, domains_of, joint_state, latched,
                         reliable, ros_env, setpoint, wait_for_status, wait_matched, wait_until)

DOMAIN = domains_of(__file__)
ARM_JOINTS = QARM_JOINTS[:4]
SHOULDER_LIMIT = 17 * math.pi / 36  # [rad] ±85°, Quanser's and urdf/qarm.urdf's
ELBOW_LIMITS = (-19 * math.pi / 36, 15 * math.pi / 36)  # [rad] -95°..+75°
MARGIN = 0.05  # [rad] limit_margin's default


def arm_config(**changes) -> ControllerConfig:
    return ControllerConfig.from_params_file(config_file("qarm4.yaml"), **changes)


def link_config(**changes) -> ControllerConfig:
    return ControllerConfig.from_params_file(config_file("controller.yaml"), **changes)


def refusal(config: ControllerConfig, positions) -> str | None:
    """The reason a one-point reference at `positions` (one per joint of `config`) is refused, or None."""
    selector = JointSelector(config.joints, InputBounds.of(config))
    zeros = [[0.0] * config.n_joints]
    try:
        checked_reference(config.joints, selector, [0], [list(positions)], zeros, zeros)
    except InputRejected as rejected:
        return rejected.reason
    return None


# -- where the limits come from ------------------------------------------------------------------

def test_the_urdf_limits_hold_and_parameters_only_tighten_them():
    urdf = arm_config()
    lower, upper = urdf.joint_limits()
    np.testing.assert_allclose(upper, [17 * math.pi / 18, SHOULDER_LIMIT, ELBOW_LIMITS[1], 8 * math.pi / 9])
    np.testing.assert_allclose(lower, [-17 * math.pi / 18, -SHOULDER_LIMIT, ELBOW_LIMITS[0], -8 * math.pi / 9])
    # Wider values change nothing; narrower ones narrow.
    wider = arm_config(position_min=-3.4, position_max=3.4)
    np.testing.assert_array_equal(wider.joint_limits()[1], upper)
    narrower = arm_config(position_max=[1.0, 1.0, 1.0, 1.0], max_position=[2.0, 1.2, 3.5, 3.5])
    np.testing.assert_allclose(narrower.joint_limits()[1], [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(narrower.joint_limits()[0], [-2.0, -1.2, ELBOW_LIMITS[0], -8 * math.pi / 9])
    # Without a URDF the configuration's limits hold, tightened by max_position.
    np.testing.assert_allclose(link_config().joint_limits(), ([-SHOULDER_LIMIT], [SHOULDER_LIMIT]))
    np.testing.assert_array_equal(ControllerConfig().joint_limits(), ([-3.5], [3.5]))
    window = link_config().reference_window()
    np.testing.assert_allclose(window, ([-SHOULDER_LIMIT + MARGIN], [SHOULDER_LIMIT - MARGIN]))


@pytest.mark.parametrize("changes", [dict(position_min=0.1, position_max=0.15), dict(position_min=0.5, position_max=0.4),
                                     dict(limit_margin=0.8, max_position=0.7)])
def test_limits_that_leave_no_room_for_a_reference_are_refused(changes):
    with pytest.raises(ConfigError, match="leave no room for a reference"):
        ControllerConfig(**changes)


# -- references ------------------------------------------------------------------------------------

def test_the_shoulder_setpoint_of_the_issue_and_every_reference_closer_than_the_margin_are_refused():
    arm = arm_config()
    assert refusal(arm, [0.0, 3.4, 0.0, 0.0]) == "outside_joint_limits"  # inside max_position (3.5)
    assert refusal(arm, [0.0, SHOULDER_LIMIT - MARGIN - 1e-3, 0.0, 0.0]) is None
    assert refusal(arm, [0.0, SHOULDER_LIMIT - MARGIN + 1e-3, 0.0, 0.0]) == "outside_joint_limits"
    # The elbow's limits are not symmetric.
    assert refusal(arm, [0.0, 0.0, ELBOW_LIMITS[0] + MARGIN + 1e-3, 0.0]) is None
    assert refusal(arm, [0.0, 0.0, ELBOW_LIMITS[0] + MARGIN - 1e-3, 0.0]) == "outside_joint_limits"
    assert refusal(arm, [0.0, 0.0, ELBOW_LIMITS[1] - MARGIN + 1e-3, 0.0]) == "outside_joint_limits"
    assert refusal(arm, [0.0, 0.0, -ELBOW_LIMITS[1], 0.0]) is None  # inside the lower limit
    assert refusal(arm, [0.0, 3.6, 0.0, 0.0]) == "out_of_range"  # beyond max_position itself
    link = link_config()
    assert refusal(link, [1.43]) is None and refusal(link, [1.44]) == "outside_joint_limits"
    assert refusal(link, [-1.44]) == "outside_joint_limits"


# -- the limit guard in the core -------------------------------------------------------------------

def without_guard(core):
    """`core` with its limit guard switched off: the law alone, for the comparison a guard test
    needs (everything else, the s bound among it, as built)."""
    core.guard_low, core.guard_high = np.full(core.lam.shape, -np.inf), np.full(core.lam.shape, np.inf)
    return core


def one_step(core, q, q_dot, q_ref, weights=None):
    n = len(q)
    weights = core.estimator.initial_weights() + 0.5 if weights is None else weights
    zeros = np.zeros(n)
    return weights, *core.step(weights, np.array(q, dtype=float), np.array(q_dot, dtype=float),
                               np.array(q_ref, dtype=float), zeros, zeros, 0.002)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_the_guard_cuts_an_outward_command_within_the_margin_and_passes_an_inward_one(side):
    guarded, free = build_controller([link_config()]), without_guard(build_controller([link_config()]))
    # In the margin (1.4335 .. 1.4835 rad), moving inward at 3 rad/s towards a reference just
    # inside: the law brakes, which is outward.
    inside_margin, reference = side * 1.45, side * 1.43
    weights, after, out = one_step(guarded, [inside_margin], [-side * 3.0], [reference])
    _, free_after, free_out = one_step(free, [inside_margin], [-side * 3.0], [reference])
    assert side * free_out.pwm[0] > 0.1  # the law alone would push outward
    assert out.pwm[0] == 0.0 and out.limit_guard[0] == 1.0
    np.testing.assert_array_equal(after, weights)  # no adaptation while cut
    assert not np.array_equal(free_after, weights)
    # Inward at rest in the margin, outward outside it, and beyond the limit itself.
    for q, q_dot, cut in [(side * 1.45, 0.0, False), (side * 1.40, -side * 3.0, False), (side * 1.60, 0.0, False),
                          (side * 1.60, -side * 20.0, True)]:
        _, _, out = one_step(guarded, [q], [q_dot], [reference])
        _, _, free_out = one_step(free, [q], [q_dot], [reference])
        if cut:
            assert side * free_out.pwm[0] > 0 and out.pwm[0] == 0.0 and out.limit_guard[0] == 1.0, (q, q_dot)
        else:
            assert out.pwm[0] == free_out.pwm[0] and out.limit_guard[0] == 0.0, (q, q_dot)


ARM_GUARDED = build_controller([arm_config()])
ARM_FREE = without_guard(build_controller([arm_config()]))
ARM_LOWER, ARM_UPPER = arm_config().reference_window()


@settings(max_examples=150, deadline=None)
@given(q=st.lists(st.floats(-3.2, 3.2), min_size=4, max_size=4), q_dot=st.lists(st.floats(-15, 15), min_size=4, max_size=4),
       fraction=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4),
       weight=st.floats(-20.0, 20.0))
def test_no_arm_joint_in_its_margin_is_ever_driven_outward_and_the_others_get_the_law(q, q_dot, fraction, weight):
    """Any state and any reference inside the limits less the margin: a joint beyond its guard
    position never gets PWM pointing further out; every other joint gets exactly the law's
    command (the guard touches only the joints it cuts). The ranges keep |s| inside the core's
    own bound (250 rad/s at λ = 30, 740 at 100), whose PWM 0 would hide the guard's."""
    q, reference = np.array(q), ARM_LOWER + np.array(fraction) * (ARM_UPPER - ARM_LOWER)
    weights = ARM_GUARDED.estimator.initial_weights() + weight / 10
    _, _, out = one_step(ARM_GUARDED, q, q_dot, reference, weights)
    _, _, free = one_step(ARM_FREE, q, q_dot, reference, weights)
    above, below = q > ARM_UPPER, q < ARM_LOWER
    assert not np.any(above & (out.pwm > 0)) and not np.any(below & (out.pwm < 0))
    cut = out.limit_guard == 1.0
    np.testing.assert_array_equal(cut, (above & (free.pwm > 0)) | (below & (free.pwm < 0)))
    np.testing.assert_array_equal(out.pwm[~cut], free.pwm[~cut])


def test_the_compiled_loop_guards_as_the_numpy_bank_bit_for_bit():
    assert compiled_loop.available(), compiled_loop.unavailable_reason()
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(duration=3.0)
    # Limits at ±0.1 rad, well inside the waves' ±0.35 rad: the law drives the link past the
    # guard at ±0.05 rad. (Gravity pulls the link away from upright, so further out a joint
    # following the wave needs an inward torque, which the guard passes: at ±0.3 rad nothing is cut.)
    trials = [dataclasses.replace(t, controller=dataclasses.replace(t.controller, position_min=(-0.1,),
                                                                    position_max=(0.1,)))
              for t in study.trials()]
    compiled = simulate(trials, study.plant, study.samples, compiled=True)
    numpy_bank = simulate(trials, study.plant, study.samples, compiled=False)
    assert_same_trace_bits(compiled, numpy_bank)
    cut = [int(trace.limit_guard.sum()) for trace in numpy_bank]
    assert max(cut) > 10, cut
    for trace in numpy_bank:
        guarded = trace.limit_guard == 1.0
        assert np.all(trace.pwm[guarded] == 0.0)
        assert not np.any((trace.position > 0.05) & (trace.pwm > 0)) and not np.any((trace.position < -0.05) & (trace.pwm < 0))


# -- through the nodes --------------------------------------------------------------------------

class ControllerUnderTest:
    """The controller as a process with a parameter file, and the test's node as its driver."""

    def __init__(self, domain: int, folder, parameters: dict) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        params_file = folder / "controller.yaml"
        params_file.write_text(yaml.safe_dump({"controller": {"ros__parameters": {
            "state_reliability": "reliable", "state_timeout": 5.0, **parameters}}}))
        self.log_path = folder / "controller.log"
        self.process = subprocess.Popen([str(BIN / "controller"), "--ros-args", "--params-file", str(params_file)],
                                        stdout=open(self.log_path, "w"), stderr=subprocess.STDOUT,
                                        env=ros_env(domain, folder / "ros_log"))
        self.probe = Probe(domain)
        self.commands = self.probe.record(Float64MultiArray, "joint_pwm_cmd")
        self.states = self.probe.record(Float64MultiArray, "controller_state", reliable(1000))
        self.diagnostics = self.probe.record(DiagnosticArray, "/diagnostics")
        self.state_pub = self.probe.publisher(JointState, "joint_states")
        self.reference_pub = self.probe.publisher(JointTrajectory, "reference", latched())
        self._stamp_ns = 1_000_000_000

    def details(self) -> str:
        return self.log_path.read_text()[-4000:]

    def connect(self) -> None:
        wait_matched([self.state_pub, self.reference_pub, self.commands.subscription, self.states.subscription],
                     timeout=30.0, details=self.details)

    def exchange(self, positions, velocities) -> tuple[list[float], dict[str, np.ndarray]]:
        """Send one JointState (the five QArm names); the command and controller_state answering it."""
        commands, states = len(self.commands), len(self.states)
        self._stamp_ns += 2_000_000
        self.state_pub.publish(joint_state(self._stamp_ns, QARM_JOINTS, positions, velocities))
        wait_until(lambda: len(self.commands) > commands and len(self.states) > states, 10.0,
                   "the command and controller_state answering a JointState", self.details)
        state = self.states.messages()[-1]
        fields = state.layout.dim[1].label.split(",")
        rows = np.array(state.data).reshape(state.layout.dim[0].size, len(fields))
        return list(self.commands.messages()[-1].data), {name: rows[:, j] for j, name in enumerate(fields)}

    def close(self) -> None:
        try:
            self.probe.close()  # before its peer stops (ros_helpers.Probe)
        finally:
            if self.process.poll() is None:
                self.process.send_signal(2)
                try:
                    self.process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait()


def publish_refused(controller: ControllerUnderTest, message, reason: str, count: int) -> None:
    """Publish a reference and wait until diagnostics count `count` refusals for `reason`."""
    controller.reference_pub.publish(message)
    key = f"rejected_reference_{reason}"
    wait_for_status(controller.diagnostics, "rbf controller", lambda s: counter(s, key) == count, 5.0,
                    f"diagnostics counting {count} {key}", details=controller.details)


def test_the_single_link_controller_refuses_references_beyond_its_limits_and_guards_the_joint(tmp_path):
    config = link_config()
    controller = ControllerUnderTest(DOMAIN[0], tmp_path, config.as_parameters())
    try:
        controller.connect()
        assert "joint limits [-1.484, 1.484] rad, references and the limit guard inside [-1.434, 1.434]" in \
            controller.details()
        controller.reference_pub.publish(setpoint(["shoulder_joint"], [1.43]))
        wait_until(lambda: controller.exchange([0, 1.40, 0, 0, 0], [0] * 5)[1]["reference"][0] == 1.43, 10.0,
                   "the reference inside the limits taken", controller.details)
        for count, beyond in enumerate((1.44, 3.4, -1.47), start=1):
            publish_refused(controller, setpoint(["shoulder_joint"], [beyond]), "outside_joint_limits", count)
        _, state = controller.exchange([0, 1.40, 0, 0, 0], [0] * 5)
        assert state["reference"][0] == 1.43  # the previous reference kept
        log = controller.details()
        assert log.count("reference refused, keeping the previous one: reference positions span") == 3, log
        assert log.count("outside the joint limits less limit_margin: [-1.43353, 1.43353] rad") == 3, log
        # In the margin, moving inward fast: the law brakes outward, the guard cuts it.
        command, state = controller.exchange([0, 1.45, 0, 0, 0], [0, -3.0, 0, 0, 0])
        assert command == [0.0] and state["limit_guard"][0] == 1.0 and state["pwm"][0] == 0.0
        assert state["torque"][0] > 0  # what the law asked for: outward
        wait_until(lambda: "limit guard: PWM 0 on shoulder_joint at 1.45 rad" in controller.details(), 5.0,
                   "the limit guard's log line", controller.details)
        # At rest in the margin the law pulls inward: it passes.
        command, state = controller.exchange([0, 1.45, 0, 0, 0], [0] * 5)
        assert command[0] < 0 and state["limit_guard"][0] == 0.0
        status = wait_for_status(controller.diagnostics, "rbf controller",
                                 lambda s: counter(s, "limit_guard_steps") == 1, 5.0, "limit_guard_steps counted",
                                 details=controller.details)
        assert counter(status, "rejected_reference_outside_joint_limits") == 3
    finally:
        controller.close()


def test_the_arm_controller_guards_the_elbow_alone_at_its_lower_limit(tmp_path):
    controller = ControllerUnderTest(DOMAIN[1], tmp_path, arm_config().as_parameters())
    reference = [0.0, 0.3, ELBOW_LIMITS[0] + MARGIN + 0.005, 0.0]
    # The elbow 20 mrad inside its margin, rising at 3 rad/s: the law brakes it (downwards, outward).
    positions = [0.0, 0.3, ELBOW_LIMITS[0] + 0.03, 0.0, 0.0]
    try:
        controller.connect()
        controller.reference_pub.publish(setpoint(ARM_JOINTS, reference))
        wait_until(lambda: controller.exchange(positions, [0.0] * 5)[1]["reference"][2] == reference[2], 10.0,
                   "the reference taken", controller.details)
        command, state = controller.exchange(positions, [0.0, 0.0, 3.0, 0.0, 0.0])
        assert state["limit_guard"].tolist() == [0.0, 0.0, 1.0, 0.0] and command[2] == 0.0, (command, state)
        assert state["torque"][2] < 0 and command[1] != 0.0  # the shoulder is still held against gravity
        free = without_guard(build_controller([arm_config()]))
        weights = free.estimator.initial_weights()
        zeros = np.zeros(4)
        # The other joints got the law's command for this state (the weights adapted on the first
        # exchanges are small at these errors: compared loosely).
        _, expected = free.step(weights, np.array(positions[:4]), np.array([0.0, 0.0, 3.0, 0.0]),
                                np.array(reference), zeros, zeros, 0.002)
        np.testing.assert_allclose(np.array(command)[[0, 1, 3]], expected.pwm[[0, 1, 3]], atol=0.02)
        wait_until(lambda: "limit guard: PWM 0 on arm_joint" in controller.details(), 5.0, "the guard's log line",
                   controller.details)
    finally:
        controller.close()


def test_a_shoulder_setpoint_beyond_its_limit_no_longer_drives_the_arm_twin_into_its_stop(tmp_path):
    """The issue's case, on the MuJoCo twin in lock-step: the arm holds a setpoint inside the
    limits, then is sent the shoulder setpoint 3.4 rad. It is refused, the arm keeps the previous
    setpoint, and the shoulder never comes near its stop (it sat there at PWM 1.0 before)."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory

    domain, duration = DOMAIN[2], 3.0
    held = [0.0, 0.3, 0.0, 0.0]
    params = tmp_path / "arm.yaml"
    params.write_text(yaml.safe_dump({
        "plant": {"ros__parameters": {"model": "qarm4", "lockstep": True, "duration": duration,
                                      "expected_state_subscribers": 2}},
        "controller": {"ros__parameters": {**arm_config().as_parameters(), "use_sim_time": True}}}))
    env = ros_env(domain, tmp_path / "ros_log")
    logs, processes = {}, {}

    def launch(name):
        logs[name] = tmp_path / f"{name}.log"
        processes[name] = subprocess.Popen([str(BIN / name), "--ros-args", "--params-file", str(params)],
                                           stdout=open(logs[name], "w"), stderr=subprocess.STDOUT, env=env)

    def details() -> str:
        return "\n".join(f"--- {name} ---\n{path.read_text()[-3000:]}" for name, path in logs.items())

    probe = Probe(domain)
    with closed_first(probe):
        commands = probe.record(Float64MultiArray, "joint_pwm_cmd", reliable(5000))
        joint_states = probe.record(JointState, "joint_states", reliable(5000))
        references = probe.publisher(JointTrajectory, "reference", latched())
        references.publish(setpoint(ARM_JOINTS, held))
        try:
            launch("controller")
            wait_until(lambda: commands.subscription.get_publisher_count() > 0, 30.0, "the controller", details)
            launch("plant")
            wait_until(lambda: len(commands) > 300, 60.0, "the arm under way", details)
            references.publish(setpoint(ARM_JOINTS, [0.0, 3.4, 0.0, 0.0]))
            wait_until(lambda: processes["plant"].poll() is not None, 90.0, "the lock-step run's end", details)
            assert processes["plant"].returncode == 0, details()
        finally:
            for process in processes.values():
                if process.poll() is None:
                    process.send_signal(2)
                    try:
                        process.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        process.kill()
                        process.wait()
    log = logs["controller"].read_text()
    assert "reference refused, keeping the previous one" in log and "outside the joint limits" in log, details()
    pwm = np.array([list(m.data) for m in commands.messages()])
    shoulder = pwm[len(pwm) // 2:, 1]  # the second half: long after the bad setpoint was sent
    assert len(pwm) > 1000 and np.mean(np.abs(shoulder) >= 0.99) < 0.01, (np.abs(shoulder).max(), details())
    shoulder_position = np.array([m.position[1] for m in joint_states.messages()])
    assert len(shoulder_position) > 1000 and np.abs(shoulder_position[len(shoulder_position) // 2:] - 0.3).max() < 0.2
    plant_log = logs["plant"].read_text()
    assert "Traceback" not in plant_log and "Traceback" not in log
