"""The JointTrajectory decoder gives what rclpy's deserializer plus trajectory_from_points give,
and refuses damaged payloads with MalformedTrajectory (or InputRejected), without allocating
from the lengths they claim."""

import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis.control import currently_in_test_context
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rbf_controller.core.inputs import InputRejected, JointSelector, trajectory_from_points
from rbf_controller.wire.trajectory_cdr import (
    MalformedTrajectory, _decode_points_one_by_one, _Reader, decode_trajectory, sampled_trajectory,
    trajectory_from_payload,
)

CONTROLLED = ("shoulder_joint", "elbow")
FIELDS = ("positions", "velocities", "accelerations", "effort")
text = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=9)
joint_name = st.one_of(st.sampled_from(CONTROLLED + ("base_joint", "wrist_joint")), text)
any_float = st.floats(allow_nan=True, allow_infinity=True)
finite_float = st.one_of(st.floats(allow_nan=False, allow_infinity=False),
                         st.sampled_from([0.0, -0.0, 5e-324, -1.7976931348623157e308, 1e-300]))
int32 = st.integers(-(2**31), 2**31 - 1)
uint32 = st.integers(0, 2**32 - 1)


def set_time(stamp, sec: int, nanosec: int) -> None:
    stamp.sec, stamp.nanosec = sec, nanosec


