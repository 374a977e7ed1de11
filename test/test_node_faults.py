"""Fault behaviour of the `controller` and `plant` nodes, over real DDS.

Each test starts the node(s) under test as subprocesses (the executables of the venv) in its own
ROS_DOMAIN_ID (one per test, inside this file's row of ros_helpers.DOMAINS) with discovery kept on this machine, and drives and observes
them from the test process through a `Probe` node in its own rclpy context (test/ros_helpers.py).

The per-message tests (invalid joint states, extra joints, refused references) start the
controller with `state_timeout:=5.0`, so that its watchdog (tested on its own, with the default
10 ms, in test_controller_commands_zero_when_joint_states_stop) does not add PWM 0 messages of
its own: every JointState sent is then answered by exactly one command, which the test checks.
Commands of valid steps are compared with what the pure core computes from the same valid
inputs, starting from the same initial weights: equality shows both that the step is the normal
one and that the refused messages left the weights untouched.

Timing assertions are orders of magnitude above the documented figures (the machine is shared);
the measured figures are printed (pytest -s shows them).
"""

from __future__ import annotations

import math
import signal
import statistics
import time

import numpy as np
import pytest

from ros_helpers import (QARM_JOINTS, NodeProcess, Probe, all_finite, closed_first, counter, describe, joint_state,
                         key_values, latched, setpoint, values, wait_for_status, wait_matched, wait_until)

JOINT = "shoulder_joint"
SETPOINT = 0.2  # [rad] the reference of the controller tests
CONTROLLER_STATUS = "rbf controller"  # part of the name of the controller's DiagnosticStatus
PLANT_STATUS = "simulated joint"
ISOLATED = ["state_timeout:=5.0"]  # the watchdog out of the way of the per-message tests


def ros_types():
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory

    return JointState, JointTrajectory, Float64MultiArray, DiagnosticArray


class CoreReplay:
    """What the controller should command: the pure core with default parameters, fed the valid
    joint states only, from the initial weights."""

    def __init__(self) -> None:
        from rbf_controller.core.config import ControllerConfig, build_controller

        self.core = build_controller([ControllerConfig()])
        self.weights = self.core.estimator.initial_weights()
        self.steps = 0

    def step(self, q: float, q_dot: float, reference: float = SETPOINT, dt: float = 0.002) -> float:
        """dt: the interval between this JointState's stamp and the previous decodable one's [s]."""
        zero = np.zeros(1)
        self.weights, out = self.core.step(self.weights, np.array([q]), np.array([q_dot]), np.array([reference]),
                                           zero, zero, dt)
        self.steps += 1
        return float(out.pwm[0])


def state_fields(message) -> dict[str, float]:
    """controller_state of a one-joint controller as {field name: value} (layout dim[1].label)."""
    names = message.layout.dim[1].label.split(",")
    return dict(zip(names, list(message.data)))


class ControllerBench:
    """A controller subprocess, and a probe that sends it joint states and a reference and
    records its commands, its state and /diagnostics."""

    def __init__(self, domain: int, folder, parameters=()) -> None:
        JointState, JointTrajectory, Float64MultiArray, DiagnosticArray = ros_types()
        self.probe = Probe(domain)
        node = self.probe
        self.commands = node.record(Float64MultiArray, "joint_pwm_cmd")
        self.states = node.record(Float64MultiArray, "controller_state")
        self.diagnostics = node.record(DiagnosticArray, "/diagnostics")
        self.state_pub = node.publisher(JointState, "joint_states")
        self.reference_pub = node.publisher(JointTrajectory, "reference", latched())
        # Reliable, although the controller's default on the wall clock is best effort: these
        # tests send one JointState and wait for its one answer, and a best-effort sample sent
        # right after discovery can be lost (seen here about once in ten runs). Best effort has
        # its own tests (a best-effort driver, and the driver modes of test_driver_modes.py).
        self.controller = NodeProcess("controller", domain, folder, ["state_reliability:=reliable", *parameters])
        self.sent = 0
        self._stamp_ns = 1_000_000_000

    def close(self) -> None:
        try:
            self.probe.close()  # before its peers stop: see ros_helpers.Probe
        finally:
            self.controller.stop()

    def details(self) -> str:
        return describe(self.controller)

    def connect(self) -> None:
        wait_matched([self.state_pub, self.reference_pub, self.commands.subscription, self.states.subscription],
                     details=self.details)

    def next_stamp(self) -> int:
        self._stamp_ns += 2_000_000  # a new stamp for every JointState: no repeated-state answers
        return self._stamp_ns

    def state(self, names=QARM_JOINTS, positions=None, velocities=None, efforts=()):
        """A JointState with a new stamp; by default the QArm's five joints, shoulder at q = 0.19."""
        if positions is None:
            positions = [0.19 if n == JOINT else 0.0 for n in names]
        if velocities is None:
            velocities = [0.0 for _ in names]
        return joint_state(self.next_stamp(), names, positions, velocities, efforts)

    def publish_reference(self, message) -> None:
        self.reference_pub.publish(message)

    def exchange(self, message, valid: bool, timeout: float = 5.0) -> list[float]:
        """Send one JointState; return the one command that answers it (and, for a valid one,
        check that a controller_state came with it)."""
        commands, states = len(self.commands), len(self.states)
        self.state_pub.publish(message)
        self.sent += 1
        wait_until(lambda: len(self.commands) > commands, timeout, f"the command answering JointState "
                   f"#{self.sent}", self.details)
        if valid:
            wait_until(lambda: len(self.states) > states, timeout, "controller_state of a valid step", self.details)
        time.sleep(0.02)  # an extra answer, if the controller sent one, would arrive by now
        assert len(self.commands) == commands + 1, "one JointState must be answered by exactly one command"
        if not valid:
            assert len(self.states) == states, "a refused JointState must not produce a control step"
        return values(self.commands.messages()[-1])

    def last_state(self) -> dict[str, float]:
        return state_fields(self.states.messages()[-1])

    def prime(self, replay: CoreReplay, reference: float = SETPOINT) -> None:
        """Discovery, the reference, and a first valid step (answered once the reference is in)."""
        self.connect()
        self.publish_reference(setpoint([JOINT], [reference], [0.0], [0.0]))
        command = self.exchange(self.state(), valid=True, timeout=10.0)
        assert command == pytest.approx([replay.step(0.19, 0.0, reference)], rel=1e-9, abs=1e-12)

    def stop_with_sigint(self) -> None:
        self.controller.signal(signal.SIGINT)
        code = self.controller.wait()
        assert code == 0, f"controller exit code {code} on SIGINT\n{self.details()}"


