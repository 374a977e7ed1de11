"""The nodes over real DDS: they add nothing to the core, and refuse bad parameters with a reason.

ROS domains: this file's row of ros_helpers.DOMAINS.
"""

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rbf_controller.bags.reader import read_controller_state
from rbf_controller.study.node_trials import run_trial
from rbf_controller.study.closed_loop import simulate
from rbf_controller.study.config import StudyConfig

from conftest import CONFIG
from ros_helpers import domains_of, ros_env

BIN = Path(sys.executable).parent
DOMAIN = domains_of(__file__)


@pytest.mark.parametrize("kernel, reference", [("gaussian", "square"), ("imq", "sine")])
def test_a_lock_step_trial_through_the_nodes_equals_the_offline_trial(tmp_path, kernel, reference):
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset([kernel], [reference], duration=3.0)
    trial = study.trials()[0]
    result = run_trial(study, trial, tmp_path, domain_id=DOMAIN[0] if kernel == "gaussian" else DOMAIN[1])
    recorded = read_controller_state(result.bag)
    offline = simulate([trial], study.plant, study.samples)[0]
    assert len(recorded) == study.samples
    np.testing.assert_allclose(recorded["stamp"], offline.time, atol=1e-12)
    for field in ("error", "combined_error", "disturbance_estimate", "weight_norm", "pwm", "position"):
        np.testing.assert_allclose(recorded[field], getattr(offline, field), rtol=0, atol=1e-12, err_msg=field)
    assert np.abs(offline.weight_norm).max() > 0  # the estimator did adapt: the comparison means something


def test_a_lock_step_trial_at_200_hz_without_velocity_equals_the_offline_trial(tmp_path):
    """The QArm driver's rate and a position-only driver: the controller adapts over the stamps'
    5 ms and estimates the velocity, exactly as the offline study does at 200 Hz with the same
    estimator."""
    import dataclasses

    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(["imq"], ["triangle"], duration=3.0)
    study = dataclasses.replace(study, controller=dataclasses.replace(study.controller, rate_hz=200.0),
                                plant=dataclasses.replace(study.plant, sample_period=0.005))
    trial = study.trials()[0]
    result = run_trial(study, trial, tmp_path, domain_id=DOMAIN[6], overrides={"plant": {"publish_velocity": False}})
    recorded = read_controller_state(result.bag)
    offline = simulate([trial], study.plant, study.samples, velocity_cutoff_hz=50.0)[0]
    assert len(recorded) == study.samples == 600
    np.testing.assert_allclose(recorded["stamp"], offline.time, atol=1e-12)
    for field in ("velocity", "error", "combined_error", "weight_norm", "pwm", "position"):
        np.testing.assert_allclose(recorded[field], getattr(offline, field), rtol=0, atol=1e-12, err_msg=field)
    assert np.abs(offline.velocity).max() > 0.1 and np.abs(offline.weight_norm).max() > 0
    log = (tmp_path / "logs" / f"{trial.name}.controller.log").read_text()
    assert "velocity estimated from joint_states positions" in log
    assert "joint_states arrive at 200.0 Hz" in log


def _start_refusal(executable, *arguments, domain_id=DOMAIN[2]):
    return subprocess.run([str(BIN / executable), "--ros-args", *arguments], capture_output=True, text=True,
                          timeout=60, env=ros_env(domain_id))


@pytest.mark.parametrize("arguments, message", [
    (["-p", "kernel:=cauchy"], "kernel = 'cauchy' is not valid; allowed: gaussian, laplacian, imq, none"),
    (["-p", "lambda:=-30.0"], "lambda = -30 is out of range; allowed: [0.1, 10000]"),
    (["-p", "pwm_limit:=1.5"], "pwm_limit = 1.5 is out of range; allowed: [0.01, 1]"),
    # (rcl's parser reads a subnormal such as 5e-324 as a string: 1e-300 stands for it here)
    (["-p", "pwm_limit:=1e-300"], "pwm_limit = 1e-300 is out of range; allowed: [0.01, 1]"),
    (["-p", "nominal.mass:=1e-300"], "nominal.mass = 1e-300 is out of range; allowed: [0.001, 1000]"),
    (["-p", "neurons:=1"], "neurons = 1 is out of range; allowed: integers [2, 1000]"),
    (["-p", "trigger:=sometimes"], "trigger = 'sometimes' is not valid"),
    (["-p", "kernel:=3"], "kernel"),
    (["-p", "model:=urdf", "-p", "joints:=[elbow_joint]"],
     "qarm.urdf: no joint 'elbow_joint'; its joints: base_joint (revolute), shoulder_joint (revolute)"),
    (["-p", "model:=urdf", "-p", "urdf:=/nonexistent/arm.urdf"], "/nonexistent/arm.urdf: no such file"),
])
def test_the_controller_refuses_to_start_with_a_bad_parameter(arguments, message):
    result = _start_refusal("controller", *arguments)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_the_plant_refuses_to_start_with_a_bad_parameter():
    result = _start_refusal("plant", "-p", "coulomb_friction:=-1.0", domain_id=DOMAIN[3])
    assert result.returncode == 2 and "coulomb_friction = -1 is out of range" in result.stderr


