"""`reference`: square, triangle and sine references on `reference` (trajectory_msgs/JointTrajectory).

    reference --ros-args -p shape:=sine -p amplitude:=0.35 -p period:=10.0
    reference --ros-args -p mode:=stream -p shape:=square

mode `trajectory` (default): the whole wave over `duration`, sampled every `sample_period`, in one
message published once on a latched (transient-local) topic, header.stamp zero so that the
controller starts it when it receives it. The controller then samples it at its own clock, which
makes lock-step runs deterministic: sample k is exactly the wave at k · sample_period.

mode `stream`: one-point setpoints at 1 / sample_period on the node clock, the wave at the time
elapsed since the node started. For live use; its timing depends on message delivery.

Every joint in `joints` gets the same wave, each delayed by its entry of `phase_lags` (fractions of
a period in [0, 1), one per joint; none given: 0 for all), e.g. four joints a quarter period apart:

    reference --ros-args -p joints:=[base_joint,shoulder_joint,arm_joint,wrist_joint] \
        -p phase_lags:=[0.0,0.25,0.5,0.75]

A lagged joint holds the offset until its own start (core.trajectories.phase_lagged), in both
modes. Positions [rad], velocities [rad/s], accelerations [rad/s²] (REP 103).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from rbf_controller.core.trajectories import (
    AMPLITUDE_LIMITS, DURATION_LIMITS, MAX_POINTS, OFFSET_LIMITS, PERIOD_LIMITS, SAMPLE_PERIOD_LIMITS, SHAPES,
    START_DELAY_LIMITS, ReferenceConfig, check_phase_lags, check_published_reference, phase_lagged, point_count, sample,
    wave_peaks, wave_samples,
)
from rbf_controller.core.validation import ConfigError, check_choice, check_joint_names, check_real
from rbf_controller.ros.common import LATCHED
from rbf_controller.ros.parameters import ConfigParameters, Param, Parameter
from rbf_controller.ros.runner import run

MODES = ("trajectory", "stream")

# The wave (core.trajectories.ReferenceConfig, which checks the same ranges); all read-only: a
# latched trajectory is published once.
WAVE_PARAMETERS = (
    Param("shape", "sine", "wave shape", check=check_choice, limits=dict(choices=SHAPES), read_only=True),
    Param("amplitude", 0.35, "[rad] half the peak-to-peak swing", check=check_real, limits=AMPLITUDE_LIMITS,
          read_only=True),
    Param("period", 10.0, "[s] period of the wave", check=check_real, limits=PERIOD_LIMITS, read_only=True),
    Param("offset", 0.0, "[rad] centre of the wave, held before it starts", check=check_real,
          limits=OFFSET_LIMITS, read_only=True),
    Param("start_delay", 1.0, "[s] time at the offset before the wave starts", check=check_real,
          limits=START_DELAY_LIMITS, read_only=True),
)
PUBLISHING_PARAMETERS = (
    Param("joints", ["shoulder_joint"], "joint names of the reference", constraints="non-empty, distinct names",
          read_only=True),
    # A typed declaration: an empty list has no ROS type. Not given, it is unset: 0 for every joint.
    Param("phase_lags", Parameter.Type.DOUBLE_ARRAY, "[periods] delay of each joint's wave, one per joint "
          "(not given: 0 for all)", constraints="each in [0, 1); reals ([0.0,0.25], not [0,1])", read_only=True),
    Param("mode", "trajectory", "trajectory: the whole wave once (latched); stream: setpoints",
          check=check_choice, limits=dict(choices=MODES), read_only=True),
    Param("duration", 62.0, "[s] length of the published trajectory", check=check_real, limits=DURATION_LIMITS,
          constraints=f"trajectory mode: duration / sample_period rounds to 1 .. {MAX_POINTS:,} points",
          read_only=True),
    Param("sample_period", 0.002, "[s] spacing of the trajectory points / stream period", check=check_real,
          limits=SAMPLE_PERIOD_LIMITS, read_only=True),
)


@dataclass(frozen=True)
class PublishingConfig:
    """How the wave is published: to `joints` (names, at least one), each delayed by its entry of
    `phase_lags` [periods] in [0, 1) (one per joint; None or empty: 0 for all), in `mode`, over
    `duration` [s] (trajectory mode), every `sample_period` [s]: ranges of
    `PUBLISHING_PARAMETERS`, and in trajectory mode 1 to MAX_POINTS points (`point_count`)."""

    joints: tuple[str, ...]
    phase_lags: tuple[float, ...] | None  # as given; a tuple of one per joint once checked
    mode: str
    duration: float
    sample_period: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", check_joint_names(self.joints))  # the controller's rule
        lags = self.phase_lags if self.phase_lags is not None and len(self.phase_lags) else (0.0,) * len(self.joints)
        if len(lags) != len(self.joints):
            raise ConfigError(f"phase_lags has {len(lags)} entries but joints has {len(self.joints)}; "
                              "give one lag per joint (or none: 0 for all)")
        object.__setattr__(self, "phase_lags", check_phase_lags(lags))
        for param in PUBLISHING_PARAMETERS:
            if param.check is not None:
                object.__setattr__(self, param.attribute, param.checked(getattr(self, param.attribute)))
        if self.mode == "trajectory":
            point_count(self.duration, self.sample_period)  # before anything is allocated


def trajectory_message(joints: Sequence[str], times_ns, positions, velocities, accelerations) -> JointTrajectory:
    """One point per row of (M, len(joints)) positions [rad], velocities [rad/s], accelerations
    [rad/s²], at times_ns (M,) [ns] from the start (e.g. `wave_samples`)."""
    points = []
    for p, v, a, t in zip(*(np.asarray(values).tolist() for values in (positions, velocities, accelerations)),
                          np.asarray(times_ns, dtype=np.int64).tolist()):
        # A point always makes its own time_from_start: setting it costs less than building another.
        point = JointTrajectoryPoint(positions=p, velocities=v, accelerations=a)
        time_from_start = point.time_from_start
        time_from_start.sec, time_from_start.nanosec = divmod(t, 1_000_000_000)
        points.append(point)
    return JointTrajectory(joint_names=list(joints), points=points)


class ReferenceNode(Node):
    def __init__(self) -> None:
        super().__init__("reference")
        self.config = ConfigParameters(self, WAVE_PARAMETERS, ReferenceConfig).config
        try:
            publishing = ConfigParameters(self, PUBLISHING_PARAMETERS, PublishingConfig).config
        except ConfigError as error:
            # DOUBLE_ARRAY: `[0, 1]` is an integer list to ROS, refused by its type alone.
            if not str(error).startswith("parameter phase_lags: "):
                raise
            raise ConfigError("phase_lags must be a list of reals with decimal points, e.g. phase_lags:=[0.0,0.25]; "
                              + str(error).removeprefix("parameter phase_lags: ")) from None
        self.joints, self.sample_period = list(publishing.joints), publishing.sample_period
        self.configs = phase_lagged(self.config, publishing.phase_lags)  # joint i's wave
        self._publisher = self.create_publisher(JointTrajectory, "reference", LATCHED)
        lags = "" if not any(publishing.phase_lags) else \
            ", phase lags " + ", ".join(f"{lag:g}" for lag in publishing.phase_lags) + " periods"
        if publishing.mode == "trajectory":
            samples = wave_samples(self.configs, publishing.duration, self.sample_period)
            check_published_reference(self.joints, *samples)  # ConfigError: refused, nothing published
            message = trajectory_message(self.joints, *samples)
            del samples
            self._publisher.publish(message)
            self.get_logger().info(f"published a {self.config.shape} trajectory of {len(message.points)} points "
                                   f"({publishing.duration:g} s{lags})")
        else:
            # The setpoints are checked at the wave's peaks, as one point (lags do not change them).
            peaks = [np.full((1, len(self.joints)), peak) for peak in wave_peaks(self.config)]
            check_published_reference(self.joints, np.zeros(1, dtype=np.int64), *peaks)
            # Each distinct wave sampled once per setpoint (with no lags: one for every joint).
            self._waves = list(dict.fromkeys(self.configs))
            self._wave_of_joint = [self._waves.index(config) for config in self.configs]
            self._started_ns = self.get_clock().now().nanoseconds
            self._point = JointTrajectoryPoint()
            self._setpoint = JointTrajectory(joint_names=self.joints, points=[self._point])
            self.create_timer(self.sample_period, self._publish_setpoint)
            if lags:
                self.get_logger().info(f"streaming a {self.config.shape} wave{lags}")

    def _publish_setpoint(self) -> None:
        elapsed = (self.get_clock().now().nanoseconds - self._started_ns) * 1e-9
        values = [[float(v) for v in sample(wave, elapsed)] for wave in self._waves]
        self._point.positions, self._point.velocities, self._point.accelerations = (
            [values[wave][k] for wave in self._wave_of_joint] for k in range(3))
        self._publisher.publish(self._setpoint)


def main(argv: list[str] | None = None) -> int:
    return run("reference", ReferenceNode, argv, hot_loop_gc=False)


if __name__ == "__main__":
    sys.exit(main())