@pytest.fixture
def bench_factory(tmp_path):
    benches = []

    def make(domain: int, parameters=()) -> ControllerBench:
        bench = ControllerBench(domain, tmp_path, parameters)
        benches.append(bench)
        return bench

    yield make
    for bench in benches:
        bench.close()


# -- 1. invalid joint states ---------------------------------------------------------------------------

INVALID_STATES = [
    # (reason counted, names, positions, velocities)
    ("missing_joint", ["base_joint", "arm_joint", "wrist_joint"], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ("length_mismatch", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0], [0.0] * 5),
    ("length_mismatch", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0, 0.0]),
    ("duplicate_joint", QARM_JOINTS + [JOINT], [0.0, 0.19, 0.0, 0.0, 0.0, 0.2], [0.0] * 6),
    ("non_finite", QARM_JOINTS, [0.0, math.nan, 0.0, 0.0, 0.0], [0.0] * 5),
    ("non_finite", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0, math.nan, 0.0, 0.0, 0.0]),
    ("non_finite", QARM_JOINTS, [0.0, math.inf, 0.0, 0.0, 0.0], [0.0] * 5),
    ("non_finite", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0, -math.inf, 0.0, 0.0, 0.0]),
    # Finite but no joint's: beyond max_position (3.5 rad) or max_velocity (20 rad/s). One such
    # value used to overflow s and leave the weights NaN, and every later command with them.
    ("out_of_range", QARM_JOINTS, [0.0, 1e307, 0.0, 0.0, 0.0], [0.0] * 5),
    ("out_of_range", QARM_JOINTS, [0.0, -1.7976931348623157e308, 0.0, 0.0, 0.0], [0.0] * 5),
    ("out_of_range", QARM_JOINTS, [0.0, 3.6, 0.0, 0.0, 0.0], [0.0] * 5),
    ("out_of_range", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0, 1e308, 0.0, 0.0, 0.0]),
    ("out_of_range", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0, -25.0, 0.0, 0.0, 0.0]),
    # (an optional fifth field: the efforts) 2 efforts for 5 names: which joint's are they?
    ("length_mismatch", QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0] * 5, [1.0, 2.0]),
]


def test_invalid_joint_states_give_pwm_zero_are_counted_and_leave_the_weights_untouched(bench_factory):
    bench = bench_factory(1, ISOLATED)
    replay = CoreReplay()
    bench.prime(replay)
    command = bench.exchange(bench.state(), valid=True)
    assert command == pytest.approx([replay.step(0.19, 0.0)], rel=1e-9, abs=1e-12)
    assert command[0] != 0.0

    for reason, names, positions, velocities, *efforts in INVALID_STATES:
        command = bench.exchange(bench.state(names, positions, velocities, *efforts), valid=False)
        assert command == [0.0], f"a JointState refused for {reason} must be answered by exactly PWM 0, got {command}"
    # Bytes that are no JointState at all (the controller decodes the serialized message itself):
    # cut in the middle of the arrays, only a CDR header, not CDR.
    from rclpy.serialization import serialize_message
    whole = bytes(serialize_message(bench.state()))
    malformed = [whole[:len(whole) - 20], b"\x00\x01\x00\x00", b"garbage!"]
    for payload in malformed:
        command = bench.exchange(payload, valid=False)
        assert command == [0.0], f"a malformed JointState must be answered by exactly PWM 0, got {command}"
    assert bench.controller.alive(), bench.details()

    expected = {f"rejected_state_{reason}": sum(1 for r, *_ in INVALID_STATES if r == reason)
                for reason, *_ in INVALID_STATES}
    expected["rejected_state_malformed"] = len(malformed)
    sent_all = time.monotonic()
    status = wait_for_status(
        bench.diagnostics, CONTROLLER_STATUS,
        lambda s: all(counter(s, k) == v for k, v in expected.items()), timeout=3.0,
        what=f"diagnostics counting {expected}", since=sent_all, details=bench.details)
    print(f"controller diagnostics after the invalid states: level {status.level!r}, {status.message!r}, "
          f"{key_values(status)}")
    from diagnostic_msgs.msg import DiagnosticStatus
    # The latest JointState was refused: no control now, and the status names why.
    assert status.level == DiagnosticStatus.ERROR and "malformed" in status.message, status.message
    assert counter(status, "steps") == replay.steps

    # A valid JointState again: the normal command, computed from weights the refusals did not move.
    # Its stamp is 4 ms after the last decodable one (the cut payload used up a stamp), and the
    # adaptation integrates over that measured interval.
    command = bench.exchange(bench.state(), valid=True)
    assert command == pytest.approx([replay.step(0.19, 0.0, dt=0.004)], rel=1e-9, abs=1e-12)
    assert command[0] != 0.0
    assert bench.last_state()["pwm"] == command[0]
    recovered = time.monotonic()
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, "steps") == replay.steps,
                             timeout=3.0, what="diagnostics after the valid state", since=recovered,
                             details=bench.details)
    assert status.level == DiagnosticStatus.WARN and "rejected" in status.message, status.message
    log = bench.controller.output()
    for reason in expected:
        assert f"refused ({reason.removeprefix('rejected_state_')})" in log, f"no log line for {reason}\n{log}"
    assert "control resumes" in log

    every = [v for m in bench.commands.messages() for v in values(m)]
    assert all_finite(every), f"a non-finite command went on the wire: {every}"
    assert all(-1.0 <= v <= 1.0 for v in every)
    assert len(bench.commands) == bench.sent
    bench.stop_with_sigint()


# -- 2. extra joints, NaN in a joint that is not controlled ------------------------------------------------

def test_extra_joints_and_nan_in_an_uncontrolled_joint_give_the_normal_command(bench_factory):
    bench = bench_factory(2, ISOLATED)
    replay = CoreReplay()
    bench.prime(replay)
    cases = [
        # the QArm driver's five joints, NaN/inf in joints that are not controlled, no effort at all
        ("nan in base_joint, inf in gripper_joint",
         QARM_JOINTS, [math.nan, 0.18, 0.3, -0.2, math.inf], [0.0, 0.05, math.nan, 0.0, -math.inf], ()),
        # another order: the joint is picked by name, not by index
        ("other order", ["gripper_joint", "wrist_joint", "shoulder_joint"], [math.nan, 1.0, 0.21], [0.0, 2.0, -0.1],
         (1.0, 2.0, 3.0)),
        ("only the controlled joint", [JOINT], [0.19], [0.02], ()),
        ("the five joints again", QARM_JOINTS, [0.0, 0.185, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [0.0] * 5),
    ]
    for label, names, positions, velocities, efforts in cases:
        i = names.index(JOINT)
        command = bench.exchange(bench.state(names, positions, velocities, efforts), valid=True)
        expected = replay.step(positions[i], velocities[i])
        print(f"{label}: PWM {command[0]:.6f} (core: {expected:.6f})")
        assert command == pytest.approx([expected], rel=1e-9, abs=1e-12), label
        assert command[0] != 0.0, label
        state = bench.last_state()
        assert (state["position"], state["velocity"]) == (positions[i], velocities[i]), label
    assert bench.controller.alive(), bench.details()
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, "steps") == replay.steps,
                             timeout=3.0, what=f"diagnostics with {replay.steps} steps", details=bench.details)
    assert not [k for k in key_values(status) if k.startswith("rejected")], key_values(status)
    bench.stop_with_sigint()


