"""The whole 4-DOF arm through the nodes over real DDS: the plant's MuJoCo twin (`model:=qarm4`),
the controller's coupled URDF model (`model:=urdf`) and the reference node in lock-step; the arm
plant alone in real time (per-joint commands, zero torque without them); its refusal of a bad
arm_config.

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

from __future__ import annotations

import math
import subprocess
import time

import numpy as np
import pytest
import yaml

from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.state_layout import SAMPLE_DIMENSION
from rbf_controller.paths import config_file
from rbf_controller.study.node_trials import executable, ros_environment, stop
from sim_plant.arm import ArmConfig

from ros_helpers import domains_of

DOMAIN = domains_of(__file__)
ARM_JOINTS = ["base_joint", "shoulder_joint", "arm_joint", "wrist_joint"]
QARM_JOINTS = [*ARM_JOINTS, "gripper_joint"]  # as the QArm driver publishes them
DURATION = 4.0  # [s] simulated
AMPLITUDE = 0.3  # [rad], inside every joint's limits (the narrowest: shoulder ±85° = ±1.48 rad)
PERIOD = 2.0  # [s]
START_DELAY = 0.2  # [s] at the offset (the home position) before the wave starts
SETTLED = 1.0  # [s] the RMS error counts from here on
# [rad] per joint. Measured here (config/qarm4.yaml's controller): base 1.10°, shoulder 0.14°, elbow 1.25°, wrist 0.91°.
RMS_BOUND = math.radians(3.0)
PWM_LIMIT = 1.0  # the controller's default pwm_limit

def trial_parameters() -> dict:
    """One section per node, as node_trials writes a lock-step trial (without the recorder). The
    controller is config/qarm4.yaml's (its torque per PWM, armature and gains for the twin)."""
    controller = ControllerConfig.from_params_file(config_file("qarm4.yaml"))
    return {
        # joint_states has two subscribers: the controller and the test's watcher.
        "plant": {"ros__parameters": {"model": "qarm4", "lockstep": True, "duration": DURATION,
                                      "expected_state_subscribers": 2}},
        "controller": {"ros__parameters": {**controller.as_parameters(), "use_sim_time": True,
                                           "pwm_limit": PWM_LIMIT}},
        "reference": {"ros__parameters": {"shape": "sine", "amplitude": AMPLITUDE, "period": PERIOD, "offset": 0.0,
                                          "start_delay": START_DELAY, "joints": list(ARM_JOINTS), "mode": "trajectory",
                                          "duration": DURATION, "sample_period": 0.002}},
    }

def state_rows(message) -> list[dict[str, np.ndarray]]:
    """controller_state as one {field: values per joint (n,)} per step, by the layout's labels."""
    dims = list(message.layout.dim)
    batched = dims[0].label == SAMPLE_DIMENSION
    samples = dims[0].size if batched else 1
    joints, fields = (dims[1], dims[2]) if batched else (dims[0], dims[1])
    data = np.asarray(message.data[message.layout.data_offset:], dtype=float)
    block = data[:samples * joints.stride].reshape(samples, joints.size, fields.size)
    names = fields.label.split(",")
    assert joints.label.split(",") == ARM_JOINTS
    return [{name: block[b, :, j] for j, name in enumerate(names)} for b in range(samples)]

