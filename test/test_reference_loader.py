"""The reference loader: what it hands the control thread, in which order, from which thread,
and that a 2 ms loop keeps ticking while it works. No ROS node: rclpy's serializer only."""

import gc
import threading
import time
import weakref

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rbf_controller.nodes import reference_loader

from rbf_controller.wire import trajectory_cdr
from rbf_controller.core.inputs import InputRejected, JointSelector, SampledTrajectory, trajectory_from_points
from rbf_controller.nodes.reference_loader import LoadedReference, ReferenceLoader
from rbf_controller.wire.trajectory_cdr import serialize_trajectory

JOINT = "shoulder_joint"
PERIOD_NS = 2_000_000


def sine_payload(count: int, phase: float = 0.0, stamp_ns: int = 0) -> bytes:
    angle = np.arange(count) * 0.002 + phase
    return serialize_trajectory(["base_joint", JOINT], np.arange(count) * PERIOD_NS,
                                np.column_stack([np.zeros(count), np.sin(angle)]),
                                np.column_stack([np.zeros(count), np.cos(angle)]),
                                np.column_stack([np.zeros(count), -np.sin(angle)]), stamp_ns=stamp_ns)


def rclpy_payload(count: int, **changes) -> bytes:
    message = JointTrajectory(joint_names=[JOINT])
    message.points = [JointTrajectoryPoint(positions=[np.sin(k / 500)], velocities=[np.cos(k / 500)])
                      for k in range(count)]
    for k, point in enumerate(message.points):
        point.time_from_start.sec, point.time_from_start.nanosec = divmod(k * PERIOD_NS, 1_000_000_000)
    message.header.stamp.sec = 7
    for name, value in changes.items():
        setattr(message, name, value)
    return bytes(serialize_message(message))


def current_path(payload: bytes) -> SampledTrajectory:
    message = deserialize_message(payload, JointTrajectory)
    points = message.points
    return trajectory_from_points(
        message.joint_names, JointSelector([JOINT]),
        [p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec for p in points],
        [p.positions for p in points], [p.velocities for p in points], [p.accelerations for p in points])


def wait_for(loader: ReferenceLoader, timeout: float = 10.0) -> LoadedReference:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = loader.take()
        if result is not None:
            return result
        time.sleep(0.001)
    raise AssertionError("no result from the loader")


@pytest.fixture
def loader():
    made = ReferenceLoader([JOINT])
    yield made
    assert made.close()