# -- 2b. a driver whose stamps jump, whose joint set changes, that sends no velocity ---------------------

def test_stamp_jumps_are_refused_once_and_control_resumes_with_the_next_good_state(bench_factory):
    bench = bench_factory(13, ISOLATED)
    replay = CoreReplay()
    bench.prime(replay)
    for label, jump_ns, reason in [("forward by 5 s", 5_000_000_000, "stamp_jump"),
                                   ("backwards by 10 s", -10_000_000_000, "stamp_backwards")]:
        bench._stamp_ns += jump_ns
        command = bench.exchange(bench.state(), valid=False)
        assert command == [0.0], f"a JointState whose stamp jumped {label} must be answered by PWM 0"
        # The jumped stamp is the new time base: the next sample, 2 ms later, is controlled again.
        command = bench.exchange(bench.state(), valid=True)
        assert command == pytest.approx([replay.step(0.19, 0.0)], rel=1e-9, abs=1e-12), label
        assert command[0] != 0.0
    # The driver changes its joint set (and order) while running: joints are picked by name.
    three = ["wrist_joint", JOINT, "base_joint"]
    command = bench.exchange(bench.state(three, [0.0, 0.19, 0.0], [0.0, 0.0, 0.0]), valid=True)
    assert command == pytest.approx([replay.step(0.19, 0.0)], rel=1e-9, abs=1e-12)
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS,
                             lambda s: counter(s, "steps") == replay.steps, timeout=3.0,
                             what="diagnostics after the jumps", details=bench.details)
    assert counter(status, "rejected_state_stamp_jump") == 1
    assert counter(status, "rejected_state_stamp_backwards") == 1
    log = bench.controller.output()
    assert log.count("refused (stamp_jump)") == 1 and log.count("refused (stamp_backwards)") == 1, log
    assert "joint_states now carry [wrist_joint, shoulder_joint, base_joint]" in log, log
    bench.stop_with_sigint()


def test_a_position_only_driver_gets_its_velocity_estimated(bench_factory):
    from rbf_controller.core.velocity import FilteredDifference

    bench = bench_factory(14, ISOLATED)
    replay = CoreReplay()
    estimator = FilteredDifference(50.0)  # the controller's default cut-off
    velocity = estimator.initial_state(1)
    bench.connect()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    first = True
    for q in (0.19, 0.1905, 0.1915, 0.1930, 0.1950):
        velocity, q_dot = estimator.update(velocity, np.array([q]), 0.002)
        positions = [q if n == JOINT else 0.0 for n in QARM_JOINTS]
        command = bench.exchange(bench.state(QARM_JOINTS, positions, []), valid=True, timeout=10.0 if first else 5.0)
        first = False
        assert command == pytest.approx([replay.step(q, float(q_dot[0]))], rel=1e-9, abs=1e-12)
        assert bench.last_state()["velocity"] == pytest.approx(float(q_dot[0]), rel=1e-12, abs=1e-15)
    assert bench.last_state()["velocity"] > 0.1  # the joint moves up: the estimate says so
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, "steps") == replay.steps,
                             timeout=3.0, what="diagnostics of the position-only steps", details=bench.details)
    assert key_values(status)["velocity_source"] == "estimated"
    assert "velocity estimated from joint_states positions" in bench.controller.output()
    bench.stop_with_sigint()


