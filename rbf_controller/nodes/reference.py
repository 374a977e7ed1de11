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
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Duration
from rclpy.node import Node
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rbf_controller.core.trajectories import SHAPES, ReferenceConfig, sample
from rbf_controller.core.validation import ConfigError, check_choice, check_real
from rbf_controller.ros.common import LATCHED
from rbf_controller.ros.parameters import ConfigParameters, Param
from rbf_controller.ros.runner import run

MODES = ("trajectory", "stream")
POSITIVE = dict(low=0.0, low_open=True)

# The wave (core.trajectories.ReferenceConfig, which checks the same ranges); all read-only: a
# latched trajectory is published once.
WAVE_PARAMETERS = (
    Param("shape", "sine", "wave shape", check=check_choice, limits=dict(choices=SHAPES), read_only=True),
    Param("amplitude", 0.35, "[rad] half the peak-to-peak swing", check=check_real, limits=POSITIVE,
          read_only=True),
    Param("period", 10.0, "[s] period of the wave", check=check_real, limits=POSITIVE, read_only=True),
    Param("offset", 0.0, "[rad] centre of the wave, held before it starts", check=check_real, read_only=True),
    Param("start_delay", 1.0, "[s] time at the offset before the wave starts", check=check_real,
          limits=dict(low=0.0), read_only=True),
)
PUBLISHING_PARAMETERS = (
    Param("joints", ["shoulder_joint"], "joint names of the reference", read_only=True),
    Param("mode", "trajectory", "trajectory: the whole wave once (latched); stream: setpoints",
          check=check_choice, limits=dict(choices=MODES), read_only=True),
    Param("duration", 62.0, "[s] length of the published trajectory", check=check_real, limits=POSITIVE,
          read_only=True),
    Param("sample_period", 0.002, "[s] spacing of the trajectory points / stream period", check=check_real,
          limits=POSITIVE, read_only=True),
)


@dataclass(frozen=True)
class PublishingConfig:
    """How the wave is published: to `joints` (names, at least one), in `mode`, over `duration`
    [s] > 0 (trajectory mode), every `sample_period` [s] > 0. Checked by `PUBLISHING_PARAMETERS`."""

    joints: tuple[str, ...]
    mode: str
    duration: float
    sample_period: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints:
            raise ConfigError("joints is empty; name at least one joint")
        for param in PUBLISHING_PARAMETERS[1:]:
            object.__setattr__(self, param.attribute, param.checked(getattr(self, param.attribute)))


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
        self.config = ConfigParameters(self, WAVE_PARAMETERS, ReferenceConfig).config
        publishing = ConfigParameters(self, PUBLISHING_PARAMETERS, PublishingConfig).config
        self.joints, self.sample_period = list(publishing.joints), publishing.sample_period
        self._publisher = self.create_publisher(JointTrajectory, "reference", LATCHED)
        if publishing.mode == "trajectory":
            message = trajectory_message(self.config, self.joints, publishing.duration, self.sample_period)
            self._publisher.publish(message)
            self.get_logger().info(f"published a {self.config.shape} trajectory of {len(message.points)} points "
                                   f"({publishing.duration:g} s)")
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
