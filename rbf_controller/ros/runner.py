"""Start a node, spin it, and stop it cleanly on SIGINT or SIGTERM.

rclpy's own signal handlers shut the context down under the executor, which makes a spinning
executor raise (SIGINT gave an RCLError traceback and exit code 1 here). So rclpy is started
without them; our handlers only set a flag, and the spin loop checks it between waits of at
most `STOP_LATENCY` seconds. Then the node's `shutdown()` (finish files, send a last command)
runs while ROS is still up, and the process exits with code 0, or with the node's `exit_code`
attribute if it set one (a recorder that could not write its bag; it also sets `done`).

The fast path. rclpy's SingleThreadedExecutor rebuilds its wait set in Python at every wake-up,
at a cost that grows with the node's entities (parameter services, timers, QoS-event handlers):
measured here, a two-process ping-pong ran 1,300 round trips/s through it and 4,200/s through a
wait set holding only the subscription. A node may therefore name the few subscriptions its
hot path depends on, and periodic calls (`FastPath`). The runner then waits on those alone,
with rclpy's own wait-set and take primitives, and serves everything else (parameters, timers,
other topics) through the ordinary executor once per `housekeeping` period. Periodic calls are
kept on the steady clock with absolute deadlines, so they do not drift and their jitter is the
scheduler's wake-up latency.
"""

from __future__ import annotations

import contextlib
import gc
import resource
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription

from rbf_controller.core.validation import ConfigError

STOP_LATENCY = 0.1  # [s] longest time between a signal and the start of the shutdown
CATCH_UP_LIMIT = 10  # periods a periodic call may fall behind before its schedule is re-based


class StartupError(Exception):
    """A node refused to start; the message says why (printed, exit code 2)."""


@dataclass
class FastPath:
    """What a node's hot path waits on: subscriptions, and periodic calls on the steady clock.

    `subscriptions` is a sequence, or a callable returning the current ones for a node that
    subscribes while it runs (the recorder discovers its topics). `timers` are (period [s],
    callback) pairs kept as absolute deadlines: a late call does not shift the next one, and
    missed calls are made up, unless `CATCH_UP_LIMIT` periods were lost (then the schedule is
    re-based and counted in `overruns`). While a periodic call runs, `deadline_ns` holds the
    steady-clock time (time.monotonic_ns) it was due at. `alarm`, if given, is a one-shot
    deadline the node moves as it goes: `alarm()` returns the steady-clock time [ns] at which
    `on_alarm()` is due, or None for none (a watchdog: due exactly when the latest input
    expires, rather than found by the next periodic check); it is asked again at every wake-up.
    Everything else (parameter services, rclpy timers, other subscriptions, /clock) is served by
    the executor every `housekeeping` seconds.
    """

    subscriptions: Sequence | Callable[[], Sequence] = ()
    timers: Sequence[tuple[float, Callable[[], None]]] = ()
    housekeeping: float = 0.05  # [s]
    alarm: Callable[[], int | None] | None = None
    on_alarm: Callable[[], None] | None = None
    overruns: int = field(default=0)
    deadline_ns: int = field(default=0)

    def current_subscriptions(self) -> list:
        return list(self.subscriptions() if callable(self.subscriptions) else self.subscriptions)


def wait_for_ready(wait_set, subscriptions: Sequence, timeout_ns: int) -> list[int]:
    """Wait up to `timeout_ns` on `subscriptions` with `wait_set` (an `_rclpy.WaitSet` sized for
    them); the indices of those with a message. Their handles are held while waiting, as
    rclpy's executor does."""
    with contextlib.ExitStack() as handles:
        wait_set.clear_entities()
        for subscription in subscriptions:
            handles.enter_context(subscription.handle)
            wait_set.add_subscription(subscription.handle)
        wait_set.wait(timeout_ns)
        return [i for i in range(len(subscriptions)) if wait_set.is_ready("subscription", i)]


def _deliver(subscription) -> None:
    """Take one message from `subscription` and run its callback, as rclpy's executor would."""
    with subscription.handle:
        taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
    _dispatch(subscription, taken)