def test_the_timer_trigger_estimates_velocity_once_per_new_joint_state(bench_factory):
    """A position-only driver at 100 Hz under a 500 Hz timer: the steps between two JointStates
    reuse the same measurement, so the estimate follows the joint's speed instead of decaying
    towards 0 between states and jumping at each one."""
    bench = bench_factory(18, [*ISOLATED, "trigger:=timer"])
    bench.connect()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    speed, period = 0.5, 0.01  # [rad/s], [s]
    stamp = 1_000_000_000
    for k in range(60):
        stamp += int(period * 1e9)
        bench.state_pub.publish(joint_state(stamp, QARM_JOINTS, [0.0, speed * k * period, 0.0, 0.0, 0.0], []))
        time.sleep(period)
    wait_until(lambda: len(bench.states) > 100, 5.0, "controller_state of the timer steps", bench.details)
    velocities = [state_fields(m)["velocity"] for m in bench.states.messages()]
    settled = velocities[len(velocities) // 2:]
    print(f"timer trigger: {len(velocities)} steps for 60 JointStates; estimated velocity over the second half "
          f"{min(settled):.3f} .. {max(settled):.3f} rad/s (true {speed})")
    assert min(settled) == pytest.approx(speed, rel=0.1) and max(settled) == pytest.approx(speed, rel=0.1)
    bench.stop_with_sigint()


def test_velocity_source_measured_refuses_position_only_states(bench_factory):
    bench = bench_factory(15, [*ISOLATED, "velocity_source:=measured"])
    bench.connect()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    positions = [0.19 if n == JOINT else 0.0 for n in QARM_JOINTS]
    command = bench.exchange(bench.state(QARM_JOINTS, positions, []), valid=False, timeout=10.0)
    assert command == [0.0]
    assert "refused (no_velocity)" in bench.controller.output()
    bench.stop_with_sigint()


# -- 2c. QoS: any driver connects, and a mismatch is said once with what to change -----------------------

def best_effort(depth: int = 10):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def test_a_best_effort_driver_connects_and_an_unlatched_reference_is_explained(tmp_path):
    JointState, JointTrajectory, Float64MultiArray, _ = ros_types()
    domain = 16
    with Probe(domain) as probe, NodeProcess("controller", domain, tmp_path, ISOLATED) as controller, \
            closed_first(probe):
        commands = probe.record(Float64MultiArray, "joint_pwm_cmd")
        states = probe.publisher(JointState, "joint_states", best_effort())
        unlatched = probe.publisher(JointTrajectory, "reference")  # reliable, volatile: `ros2 topic pub`
        unlatched.publish(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))  # never arrives
        details = lambda: describe(controller)  # noqa: E731
        wait_until(lambda: "reference: a publisher offers data with incompatible QoS (DURABILITY)" in
                   controller.output(), 10.0, "the controller to explain the unlatched reference", details)
        assert "reference_durability:=volatile" in controller.output()
        latched_reference = probe.publisher(JointTrajectory, "reference", latched())
        latched_reference.publish(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
        wait_matched([states, commands.subscription], details=details)
        stamp = 1_000_000_000
        for _ in range(100):  # best effort may drop one; enough arrive
            stamp += 2_000_000
            states.publish(joint_state(stamp, QARM_JOINTS, [0.0, 0.19, 0.0, 0.0, 0.0], [0.0] * 5))
            time.sleep(0.003)
        wait_until(lambda: sum(values(m) != [0.0] for m in commands.messages()) >= 50, 5.0,
                   "commands answering a best-effort driver", details)
        assert controller.output().count("incompatible QoS") == 1, controller.output()  # said once


def test_a_reliable_subscription_to_a_best_effort_driver_is_explained(tmp_path):
    JointState, JointTrajectory, _, _ = ros_types()
    domain = 17
    parameters = [*ISOLATED, "state_reliability:=reliable"]
    with Probe(domain) as probe, NodeProcess("controller", domain, tmp_path, parameters) as controller, \
            closed_first(probe):
        states = probe.publisher(JointState, "joint_states", best_effort())
        probe.publisher(JointTrajectory, "reference", latched()).publish(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
        details = lambda: describe(controller)  # noqa: E731
        expected = ["joint_states: a publisher offers data with incompatible QoS (RELIABILITY)",
                    "state_reliability:=best_effort",
                    # no command reader and no matched state writer: the two open-loop cases, with their remaps
                    "nobody subscribes to the commands: remap joint_pwm_cmd:=",
                    "nobody publishes joint states: remap joint_states:="]
        wait_until(lambda: all(line in controller.output() for line in expected), 15.0,
                   f"the controller to log {expected}", details)
        assert states.get_subscription_count() == 0  # indeed never matched


# -- 3. joint_states stop: the watchdog ----------------------------------------------------------------------

def stream_states(bench: ControllerBench, duration: float, period: float = 0.002) -> tuple[float, float, int]:
    """Publish valid JointStates every `period` s for `duration` s (absolute deadlines).
    Returns (monotonic time of the first, of the last publication, count)."""
    first = time.monotonic()
    end = first + duration
    deadline, last, count = first, first, 0
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if now < deadline:
            time.sleep(deadline - now)
            continue
        bench.state_pub.publish(bench.state(positions=[0.0] * 5))
        last = time.monotonic()
        count += 1
        deadline += period
        if deadline < now:
            deadline = now + period
    return first, last, count


def is_zero(message) -> bool:
    return values(message) == [0.0]


def test_controller_commands_zero_when_joint_states_stop(bench_factory):
    bench = bench_factory(3)  # default state_timeout: 0.01 s
    bench.connect()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    _, _, count = stream_states(bench, 1.0)
    stopped = time.monotonic()
    time.sleep(0.5)
    commands = bench.commands.items[:]
    during = [m for t, m in commands if stopped - 0.5 <= t < stopped]
    assert sum(not is_zero(m) for m in during) >= 10, (
        f"{count} JointStates sent in 1 s, {len(commands)} commands, of which in the last 0.5 s "
        f"{sum(not is_zero(m) for m in during)} non-zero\n{bench.details()}")

    nonzero_after = [t for t, m in commands if t >= stopped and not is_zero(m)]
    last_nonzero = max(nonzero_after, default=stopped)
    assert last_nonzero - stopped < 0.2, "non-zero commands went on after joint_states stopped"
    zeros = [t for t, m in commands if t >= last_nonzero and is_zero(m)]
    assert zeros, f"no PWM 0 after joint_states stopped\n{bench.details()}"
    latency = zeros[0] - stopped
    gaps = np.diff(zeros)
    print(f"watchdog: first PWM 0 {latency * 1e3:.1f} ms after the last JointState (state_timeout 10 ms, "
          f"documented ≤ 15 ms); then {len(zeros)} zeros in {commands[-1][0] - stopped:.2f} s, median interval "
          f"{statistics.median(gaps) * 1e3 if len(gaps) else float('nan'):.1f} ms (documented 5 ms)")
    assert latency < 0.2
    late = [t for t in zeros if t >= stopped + 0.1]
    assert len(late) >= 10, f"only {len(late)} PWM 0 in the 0.4 s after the first 0.1 s without data"
    assert late[-1] >= stopped + 0.3, "the PWM 0 commands did not keep coming"
    assert statistics.median(gaps) < 0.05

    # Data again: control resumes with the next valid JointState.
    resumed, resume_end, _ = stream_states(bench, 0.4)
    time.sleep(0.05)
    after = [(t, m) for t, m in bench.commands.since(resumed) if t < resume_end + 0.01]
    nonzero = [t for t, m in after if not is_zero(m)]
    assert len(nonzero) >= 10, f"{len(nonzero)} non-zero commands after joint_states came back\n{bench.details()}"
    print(f"control resumed {(nonzero[0] - resumed) * 1e3:.1f} ms after the first new JointState")
    assert nonzero[0] - resumed < 0.2

    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, "state_timeouts") >= 2,
                             timeout=3.0, what="diagnostics counting both outages as state_timeouts",
                             since=resume_end, details=bench.details)
    print(f"controller diagnostics: {key_values(status)}")
    every = [v for m in bench.commands.messages() for v in values(m)]
    assert all_finite(every)
    bench.stop_with_sigint()


# -- 4, 5. plant and controller together: either one dies -------------------------------------------------------

