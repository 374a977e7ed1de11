"""Checking and selecting what arrives from outside: joint states and reference trajectories.

Pure functions over plain sequences, so the nodes stay thin and every refusal is testable
without ROS. A refusal is an `InputRejected` with a short `reason` key (counted in diagnostics)
and a human-readable message.
"""

from __future__ import annotations

import bisect

from collections.abc import Sequence

import numpy as np


class InputRejected(ValueError):
    """An input message was not used. `reason` is a stable key for counting."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class JointSelector:
    """Picks the controlled joints, by name, out of messages that may carry more joints.

    The name → index map is cached for the last name list seen: a driver sends the same names
    every time, so the lookup costs one list comparison per message.
    """

    def __init__(self, joints: Sequence[str]) -> None:
        self.joints = tuple(joints)
        self._names: tuple[str, ...] | None = None
        self._index: np.ndarray | None = None

    def indices(self, names: Sequence[str]) -> np.ndarray:
        # A decoder that hands out the same tuple for the same names is matched by identity.
        if names is not self._names and tuple(names) != self._names:
            position = {name: i for i, name in enumerate(names)}
            missing = [j for j in self.joints if j not in position]
            if missing:
                raise InputRejected("missing_joint", f"message lacks joint(s) {', '.join(missing)}; "
                                                     f"it has: {', '.join(names) or 'none'}")
            self._names, self._index = tuple(names), np.array([position[j] for j in self.joints])
        return self._index

    def state(self, names: Sequence[str], position, velocity) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], q' [rad/s]) of the controlled joints from a JointState's arrays."""
        if len(position) != len(names) or len(velocity) != len(names):
            raise InputRejected("length_mismatch", f"{len(names)} names but {len(position)} positions and "
                                                   f"{len(velocity)} velocities")
        index = self.indices(names)
        q = np.asarray(position, dtype=float)[index]
        q_dot = np.asarray(velocity, dtype=float)[index]
        if not (np.isfinite(q).all() and np.isfinite(q_dot).all()):
            raise InputRejected("non_finite", f"non-finite position or velocity: q = {q}, q' = {q_dot}")
        return q, q_dot


class SampledTrajectory:
    """A reference as samples, held between them: at time τ the last sample at or before τ is used.

    times_ns: (M,) int64, non-decreasing, nanoseconds from the trajectory's start; positions,
    velocities, accelerations: (M, n) [rad, rad/s, rad/s²]. Integer times make the lookup exact,
    so a trajectory sampled at the control period gives the controller exactly those samples.
    Before the first sample the first is held; past the last, its position is held at rest.
    """

    def __init__(self, times_ns, positions, velocities, accelerations) -> None:
        self.times_ns = np.asarray(times_ns, dtype=np.int64)
        self.positions = np.asarray(positions, dtype=float)
        self.velocities = np.asarray(velocities, dtype=float)
        self.accelerations = np.asarray(accelerations, dtype=float)
        self._rest = np.zeros(self.positions.shape[1])
        self._times = self.times_ns.tolist()  # bisect on a list: a tenth of np.searchsorted's cost per call
        self._last_time = self._times[-1]

    def __len__(self) -> int:
        return len(self.times_ns)

    def at(self, tau_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        index = bisect.bisect_right(self._times, tau_ns) - 1
        if index < 0:
            index = 0
        if tau_ns > self._last_time and len(self._times) > 1:
            return self.positions[-1], self._rest, self._rest
        return self.positions[index], self.velocities[index], self.accelerations[index]


def trajectory_from_points(joint_names: Sequence[str], selector: JointSelector, times_ns, positions, velocities,
                           accelerations) -> SampledTrajectory:
    """Check and convert JointTrajectory points for the controlled joints.

    times_ns: one time_from_start [ns] per point; positions, velocities, accelerations: one array
    per point, indexed like `joint_names` (empty velocities/accelerations mean zero). Converted
    in bulk: a 62 s trajectory at 500 Hz has 31,000 points, and the controller's loop waits.
    """
    count = len(times_ns)
    if count == 0:
        raise InputRejected("empty_reference", "reference has no points")
    index = selector.indices(list(joint_names))
    width = len(joint_names)
    columns = []
    for field, per_point in (("positions", positions), ("velocities", velocities), ("accelerations", accelerations)):
        lengths = {len(values) for values in per_point}
        if field != "positions" and lengths == {0}:
            columns.append(np.zeros((count, len(index))))
            continue
        if lengths != {width}:
            raise InputRejected("length_mismatch", f"reference {field} have {sorted(lengths)} values "
                                                   f"for {width} joint names")
        columns.append(np.array(per_point, dtype=float).reshape(count, width)[:, index])
    if not all(np.isfinite(c).all() for c in columns):
        raise InputRejected("non_finite", "reference has non-finite values")
    times = np.asarray(times_ns, dtype=np.int64)
    if (np.diff(times) < 0).any():
        raise InputRejected("unordered", "reference times_from_start decrease")
    return SampledTrajectory(times, *columns)