def _dispatch(subscription, taken) -> None:
    if taken is None:
        return
    if subscription._callback_type is Subscription.CallbackType.WithMessageInfo:
        subscription.callback(*taken)
    else:
        subscription.callback(taken[0])


def _spin_fast(executor, node, fast: FastPath, stop_requested: list) -> None:
    now = time.monotonic_ns()
    periods = [int(round(period * 1e9)) for period, _ in fast.timers]
    callbacks = [callback for _, callback in fast.timers]
    deadlines = [now + period for period in periods]
    housekeeping_ns = int(round(fast.housekeeping * 1e9))
    next_housekeeping = now
    wait_set, wait_set_size = None, -1
    while not stop_requested and not getattr(node, "done", False):
        now = time.monotonic_ns()
        due = next((i for i, deadline in enumerate(deadlines) if now >= deadline), None)
        if due is not None:
            fast.deadline_ns = deadlines[due]
            callbacks[due]()
            deadlines[due] += periods[due]
            # A late call is made up at once, so the average rate stays exact (a simulated joint
            # keeps its time in step with the wall clock); only after falling CATCH_UP_LIMIT
            # periods behind is the schedule re-based, counted as an overrun.
            if now - deadlines[due] > CATCH_UP_LIMIT * periods[due]:
                fast.overruns += 1
                deadlines[due] = now + periods[due]
            continue
        alarm_ns = fast.alarm() if fast.alarm is not None else None
        if alarm_ns is not None and now >= alarm_ns:
            fast.on_alarm()
            continue
        if now >= next_housekeeping:
            executor.spin_once(timeout_sec=0)
            next_housekeeping = time.monotonic_ns() + housekeeping_ns
            continue
        subscriptions = fast.current_subscriptions()
        deadline = min([next_housekeeping, *deadlines])
        if alarm_ns is not None and alarm_ns < deadline:
            deadline = alarm_ns
        if not subscriptions:  # rcl refuses to wait on an empty wait set
            time.sleep(max(0, deadline - now) * 1e-9)
            continue
        if len(subscriptions) != wait_set_size:
            wait_set_size = len(subscriptions)
            wait_set = _rclpy.WaitSet(wait_set_size, 0, 0, 0, 0, 0, node.context.handle)
        if wait_set_size == 1:
            # The nodes' usual case, once per message: wait and take under one hold of the handle.
            subscription = subscriptions[0]
            handle = subscription.handle
            with handle:
                wait_set.clear_entities()
                wait_set.add_subscription(handle)
                wait_set.wait(max(0, deadline - now))
                taken = (handle.take_message(subscription.msg_type, subscription.raw)
                         if wait_set.is_ready("subscription", 0) else None)
            _dispatch(subscription, taken)
            continue
        for index in wait_for_ready(wait_set, subscriptions, max(0, deadline - now)):
            _deliver(subscriptions[index])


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
        # The start-up objects never die: move them out of the collector's sight, and collect
        # the young generation rarely. A full collection inside a 2 ms period is a missed slot.
        gc.collect()
        gc.freeze()
        gc.set_threshold(50_000, 50, 1000)
        fast = node.fast_path() if hasattr(node, "fast_path") else None
        exit_code = 0
        try:
            if fast is not None:
                _spin_fast(executor, node, fast, stop_requested)
            while not stop_requested and not getattr(node, "done", False):
                executor.spin_once(timeout_sec=STOP_LATENCY)
        except Exception:  # a bug: say so, but still run shutdown (a recorder still closes its bag)
            node.get_logger().fatal("unexpected error, shutting down:\n" + traceback.format_exc())
            exit_code = 1
        shutdown = getattr(node, "shutdown", None)
        if shutdown is not None:
            shutdown()
        exit_code = exit_code or getattr(node, "exit_code", 0)  # the node's own verdict on its run
        usage = resource.getrusage(resource.RUSAGE_SELF)
        node.get_logger().info(f"stopping: {usage.ru_utime + usage.ru_stime:.2f} s CPU, "
                               f"peak resident memory {usage.ru_maxrss / 1024:.0f} MiB")
        return exit_code
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
