"""Rows of the controller's `controller_state` message, written by field name and sent in batches.

One row per controlled joint and step, with the fields of `state_layout.STATE_FIELDS`; B steps
(the controller's `state_batch`) fill one message. The rows are written in place into the
serialized message (a numpy view of its data), so a full batch is published as it stands.
Columns are found by field name (`FIELD_INDEX`), never by position, so fields can be added to
the layout without touching the writer. No ROS import: testable on its own.
"""

from __future__ import annotations

import numpy as np

from rbf_controller.core.control_law import ControlStep
from rbf_controller.core.state_layout import STATE_FIELDS

FIELD_INDEX = {name: index for index, name in enumerate(STATE_FIELDS)}
FLUSH_AFTER_NS = 50_000_000  # a partial batch waits at most this long after its last step [ns, steady clock]
# (position in ControlStep, column) of every field the control law computes
_STEP_COLUMNS = tuple((position, FIELD_INDEX[name]) for position, name in enumerate(ControlStep._fields))
_STAMP, _REFERENCE, _REFERENCE_VELOCITY, _POSITION, _VELOCITY = (
    FIELD_INDEX[name] for name in ("stamp", "reference", "reference_velocity", "position", "velocity"))


def _row_sources() -> tuple[int, ...] | None:
    """For each column, where `add` takes its value: -1 the stamp, 0-3 reference, reference
    velocity, position, velocity, 4 + i the ControlStep's field i; None when a column has no
    source (then `add` writes column by column, leaving it as it is)."""
    sources = {_STAMP: -1, _REFERENCE: 0, _REFERENCE_VELOCITY: 1, _POSITION: 2, _VELOCITY: 3}
    sources.update({column: 4 + position_in_step for position_in_step, column in _STEP_COLUMNS})
    if sorted(sources) != list(range(len(STATE_FIELDS))):
        return None
    return tuple(sources[column] for column in range(len(STATE_FIELDS)))


_ROW_SOURCES = _row_sources()


class StateBatch:
    """`size` steps of rows for `n_joints` joints: `samples` has shape (size, n_joints, F).

    buffer: the float64 storage to write into, a flat numpy array of size·n·F values (the data
    inside the serialized message, `ros.common.serialized_float64_data`); None: a buffer of its own. `count` steps are filled; `last_ns` is the
    steady-clock time [ns] of the latest.
    """

    def __init__(self, n_joints: int, size: int, buffer=None, flush_after_ns: int = FLUSH_AFTER_NS) -> None:
        shape = (size, n_joints, len(STATE_FIELDS))
        self.samples = np.zeros(shape) if buffer is None else buffer.reshape(shape)
        self.count = 0
        self.last_ns = 0
        self.flush_after_ns = flush_after_ns

    def add(self, now_ns: int, stamp_s: float, reference, reference_velocity, position, velocity,
            step: ControlStep) -> bool:
        """Write one step's rows (stamp [s]; arrays of shape (n_joints,)); True when the batch is
        full: `samples` then holds it, and the next `add` starts a new one."""
        rows = self.samples[self.count]
        if _ROW_SOURCES is not None and len(rows) == 1:
            # One joint (the single link, each step): the row as one list of Python floats, one write
            # (a dozen column writes of one value each cost more than the values).
            sources = (reference, reference_velocity, position, velocity) + tuple(step)
            values = [float(sources[source][0]) if source >= 0 else stamp_s for source in _ROW_SOURCES]
            rows[0] = values
        else:
            rows[:, _STAMP] = stamp_s
            rows[:, _REFERENCE] = reference
            rows[:, _REFERENCE_VELOCITY] = reference_velocity
            rows[:, _POSITION] = position
            rows[:, _VELOCITY] = velocity
            for position_in_step, column in _STEP_COLUMNS:
                rows[:, column] = step[position_in_step]
        self.last_ns = now_ns
        self.count += 1
        if self.count == len(self.samples):
            self.count = 0
            return True
        return False

    def due(self, now_ns: int) -> bool:
        """Whether a partial batch has waited longer than `flush_after_ns` since its last step."""
        return bool(self.count) and now_ns - self.last_ns > self.flush_after_ns

    def due_ns(self) -> int | None:
        """Steady-clock time [ns] at which the partial batch becomes `due`; None when no step waits."""
        return self.last_ns + self.flush_after_ns + 1 if self.count else None

    def take_partial(self) -> np.ndarray | None:
        """The rows of a batch that is not full, (count, n_joints, F) (a copy), and start a new
        batch; None when no step is waiting."""
        if not self.count:
            return None
        rows = self.samples[:self.count].copy()
        self.count = 0
        return rows
