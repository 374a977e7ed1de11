"""Small helpers shared by the nodes: parameter declaration and reading, times, QoS profiles."""

from __future__ import annotations

import array

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Streams that lock-step runs depend on: nothing may be dropped, and one message at a time is in
# flight, so a short history is enough.
RELIABLE_STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
BEST_EFFORT_STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
# A whole reference trajectory is published once and kept for late subscribers, like a latched topic.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


# rclpy's executor rebuilds its wait set in Python at every wake-up, at a cost per entity; the
# default QoS-event handlers add one entity per publisher and subscription. The hot topics go
# without them (measured: a third of the lock-step round trip went into the wait-set bookkeeping).
QUIET_PUBLISHER = PublisherEventCallbacks(use_default_callbacks=False)
QUIET_SUBSCRIPTION = SubscriptionEventCallbacks(use_default_callbacks=False)


def stream_qos(reliability: str) -> QoSProfile:
    return RELIABLE_STREAM if reliability == "reliable" else BEST_EFFORT_STREAM


def declare(node, name: str, default, description: str, *, read_only: bool = False, dynamic: bool = False,
            constraints: str = "") -> None:
    """Declare a parameter with a descriptor (description, constraints, read-only, dynamic typing).

    Per-joint parameters use dynamic typing so that both `-p lambda:=30.0` and
    `-p lambda:=[30.0, 20.0]` are accepted; their range is checked by the config object. Real
    parameters are dynamically typed too, so `-p duration:=10` (an integer to ROS) is not refused
    for being written without a decimal point; the config objects check they are numbers.
    """
    node.declare_parameter(name, default, ParameterDescriptor(
        name=name, description=description, read_only=read_only,
        dynamic_typing=dynamic or isinstance(default, float),
        additional_constraints=constraints,
    ))


def plain(value):
    """A parameter value as plain Python: arrays become lists."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    return value


def parameter_values(node, names) -> dict:
    return {name: plain(node.get_parameter(name).value) for name in names}


def time_ns(stamp) -> int:
    """builtin_interfaces/Time → integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_time(stamp, nanoseconds: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(nanoseconds), 1_000_000_000)
