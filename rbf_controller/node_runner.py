"""Start a node, spin it, and stop it cleanly on SIGINT or SIGTERM.

rclpy's own signal handlers shut the context down under the executor, which makes a spinning
executor raise (SIGINT gave an RCLError traceback and exit code 1 here). So rclpy is started
without them; our handlers only set a flag, and the spin loop checks it between waits of at
most `STOP_LATENCY` seconds. Then the node's `shutdown()` (finish files, send a last command)
runs while ROS is still up, and the process exits with code 0.

The fast path. rclpy's SingleThreadedExecutor rebuilds its wait set in Python at every wake-up,
at a cost that grows with the node's entities (parameter services, timers, QoS-event handlers):
measured here, a two-process ping-pong ran 1,300 round trips/s through it and 4,200/s through a
wait set holding only the subscription. A node may therefore name the few subscriptions its
hot path depends on, and optionally one periodic deadline (`FastPath`). The runner then waits on
those alone, with rclpy's own wait-set and take primitives, and serves everything else
(parameters, timers, other topics) through the ordinary executor once per `housekeeping`
period. The periodic deadline is kept on the steady clock with absolute deadlines, so it does not
drift and its jitter is the scheduler's wake-up latency.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

from .core.validation import ConfigError

STOP_LATENCY = 0.1  # [s] longest time between a signal and the start of the shutdown


class StartupError(Exception):
    """A node refused to start; the message says why (printed, exit code 2)."""


@dataclass
class FastPath:
    """What a node's hot path waits on: subscriptions, and optionally a periodic tick [s]."""

    subscriptions: Sequence = ()
    period: float | None = None
    tick: Callable[[], None] | None = None
    housekeeping: float = 0.005  # [s] how often the executor serves everything else
    overruns: int = field(default=0)  # ticks that started a whole period late (deadline re-based)


def _spin_fast(executor, node, fast: FastPath, stop_requested: list) -> None:
    subscriptions = list(fast.subscriptions)
    wait_set = _rclpy.WaitSet(len(subscriptions), 0, 0, 0, 0, 0, node.context.handle)
    period_ns = int(round(fast.period * 1e9)) if fast.period else None
    housekeeping_ns = int(round(fast.housekeeping * 1e9))
    now = time.monotonic_ns()
    next_tick = now + period_ns if period_ns else None
    next_housekeeping = now
    with contextlib.ExitStack() as handles:
        for subscription in subscriptions:
            handles.enter_context(subscription.handle)
        while not stop_requested and not getattr(node, "done", False):
            now = time.monotonic_ns()
            if next_tick is not None and now >= next_tick:
                fast.tick()
                next_tick += period_ns
                if next_tick <= now:  # a whole period was lost: re-base instead of bursting
                    fast.overruns += 1
                    next_tick = now + period_ns
                continue
            if now >= next_housekeeping:
                executor.spin_once(timeout_sec=0)
                next_housekeeping = time.monotonic_ns() + housekeeping_ns
                continue
            deadline = next_housekeeping if next_tick is None else min(next_tick, next_housekeeping)
            wait_set.clear_entities()
            for subscription in subscriptions:
                wait_set.add_subscription(subscription.handle)
            wait_set.wait(max(0, deadline - now))
            for index, subscription in enumerate(subscriptions):
                if wait_set.is_ready("subscription", index):
                    taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
                    if taken is not None:
                        subscription.callback(taken[0])


def run(name: str, node_factory: Callable[[], "rclpy.node.Node"], args: list[str] | None = None) -> int:
    """Run the node built by `node_factory` until a signal or `node.done` becomes true."""
    stop_requested = []

    def request_stop(signum, _frame):
        stop_requested.append(signum)

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        try:
            node = node_factory()
        except (ConfigError, StartupError, ParameterException) as error:
            print(f"{name}: refusing to start: {error}", file=sys.stderr, flush=True)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        fast = node.fast_path() if hasattr(node, "fast_path") else None
        if fast is not None:
            _spin_fast(executor, node, fast, stop_requested)
        while not stop_requested and not getattr(node, "done", False):
            executor.spin_once(timeout_sec=STOP_LATENCY)
        shutdown = getattr(node, "shutdown", None)
        if shutdown is not None:
            shutdown()
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
