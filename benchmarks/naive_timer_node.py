"""The anchor of benchmarks/realtime.py: a naive rclpy timer node at 500 Hz, as anyone would write it.

    .venv/bin/python benchmarks/naive_timer_node.py            # publishes naive_timer until SIGINT/SIGTERM

rclpy.init(), one node with create_timer(0.002, callback), the callback publishing a new
std_msgs/Float64MultiArray (one value: its tick count) on `naive_timer` (default QoS: depth 10,
reliable, volatile, like the controller's joint_pwm_cmd), rclpy.spin() on the default
SingleThreadedExecutor. Nothing else: no priority, no affinity, no garbage-collector settings,
no package code. What it gets from the machine is what a 500 Hz loop in rclpy gets without any
care, which is what the package's nodes are compared with.

Exits with 0 on SIGINT or SIGTERM (rclpy's default signal handlers shut the context down), after
one line on stdout: the ticks it ran.
"""

from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

PERIOD_S = 0.002
TOPIC = "naive_timer"


class NaiveTimerNode(Node):
    def __init__(self) -> None:
        super().__init__("naive_timer")
        self.ticks = 0
        self.publisher = self.create_publisher(Float64MultiArray, TOPIC, 10)
        self.create_timer(PERIOD_S, self.tick)

    def tick(self) -> None:
        self.ticks += 1
        self.publisher.publish(Float64MultiArray(data=[float(self.ticks)]))


def main() -> int:
    rclpy.init()  # default signal handlers: SIGINT and SIGTERM shut the context down
    node = NaiveTimerNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    print(f"naive_timer: stopping after {node.ticks} ticks", flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