def test_the_reference_node_gives_each_joint_its_own_phase_lagged_wave():
    """Two joints a quarter period apart from `-p phase_lags:=[0.0,0.25]`: the latched trajectory
    is each joint's wave from core.trajectories.phase_lagged, sampled every sample_period."""
    import rclpy
    from trajectory_msgs.msg import JointTrajectory

    from rbf_controller.core.trajectories import ReferenceConfig, phase_lagged, sample
    from rbf_controller.ros.common import LATCHED

    domain_id = DOMAIN[7]
    joints = ["shoulder_joint", "arm_joint"]
    process = subprocess.Popen([str(BIN / "reference"), "--ros-args", "-p", f"joints:=[{','.join(joints)}]",
                                "-p", "phase_lags:=[0.0,0.25]", "-p", "shape:=triangle", "-p", "duration:=12.0"],
                               env=ros_env(domain_id), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    received = []
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node("test_reference_listener", context=context)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        executor.add_node(node)
        node.create_subscription(JointTrajectory, "reference", received.append, LATCHED)
        deadline = time.monotonic() + 30.0
        while not received and time.monotonic() < deadline and process.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
        process.terminate()
        output = process.communicate(timeout=20)[0]
    assert process.returncode == 0 and received, output
    assert "phase lags 0, 0.25 periods" in output
    message = received[0]
    assert list(message.joint_names) == joints and len(message.points) == 6000
    times = np.arange(6000) * 0.002
    assert [p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec for p in message.points] == \
        np.round(times * 1e9).astype(np.int64).tolist()
    received_waves = [np.array([getattr(p, field) for p in message.points]) for field in
                      ("positions", "velocities", "accelerations")]  # each (samples, joints)
    waves = phase_lagged(ReferenceConfig("triangle", amplitude=0.35, period=10.0, start_delay=1.0), [0.0, 0.25])
    for joint, wave in enumerate(waves):
        for values, expected in zip(received_waves, sample(wave, times)):
            np.testing.assert_array_equal(values[:, joint], expected)
    position = received_waves[0]
    assert (position[times < 3.5, 1] == 0.0).all() and position[times < 3.5, 0].max() > 0.3  # a quarter period


@pytest.mark.parametrize("arguments, message", [
    (["-p", "phase_lags:=[0.25]"], "phase_lags has 1 entries but joints has 2; give one lag per joint"),
    (["-p", "phase_lags:=[0.0,1.0]"], "phase_lags[1] = 1 is out of range; allowed: [0, 1)"),
    (["-p", "phase_lags:=[0,1]"], "phase_lags must be a list of reals with decimal points, e.g. phase_lags:=[0.0,"),
])
def test_the_reference_node_refuses_bad_phase_lags_in_one_line(arguments, message):
    result = _start_refusal("reference", "-p", "joints:=[shoulder_joint,arm_joint]", *arguments, domain_id=DOMAIN[8])
    assert result.returncode == 2, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("reference: refusing to start: ") and message in line


@pytest.mark.parametrize("arguments, message", [
    (["-p", "joints:=[shoulder_joint,shoulder_joint]"], "joints = ['shoulder_joint', 'shoulder_joint'] must be "
                                                        "distinct, non-empty names"),
    (["-p", "joints:=['']"], "joints = [''] must be distinct, non-empty names"),
    (["-p", "amplitude:=1e300"], "amplitude = 1e+300 is out of range; allowed: (0, 1000]"),
    (["-p", "offset:=1e308"], "offset = 1e+308 is out of range; allowed: [-1000, 1000]"),
    (["-p", "sample_period:=1e300"], "sample_period = 1e+300 is out of range; allowed: [0.0001, 1000]"),
    (["-p", "amplitude:=999.0", "-p", "offset:=2.0"], "the controller would refuse this reference (out_of_range)"),
    (["-p", "mode:=stream", "-p", "amplitude:=999.0", "-p", "offset:=2.0"],
     "the controller would refuse this reference (out_of_range)"),
    (["-p", "mode:=stream", "-p", "amplitude:=100.0", "-p", "period:=0.01"],  # 62,832 rad/s
     "the controller would refuse this reference (out_of_range)"),
    (["-p", "duration:=0.0001", "-p", "sample_period:=1.0"], "rounds to 0 points; a trajectory needs at least one"),
    # Sizes: an OverflowError and two ArrayMemoryErrors (3.6 and 451 TiB) had ended in tracebacks.
    (["-p", "period:=1e-300"], "period = 1e-300 is out of range; allowed: [0.001, 1e+06]"),
    (["-p", "duration:=1e9"], "duration = 1e+09 is out of range; allowed: (0, 1e+06]"),
    (["-p", "sample_period:=1e-12"], "sample_period = 1e-12 is out of range; allowed: [0.0001, 1000]"),
    (["-p", "duration:=1e6"], "= 5e+08 points, more than the 2,000,000 a trajectory may have"),
])
def test_the_reference_node_refuses_in_one_line_what_the_controller_would_refuse(arguments, message):
    result = _start_refusal("reference", *arguments, domain_id=DOMAIN[8])
    assert result.returncode == 2, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("reference: refusing to start: ") and message in line


@pytest.fixture
def running_controller():
    """A controller process and a test node that feeds it a reference and joint states."""
    import rclpy
    from rclpy.parameter_client import AsyncParameterClient
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from rbf_controller.ros.common import LATCHED

    domain_id = DOMAIN[4]
    process = subprocess.Popen([str(BIN / "controller")], env=ros_env(domain_id),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = rclpy.create_node("test_driver", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    states = []
    node.create_subscription(Float64MultiArray, "controller_state", lambda m: states.append(list(m.data)), 100)
    state_pub = node.create_publisher(JointState, "joint_states", 10)
    reference_pub = node.create_publisher(JointTrajectory, "reference", LATCHED)
    reference_pub.publish(JointTrajectory(joint_names=["shoulder_joint"],
                                          points=[JointTrajectoryPoint(positions=[0.2])]))
    client = AsyncParameterClient(node, "controller")

    class Driver:
        stamp = 0

        def spin_until(self, condition, timeout=10.0):
            deadline = time.monotonic() + timeout
            while not condition() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
            return condition()

        def send_state(self, position=0.0):
            self.stamp += 2_000_000
            message = JointState(name=["shoulder_joint"], position=[position], velocity=[0.0], effort=[0.0])
            message.header.stamp.sec, message.header.stamp.nanosec = divmod(self.stamp, 1_000_000_000)
            state_pub.publish(message)

        def step(self, position=0.0):
            """One JointState; returns the controller_state row it produced."""
            count = len(states)
            self.send_state(position)
            assert self.spin_until(lambda: len(states) > count, 5.0), "no controller_state"
            return dict(zip(FIELDS, states[-1]))

        def set(self, **values):
            future = client.set_parameters([rclpy.parameter.Parameter(k, value=v) for k, v in values.items()])
            assert self.spin_until(future.done, 10.0)
            return future.result().results

        def get(self, name):
            future = client.get_parameters([name])
            assert self.spin_until(future.done, 10.0)
            return rclpy.parameter.parameter_value_to_python(future.result().values[0])

    from rbf_controller.core.state_layout import STATE_FIELDS as FIELDS

    driver = Driver()
    driver.states = states
    try:
        assert client.wait_for_services(timeout_sec=20.0)
        assert driver.spin_until(lambda: state_pub.get_subscription_count() > 0 and
                                 reference_pub.get_subscription_count() > 0, 20.0)
        driver.spin_until(lambda: False, 0.5)  # let the latched reference arrive
        yield driver
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        process.terminate()
        output = process.communicate(timeout=20)[0]
        assert process.returncode == 0, output


def test_a_bad_change_at_run_time_is_refused_and_changes_nothing(running_controller):
    driver = running_controller
    before = [driver.step() for _ in range(20)][-1]
    for change, reason in [({"kernel": "cauchy"}, "kernel = 'cauchy' is not valid"),
                           ({"lambda": -1.0}, "lambda = -1 is out of range"),
                           ({"mu": 0.0}, "mu = 0 is out of range"),
                           ({"eta": float("nan")}, "eta = nan is not finite"),
                           # positive, but no joint's (they had been accepted)
                           ({"pwm_limit": 5e-324}, "pwm_limit = 4.94066e-324 is out of range"),
                           ({"nominal.mass": 1e-300}, "nominal.mass = 1e-300 is out of range")]:
        (result,) = driver.set(**change)
        assert not result.successful and reason in result.reason
    (result,) = driver.set(rate_hz=100.0)  # read-only
    assert not result.successful
    assert driver.get("kernel") == "gaussian" and driver.get("lambda") == 30.0
    assert driver.get("pwm_limit") == 1.0 and driver.get("nominal.mass") == 5.0
    after = driver.step()
    assert after["weight_norm"] > before["weight_norm"] > 0  # still adapting, with the old kernel


def test_safety_limits_may_only_be_lowered_while_running(running_controller):
    driver = running_controller
    assert abs(driver.step(position=-1.0)["pwm"]) == 1.0  # a large error saturates at the start-up limit
    (result,) = driver.set(pwm_limit=0.3)
    assert result.successful, result.reason
    assert abs(driver.step(position=-1.0)["pwm"]) == 0.3
    for change in ({"pwm_limit": 0.6}, {"pwm_limit": 1.0}, {"max_position": 4.0}, {"max_velocity": 50.0}):
        (result,) = driver.set(**change)
        assert not result.successful and "may only be lowered while running" in result.reason, (change, result.reason)
    assert driver.get("pwm_limit") == 0.3
    assert abs(driver.step(position=-1.0)["pwm"]) == 0.3
    # A bound lowered below the active reference (0.2 rad) drops it: no more control steps.
    (result,) = driver.set(max_position=0.1)
    assert result.successful, result.reason
    count = len(driver.states)
    driver.send_state(position=0.0)
    driver.spin_until(lambda: False, 0.3)
    assert len(driver.states) == count, "a step ran with a reference outside the lowered max_position"


def test_a_kernel_change_takes_effect_at_the_next_step_and_resets_the_weights(running_controller):
    driver = running_controller
    learned = [driver.step() for _ in range(50)][-1]
    assert learned["weight_norm"] > 0 and learned["disturbance_estimate"] != 0
    (result,) = driver.set(kernel="none")
    assert result.successful
    first = driver.step()
    assert first["disturbance_estimate"] == 0.0 and first["weight_norm"] == 0.0
    assert all(r.successful for r in driver.set(kernel="imq", eta=20.0))
    first = driver.step()
    # weights start from zero with the new kernel, then adapt with the new gain
    assert first["disturbance_estimate"] == 0.0 and 0.0 < first["weight_norm"]
    (result,) = driver.set(mu=1e-3)  # a smaller bound scales the weights into it, keeps them
    assert result.successful
    assert 0.0 < driver.step()["weight_norm"] <= 1e-3


def test_a_real_time_trial_runs_the_whole_trial_and_tracks_like_the_offline_one(tmp_path):
    study = StudyConfig.from_file(CONFIG / "study.yaml").subset(["gaussian"], ["sine"], duration=3.0)
    trial = study.trials()[0]
    result = run_trial(study, trial, tmp_path, domain_id=DOMAIN[5], realtime=True)
    recorded = read_controller_state(result.bag)
    # States are stamped with their sample time, so a span of the whole duration means the
    # controller answered the first sample (the plant waited for it: nothing lost to discovery)
    # and the last, even if a stalled machine made the plant skip samples in between.
    span = recorded["stamp"][-1] - recorded["stamp"][0]
    assert span == pytest.approx(study.duration, abs=0.01)
    # Every sample was answered, or counted by the plant as lost to a late wake-up, or by the
    # controller as refused (e.g. stale after a stall of the machine) or skipped (a newer one
    # was already waiting).
    plant_log = (tmp_path / "logs" / f"{trial.name}.plant.log").read_text()
    lost = int(re.search(r"(\d+) lost to late wake-ups", plant_log).group(1))
    summary = re.search(r"summary: (.*)", (tmp_path / "logs" / f"{trial.name}.controller.log").read_text()).group(1)
    counts = {key: int(value) for key, value in (item.rsplit(" ", 1) for item in summary.split(", ") if item)}
    unanswered = counts.get("skipped_states", 0) + sum(v for k, v in counts.items() if k.startswith("rejected_state"))
    assert counts["steps"] == len(recorded), summary
    # The state subscription is best effort on the wall clock: a sample lost on the way shows as a
    # gap in the publication sequence numbers (skipped_states), except the very last one.
    unaccounted = study.samples + 1 - (len(recorded) + lost + unanswered)
    assert 0 <= unaccounted <= 1, (summary, plant_log)
    # Until the first lost sample the run is the offline one, up to commands that came a sample
    # late: wall-clock timing moves the numbers a little, not the behaviour. (After a stall the
    # joint has moved on without control, as a real one would, and the runs part.)
    gaps = np.flatnonzero(np.diff(recorded["stamp"]) > 1.5 * trial.controller.dt)
    until = int(gaps[0]) + 1 if gaps.size else len(recorded)
    offline = simulate([trial], study.plant, study.samples)[0]
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
    print(f"real time: {len(recorded)} samples, {lost} lost; RMS error over the first {until}: "
          f"{rms(recorded['error'][:until]):.3g} rad, offline {rms(offline.error[:until]):.3g} rad")
    assert rms(recorded["error"][:until]) == pytest.approx(rms(offline.error[:until]), rel=0.2, abs=1e-9)


def test_seven_changes_one_at_a_time_are_all_applied_in_order_and_the_commands_are_the_new_gains(running_controller):
    """Issue 21's scenario, stepped by the test: seven separate set_parameters calls (lambda, eta,
    mu, gamma, s_scale, torque_per_pwm, pwm_limit; on the arm they had stalled the loop). Each is
    accepted; the step after each commands exactly what an offline controller given the same
    changes in the same order commands (never PWM 0); seven more in a row with no step between
    them take effect together at the next step. A change that leaves the model's fields as they
    were keeps the running model, and one of them (nominal.mass) builds a new one: the offline
    controller builds its own every time, so both are checked."""
    from rbf_controller.core.config import ControllerConfig, build_controller, carried_weights

    driver = running_controller
    config = ControllerConfig()  # the fixture's controller runs on the defaults
    core = build_controller([config])
    weights = core.estimator.initial_weights()
    position, reference = 0.17, 0.2  # [rad] the fixture's latched reference is 0.2 rad

    def offline_step() -> float:
        nonlocal weights
        weights, out = core.step(weights, np.array([position]), np.zeros(1), np.array([reference]), np.zeros(1),
                                 np.zeros(1), config.dt)
        return float(out.pwm[0])

    def offline_change(name, value) -> None:
        nonlocal config, core, weights
        new = ControllerConfig.from_parameters({name: value}, config)
        core = build_controller([new])
        weights = carried_weights(weights, config, new, core.estimator)
        config = new

    def check_step() -> None:
        row, expected = driver.step(position=position), offline_step()
        assert 0.0 < abs(expected) < config.pwm_limit[0], expected  # a command the gains shape, not the limit
        assert row["pwm"] == pytest.approx(expected, rel=1e-9, abs=1e-12), (row, expected)

    for _ in range(20):
        check_step()
    first = {"lambda": 35.0, "eta": 12.0, "mu": 80.0, "gamma": 1.2, "s_scale": 1.1, "torque_per_pwm": 36.0,
             "pwm_limit": 0.9}
    for name, value in first.items():  # one call each, one step after each
        (result,) = driver.set(**{name: value})
        assert result.successful, (name, result.reason)
        offline_change(name, value)
        check_step()
    second = {"lambda": 25.0, "eta": 8.0, "mu": 120.0, "gamma": 0.9, "s_scale": 0.8, "torque_per_pwm": 44.0,
              "pwm_limit": 0.8}
    for name, value in second.items():  # seven calls in a row, no step between them
        (result,) = driver.set(**{name: value})
        assert result.successful, (name, result.reason)
        offline_change(name, value)
    assert [driver.get(name) for name in second] == list(second.values())
    for _ in range(5):
        check_step()
    # A change of the model's own fields builds a new model: the commands follow it too.
    (result,) = driver.set(**{"nominal.mass": 6.0})
    assert result.successful, result.reason
    offline_change("nominal.mass", 6.0)
    for _ in range(3):
        check_step()
    assert abs(driver.step(position=-1.0)["pwm"]) == 0.8  # the last pwm_limit holds


def test_the_controller_refuses_a_params_file_with_yaml_aliases_in_one_line(tmp_path):
    """rcl parses --params-file itself and will not take YAML aliases (a billion laughs); the
    node says so in one line of its own with exit 2, as for a bad value (it had been an RCLError
    traceback, exit 1). rcl's own log line comes before it."""
    from helpers import billion_laughs

    laughs = billion_laughs(tmp_path / "laughs.yaml", "controller:\n  ros__parameters:\n", indent="    ")
    result = _start_refusal("controller", "--params-file", str(laughs))
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    ours = [line for line in result.stderr.splitlines() if line.startswith("controller: ")]
    assert len(ours) == 1 and "refusing to start" in ours[0] and str(laughs) in ours[0] \
        and "aliasing" in ours[0], result.stderr
