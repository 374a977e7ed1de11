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
with rclpy's own wait-set and take primitives (ros.rclpy_internals), and serves everything else
(parameters, timers, other topics) through the ordinary executor once per `housekeeping`
period. Periodic calls are kept on the steady clock with absolute deadlines, so they do not
drift and their jitter is the scheduler's wake-up latency.
"""

from __future__ import annotations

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
from rclpy.signals import SignalHandlerOptions

from rbf_controller.core.validation import ConfigError
from rbf_controller.ros.environment import domain_id_refusal
from rbf_controller.ros.rclpy_internals import RCLError, SubscriptionWaitSet, run_callback, take, use_quick_logger
from rbf_controller.ros.realtime import RealtimeRefused, configure_realtime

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
    the executor every `housekeeping` seconds, right after a hot-path call (then the next one is
    furthest away), or a period later on its own when none comes.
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


def _spin_fast(executor, node, fast: FastPath, stop_requested: list) -> None:
    now = time.monotonic_ns()
    periods = [int(round(period * 1e9)) for period, _ in fast.timers]
    callbacks = [callback for _, callback in fast.timers]
    deadlines = [now + period for period in periods]
    housekeeping_ns = int(round(fast.housekeeping * 1e9))
    next_housekeeping = now
    wait_set = None
    # Whether the previous turn of the loop ran a hot-path call. Housekeeping that falls due is
    # served right after one, when the next message or period is furthest away: a parameter
    # change's callback (validation, building the core: about 1 ms on the arm) then fits
    # between two steps instead of delaying the one whose JointState arrives meanwhile. Only
    # when no hot-path call comes for another `housekeeping` period is it served on its own.
    after_hot_call = True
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
            after_hot_call = True
            continue
        alarm_ns = fast.alarm() if fast.alarm is not None else None
        if alarm_ns is not None and now >= alarm_ns:
            fast.on_alarm()
            after_hot_call = True
            continue
        if now >= next_housekeeping and (after_hot_call or now >= next_housekeeping + housekeeping_ns):
            executor.spin_once(timeout_sec=0)
            next_housekeeping = time.monotonic_ns() + housekeeping_ns
            after_hot_call = False
            continue
        after_hot_call = False
        subscriptions = fast.current_subscriptions()
        housekeeping_deadline = next_housekeeping if now < next_housekeeping else next_housekeeping + housekeeping_ns
        deadline = min([housekeeping_deadline, *deadlines])
        if alarm_ns is not None and alarm_ns < deadline:
            deadline = alarm_ns
        if not subscriptions:  # rcl refuses to wait on an empty wait set
            time.sleep(max(0, deadline - now) * 1e-9)
            continue
        if wait_set is None or wait_set.size != len(subscriptions):
            wait_set = SubscriptionWaitSet(len(subscriptions), node.context)
        if wait_set.size == 1:  # the nodes' usual case, once per message
            taken = wait_set.wait_and_take(subscriptions[0], max(0, deadline - now))
            run_callback(subscriptions[0], taken)
            after_hot_call = taken is not None
            continue
        for index in wait_set.wait(subscriptions, max(0, deadline - now)):
            run_callback(subscriptions[index], take(subscriptions[index]))
            after_hot_call = True


def collect_for_hot_loop() -> None:
    """Set the garbage collector for a node whose loop has a period of a few milliseconds.

    The start-up objects (rclpy, numpy, the node: about 37,000 tracked objects once the plant or
    the controller is built) never die, yet every full collection walks them: 10 ms here (median
    of 20 on 2 CPUs shared with other work, 70 ms while they were busy), five 2 ms periods or
    more, against 0.001 ms once they are frozen (benchmarks/gc_pause.py). So they are collected
    once, moved out of the collector's sight (gc.freeze), and the young generation is collected
    rarely (the loop's own garbage is freed by reference counting).
    """
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 50, 1000)


def run(name: str, node_factory: Callable[[], "rclpy.node.Node"], args: list[str] | None = None, *,
        hot_loop_gc: bool = False) -> int:
    """Run the node built by `node_factory` until a signal or `node.done` becomes true.

    A ROS_DOMAIN_ID that DDS cannot use (`ros.environment`) makes it refuse to start (exit code 2), in
    one line, before rclpy starts. Once the node is built its real-time options are declared and
    applied (`ros.realtime`:
    thread_priority, cpu_affinity, lock_memory, realtime_required; the report is `node.realtime`);
    a refused option the node requires makes it refuse to start (exit code 2), in one line.
    `hot_loop_gc`: set the garbage collector for a millisecond loop (`collect_for_hot_loop`) once
    the node is built; a node without such a loop (the reference, the recorder, whose keep-all
    queues absorb a pause) leaves Python's default.
    """
    refusal = domain_id_refusal()  # before rclpy, whose own error would not name the variable
    if refusal is not None:
        print(f"{name}: refusing to start: {refusal}", file=sys.stderr, flush=True)
        return 2
    stop_requested = []

    def request_stop(signum, _frame):
        stop_requested.append(signum)

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as error:
        # rcl's own parsing of the ROS arguments, e.g. a --params-file that is not valid YAML or
        # holds YAML aliases (rcl "will not support aliasing"): one line, not a traceback.
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        reason = str(error).split("\n")[0].split(", at /")[0].rstrip(", ")
        print(f"{name}: refusing to start: {reason}", file=sys.stderr, flush=True)
        return 2
    node = None
    try:
        try:
            node = node_factory()
            use_quick_logger(node)  # a log line costs microseconds, not half a control period
            # After the build, so the threads it started get them too; before the first wait.
            configure_realtime(node)
        except (ConfigError, StartupError, ParameterException, RealtimeRefused) as error:
            print(f"{name}: refusing to start: {error}", file=sys.stderr, flush=True)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        if hot_loop_gc:
            collect_for_hot_loop()
        try:
            # May open hardware (the controller's hardware:=qarm_hil card): after the checks above.
            fast = node.fast_path() if hasattr(node, "fast_path") else None
        except (ConfigError, StartupError) as error:
            print(f"{name}: refusing to start: {error}", file=sys.stderr, flush=True)
            return 2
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
