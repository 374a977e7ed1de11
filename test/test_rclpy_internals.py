"""The shape of rclpy's private API that rbf_controller/ros/rclpy_internals.py relies on.

The nodes' fast path and the benchmarks' monitors wait and take through that module, which uses
rclpy's internals (the pybind WaitSet, a subscription handle's take_message, the callback type).
After an rclpy upgrade these tests fail first, each naming what changed, instead of a node
failing in a trial. Runs one node in its own Context, in this file's ROS domain (ros_helpers.DOMAINS).
"""

from __future__ import annotations

import inspect
import time
from importlib import metadata

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy  # noqa: E402
from rclpy.subscription import Subscription  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from rbf_controller.ros import rclpy_internals  # noqa: E402
from rbf_controller.ros.rclpy_internals import MESSAGE_INFO_KEYS, SubscriptionWaitSet, run_callback, take  # noqa: E402
from ros_helpers import domains_of  # noqa: E402

DOMAIN_ID = domains_of(__file__)[0]
WAIT_SET_METHODS = ("clear_entities", "add_subscription", "wait", "is_ready", "destroy_when_not_in_use")


def _version() -> str:
    try:
        return metadata.version("rclpy")
    except metadata.PackageNotFoundError:
        return "(unknown version)"


def changed(thing: str) -> str:
    return f"rclpy {_version()} changed {thing}: update rbf_controller/ros/rclpy_internals.py"


@pytest.fixture
def node():
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    node = rclpy.create_node("rclpy_internals_test", context=context)
    yield node
    node.destroy_node()
    context.try_shutdown()


def _publish_and_wait(node, raw: bool, callback=lambda message: None):
    """A subscription with one message waiting in it (published by the same node)."""
    subscription = node.create_subscription(Float64MultiArray, "rclpy_internals_test", callback, 10, raw=raw)
    publisher = node.create_publisher(Float64MultiArray, "rclpy_internals_test", 10)
    deadline = time.monotonic() + 10.0
    while publisher.get_subscription_count() == 0 or subscription.get_publisher_count() == 0:
        assert time.monotonic() < deadline, "publisher and subscription never matched"
        time.sleep(0.01)
    publisher.publish(Float64MultiArray(data=[1.5, -2.0]))
    wait_set = SubscriptionWaitSet(1, node.context)
    deadline = time.monotonic() + 10.0
    while not wait_set.wait([subscription], 100_000_000):
        assert time.monotonic() < deadline, "the message never arrived"
    wait_set.destroy()
    return subscription


def test_the_private_modules_and_names_exist():
    assert hasattr(_rclpy, "WaitSet"), changed("rclpy.impl.implementation_singleton.rclpy_implementation.WaitSet")
    for method in WAIT_SET_METHODS:
        assert callable(getattr(_rclpy.WaitSet, method, None)), changed(f"_rclpy.WaitSet.{method}")
    for dunder in ("__enter__", "__exit__"):
        assert hasattr(_rclpy.WaitSet, dunder), changed("_rclpy.WaitSet as a context manager")
    assert callable(getattr(_rclpy.Subscription, "take_message", None)), changed("_rclpy.Subscription.take_message")
    assert isinstance(getattr(_rclpy, "RCLError", None), type) and issubclass(_rclpy.RCLError, Exception), \
        changed("_rclpy.RCLError")
    assert isinstance(inspect.getattr_static(Subscription, "handle", None), property), changed("Subscription.handle")
    assert isinstance(inspect.getattr_static(rclpy.Context, "handle", None), property), changed("Context.handle")
    members = {member.name for member in Subscription.CallbackType}
    assert {"MessageOnly", "WithMessageInfo"} <= members, changed(f"Subscription.CallbackType (now {members})")


def test_the_wait_set_takes_six_counts_and_a_context_handle(node):
    try:
        wait_set = _rclpy.WaitSet(2, 0, 0, 0, 0, 0, node.context.handle)
    except TypeError as error:
        pytest.fail(changed(f"the WaitSet constructor (subscriptions, guard conditions, timers, clients, "
                            f"services, events, context handle): {error}"))
    with wait_set:
        wait_set.clear_entities()
    wait_set.destroy_when_not_in_use()


def test_a_waiting_subscription_is_ready_and_an_empty_one_is_not(node):
    subscription = _publish_and_wait(node, raw=False)
    quiet = node.create_subscription(Float64MultiArray, "rclpy_internals_quiet", lambda message: None, 10)
    wait_set = SubscriptionWaitSet(2, node.context, hold_context=True)
    try:
        assert wait_set.wait([quiet, subscription], 1_000_000_000) == [1], changed("WaitSet.is_ready('subscription', i)")
    finally:
        wait_set.destroy()