class Loop:
    """plant + controller subprocesses, the probe publishing the reference and recording the
    commands, the joint states and /diagnostics."""

    def __init__(self, domain: int, folder) -> None:
        JointState, JointTrajectory, Float64MultiArray, DiagnosticArray = ros_types()
        self.probe = Probe(domain)
        self.commands = self.probe.record(Float64MultiArray, "joint_pwm_cmd")
        self.joint_states = self.probe.record(JointState, "joint_states")
        self.diagnostics = self.probe.record(DiagnosticArray, "/diagnostics")
        self.reference_pub = self.probe.publisher(JointTrajectory, "reference", latched())
        self.reference_pub.publish(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
        self.plant = NodeProcess("plant", domain, folder)
        self.controller = NodeProcess("controller", domain, folder)

    def close(self) -> None:
        try:
            self.probe.close()  # before its peers stop: see ros_helpers.Probe
        finally:
            self.controller.stop()
            self.plant.stop()

    def details(self) -> str:
        return describe(self.plant, self.controller)

    def wait_controlling(self) -> None:
        """Until the controller has sent 100 non-zero commands and the plant applied torque."""
        wait_until(lambda: sum(not is_zero(m) for m in self.commands.messages()) >= 100, 15.0,
                   "the controller to control the plant", self.details)
        wait_until(lambda: any(effort(m) != 0.0 for m in self.joint_states.messages()[-50:]), 5.0,
                   "non-zero effort in joint_states", self.details)


def effort(message) -> float:
    return message.effort[list(message.name).index(JOINT)]


@pytest.fixture
def loop_factory(tmp_path):
    loops = []

    def make(domain: int) -> Loop:
        loop = Loop(domain, tmp_path)
        loops.append(loop)
        return loop

    yield make
    for loop in loops:
        loop.close()


def test_controller_commands_zero_when_the_plant_is_killed(loop_factory):
    loop = loop_factory(4)
    loop.wait_controlling()
    killed = time.monotonic()
    loop.plant.kill()
    time.sleep(0.5)
    last_state = loop.joint_states.items[-1][0]
    commands = loop.commands.items[:]
    # The last non-zero command and the PWM 0 after it, wherever they fall against the kill: a
    # plant that stalled for a state timeout just before it was killed has already been answered
    # with its PWM 0 (and then nothing more comes), which is the behaviour asked for.
    last_nonzero = max((t for t, m in commands if not is_zero(m)), default=killed)
    assert last_nonzero - killed < 0.2, "non-zero commands went on after the plant died"
    zeros = [t for t, m in commands if t >= last_nonzero and is_zero(m)]
    assert zeros, f"no PWM 0 after the plant died\n{loop.details()}"
    print(f"plant killed: first PWM 0 {(zeros[0] - killed) * 1e3:.1f} ms after SIGKILL, "
          f"{(zeros[0] - last_state) * 1e3:.1f} ms after the last joint_states received by the test; "
          f"{len(zeros)} zeros in 0.5 s")
    assert zeros[0] - killed < 0.2
    assert len([t for t in zeros if t >= killed + 0.1]) >= 10, "the PWM 0 commands did not keep coming"
    assert loop.controller.alive(), loop.details()
    loop.controller.signal(signal.SIGINT)
    assert loop.controller.wait() == 0, loop.details()
    assert is_zero(loop.commands.messages()[-1])


@pytest.mark.parametrize("signum, domain", [(signal.SIGKILL, 5), (signal.SIGINT, 6), (signal.SIGTERM, 7)],
                         ids=["SIGKILL", "SIGINT", "SIGTERM"])
def test_plant_torque_goes_to_zero_when_the_controller_stops(loop_factory, signum, domain):
    loop = loop_factory(domain)
    loop.wait_controlling()
    stopped = time.monotonic()
    loop.controller.signal(signum)
    code = loop.controller.wait()
    exited = time.monotonic()
    time.sleep(0.5)
    states = loop.joint_states.items[:]
    last_nonzero = max((t for t, m in states if t >= stopped and effort(m) != 0.0), default=stopped)
    zeros = [t for t, m in states if t >= last_nonzero and effort(m) == 0.0]
    assert zeros, f"the plant's effort never went to 0\n{loop.details()}"
    latency = zeros[0] - stopped
    print(f"controller stopped by {signal.Signals(signum).name}: exited after {(exited - stopped) * 1e3:.0f} ms, "
          f"plant effort 0 after {latency * 1e3:.1f} ms (command_timeout 20 ms), "
          f"{len(zeros)} joint_states with effort 0 in the next 0.5 s")
    assert latency < 0.3
    assert len(zeros) >= 25, "the plant must keep publishing joint_states"
    assert all(effort(m) == 0.0 for t, m in states if t >= zeros[0]), "the effort must stay 0"
    assert loop.plant.alive(), loop.details()
    if signum == signal.SIGKILL:
        status = wait_for_status(loop.diagnostics, PLANT_STATUS, lambda s: counter(s, "command_timeouts") >= 1,
                                 timeout=3.0, what="plant diagnostics counting the command timeout",
                                 details=loop.details)
        print(f"plant diagnostics: {key_values(status)}")
    else:
        assert code == 0, f"controller exit code {code} on {signal.Signals(signum).name}\n{loop.details()}"
        last = values(loop.commands.messages()[-1])
        assert last == [0.0], f"the controller's last command was {last}"
        assert "stopping" in loop.controller.output()
    plant_signal = signal.SIGINT if signum == signal.SIGKILL else signum
    loop.plant.signal(plant_signal)
    code = loop.plant.wait()
    assert code == 0, f"plant exit code {code} on {signal.Signals(plant_signal).name}\n{loop.details()}"


# -- 6. the plant refuses invalid commands ---------------------------------------------------------------

def test_plant_refuses_invalid_commands_with_zero_torque_and_counts_them(tmp_path):
    JointState, _, Float64MultiArray, DiagnosticArray = ros_types()
    domain = 8
    with Probe(domain) as probe, NodeProcess("plant", domain, tmp_path) as plant, closed_first(probe):
        states = probe.record(JointState, "joint_states")
        diagnostics = probe.record(DiagnosticArray, "/diagnostics")
        command_pub = probe.publisher(Float64MultiArray, "joint_pwm_cmd")
        wait_matched([command_pub, states.subscription], details=lambda: describe(plant))
        valid = [0.1]
        torque = 0.1 * 40.0  # torque_per_pwm of config/plant.yaml

        def stream(data, duration, period=0.01):
            """Commands every 10 ms (half the plant's command_timeout); returns (start, end, count).
            `data` is the command's values, or bytes sent as the serialized message."""
            message = data if isinstance(data, bytes) else Float64MultiArray(data=[float(v) for v in data])
            start = time.monotonic()
            count = 0
            while time.monotonic() < start + duration:
                command_pub.publish(message)
                count += 1
                time.sleep(period)
            return start, time.monotonic(), count

        deadline = time.monotonic() + 10.0
        while not any(effort(m) == pytest.approx(torque) for m in states.messages()[-20:]):
            assert time.monotonic() < deadline, f"the plant never applied the valid command\n{describe(plant)}"
            stream(valid, 0.05)

        invalid = [("two values for one joint", [0.1, 0.1]), ("no value", []), ("NaN", [math.nan]),
                   ("inf", [math.inf]), ("three values", [0.1, 0.1, 0.1]),
                   ("not CDR", b"garbage!"), ("cut short", b"\x00\x01\x00\x00\x00\x00\x00\x00\x01\x00")]
        sent = 0
        for label, data in invalid:
            start, end, count = stream(data, 0.15)
            sent += count
            window = [m for t, m in states.between(start + 0.05, end)]
            efforts = [effort(m) for m in window]
            print(f"{label}: {count} commands, efforts {sorted(set(efforts))}")
            assert len(window) >= 10, describe(plant)
            assert all(e == 0.0 for e in efforts), f"{label}: the plant applied torque {set(efforts)}"
            start, end, _ = stream(valid, 0.15)
            efforts = [effort(m) for t, m in states.between(start + 0.05, end)]
            assert any(e == pytest.approx(torque) for e in efforts), (
                f"after {label}: a valid command must be applied again, efforts {set(efforts)}")
        assert all(all_finite(m.effort) and all_finite(m.position) for m in states.messages())

        status = wait_for_status(diagnostics, PLANT_STATUS, lambda s: counter(s, "invalid_commands") >= sent,
                                 timeout=3.0, what=f"plant diagnostics counting {sent} invalid commands",
                                 since=time.monotonic(), details=lambda: describe(plant))
        print(f"plant diagnostics: {key_values(status)}")
        assert counter(status, "invalid_commands") == sent
        from diagnostic_msgs.msg import DiagnosticStatus
        assert status.level == DiagnosticStatus.WARN
        plant.signal(signal.SIGTERM)
        assert plant.wait() == 0, describe(plant)


def test_a_stalled_real_time_plant_keeps_time_with_the_wall_clock(tmp_path):
    """A plant process stopped for 0.3 s (a stalled machine) resumes on the wall clock: the next
    state is stamped one stall later, on the 2 ms sample grid, and the skipped samples are counted."""
    JointState, _, _, DiagnosticArray = ros_types()
    domain = 12
    with Probe(domain) as probe, NodeProcess("plant", domain, tmp_path) as plant, closed_first(probe):
        states = probe.record(JointState, "joint_states")
        diagnostics = probe.record(DiagnosticArray, "/diagnostics")
        wait_until(lambda: len(states) >= 100, 10.0, "joint_states from the plant", lambda: describe(plant))
        plant.signal(signal.SIGSTOP)
        stalled = time.monotonic()
        time.sleep(0.3)
        plant.signal(signal.SIGCONT)
        wait_until(lambda: len(states.since(stalled + 0.4)) >= 100, 10.0, "joint_states after the stall",
                   lambda: describe(plant))
        stamps = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in states.messages()])
        gaps = np.diff(stamps)
        assert np.all(gaps > 0), "stamps must increase"
        assert np.all(gaps % 2_000_000 == 0), "every stamp is a sample time: start + k · 2 ms"
        assert gaps.max() >= 290_000_000, f"largest stamp gap {gaps.max() * 1e-6:.1f} ms after a 300 ms stall"
        status = wait_for_status(diagnostics, PLANT_STATUS, lambda s: counter(s, "lost_samples") >= 140,
                                 timeout=3.0, what="plant diagnostics counting the skipped samples",
                                 since=time.monotonic(), details=lambda: describe(plant))
        print(f"stall of 300 ms: largest stamp gap {gaps.max() * 1e-6:.1f} ms; plant diagnostics {key_values(status)}")
        plant.signal(signal.SIGINT)
        assert plant.wait() == 0, describe(plant)


