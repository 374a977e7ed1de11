"""The controller's JointState decoder reads what rclpy's serializer writes, and refuses the rest."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from rbf_controller.wire.joint_state_cdr import JointStateDecoder, MalformedJointState

names = st.lists(st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12), max_size=6)
values = st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=7)


@st.composite
def joint_states(draw):
    message = JointState(name=draw(names), position=draw(values), velocity=draw(values), effort=draw(values))
    message.header.stamp.sec = draw(st.integers(-(2**31), 2**31 - 1))
    message.header.stamp.nanosec = draw(st.integers(0, 2**32 - 1))
    message.header.frame_id = draw(st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=9))
    return message


def same_floats(decoded: np.ndarray, sent) -> bool:
    return [repr(float(v)) for v in decoded] == [repr(float(v)) for v in sent]  # NaN and -0.0 too


@settings(max_examples=300, deadline=None)
@given(st.lists(joint_states(), min_size=1, max_size=4))
def test_decoded_fields_equal_the_serialized_message(messages):
    decoder = JointStateDecoder()  # one decoder for a stream: its name cache must not leak
    for message in messages:
        decoded = decoder.decode(bytes(serialize_message(message)))
        assert decoded.stamp_ns == message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec
        assert decoded.names == tuple(message.name)
        assert same_floats(decoded.position, message.position)
        assert same_floats(decoded.velocity, message.velocity)
        assert same_floats(decoded.effort, message.effort)


def test_the_same_names_are_the_same_tuple():
    decoder = JointStateDecoder()
    message = JointState(name=["a", "b"], position=[1.0, 2.0], velocity=[0.0, 0.0])
    first = decoder.decode(bytes(serialize_message(message)))
    message.position = [3.0, math.pi]
    second = decoder.decode(bytes(serialize_message(message)))
    assert second.names is first.names and list(second.position) == [3.0, math.pi]


@settings(max_examples=300, deadline=None)
@given(joint_states(), st.data())
def test_cut_or_damaged_payloads_are_refused_or_decoded_never_crash(message, data):
    payload = bytearray(serialize_message(message))
    if data.draw(st.booleans()):
        payload = payload[:data.draw(st.integers(0, len(payload) - 1))]
    else:
        for _ in range(data.draw(st.integers(1, 4))):
            payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    try:
        decoded = JointStateDecoder().decode(bytes(payload))
    except MalformedJointState:
        return
    assert all(isinstance(name, str) for name in decoded.names)
    assert all(array.dtype.kind == "f" for array in (decoded.position, decoded.velocity, decoded.effort))


@pytest.mark.parametrize("payload, reason", [
    (b"", "not plain CDR"), (b"\x00\x01\x00", "not plain CDR"), (b"\x00\x07\x00\x00" + bytes(40), "not plain CDR"),
    (b"\x00\x01\x00\x00\x01\x00\x00\x00", "ends inside the stamp"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00" + bytes(4) + b"\xff\xff\xff\x7f", "names cannot fit"),
    (b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00", "ends before a length field"),
])
def test_refusals_say_where_the_payload_breaks(payload, reason):
    with pytest.raises(MalformedJointState, match=reason):
        JointStateDecoder().decode(payload)


@st.composite
def streams_of_one_layout(draw):
    """A driver's stream: mostly the same names, frame and counts with new stamps and values,
    sometimes the counts moved between the arrays (the same size), other names of the same
    length, or a damaged payload: what the decoder's layout cache must tell apart."""
    base = draw(joint_states())
    payloads = []
    for _ in range(draw(st.integers(2, 12))):
        names, arrays = list(base.name), [list(base.position), list(base.velocity), list(base.effort)]
        kind = draw(st.sampled_from(["values", "values", "values", "moved", "renamed", "damaged"]))
        if kind == "moved":  # one value from one array to another: same size, other layout
            source, target = draw(st.permutations(range(3)))[:2]
            if arrays[source]:
                arrays[target].append(arrays[source].pop())
        elif kind == "renamed" and names:
            names[0] = "".join(chr(ord("a") + (ord(c) + 1) % 26) if c.isascii() else c for c in names[0])
        arrays = [[draw(st.floats(allow_nan=True, allow_infinity=True)) for _ in values] for values in arrays]
        variant = JointState(name=names, position=arrays[0], velocity=arrays[1], effort=arrays[2])
        variant.header.frame_id = base.header.frame_id
        variant.header.stamp.sec = draw(st.integers(0, 2**31 - 1))
        payload = bytearray(serialize_message(variant))
        if kind == "damaged":
            payload[draw(st.integers(0, len(payload) - 1))] = draw(st.integers(0, 255))
        payloads.append(bytes(payload))
    return payloads


def decoded_or_refused(decoder, payload):
    try:
        decoded = decoder.decode(payload)
    except MalformedJointState as error:
        return "refused", str(error)
    return (decoded.stamp_ns, decoded.names,
            *[[repr(float(v)) for v in array] for array in (decoded.position, decoded.velocity, decoded.effort)])


@settings(max_examples=300, deadline=None)
@given(streams_of_one_layout())
def test_a_stream_decodes_as_each_message_alone(payloads):
    # The decoder reuses the last layout when the bytes that fix it repeat; a decoder that has
    # seen nothing before must read every payload the same way.
    stream = JointStateDecoder()
    for payload in payloads:
        assert decoded_or_refused(stream, payload) == decoded_or_refused(JointStateDecoder(), payload)


def test_a_changed_effort_count_of_the_same_size_is_read_anew():
    # Bytes after the last array are allowed, so the size alone does not fix the effort count
    # (found by the stream test above): a payload like the last one but for that count.
    decoder = JointStateDecoder()
    message = JointState(name=["a"], position=[1.0], velocity=[2.0], effort=[3.0])
    payload = bytearray(serialize_message(message))
    assert list(decoder.decode(bytes(payload)).effort) == [3.0]
    effort_count_at = payload.rfind(b"\x01\x00\x00\x00", 0, len(payload) - 8)  # then padding, the float64
    assert effort_count_at > 0
    payload[effort_count_at] = 0
    assert list(decoder.decode(bytes(payload)).effort) == list(JointStateDecoder().decode(bytes(payload)).effort) == []
