"""Small helpers shared by the nodes: QoS profiles, QoS-mismatch reports, times, payload templates.

Parameters are declared by `ros.parameters`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence

import numpy as np
from rclpy.serialization import serialize_message
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy

# Streams that lock-step runs depend on: nothing may be dropped, and one message at a time is in
# flight, so a short history is enough.
RELIABLE_STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
BEST_EFFORT_STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
# A whole reference trajectory is published once and kept for late subscribers, like a latched topic.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The same for publishers that do not latch (`ros2 topic pub` by default): a latched subscription
# cannot match them, this one can (and then misses what was published before it joined).
VOLATILE_REFERENCE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)


# rclpy's executor rebuilds its wait set in Python at every wake-up, at a cost per entity; the
# default QoS-event handlers add one entity per publisher and subscription. The hot topics go
# without them (measured: a third of the lock-step round trip went into the wait-set bookkeeping).
QUIET_PUBLISHER = PublisherEventCallbacks(use_default_callbacks=False)
QUIET_SUBSCRIPTION = SubscriptionEventCallbacks(use_default_callbacks=False)


def driver_endpoints(node, on_command, state_reliability: str, command_reliability: str):
    """The driver side of the joint interface, one definition for the simulated plant and the
    QArm driver (which replaces it with no remap): the `joint_states` and `/diagnostics`
    publishers and the raw `joint_pwm_cmd` subscription (`on_command(payload, info)`), with the
    stream QoS of the given reliabilities and no QoS-event handlers. Returns (state publisher,
    diagnostics publisher, command subscription)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    states = node.create_publisher(JointState, "joint_states", stream_qos(state_reliability),
                                   event_callbacks=QUIET_PUBLISHER)
    diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", 10, event_callbacks=QUIET_PUBLISHER)
    commands = node.create_subscription(Float64MultiArray, "joint_pwm_cmd", on_command,
                                        stream_qos(command_reliability), event_callbacks=QUIET_SUBSCRIPTION,
                                        raw=True)
    return states, diagnostics, commands


def stream_qos(reliability: str, depth: int | None = None) -> QoSProfile:
    """The stream profile of `reliability` ("reliable" or "best_effort"), with `depth` if given."""
    profile = RELIABLE_STREAM if reliability == "reliable" else BEST_EFFORT_STREAM
    if depth is None:
        return profile
    return QoSProfile(history=profile.history, depth=depth, reliability=profile.reliability,
                      durability=profile.durability)


class IncompatibleQosReport:
    """QoS-event callbacks that say, once per topic and policy, that an endpoint cannot match and
    what to change. Without them DDS silently never connects (a best-effort driver and a reliable
    subscription), which on a robot looks like a dead driver.

    `advice` maps a policy name (RELIABILITY, DURABILITY, ...) to the sentence telling the user
    what to change; `reported` holds (topic, policy) pairs already logged.
    """

    def __init__(self, logger) -> None:
        self._logger = logger
        self.reported: set[tuple[str, str]] = set()

    def _callback(self, topic: str, side: str, advice: dict[str, str]):
        def report(status) -> None:
            try:
                policy = QoSPolicyKind(status.last_policy_kind).name
            except ValueError:
                policy = str(status.last_policy_kind)
            if (topic, policy) in self.reported:
                return
            self.reported.add((topic, policy))
            self._logger.error(f"{topic}: {side} with incompatible QoS ({policy}); no messages will flow. "
                               + advice.get(policy, "Make both sides use the same QoS policy."))
        return report

    def subscription(self, topic: str, advice: dict[str, str]) -> SubscriptionEventCallbacks:
        return SubscriptionEventCallbacks(incompatible_qos=self._callback(topic, "a publisher offers data", advice),
                                          use_default_callbacks=False)

    def publisher(self, topic: str, advice: dict[str, str]) -> PublisherEventCallbacks:
        return PublisherEventCallbacks(incompatible_qos=self._callback(topic, "a subscriber requests data", advice),
                                       use_default_callbacks=False)


def time_ns(stamp) -> int:
    """builtin_interfaces/Time → integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_time(stamp, nanoseconds: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(nanoseconds), 1_000_000_000)


class PayloadTemplate:
    """A message serialized once, whose numeric fields are patched in the bytes before each publish.

    Why by hand: rclpy converts the Python message to C and serializes it at every publish, about
    15 of the 40 µs CPU one JointState publication costs here (measured with a subscriber in
    another process); the hot messages keep their shape (names, layout) and change in a few
    numbers. The byte offset of each field is found once by serializing sentinel values with
    rclpy's own serializer, so the CDR alignment is rclpy's, not re-derived here.

    fields: (kind, setter) per patched field, kind "d" (float64), "i" (int32) or "I" (uint32);
    setter(message, value) writes the field into the message (used once, for the sentinels).
    """

    def __init__(self, message, fields: Sequence[tuple[str, Callable[[object, float], None]]]) -> None:
        packers = []
        for index, (kind, setter) in enumerate(fields):
            sentinel = _sentinel(kind, index)
            setter(message, sentinel)
            packers.append((struct.Struct("=" + kind), struct.pack("=" + kind, sentinel)))
        self.buffer = bytearray(serialize_message(message))
        self._packers = []
        for packer, pattern in packers:
            offset = self.buffer.find(pattern)
            if offset < 0 or self.buffer.find(pattern, offset + 1) >= 0:
                raise RuntimeError(f"cannot locate a field of {type(message).__name__} in its serialization")
            self._packers.append((packer.pack_into, offset))

    def payload(self, *values) -> bytes:
        """The serialized message with the fields set to `values`, in the order of `fields`."""
        buffer = self.buffer
        for (pack_into, offset), value in zip(self._packers, values):
            pack_into(buffer, offset, value)
        return bytes(buffer)


def serialized_float64_data(message) -> tuple[bytearray, np.ndarray]:
    """A message with a float64 sequence `data` (std_msgs/Float64MultiArray), serialized once:
    (the payload's bytes, a writable numpy view of the data inside them, shape (len(data),)).

    What is written into the view is what the next `bytes(payload)` publishes: the message's
    layout is serialized once, not converted from Python at every publish (PayloadTemplate's
    reason, for a message of a few dozen numbers). The data's offset is found from sentinel
    values serialized by rclpy, and every value is checked to land where the view says.
    """
    count = len(message.data)
    sentinels = [_sentinel("d", index % 256) for index in range(count)]
    message.data = sentinels
    payload = bytearray(serialize_message(message))
    message.data = [0.0] * count
    little_endian = payload[1] == 1  # CDR encapsulation: 0x0001 is little-endian CDR
    dtype = np.dtype("<f8" if little_endian else ">f8")
    offset = payload.find(np.array(sentinels[:1], dtype=dtype).tobytes()) if count else len(payload)
    view = np.frombuffer(payload, dtype=dtype, count=count, offset=max(offset, 0))
    if offset < 0 or not np.array_equal(view, sentinels):
        raise RuntimeError(f"cannot locate the data of {type(message).__name__} in its serialization")
    view[:] = 0.0
    return payload, view


def _sentinel(kind: str, index: int):
    """A value whose packed bytes occur nowhere else in a small message."""
    if kind == "d":
        return struct.unpack("<d", bytes([0xA5, index, 0x5A, 0xC3, 0x3C, index, 0x96, 0x49]))[0]
    return 0x5AC30000 + 0x101 * index  # fits int32 and uint32