# -- 7. refused references ---------------------------------------------------------------------------

def test_refused_references_keep_the_previous_one(bench_factory):
    bench = bench_factory(9, ISOLATED)
    replay = CoreReplay()
    bench.prime(replay)
    assert bench.last_state()["reference"] == SETPOINT
    refused = [
        ("non_finite", setpoint([JOINT], [math.nan], [0.0], [0.0])),
        ("length_mismatch", setpoint([JOINT, "arm_joint"], [0.5], [0.0], [0.0])),
        ("missing_joint", setpoint(["arm_joint", "wrist_joint"], [0.5, 0.5], [0.0, 0.0], [0.0, 0.0])),
        ("out_of_range", setpoint([JOINT], [1e308], [0.0], [0.0])),
    ]
    for reason, message in refused:
        published = time.monotonic()
        bench.publish_reference(message)
        key = f"rejected_reference_{reason}"
        status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, key) == 1, timeout=3.0,
                                 what=f"diagnostics counting {key}", since=published, details=bench.details)
        from diagnostic_msgs.msg import DiagnosticStatus
        assert status.level == DiagnosticStatus.WARN, key_values(status)
        command = bench.exchange(bench.state(), valid=True)
        state = bench.last_state()
        assert (state["reference"], state["reference_velocity"]) == (SETPOINT, 0.0), (
            f"after a reference refused for {reason} the controller tracks {state['reference']}")
        assert command == pytest.approx([replay.step(0.19, 0.0)], rel=1e-9, abs=1e-12)
        assert all_finite(command)
    print(f"controller diagnostics: {key_values(status)}")

    # A valid reference is taken: the refusals above were not a deaf subscription.
    bench.publish_reference(setpoint([JOINT], [0.3], [0.0], [0.0]))
    deadline = time.monotonic() + 3.0
    while bench.last_state()["reference"] != 0.3:
        assert time.monotonic() < deadline, f"the new reference was not taken\n{bench.details()}"
        bench.exchange(bench.state(), valid=True)
        time.sleep(0.05)
    bench.stop_with_sigint()


def test_a_bound_lowered_below_the_reference_gives_pwm_zero_for_every_state_until_a_new_reference(bench_factory):
    """Contract (doc/nodes.md, faults): a max_velocity lowered below the running reference drops
    it, and every JointState is then answered with PWM 0 (the loop rate) until a reference inside
    the bounds arrives; then control resumes. (It had sent PWM 0 once, then nothing.)"""
    bench = bench_factory(24, ISOLATED)
    replay = CoreReplay()
    bench.prime(replay)
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [2.0], [0.0]))  # moving at 2 rad/s
    wait_until(lambda: bench.exchange(bench.state(), valid=True) and bench.last_state()["reference_velocity"] == 2.0,
               3.0, "the moving reference taken", bench.details)
    (lowered,) = bench.probe.set_parameters("controller", max_velocity=1.0)
    assert lowered.successful, lowered.reason
    answers = [bench.exchange(bench.state(), valid=False) for _ in range(10)]
    assert answers == [[0.0]] * 10, f"the states after the drop were answered with {answers}"
    from diagnostic_msgs.msg import DiagnosticStatus
    dropped = time.monotonic()
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS,
                             lambda s: counter(s, "rejected_reference_out_of_range") == 1, timeout=3.0,
                             what="diagnostics counting the dropped reference", since=dropped, details=bench.details)
    assert status.level == DiagnosticStatus.ERROR and "reference dropped" in status.message, status.message
    # A reference inside the lowered bounds: control resumes.
    bench.publish_reference(setpoint([JOINT], [0.3], [0.5], [0.0]))
    deadline = time.monotonic() + 3.0
    while True:
        commands, states = len(bench.commands), len(bench.states)
        bench.state_pub.publish(bench.state())
        wait_until(lambda: len(bench.commands) > commands, 5.0, "the command answering a JointState", bench.details)
        command = values(bench.commands.messages()[-1])
        if command != [0.0]:
            break
        assert time.monotonic() < deadline, f"control did not resume with a reference inside the bounds\n{bench.details()}"
        time.sleep(0.05)
    wait_until(lambda: len(bench.states) > states, 5.0, "controller_state of the resumed step", bench.details)
    state = bench.last_state()
    assert (state["reference"], state["reference_velocity"]) == (0.3, 0.5) and state["pwm"] == command[0]
    assert bench.controller.alive(), bench.details()
    bench.stop_with_sigint()