def test_take_message_returns_the_message_and_its_info(node):
    subscription = _publish_and_wait(node, raw=False)
    with subscription.handle:
        taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
    assert isinstance(taken, tuple) and len(taken) == 2, changed(f"take_message's result (now {taken!r})")
    message, info = taken
    assert isinstance(message, Float64MultiArray) and list(message.data) == [1.5, -2.0], \
        changed("the message take_message returns")
    assert isinstance(info, dict), changed(f"take_message's message info (now {type(info).__name__})")
    missing = [key for key in MESSAGE_INFO_KEYS if key not in info]
    assert not missing, changed(f"the message info keys (missing {missing}, has {sorted(info)})")
    # The sequence numbers are None where the middleware has none (reception, on Fast DDS); the
    # controller counts skipped states from the publication's.
    for key in ("source_timestamp", "received_timestamp", "publication_sequence_number"):
        assert isinstance(info[key], int), changed(f"the type of message info {key} (now {type(info[key]).__name__})")
    assert info["reception_sequence_number"] is None or isinstance(info["reception_sequence_number"], int), \
        changed("the type of message info reception_sequence_number")
    now_ns = time.time_ns()
    assert 0 < info["source_timestamp"] <= now_ns, changed("source_timestamp (no longer system time [ns])")
    assert info["publication_sequence_number"] >= 1, changed("publication_sequence_number")
    assert take(subscription) is None, changed("take_message on an empty subscription (no longer None)")


def test_a_raw_subscription_takes_bytes(node):
    subscription = _publish_and_wait(node, raw=True)
    taken = take(subscription)
    assert taken is not None, changed("take_message on a raw subscription")
    data, info = taken
    assert isinstance(data, bytes) and data[:4] == b"\x00\x01\x00\x00", changed("take_message(raw=True): CDR bytes")
    assert "source_timestamp" in info, changed("the message info of a raw take")


@pytest.mark.parametrize("with_info", [False, True])
def test_the_callback_type_says_whether_the_callback_takes_the_info(node, with_info):
    received = []
    callback = (lambda message, info: received.append((message, info))) if with_info else received.append
    subscription = _publish_and_wait(node, raw=False, callback=callback)
    expected = Subscription.CallbackType.WithMessageInfo if with_info else Subscription.CallbackType.MessageOnly
    assert getattr(subscription, "_callback_type", None) is expected, changed("Subscription._callback_type")
    run_callback(subscription, take(subscription))
    assert len(received) == 1, changed("Subscription.callback")
    if with_info:
        message, info = received[0]
        assert "source_timestamp" in info
    else:
        assert isinstance(received[0], Float64MultiArray)


def test_wait_and_take_returns_none_on_timeout_and_the_message_otherwise(node):
    subscription = _publish_and_wait(node, raw=True)
    wait_set = SubscriptionWaitSet(1, node.context)
    try:
        data, info = wait_set.wait_and_take(subscription, 1_000_000_000)
        assert isinstance(data, bytes) and info["source_timestamp"] > 0
        started = time.monotonic()
        assert wait_set.wait_and_take(subscription, 20_000_000) is None
        assert time.monotonic() - started >= 0.015, changed("WaitSet.wait's timeout (no longer nanoseconds)")
    finally:
        wait_set.destroy()


def test_the_module_is_the_only_one_importing_rclpy_internals():
    """Every other module of the package and the benchmarks go through rclpy_internals."""
    from pathlib import Path

    repo = Path(rclpy_internals.__file__).resolve().parents[2]
    offenders = []
    for folder in ("rbf_controller", "sim_plant", "benchmarks"):
        for path in (repo / folder).rglob("*.py"):
            if path.name == "rclpy_internals.py":
                continue
            text = path.read_text()
            if any(word in text for word in ("rclpy.impl", "take_message", "_callback_type", "_rclpy.")):
                offenders.append(str(path.relative_to(repo)))
    assert not offenders, f"rclpy internals used outside ros/rclpy_internals.py: {offenders}"


QUICK_LOGGER_SCRIPT = """
import rclpy
from rclpy.logging import LoggingSeverity
from rbf_controller.ros.rclpy_internals import QuickLogger, use_quick_logger
rclpy.init()
node = rclpy.create_node("quick_logger_test")
node.get_logger().info("through rclpy")
use_quick_logger(node)
logger = node.get_logger()
assert isinstance(logger, QuickLogger) and logger.name == "quick_logger_test"
logger.info("through the quick logger")
logger.warning("a warning")
logger.debug("not shown at the default level")
for i in range(3):
    logger.info(f"throttled {i}", throttle_duration_sec=60.0)
logger.set_level(LoggingSeverity.ERROR)
logger.warning("not shown above the level")
logger.error("an error")
node.destroy_node()
rclpy.try_shutdown()
"""


def test_the_quick_logger_writes_what_rclpy_writes(tmp_path):
    import os
    import re
    import subprocess
    import sys

    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    result = subprocess.run([sys.executable, "-c", QUICK_LOGGER_SCRIPT], capture_output=True, text=True,
                            env=env, timeout=60, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    lines = [re.sub(r"\[\d+\.\d+\]", "[T]", line) for line in result.stderr.splitlines()]
    assert lines == [
        "[INFO] [T] [quick_logger_test]: through rclpy",
        "[INFO] [T] [quick_logger_test]: through the quick logger",
        "[WARN] [T] [quick_logger_test]: a warning",
        "[INFO] [T] [quick_logger_test]: throttled 0",  # one line per call site per 60 s
        "[ERROR] [T] [quick_logger_test]: an error",
    ], result.stderr
