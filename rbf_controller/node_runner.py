"""Start a node, spin it, and stop it cleanly on SIGINT or SIGTERM.

rclpy's own signal handlers shut the context down under the executor, which makes a spinning
executor raise (SIGINT gave an RCLError traceback and exit code 1 here). So rclpy is started
without them; our handlers only set a flag, and the spin loop checks it between waits of at
most `STOP_LATENCY` seconds. Then the node's `shutdown()` (finish files, send a last command)
runs while ROS is still up, and the process exits with code 0.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from .core.validation import ConfigError

STOP_LATENCY = 0.1  # [s] longest time between a signal and the start of the shutdown


class StartupError(Exception):
    """A node refused to start; the message says why (printed, exit code 2)."""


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
        except (ConfigError, StartupError) as error:
            print(f"{name}: refusing to start: {error}", file=sys.stderr, flush=True)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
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