# -- no reference, stale data ----------------------------------------------------------------------------

def test_without_a_reference_no_command_is_sent_even_when_joint_states_stop(bench_factory):
    """Contract: without any reference the controller publishes no command at all (the driver's
    own command timeout keeps the joint unpowered) -- neither while joint states arrive nor when
    they stop."""
    bench = bench_factory(10)  # default state_timeout: 0.01 s
    bench.connect()
    _, stopped, count = stream_states(bench, 0.3)
    time.sleep(0.3)
    streaming = [m for t, m in bench.commands.items if t < stopped]
    after = [values(m) for t, m in bench.commands.items if t >= stopped]
    print(f"no reference: {count} JointStates, {len(streaming)} commands while they came, "
          f"{len(after)} commands in the 0.3 s after they stopped (first: {after[:3]})")
    assert not streaming, "a command was sent without a reference"
    assert not after, (f"{len(after)} commands {after[:3]}... were sent without a reference after joint_states "
                       f"stopped: the watchdog publishes PWM 0 even when no reference was ever received")


def test_a_reference_arriving_after_joint_states_stopped_commands_nothing_from_the_old_state(bench_factory):
    """Contract: no JointState for state_timeout -> PWM 0 until data returns. A reference that
    arrives during the outage must not make the controller compute and send a command from the
    last, stale JointState (received before the reference)."""
    bench = bench_factory(11)  # default state_timeout: 0.01 s
    bench.connect()
    _, stopped, _ = stream_states(bench, 0.3)  # no reference yet: nothing is answered
    time.sleep(0.2)  # joint_states have been missing for 20 state_timeouts
    published = time.monotonic()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    time.sleep(0.5)
    during_outage = [values(m) for t, m in bench.commands.since(published)]
    nonzero = [c for c in during_outage if c != [0.0]]
    steps = [state_fields(m) for t, m in bench.states.items if t >= published]
    print(f"reference {(published - stopped) * 1e3:.0f} ms after the last JointState: {len(during_outage)} commands "
          f"during the outage, non-zero: {nonzero[:3]}; control steps: {len(steps)}")
    assert not nonzero, (f"the controller sent {nonzero} {published - stopped:.2f} s after the last JointState: "
                         f"a command computed from a stale measurement")
    assert not steps, "a control step ran on a JointState older than state_timeout"

    resumed, _, _ = stream_states(bench, 0.3)
    time.sleep(0.05)
    assert any(not is_zero(m) for t, m in bench.commands.since(resumed)), "control must resume with fresh data"


# -- a stalled controller, and fuzzing over DDS ----------------------------------------------------------

def test_after_a_stall_no_command_is_computed_from_a_stale_state(bench_factory):
    """The controller process is stopped (SIGSTOP) for 0.4 s while the driver keeps publishing at
    500 Hz. Once it runs again, every command it computes answers a JointState younger than the
    state timeout (10 ms, plus transit), judged by the command's DDS source timestamp: the backlog
    is dropped or answered with PWM 0, never with a command computed from a 0.4 s old measurement.
    (A controller_state row may leave after the stall for a command that left before it.) One
    residual is allowed and reported: a stall that begins between the controller's last age check
    and the middleware's write of that command (a window of some µs per step) sends that one
    command late; every other command must be fresh."""
    import threading

    from std_msgs.msg import Float64MultiArray

    bench = bench_factory(19)  # default state_timeout: 5 periods = 10 ms
    sent_commands: list[tuple[int, list[float]]] = []  # (source timestamp [ns], values)
    bench.probe.node.create_subscription(Float64MultiArray, "joint_pwm_cmd",
                                         lambda m, info: sent_commands.append((info["source_timestamp"], values(m))),
                                         1000)
    bench.connect()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    published: dict[float, int] = {}  # JointState stamp [s] -> system time it was published [ns]
    stop = threading.Event()

    def driver():
        deadline = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
                continue
            message = bench.state(positions=[0.0] * 5)
            published[round(message.header.stamp.sec + message.header.stamp.nanosec * 1e-9, 6)] = time.time_ns()
            bench.state_pub.publish(message)
            deadline = max(deadline + 0.002, now)

    thread = threading.Thread(target=driver, daemon=True)
    thread.start()
    try:
        wait_until(lambda: len(bench.states) > 200, 10.0, "controller_state of the first steps", bench.details)
        bench.controller.signal(signal.SIGSTOP)
        time.sleep(0.4)
        resumed = time.monotonic()
        bench.controller.signal(signal.SIGCONT)
        time.sleep(0.5)
    finally:
        stop.set()
        thread.join(5.0)
    time.sleep(0.1)
    commands = sorted(sent_commands)
    ages = []
    for _, row in bench.states.since(resumed):
        fields = state_fields(row)
        sent_state = published.get(round(fields["stamp"], 6))
        if sent_state is None:
            continue
        # the command of this step: the first one sent after its JointState with the row's PWM
        sent_command = next(source for source, command in commands
                            if source >= sent_state and command == [fields["pwm"]])
        ages.append((sent_command - sent_state) * 1e-9)
    assert len(ages) > 50, f"only {len(ages)} steps after the stall\n{bench.details()}"
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, "steps") > 0, timeout=3.0,
                             what="diagnostics after the stall", since=resumed + 0.5, details=bench.details)
    print(f"after a 0.4 s stall: {len(ages)} steps, age of their JointStates when the command was sent: max "
          f"{max(ages) * 1e3:.1f} ms, median "
          f"{statistics.median(ages) * 1e3:.2f} ms; stale refused {counter(status, 'rejected_state_stale')}")
    stale = [age for age in ages if age >= 0.05]
    assert len(stale) <= 1, f"commands computed from JointStates {[round(a * 1e3) for a in stale]} ms old"
    every = [v for m in bench.commands.messages() for v in values(m)]
    assert all_finite(every)
    bench.stop_with_sigint()