class Watcher:
    """The test's node in `domain`: records controller_state and joint_states."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray


        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("arm_watcher", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.rows: list[dict] = []
        self.subscription = self.node.create_subscription(
            Float64MultiArray, "controller_state", lambda m: self.rows.extend(state_rows(m)), 10_000)
        self.joint_states: list = []
        self.node.create_subscription(JointState, "joint_states", self.joint_states.append, 10_000)
        self.commands = None  # joint_pwm_cmd, made by `command_publisher` (a lock-step plant counts it)

    def command_publisher(self):
        from std_msgs.msg import Float64MultiArray

        self.commands = self.node.create_publisher(Float64MultiArray, "joint_pwm_cmd", 10)
        return self.commands

    def command(self, pwm) -> None:
        from std_msgs.msg import Float64MultiArray

        self.commands.publish(Float64MultiArray(data=[float(v) for v in pwm]))

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not condition() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)
        return bool(condition())

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

def test_the_whole_arm_tracks_a_sine_on_every_joint_in_lock_step(tmp_path):
    domain = DOMAIN[0]
    params_file = tmp_path / "arm.yaml"
    params_file.write_text(yaml.safe_dump(trial_parameters(), sort_keys=False))
    env = ros_environment(domain)
    started = time.perf_counter()
    watcher = Watcher(domain)
    processes, logs = {}, {}

    def launch(name):
        logs[name] = tmp_path / f"{name}.log"
        processes[name] = subprocess.Popen([executable(name), "--ros-args", "--params-file", str(params_file)],
                                           stdout=open(logs[name], "w"), stderr=subprocess.STDOUT, env=env)

    def details() -> str:
        return "\n".join(f"--- {name} ---\n{path.read_text()[-3000:]}" for name, path in logs.items())

    try:
        launch("reference")
        launch("controller")
        # The plant starts the loop once the controller listens: the watcher must hear the
        # controller before, or it would miss the first steps.
        assert watcher.spin_until(lambda: watcher.subscription.get_publisher_count() > 0, 30.0), details()
        launch("plant")
        plant = processes["plant"]
        assert watcher.spin_until(lambda: plant.poll() is not None, 60.0), details()
        assert plant.returncode == 0, details()
        samples = int(round(DURATION / 0.002))
        watcher.spin_until(lambda: len(watcher.rows) >= samples - 1, 5.0)
        for name in ("controller", "reference"):
            assert stop(processes[name]) == 0, details()
    finally:
        # The watcher's participant is deleted before its peers are killed: deleted just after
        # a peer died mid-write, it can crash in Fast DDS's shared memory (ros_helpers.Probe).
        watcher.close()
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.wait()
    wall = time.perf_counter() - started

    rows = watcher.rows
    assert len(rows) >= samples - 1, f"{len(rows)} controller states of {samples}\n{details()}"
    stamp = np.array([row["stamp"][0] for row in rows])
    error = np.array([row["error"] for row in rows])  # (steps, 4) [rad]
    pwm = np.array([row["pwm"] for row in rows])
    reference = np.array([row["reference"] for row in rows])
    assert np.all(np.diff(stamp) > 0) and stamp[-1] > DURATION - 0.1
    assert np.ptp(reference, axis=0).min() > 1.9 * AMPLITUDE  # every joint was asked to move
    assert np.all(np.isfinite(pwm)) and np.abs(pwm).max() <= PWM_LIMIT
    rms = np.sqrt(np.mean(error[stamp >= SETTLED] ** 2, axis=0))
    print(f"RMS error after {SETTLED:g} s [deg]: "
          + ", ".join(f"{j} {math.degrees(e):.3f}" for j, e in zip(ARM_JOINTS, rms))
          + f"; max |PWM| {np.abs(pwm).max(axis=0).round(3).tolist()}; wall {wall:.1f} s")
    assert np.all(rms < RMS_BOUND), (np.degrees(rms), details())
    # The driver's message: five names, the gripper at 0, the four joints as the controller read them.
    last = watcher.joint_states[-1]
    assert list(last.name) == QARM_JOINTS
    assert last.position[4] == last.velocity[4] == last.effort[4] == 0.0
    by_stamp = {row["stamp"][0]: row["position"] for row in rows}
    stamp_of = last.header.stamp.sec + 1e-9 * last.header.stamp.nanosec
    matched = [t for t in by_stamp if abs(t - stamp_of) < 1e-6]
    assert matched and np.array_equal(np.array(last.position[:4]), by_stamp[matched[0]])

@pytest.mark.parametrize("damping", ["-1.0"])
def test_the_arm_plant_refuses_a_bad_arm_config_with_one_line(tmp_path, damping):
    shipped = (config_file("qarm4.yaml")).read_text()
    bad = tmp_path / "qarm4.yaml"
    bad.write_text(shipped.replace("damping: [1.79,", f"damping: [{damping},", 1))
    assert bad.read_text() != shipped
    for arm_config, message in [(bad, "damping"), (tmp_path / "missing.yaml", "cannot read parameter file")]:
        result = subprocess.run([executable("plant"), "--ros-args", "-p", "model:=qarm4",
                                 "-p", f"arm_config:={arm_config}"], capture_output=True, text=True, timeout=60,
                                env=ros_environment(DOMAIN[1]))
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0] and str(arm_config) in lines[0], result.stderr

def test_the_arm_plant_in_real_time_applies_each_joint_s_command_and_stops_without_one(tmp_path):
    """Real time, the test as the controller: each joint's effort is its own PWM times its torque
    per PWM; a command of the wrong length and commands that stop give zero torque on every joint."""
    domain = DOMAIN[1]
    timeout = 0.05  # [s] command_timeout
    arm = ArmConfig.from_params_file(config_file("qarm4.yaml"))
    watcher = Watcher(domain)
    commands = watcher.command_publisher()
    log = tmp_path / "plant.log"
    plant = subprocess.Popen([executable("plant"), "--ros-args", "-p", "model:=qarm4", "-p",
                              f"command_timeout:={timeout}"], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                             env=ros_environment(domain))

    def efforts_for(seconds: float, pwm=None) -> np.ndarray:
        """The efforts of the four joints published over `seconds`, commanding `pwm` (None: nothing)."""
        first = len(watcher.joint_states)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if pwm is not None:
                watcher.command(pwm)
            watcher.executor.spin_once(timeout_sec=0.005)
        return np.array([list(m.effort[:4]) for m in watcher.joint_states[first:]])

    pwm = np.array([0.1, 0.3, -0.2, 0.05])
    try:
        assert watcher.spin_until(lambda: commands.get_subscription_count() > 0
                                  and len(watcher.joint_states) > 10, 30.0), log.read_text()
        held = efforts_for(0.5, pwm)
        invalid = efforts_for(0.3, pwm[:3])  # three values for four command joints
        resumed = efforts_for(0.3, pwm)
        silent = efforts_for(timeout + 0.2)
    finally:
        watcher.close()  # before the plant is killed (see above)
        plant.kill()
        plant.wait()
    expected = np.array(arm.torque_per_pwm) * pwm
    for name, efforts in [("held", held), ("resumed", resumed)]:
        assert len(efforts) > 50, name
        np.testing.assert_allclose(efforts[-10:], np.tile(expected, (10, 1)), rtol=1e-12, err_msg=name)
    assert len(invalid) > 50 and np.all(invalid[-50:] == 0.0)
    # Zero torque at most command_timeout after the last command (the effort shows it a period later).
    assert len(silent) > 50 and np.all(silent[-30:] == 0.0) and np.any(silent[:5] != 0.0)