@st.composite
def trajectories(draw):
    """Random JointTrajectory messages with 0, 1 or many points: valid references (equal lengths,
    finite, ordered times), valid ones spoilt in one way (a non-finite value, times out of
    order), and anything (ragged lengths, missing or repeated joints, extreme values)."""
    mode = draw(st.sampled_from(["valid", "valid", "non_finite", "unordered", "wrong_length", "anything", "anything"]))
    if mode == "anything":
        names = draw(st.lists(joint_name, max_size=7))
    else:
        names = draw(st.permutations(CONTROLLED + tuple(draw(st.sets(st.sampled_from(["base_joint", "wrist", "x"]))))))
    width = len(names)
    point_count = draw(st.one_of(st.integers(0, 3), st.integers(4, 60)))
    floats = finite_float if mode != "anything" else st.one_of(finite_float, any_float)
    # Equal lengths in every point (the decoder's fast path), or, for "anything", lengths drawn per point.
    shared_lengths = [width] + [draw(st.sampled_from([width, 0])) for _ in range(2)] + [draw(st.integers(0, 3))]
    if mode == "anything":
        shared_lengths = [draw(st.sampled_from([width, width, 0, 1, 2])) for _ in range(4)]
    if mode == "wrong_length":  # one of positions, velocities, accelerations with another length
        shared_lengths[draw(st.integers(0, 2))] = draw(st.integers(1, width + 1).filter(lambda n: n != width))
    ragged = mode in ("anything", "wrong_length") and draw(st.booleans())
    if mode == "anything":
        times = draw(st.lists(st.tuples(int32, uint32), min_size=point_count, max_size=point_count))
    else:  # as a generator writes them: nanosec < 1e9, sec possibly negative
        stamps = sorted(draw(st.lists(st.integers(-2 * 10**9, (2**31 - 1) * 10**9), min_size=point_count,
                                      max_size=point_count)))
        if mode == "unordered":
            stamps = draw(st.permutations(stamps))
        times = [divmod(t, 10**9) for t in stamps]
    message = JointTrajectory(joint_names=names)
    set_time(message.header.stamp, draw(int32), draw(uint32))
    message.header.frame_id = draw(text)
    points = []
    for sec, nanosec in times:
        lengths = [draw(st.integers(0, 4)) if ragged and draw(st.booleans()) else n for n in shared_lengths]
        point = JointTrajectoryPoint(**{field: draw(st.lists(floats, min_size=n, max_size=n))
                                        for field, n in zip(FIELDS, lengths)})
        set_time(point.time_from_start, sec, nanosec)
        points.append(point)
    if mode == "non_finite" and points:
        point = draw(st.sampled_from(points))
        field = draw(st.sampled_from(FIELDS))
        values = list(getattr(point, field))
        if values:  # in a controlled joint or not, or in effort: only the first is refused
            values[draw(st.integers(0, len(values) - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
            setattr(point, field, values)
    message.points = points
    return message


def encode(message: JointTrajectory, big_endian: bool) -> bytes:
    """Plain CDR by hand (zero padding), either byte order: rclpy's serializer writes little-endian only."""
    order = ">" if big_endian else "<"
    out = bytearray(b"\x00\x00\x00\x00" if big_endian else b"\x00\x01\x00\x00")

    def align(size):
        out.extend(bytes(-(len(out) - 4) % size))

    def put(fmt, *values):
        align(struct.calcsize(fmt.lstrip("0123456789")[0]))
        out.extend(struct.pack(order + fmt, *values))

    def string(value):
        data = value.encode() + b"\0"
        put("I", len(data))
        out.extend(data)

    put("iI", message.header.stamp.sec, message.header.stamp.nanosec)
    string(message.header.frame_id)
    put("I", len(message.joint_names))
    for name in message.joint_names:
        string(name)
    put("I", len(message.points))
    for point in message.points:
        for values in (point.positions, point.velocities, point.accelerations, point.effort):
            put("I", len(values))
            if len(values):
                put(f"{len(values)}d", *values)
        put("iI", point.time_from_start.sec, point.time_from_start.nanosec)
    return bytes(out)


def current_path(payload: bytes, joints=CONTROLLED):
    """What the controller does today: rclpy deserializes, trajectory_from_points converts."""
    message = deserialize_message(payload, JointTrajectory)
    points = message.points
    try:
        return trajectory_from_points(
            message.joint_names, JointSelector(joints),
            [p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec for p in points],
            [p.positions for p in points], [p.velocities for p in points], [p.accelerations for p in points])
    except InputRejected as rejection:
        return rejection


def count(outcome: str) -> None:
    """What the examples covered (pytest --hypothesis-show-statistics)."""
    if currently_in_test_context():
        event(outcome)


def bits(values) -> bytes:
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64)).tobytes()  # NaN payloads and -0.0 too


def assert_same_outcome(expected, payload: bytes, joints=CONTROLLED):
    try:
        trajectory, _ = trajectory_from_payload(payload, JointSelector(joints))
    except InputRejected as rejection:
        count(f"refused: {rejection.reason}")
        assert isinstance(expected, InputRejected), f"refused ({rejection.reason}: {rejection}), rclpy's path accepts"
        assert (rejection.reason, str(rejection)) == (expected.reason, str(expected))
        return
    count("accepted")
    assert not isinstance(expected, InputRejected), f"accepted but rclpy's path refuses: {expected.reason}"
    assert trajectory.times_ns.dtype == np.int64 and np.array_equal(trajectory.times_ns, expected.times_ns)
    for field in ("positions", "velocities", "accelerations"):
        ours, theirs = getattr(trajectory, field), getattr(expected, field)
        assert ours.shape == theirs.shape and ours.dtype == theirs.dtype and bits(ours) == bits(theirs), field
    assert trajectory._times == expected._times and len(trajectory) == len(expected)
    for tau in (int(expected.times_ns[0]) - 1, *expected.times_ns[:5].tolist(), int(expected.times_ns[-1]) + 1):
        for ours, theirs in zip(trajectory.at(tau), expected.at(tau)):
            assert bits(ours) == bits(theirs)


def assert_decoded_equals(decoded, message: JointTrajectory):
    assert decoded.stamp_ns == message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
    assert decoded.frame_id == message.header.frame_id
    assert decoded.joint_names == tuple(message.joint_names)
    assert decoded.point_count == len(message.points)
    assert decoded.times_ns.tolist() == [p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec
                                         for p in message.points]
    for field in ("positions", "velocities", "accelerations", "effort"):
        values = getattr(decoded, field)
        assert len(values) == len(message.points)
        for ours, point in zip(values, message.points):
            assert bits(ours) == bits(getattr(point, field)), field


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(trajectories())
def test_decoded_message_and_trajectory_equal_rclpys_path(message):
    payload = bytes(serialize_message(message))
    decoded = decode_trajectory(payload)
    count("ragged (per-point loop)" if any(isinstance(v, list) for v in decoded[4:]) else "uniform (strided)")
    assert_decoded_equals(decoded, message)
    assert_same_outcome(current_path(payload), payload)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(trajectories(), st.booleans())
def test_hand_encoded_big_and_little_endian_payloads_decode_alike(message, big_endian):
    payload = encode(message, big_endian)
    # rclpy reads both byte orders: it checks the hand encoder and gives the expected outcome.
    assert_decoded_equals(decode_trajectory(payload), deserialize_message(payload, JointTrajectory))
    assert_decoded_equals(decode_trajectory(payload), message)
    assert_same_outcome(current_path(payload), payload)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(trajectories())
def test_the_per_point_loop_gives_what_the_strided_path_gives(message):
    payload = bytes(serialize_message(message))
    fast = decode_trajectory(payload)
    if fast.point_count == 0:
        return
    reader = _Reader(payload)
    # Re-read every point with the loop, from where point 0 starts (found by decoding an empty tail).
    head = len(encode(JointTrajectory(header=message.header, joint_names=message.joint_names), False)) - 4
    first_values, first_time, position = reader.point_at(head, 0)
    slow = _decode_points_one_by_one(reader, position, fast.point_count, first_values, first_time, pause=None)
    assert np.array_equal(slow[0], fast.times_ns)
    for ours, theirs in zip(slow[1:], fast[4:]):
        assert type(ours) is type(theirs)
        assert all(bits(a) == bits(b) for a, b in zip(ours, theirs))


def test_a_point_with_other_lengths_falls_back_to_the_loop():
    points = [JointTrajectoryPoint(positions=[float(k)], velocities=[0.5]) for k in range(50)]
    points[37].effort = [1.0, 2.0]  # ragged effort only: still a valid reference
    for k, point in enumerate(points):
        point.time_from_start.nanosec = 2_000_000 * k
    message = JointTrajectory(joint_names=["shoulder_joint"], points=points)
    payload = bytes(serialize_message(message))
    decoded = decode_trajectory(payload)
    assert isinstance(decoded.effort, list) and isinstance(decoded.positions, np.ndarray)
    assert_decoded_equals(decoded, message)
    assert_same_outcome(current_path(payload, ("shoulder_joint",)), payload, ("shoulder_joint",))


@pytest.mark.parametrize("joints, reason", [
    (("shoulder_joint",), None), (("missing",), "missing_joint"),
])
def test_a_large_trajectory_equals_rclpys_path(joints, reason):
    count = 31_000
    message = JointTrajectory(joint_names=["base_joint", "shoulder_joint"])
    message.points = [JointTrajectoryPoint(positions=[0.0, np.sin(k / 500)], velocities=[0.0, np.cos(k / 500)],
                                           accelerations=[0.0, -np.sin(k / 500)]) for k in range(count)]
    for k, point in enumerate(message.points):
        set_time(point.time_from_start, (2_000_000 * k) // 10**9, (2_000_000 * k) % 10**9)
    payload = bytes(serialize_message(message))
    expected = current_path(payload, joints)
    assert (expected.reason if isinstance(expected, InputRejected) else None) == reason
    assert_same_outcome(expected, payload, joints)
    # And with the GIL-friendly build of the bisect list.
    if reason is None:
        chunked = sampled_trajectory(decode_trajectory(payload), JointSelector(joints), pause=lambda: None)
        assert chunked._times == expected._times and set(vars(chunked)) == set(vars(expected))
        assert all(np.array_equal(getattr(chunked, k), getattr(expected, k)) for k in vars(expected))


def decode_or_refuse(payload: bytes):
    """Decode and convert; only MalformedTrajectory and InputRejected may come out."""
    try:
        return trajectory_from_payload(payload, JointSelector(CONTROLLED[:1]))
    except (MalformedTrajectory, InputRejected):
        return None


def assert_small_allocations(payload: bytes):
    """Decoding allocates on the order of the payload, never what a damaged length claims."""
    tracemalloc.start()
    try:
        decode_or_refuse(payload)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * len(payload) + 256 * 1024, f"{peak} bytes allocated for a {len(payload)}-byte payload"


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(trajectories(), st.data())
def test_cut_or_damaged_payloads_are_refused_or_decoded_never_crash(message, data):
    payload = bytearray(serialize_message(message) if data.draw(st.booleans())
                        else encode(message, data.draw(st.booleans())))
    if data.draw(st.booleans()):
        payload = payload[:data.draw(st.integers(0, len(payload) - 1))]
    else:
        for _ in range(data.draw(st.integers(1, 4))):
            byte = data.draw(st.sampled_from([0, 1, 0x7F, 0xFF]) | st.integers(0, 255))
            payload[data.draw(st.integers(0, len(payload) - 1))] = byte
    assert_small_allocations(bytes(payload))


def test_every_length_field_set_huge_is_refused_cheaply():
    message = JointTrajectory(joint_names=["shoulder_joint", "b"])
    message.header.frame_id = "map"
    message.points = [JointTrajectoryPoint(positions=[1.0, 2.0], velocities=[0.1, 0.2], effort=[3.0])
                      for _ in range(3)]
    for big_endian in (False, True):
        payload = encode(message, big_endian)
        order = ">" if big_endian else "<"
        for position in range(4, len(payload) - 3, 4):  # every 4-aligned word, counts among them
            for value in (0xFFFFFFFF, 0x7FFFFFFF, 0x10000, len(payload)):
                damaged = bytearray(payload)
                damaged[position:position + 4] = struct.pack(order + "I", value)
                assert_small_allocations(bytes(damaged))


@pytest.mark.parametrize("payload, where", [
    (b"", "not plain CDR"), (b"\x00\x01\x00", "not plain CDR"), (b"\x00\x07\x00\x00" + bytes(40), "not plain CDR"),
    (b"\x00\x01\x00\x00\x01\x00\x00\x00", "ends inside the header stamp"),
    (b"\x00\x01\x00\x00" + bytes(8), "ends before the length of frame_id"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x09\x00\x00\x00abc", "ends inside frame_id"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00" + bytes(4) + b"\xff\xff\xff\x7f", "joint names cannot fit"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00" + bytes(4) + bytes(4) + b"\x00\x00\x01\x00" + bytes(24),
     "points cannot fit"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00" + bytes(4) + bytes(4) + b"\x01\x00\x00\x00"
     + b"\x05\x00\x00\x00" + bytes(20), "too short for 5 point 0 positions values"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00" + bytes(4) + bytes(4) + b"\x01\x00\x00\x00"
     + b"\x02\x00\x00\x00" + bytes(4 + 16 + 12 + 4), "ends inside point 0 time_from_start"),
])
def test_refusals_say_where_the_payload_breaks(payload, where):
    with pytest.raises(MalformedTrajectory, match=where):
        decode_trajectory(payload)


def test_a_cut_large_trajectory_is_refused_at_the_point_where_it_ends():
    message = JointTrajectory(joint_names=["shoulder_joint"])
    message.points = [JointTrajectoryPoint(positions=[float(k)]) for k in range(1000)]
    payload = encode(message, False)  # exact length: rclpy's serializer leaves ~30 % spare bytes at the end here
    with pytest.raises(MalformedTrajectory, match="point 8[0-9][0-9]"):
        decode_trajectory(payload[:len(payload) * 85 // 100])
