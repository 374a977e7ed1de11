"""`reference`: square, triangle and sine references on `reference` (trajectory_msgs/JointTrajectory).

    reference --ros-args -p shape:=sine -p amplitude:=0.35 -p period:=10.0
    reference --ros-args -p mode:=stream -p shape:=square

mode `trajectory` (default): the whole wave over `duration`, sampled every `sample_period`, in one
message published once on a latched (transient-local) topic, header.stamp zero so that the
controller starts it when it receives it. The controller then samples it at its own clock, which
makes lock-step runs deterministic: sample k is exactly the wave at k · sample_period.

mode `stream`: one-point setpoints at 1 / sample_period on the node clock, the wave at the time
elapsed since the node started. For live use; its timing depends on message delivery.

Every joint in `joints` gets the same wave. Positions [rad], velocities [rad/s], accelerations
[rad/s²] (REP 103).
"""

from __future__ import annotations

import sys

import numpy as np
from builtin_interfaces.msg import Duration
from rclpy.node import Node
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rbf_controller.core.trajectories import SHAPES, ReferenceConfig, sample
from rbf_controller.core.validation import ConfigError, check_choice, check_real
from rbf_controller.ros.runner import run
from rbf_controller.ros.common import LATCHED, declare, parameter_values

MODES = ("trajectory", "stream")


def trajectory_message(config: ReferenceConfig, joints, duration: float, sample_period: float) -> JointTrajectory:
    """The wave sampled at k · sample_period, k = 0 .. duration / sample_period - 1."""
    samples = int(round(duration / sample_period))
    times = np.arange(samples) * sample_period
    position, velocity, acceleration = sample(config, times)
    times_ns = np.round(times * 1e9).astype(np.int64)
    width = len(joints)
    message = JointTrajectory(joint_names=list(joints))
    message.points = [
        JointTrajectoryPoint(positions=[p] * width, velocities=[v] * width, accelerations=[a] * width,
                             time_from_start=Duration(sec=int(t // 1_000_000_000), nanosec=int(t % 1_000_000_000)))
        for p, v, a, t in zip(position.tolist(), velocity.tolist(), acceleration.tolist(), times_ns.tolist())
    ]
    return message


class ReferenceNode(Node):
    def __init__(self) -> None:
        super().__init__("reference")
        declare(self, "shape", "sine", "wave shape", constraints="one of: " + ", ".join(SHAPES), read_only=True)
        declare(self, "amplitude", 0.35, "[rad] half the peak-to-peak swing", constraints="> 0", read_only=True)
        declare(self, "period", 10.0, "[s] period of the wave", constraints="> 0", read_only=True)
        declare(self, "offset", 0.0, "[rad] centre of the wave, held before it starts", read_only=True)
        declare(self, "start_delay", 1.0, "[s] time at the offset before the wave starts", constraints=">= 0",
                read_only=True)
        declare(self, "joints", ["shoulder_joint"], "joint names of the reference", read_only=True)
        declare(self, "mode", "trajectory", "trajectory: the whole wave once (latched); stream: setpoints",
                constraints="one of: " + ", ".join(MODES), read_only=True)
        declare(self, "duration", 62.0, "[s] length of the published trajectory", constraints="> 0", read_only=True)
        declare(self, "sample_period", 0.002, "[s] spacing of the trajectory points / stream period",
                constraints="> 0", read_only=True)
        values = parameter_values(self, ("shape", "amplitude", "period", "offset", "start_delay"))
        self.config = ReferenceConfig(**values)
        options = parameter_values(self, ("joints", "mode", "duration", "sample_period"))
        self.joints = list(options["joints"])
        if not self.joints:
            raise ConfigError("joints is empty; name at least one joint")
        mode = check_choice("mode", options["mode"], MODES)
        duration = check_real("duration", options["duration"], low=0.0, low_open=True)
        self.sample_period = check_real("sample_period", options["sample_period"], low=0.0, low_open=True)
        self._publisher = self.create_publisher(JointTrajectory, "reference", LATCHED)
        if mode == "trajectory":
            message = trajectory_message(self.config, self.joints, duration, self.sample_period)
            self._publisher.publish(message)
            self.get_logger().info(f"published a {self.config.shape} trajectory of {len(message.points)} points "
                                   f"({duration:g} s)")
        else:
            self._started_ns = self.get_clock().now().nanoseconds
            self._point = JointTrajectoryPoint()
            self._setpoint = JointTrajectory(joint_names=self.joints, points=[self._point])
            self.create_timer(self.sample_period, self._publish_setpoint)

    def _publish_setpoint(self) -> None:
        elapsed = (self.get_clock().now().nanoseconds - self._started_ns) * 1e-9
        position, velocity, acceleration = (float(v) for v in sample(self.config, elapsed))
        width = len(self.joints)
        self._point.positions, self._point.velocities, self._point.accelerations = (
            [position] * width, [velocity] * width, [acceleration] * width)
        self._publisher.publish(self._setpoint)


def main(argv: list[str] | None = None) -> int:
    return run("reference", ReferenceNode, argv, hot_loop_gc=False)


if __name__ == "__main__":
    sys.exit(main())
