"""The active reference and the time it is sampled at.

A reference trajectory is sampled at τ = t − t0, t the control time of the step, where t0 is the
message's header stamp or, when the stamp is zero, the control time of the first step that uses
it: the trajectory starts when control does, so a run whose clock starts with its first sample
(lock-step) or late (a slow start) begins at τ = 0. A new reference comes from the
`ReferenceLoader`, which decoded and checked it on its own thread; it is switched to between two
steps, never inside one, and only if the bounds it was checked against still hold (a limit may
have been lowered while it was decoded). No ROS import.
"""

from __future__ import annotations

import numpy as np

from rbf_controller.core.inputs import InputBounds, InputRejected, SampledTrajectory
from rbf_controller.nodes.reference_loader import LoadedReference, ReferenceLoader


class ReferenceClock:
    """`trajectory`: the reference in use (None: none yet, or dropped); `start_ns`: its t0 [ns]
    (None until the first step that uses an unstamped one); `dropped`: the last reference was
    dropped (`drop`) and no new one taken since."""

    def __init__(self, loader: ReferenceLoader) -> None:
        self.loader = loader
        self.trajectory: SampledTrajectory | None = None
        self.start_ns: int | None = None
        self.dropped = False

    @property
    def commanding(self) -> bool:
        """Whether the joint is commanded: with a reference, or with PWM 0 after one was dropped.
        Before the first reference nothing is commanded (the driver's own timeout holds the
        joint); after a drop the joint was being driven, and PWM 0 must keep coming."""
        return self.trajectory is not None or self.dropped

    def take(self, bounds: InputBounds) -> LoadedReference | InputRejected | None:
        """Switch to the reference the loader finished, if any, and return it; the refusal when it
        was refused (the previous reference stays); None when none was finished."""
        loaded = self.loader.take()
        if loaded is None:
            return None
        if loaded.rejection is not None:
            return loaded.rejection
        refusal = None if loaded.bounds is bounds else bounds.reference_refusal(loaded.trajectory.peaks())
        if refusal is not None:
            self.loader.retire(loaded.trajectory)
            return InputRejected(refusal.reason, f"reference beyond the limits lowered while it was decoded: {refusal}")
        self.loader.retire(self.trajectory)  # a large one is freed off the control thread
        self.trajectory = loaded.trajectory
        self.start_ns = loaded.stamp_ns or None
        self.dropped = False
        return loaded

    def at(self, control_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_ref [rad], q_ref' [rad/s], q_ref'' [rad/s²]), shape (n_joints,), at control time
        `control_ns` [ns]; the first call for an unstamped reference starts it."""
        if self.start_ns is None:
            self.start_ns = control_ns
        return self.trajectory.at(control_ns - self.start_ns)

    def drop(self) -> None:
        """No reference any more (it lies outside lowered bounds): PWM 0 until a new one."""
        self.loader.retire(self.trajectory)
        self.trajectory = None
        self.dropped = True
