"""One trial of one joint as arrays of the controller's state fields.

The one type that both the offline simulation and the bag reader return, and that the results
pipeline (tables, figures, report) takes: wherever a trial came from, it is read the same way.

    trace["position"]      (N,) float64, read-only; field names as `state_layout.STATE_FIELDS`
    trace.position         the same, as an attribute
    "weight_norm" in trace  whether the field was recorded
    len(trace)             N samples
    trace.time             stamp − first stamp [s], so real-time and lock-step runs start at 0

Units as on the wire: stamp [s], angles [rad], rates [rad/s], d^ [rad/s²], torque [N·m], pwm [-].
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from rbf_controller.core.state_layout import STAMP_FIELD


def _read_only(name: str, values: object) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"field {name!r} must be 1-D, got shape {array.shape}")
    if array.flags.writeable:  # the caller may still write to its own array: keep a copy
        array = array.copy()
        array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Trace:
    """The recorded fields of one joint over one trial, on one time base.

    arrays          {field name: (N,) float64}, read-only, `stamp` [s] among them, increasing
    label           the controller's label in tables and legends, e.g. "gaussian" or a bag name
    joint           the joint's name ("" when not known)
    reference_name  the reference it tracked, e.g. "square"; None when not known
    shape           that reference's shape ("square", "triangle", "sine"); None when not known
    pwm_limit       |PWM| of saturation [-]; None when not known
    weight_bound    μ, the projection bound on ‖w‖; None when not known
    origin          where the trace came from: the study's Trial, or what the bag reader read
                    (files, truncation, notes); None when not given
    """

    arrays: Mapping[str, np.ndarray]
    label: str = ""
    joint: str = ""
    reference_name: str | None = None
    shape: str | None = None
    pwm_limit: float | None = None
    weight_bound: float | None = None
    origin: object | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        arrays = {name: _read_only(name, values) for name, values in self.arrays.items()}
        if STAMP_FIELD not in arrays:
            raise ValueError(f"a trace needs the {STAMP_FIELD!r} field; got {', '.join(arrays) or 'none'}")
        size = arrays[STAMP_FIELD].size
        for name, values in arrays.items():
            if values.size != size:
                raise ValueError(f"field {name!r} has {values.size} samples, {STAMP_FIELD} has {size}")
        object.__setattr__(self, "arrays", arrays)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise KeyError(f"field {name!r} was not recorded; recorded: {', '.join(self.arrays)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.arrays

    def __getattr__(self, name: str) -> np.ndarray:
        # Only for names that are not attributes: the fields, e.g. trace.position.
        arrays = self.__dict__.get("arrays")
        if arrays is not None and name in arrays:
            return arrays[name]
        raise AttributeError(f"{type(self).__name__} has no attribute or recorded field {name!r}")

    def __repr__(self) -> str:
        known = {"label": self.label, "joint": self.joint, "reference_name": self.reference_name, "shape": self.shape,
                 "pwm_limit": self.pwm_limit, "weight_bound": self.weight_bound}
        metadata = "".join(f", {name}={value!r}" for name, value in known.items() if value not in (None, ""))
        return f"Trace({len(self)} samples of {', '.join(self.arrays)}{metadata})"

    def __len__(self) -> int:
        return int(self.arrays[STAMP_FIELD].size)

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.arrays)

    @property
    def stamp(self) -> np.ndarray:
        """(N,) the controller's clock at each step [s]."""
        return self.arrays[STAMP_FIELD]

    @property
    def time(self) -> np.ndarray:
        """(N,) stamp − first stamp [s]."""
        stamp = self.stamp
        return stamp - stamp[0] if stamp.size else stamp

    def with_fields(self, **arrays: object) -> "Trace":
        """A copy with `arrays` added or replaced (e.g. an error computed from position − reference)."""
        return replace(self, arrays={**self.arrays, **arrays})

    def labelled(self, **metadata: object) -> "Trace":
        """A copy with the metadata fields (label, reference_name, shape, ...) changed."""
        return replace(self, **metadata)