class GatedLoader(ReferenceLoader):
    """Its thread waits at `gate` before each decode, so tests decide what is queued meanwhile."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.gate = threading.Semaphore(0)
        self.started = threading.Semaphore(0)

    def _load(self, payload):
        self.started.release()
        self.gate.acquire()
        return super()._load(payload)


def test_the_result_equals_rclpys_path(loader):
    for payload in (rclpy_payload(31_000), rclpy_payload(1)):
        loader.submit(payload)
        result = wait_for(loader)
        expected = current_path(payload)
        assert result.rejection is None and result.stamp_ns == 7_000_000_000
        assert result.point_count == len(expected) and result.payload_size == len(payload)
        assert vars(result.trajectory).keys() == vars(expected).keys()
        for name, value in vars(expected).items():
            assert np.array_equal(getattr(result.trajectory, name), value), name


def test_the_chunked_build_makes_what_sampled_trajectory_makes(loader):
    """The loader builds the bisect list of a long trajectory in chunks and hands it to
    SampledTrajectory: the result is what the plain constructor makes."""
    payload = sine_payload(40_000)
    loader.submit(payload)
    result = wait_for(loader)
    assert set(vars(result.trajectory)) == set(vars(current_path(payload)))
    expected = current_path(payload)
    for name, value in vars(expected).items():
        assert np.array_equal(getattr(result.trajectory, name), value), name
    for tau in (-1, 0, 1_999_999, 2_000_000, 79_998_000_000, 10**12):
        assert all(np.array_equal(a, b) for a, b in zip(result.trajectory.at(tau), expected.at(tau)))


def test_the_newest_queued_payload_wins():
    loader = GatedLoader([JOINT])
    try:
        loader.submit(sine_payload(10, stamp_ns=1))
        assert loader.started.acquire(timeout=5)  # decoding 1 has begun: 2 and 3 wait, 3 replaces 2
        loader.submit(sine_payload(10, stamp_ns=2))
        loader.submit(sine_payload(10, stamp_ns=3))
        assert loader.take() is None
        loader.gate.release()
        assert wait_for(loader).stamp_ns == 1  # a decode that has started is delivered
        loader.gate.release()
        assert wait_for(loader).stamp_ns == 3
        assert loader.superseded == 1
        time.sleep(0.05)
        assert loader.take() is None
    finally:
        loader.gate.release(10)
        assert loader.close()


def test_an_untaken_trajectory_is_replaced_by_a_newer_one_but_rejections_stay_queued():
    loader = GatedLoader([JOINT])
    try:
        for payload in (sine_payload(10, stamp_ns=1), b"not cdr", sine_payload(10, stamp_ns=3)):
            loader.submit(payload)
            assert loader.started.acquire(timeout=5)
            loader.gate.release()
            deadline = time.monotonic() + 5
            while loader._pending is not None or len(loader._results) < 1 and time.monotonic() < deadline:
                time.sleep(0.001)
            time.sleep(0.02)  # the result of this payload is queued before the next is submitted
        first, second = wait_for(loader), wait_for(loader)
        assert first.rejection.reason == "malformed" and second.stamp_ns == 3
        assert loader.take() is None
    finally:
        loader.gate.release(10)
        assert loader.close()


@pytest.mark.parametrize("payload, reason", [
    (b"", "malformed"), (b"\x00\x01\x00\x00\x05", "malformed"),
    (rclpy_payload(3)[:60], "malformed"),
    (rclpy_payload(0), "empty_reference"),
    (rclpy_payload(3, joint_names=["elbow"]), "missing_joint"),
    (rclpy_payload(3, joint_names=[JOINT, JOINT]), None),  # length_mismatch or duplicate_joint: as the current path
    (serialize_trajectory([JOINT], [0, 2, 1], [[0.0], [1.0], [2.0]]), "unordered"),
    (serialize_trajectory([JOINT], [0, 1], [[0.0], [np.nan]]), "non_finite"),
    (serialize_trajectory([JOINT], [0, 1], [[0.0], [1.0]], velocities=[[0.0, 1.0], [0.0, 1.0]]), "length_mismatch"),
])
def test_rejections_are_delivered_as_rejections(loader, payload, reason):
    loader.submit(payload)
    result = wait_for(loader)
    assert result.trajectory is None and isinstance(result.rejection, InputRejected)
    if reason is None:
        with pytest.raises(InputRejected) as expected:
            current_path(payload)
        reason = expected.value.reason
    assert result.rejection.reason == reason, str(result.rejection)
    if reason != "malformed":
        with pytest.raises(InputRejected) as expected:
            current_path(payload)
        assert str(result.rejection) == str(expected.value)
    loader.submit(sine_payload(5))  # the loader goes on after a rejection
    assert wait_for(loader).trajectory is not None


def test_a_decoder_bug_is_a_rejection_and_the_loader_goes_on(loader, monkeypatch):
    calls = []

    def broken(payload, pause=None):
        calls.append(0)
        if len(calls) == 1:
            raise RuntimeError("a bug")
        return trajectory_cdr.decode_trajectory(payload, pause)

    monkeypatch.setattr(reference_loader, "decode_trajectory", broken)
    loader.submit(sine_payload(5))
    result = wait_for(loader)
    assert result.rejection.reason == "decoder_error" and "RuntimeError: a bug" in str(result.rejection)
    loader.submit(sine_payload(5))
    assert wait_for(loader).trajectory is not None


def test_close_joins_the_thread_and_later_calls_are_ignored():
    loader = ReferenceLoader([JOINT])
    assert loader.close()  # never started
    loader = ReferenceLoader([JOINT])
    loader.submit(sine_payload(5))
    wait_for(loader)
    thread = loader._thread
    assert thread.daemon and thread.is_alive()
    assert loader.close() and not thread.is_alive()
    assert loader.close()
    loader.submit(sine_payload(5))
    loader.retire(None)
    time.sleep(0.02)
    assert loader.take() is None and not thread.is_alive()


def test_close_abandons_a_long_decode():
    """close() mid-decode stops the loader's thread (True) and hands over nothing; how long it
    takes is a figure of benchmarks/reference_switch.py (section close)."""
    message = JointTrajectory(joint_names=[JOINT])
    message.points = [JointTrajectoryPoint(positions=[float(k)]) for k in range(31_000)]
    message.points[-1].effort = [1.0]  # the per-point loop: ≈0.4 s
    payload = bytes(serialize_message(message))
    loader = ReferenceLoader([JOINT])
    loader.submit(payload)
    time.sleep(0.05)
    assert loader.close()
    assert loader.take() is None


def test_on_ready_runs_on_the_loaders_thread():
    threads, ready = [], threading.Event()

    def on_ready():
        threads.append(threading.current_thread().name)
        ready.set()

    loader = ReferenceLoader([JOINT], on_ready=on_ready)
    try:
        loader.submit(sine_payload(5))
        assert ready.wait(5)
        assert threads == ["reference-loader"] and loader.take().trajectory is not None
    finally:
        assert loader.close()


def test_a_retired_trajectory_is_freed_on_the_loaders_thread(loader):
    loader.submit(sine_payload(40_000))
    trajectory = wait_for(loader).trajectory
    freed_on, freed = [], threading.Event()
    weakref.finalize(trajectory, lambda: (freed_on.append(threading.current_thread().name), freed.set()))
    loader.retire(trajectory)
    del trajectory
    assert freed.wait(5) and freed_on == ["reference-loader"]


def test_a_retired_trajectory_still_in_use_is_left_alone(loader):
    loader.submit(sine_payload(40_000))
    trajectory = wait_for(loader).trajectory
    loader.retire(trajectory)
    time.sleep(0.1)
    assert len(trajectory._times) == 40_000 and trajectory.at(2_000_000)[0][0] == np.sin(0.002)


def test_untaken_rejections_are_capped():
    loader = GatedLoader([JOINT])
    try:
        for _ in range(reference_loader.MAX_QUEUED_REJECTIONS + 3):
            loader.submit(b"bad")
            assert loader.started.acquire(timeout=5)
            loader.gate.release()
            time.sleep(0.005)
        time.sleep(0.05)
        taken = []
        while (result := loader.take()) is not None:
            taken.append(result)
        assert len(taken) == reference_loader.MAX_QUEUED_REJECTIONS and loader.dropped == 3
    finally:
        loader.gate.release(100)
        assert loader.close()


def largest_tick_gap_ms(loader: ReferenceLoader, payloads: list[bytes]) -> tuple[float, list]:
    """Tick every 2 ms on absolute deadlines, as the control loop does (take() every tick,
    retire() the trajectory it replaces), while the loader decodes each payload in turn.
    (largest interval between two wake-ups [ms], the trajectories taken, in order)."""
    wakes, current, taken = [], None, []
    for payload in payloads:
        loader.submit(payload)
        deadline, after = time.monotonic_ns() + PERIOD_NS, None
        while after is None or after < 10:  # 10 more ticks: the retired trajectory is freed meanwhile
            now = time.monotonic_ns()
            if deadline > now:
                time.sleep((deadline - now) * 1e-9)
            wakes.append(time.monotonic_ns())
            deadline += PERIOD_NS
            result = loader.take()
            if result is not None:
                assert result.trajectory is not None
                loader.retire(current)
                current, after = result.trajectory, 0
                taken.append(current)
            elif after is not None:
                after += 1
    return float(np.diff(np.array(wakes)).max() / 1e6), taken


@pytest.mark.parametrize("count", [31_000, 300_000])
def test_a_2ms_loop_takes_each_long_trajectory_while_it_ticks(loader, count):
    """A loop ticking every 2 ms on the control thread takes each of three long trajectories, in
    the order they were submitted, while the loader decodes them on its own thread. How long the
    loop is delayed meanwhile (the target: at most 2 periods) is a figure of
    benchmarks/reference_switch.py (section gaps), printed here, not a bound asserted on a
    shared machine."""
    payloads = [sine_payload(count, phase) for phase in (0.0, 1.0, 2.0)]
    gc.collect()  # not a collection of the earlier tests' garbage (20-30 ms here) inside the window
    gap, taken = largest_tick_gap_ms(loader, payloads)
    print(f"\nlargest interval between 2 ms ticks while loading {count:,}-point trajectories: {gap:.2f} ms")
    assert len(taken) == len(payloads)
    for trajectory, phase in zip(taken, (0.0, 1.0, 2.0)):
        assert trajectory.positions[0, 0] == np.sin(phase) and len(trajectory.times_ns) == count