def _fuzzed_joint_state(bench: ControllerBench, rng: np.random.Generator):
    """A JointState or raw payload drawn to break the controller: extreme and random-bit floats,
    wrong lengths, other names, stamps that jump, and bit flips in a valid serialization."""
    from rclpy.serialization import serialize_message

    extremes = np.array([0.0, -0.0, 5e-324, 1e-310, 1e300, -1e300, 1e307, -1e308, 1.7976931348623157e308,
                         math.inf, -math.inf, math.nan, 0.19, 3.4999, 3.5001, 19.99, 20.01])
    kind = rng.integers(6)

    def floats(count):
        drawn = rng.choice(extremes, count)
        random_bits = rng.integers(0, 2**63, count, dtype=np.int64).view(np.float64) * rng.choice([-1.0, 1.0], count)
        return np.where(rng.random(count) < 0.5, drawn, random_bits).tolist()

    if kind == 0:  # random values in every joint
        return bench.state(QARM_JOINTS, floats(5), floats(5))
    if kind == 1:  # plausible values with one extreme one
        positions, velocities = [0.0, 0.19, 0.0, 0.0, 0.0], [0.0] * 5
        (positions if rng.random() < 0.5 else velocities)[rng.integers(5)] = floats(1)[0]
        return bench.state(QARM_JOINTS, positions, velocities)
    if kind == 2:  # wrong lengths, empty arrays, duplicated or missing names
        names = list(rng.choice(QARM_JOINTS + [JOINT, "other"], rng.integers(0, 7)))
        return bench.state(names, floats(int(rng.integers(0, 7))), floats(int(rng.choice([0, len(names), 3]))))
    if kind == 3:  # stamps that jump or go back
        bench._stamp_ns += int(rng.choice([-10**10, -1, 0, 2 * 10**9, 10**12]))
        return bench.state()
    payload = bytearray(serialize_message(bench.state()))
    if kind == 4:  # bit flips anywhere in a valid payload
        for _ in range(int(rng.integers(1, 4))):
            payload[int(rng.integers(len(payload)))] ^= 1 << int(rng.integers(8))
        return bytes(payload)
    return bytes(payload[:int(rng.integers(len(payload)))])  # cut short


def _fuzzed_reference(rng: np.random.Generator):
    values = [0.2, 0.35, -3.6, 1e308, math.nan, math.inf, 5e-324, 2.0]
    count = int(rng.integers(1, 4))
    return setpoint([JOINT] if rng.random() < 0.8 else ["arm_joint"], [float(rng.choice(values))] * 1,
                    [float(rng.choice(values + [0.0] * 5))], [float(rng.choice(values + [0.0] * 5))]) \
        if count == 1 else setpoint([JOINT], [float(rng.choice(values))], [0.0, 1.0], [])


def test_fuzzed_joint_states_references_and_limit_changes_never_put_a_bad_command_on_the_wire(bench_factory):
    """Seeded fuzz over DDS: JointStates drawn to break the controller (see _fuzzed_joint_state),
    bad references, a pwm_limit lowered from 0.8 to 0.5 and an attempt to raise it again. Every
    command is finite and within the limit in force (0.8 set at start-up, 0.5 once lowered), and
    afterwards valid inputs are controlled again. RBF_DDS_FUZZ_MESSAGES sets the count (the
    closing note's figure was taken with 10,000)."""
    import os

    count = int(os.environ.get("RBF_DDS_FUZZ_MESSAGES", "2000"))
    rng = np.random.default_rng(8)
    bench = bench_factory(20, ["pwm_limit:=0.8"])
    bench.connect()
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    deadline = time.monotonic() + 10.0
    while not len(bench.states):  # until the reference is in and a step ran
        assert time.monotonic() < deadline, f"no control step\n{bench.details()}"
        bench.state_pub.publish(bench.state())
        time.sleep(0.02)
    lowered_at = None
    for index in range(count):
        if index == count // 2:
            (lowered,) = bench.probe.set_parameters("controller", pwm_limit=0.5)
            assert lowered.successful, lowered.reason
            lowered_at = time.monotonic()
            (raised,) = bench.probe.set_parameters("controller", pwm_limit=1.0)
            assert not raised.successful and "may only be lowered" in raised.reason, raised.reason
        if rng.random() < 0.02:
            bench.publish_reference(_fuzzed_reference(rng))
        bench.state_pub.publish(_fuzzed_joint_state(bench, rng))
        time.sleep(0.0005)
    # Valid inputs again: the setpoint, and JointStates of a joint at rest near it.
    bench.publish_reference(setpoint([JOINT], [SETPOINT], [0.0], [0.0]))
    time.sleep(0.2)
    recovered = time.monotonic()
    for _ in range(100):
        bench.state_pub.publish(bench.state())
        time.sleep(0.002)
    time.sleep(0.2)
    assert bench.controller.alive(), bench.details()
    commands = list(bench.commands.items)
    every = [v for _, m in commands for v in values(m)]
    print(f"DDS fuzz: {count} JointStates sent, {len(commands)} commands received; largest |PWM| "
          f"{max(map(abs, every)):.3f}; after the lowering {max((abs(v) for t, m in commands if t > lowered_at + 0.05 for v in values(m)), default=0):.3f}")
    assert all_finite(every), "a non-finite command went on the wire"
    assert all(abs(v) <= 0.8 for v in every), f"a command beyond the start-up limit 0.8: {max(map(abs, every))}"
    late = [abs(v) for t, m in commands if t > lowered_at + 0.05 for v in values(m)]
    assert late and max(late) <= 0.5, f"a command beyond the lowered limit 0.5: {max(late)}"
    controlled = [values(m)[0] for t, m in commands if t > recovered and values(m) != [0.0]]
    assert len(controlled) >= 50, f"only {len(controlled)} controlled commands once the inputs were valid again"
    status = wait_for_status(bench.diagnostics, CONTROLLER_STATUS, lambda s: counter(s, "steps") > 0, timeout=3.0,
                             what="diagnostics after the fuzz", since=recovered + 0.3, details=bench.details)
    rejected = {k: v for k, v in key_values(status).items() if k.startswith("rejected")}
    print(f"DDS fuzz diagnostics: level {status.level!r} {status.message!r}; steps {counter(status, 'steps')}, "
          f"{rejected}; weight_norm {key_values(status)['weight_norm']}")
    assert math.isfinite(float(key_values(status)["weight_norm"])) and float(key_values(status)["weight_norm"]) <= 100
    bench.stop_with_sigint()
