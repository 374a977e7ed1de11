"""The one module that uses rclpy's private API: a wait set over subscriptions, and taking a message.

The runner's fast path (see ros.runner: it ran a ping-pong three times faster than rclpy's
executor) and the benchmarks' monitors wait on a few subscriptions alone and take their messages
directly. rclpy has no public API for that, so this module uses what its executor uses inside:

- `rclpy.impl.implementation_singleton.rclpy_implementation.WaitSet(subscriptions, guard
  conditions, timers, clients, services, events, context.handle)` with `clear_entities`,
  `add_subscription`, `wait(timeout_ns)`, `is_ready("subscription", i)`, `destroy_when_not_in_use`;
- `Subscription.handle.take_message(msg_type, raw)`: None, or (message, info) where the message
  is bytes when `raw` and `info` a dict with the keys in `MESSAGE_INFO_KEYS` (times [ns] on the
  system clock; a sequence number is None where the middleware keeps none);
- `Subscription._callback_type` (`Subscription.CallbackType.MessageOnly` / `WithMessageInfo`):
  whether the callback takes the info too;
- `Context.handle`, and every handle as a context manager (held while in use, so that rclpy does
  not destroy it underneath);
- `_rclpy.RCLError`, what rcl's failures raise (rclpy.init refusing a --params-file: the runner
  says so in one line);
- `_rclpy.rclpy_logging_rcutils_log(severity, name, message, function, file, line)`, what
  rclpy's logger calls once it has found its caller, and `Node._logger`, what
  `Node.get_logger()` returns (`QuickLogger`).

test/test_rclpy_internals.py asserts the shape of each for the installed rclpy: after an rclpy
upgrade that test fails, naming what changed and this file, instead of the nodes failing.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Sequence

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.logging import LoggingSeverity
from rclpy.subscription import Subscription

RCLError = _rclpy.RCLError  # rclpy exports no name for it

# The keys of the info dict of a taken message that this package reads.
MESSAGE_INFO_KEYS = ("source_timestamp", "received_timestamp", "publication_sequence_number",
                     "reception_sequence_number")


def take(subscription: Subscription):
    """One message waiting in `subscription`, as (message, info dict), or None if none is.

    The message is its serialized bytes if the subscription was created with `raw=True`.
    """
    with subscription.handle:
        return subscription.handle.take_message(subscription.msg_type, subscription.raw)


def run_callback(subscription: Subscription, taken) -> None:
    """Run `subscription`'s callback on `taken` (from `take`; None: nothing), as rclpy's executor
    would: with the message info if the callback takes two arguments."""
    if taken is None:
        return
    if subscription._callback_type is Subscription.CallbackType.WithMessageInfo:
        subscription.callback(*taken)
    else:
        subscription.callback(taken[0])


class SubscriptionWaitSet:
    """An rcl wait set for up to `size` subscriptions and nothing else.

    `hold_context`: also hold the context and the wait set itself while waiting, for a wait set
    used on one thread while another may shut the context down or call `destroy` (the
    kill-matrix probe); a node waiting on its own thread need not pay for it.
    """

    def __init__(self, size: int, context, *, hold_context: bool = False) -> None:
        self.size = size
        self._context = context
        self._hold_context = hold_context
        self._wait_set = _rclpy.WaitSet(size, 0, 0, 0, 0, 0, context.handle)

    def wait(self, subscriptions: Sequence[Subscription], timeout_ns: int) -> list[int]:
        """Wait up to `timeout_ns` [ns] for a message on any of `subscriptions` (at most `size`);
        the indices of those with one. Their handles are held while waiting, as rclpy's executor
        does."""
        wait_set = self._wait_set
        with contextlib.ExitStack() as handles:
            if self._hold_context:
                handles.enter_context(self._context.handle)
                handles.enter_context(wait_set)
            wait_set.clear_entities()
            for subscription in subscriptions:
                handles.enter_context(subscription.handle)
                wait_set.add_subscription(subscription.handle)
            wait_set.wait(timeout_ns)
            return [i for i in range(len(subscriptions)) if wait_set.is_ready("subscription", i)]

    def wait_and_take(self, subscription: Subscription, timeout_ns: int):
        """Wait up to `timeout_ns` [ns] on `subscription` alone and take its message, under one
        hold of its handle (a node's usual case, once per message): as `take`, or None."""
        wait_set = self._wait_set
        handle = subscription.handle
        with handle:
            wait_set.clear_entities()
            wait_set.add_subscription(handle)
            wait_set.wait(timeout_ns)
            if not wait_set.is_ready("subscription", 0):
                return None
            return handle.take_message(subscription.msg_type, subscription.raw)

    def destroy(self) -> None:
        """Free the rcl wait set (once no wait uses it)."""
        self._wait_set.destroy_when_not_in_use()


class QuickLogger:
    """A node's logger without rclpy's search for the caller's source line.

    rclpy's `RcutilsLogger.log` identifies its caller with `inspect.getframeinfo`, which reads
    the caller's source file: 0.5 ms per call here, throttled or not (benchmarks in issue 12's
    note), a quarter of a 2 ms control period. A node that says "refused" and "valid again" on
    alternate JointStates would miss its deadlines by logging them. This logger takes the caller
    from the frame (function, file, line) and calls the same rcutils function, so the output,
    the severity filter, the log files and /rosout are rclpy's. `throttle_duration_sec` is kept
    per call site on the steady clock; other rclpy filters (once, skip_first) are not offered.
    Everything else (`name`, `get_child`, `set_level`, ...) is the wrapped logger's.
    """

    def __init__(self, logger) -> None:
        self._logger = logger
        self._last_logged: dict[tuple[str, int], float] = {}

    def __getattr__(self, name):
        return getattr(self._logger, name)

    def log(self, message, severity, throttle_duration_sec: float | None = None, *, _depth: int = 1) -> bool:
        severity = LoggingSeverity(severity)
        if not self._logger.is_enabled_for(severity):
            return False
        frame = sys._getframe(_depth)
        code = frame.f_code
        if throttle_duration_sec is not None:
            site, now = (code.co_filename, frame.f_lineno), time.monotonic()
            last = self._last_logged.get(site)
            if last is not None and now - last < throttle_duration_sec:
                return False
            self._last_logged[site] = now
        _rclpy.rclpy_logging_rcutils_log(severity, self._logger.name, str(message), code.co_name, code.co_filename,
                                         frame.f_lineno)
        return True

    def debug(self, message, **filters) -> bool:
        return self.log(message, LoggingSeverity.DEBUG, **filters, _depth=2)

    def info(self, message, **filters) -> bool:
        return self.log(message, LoggingSeverity.INFO, **filters, _depth=2)

    def warning(self, message, **filters) -> bool:
        return self.log(message, LoggingSeverity.WARN, **filters, _depth=2)

    warn = warning

    def error(self, message, **filters) -> bool:
        return self.log(message, LoggingSeverity.ERROR, **filters, _depth=2)

    def fatal(self, message, **filters) -> bool:
        return self.log(message, LoggingSeverity.FATAL, **filters, _depth=2)


def use_quick_logger(node) -> None:
    """Make `node.get_logger()` a QuickLogger of the node's own logger (from now on)."""
    if not isinstance(node._logger, QuickLogger):
        node._logger = QuickLogger(node._logger)
