"""One row of a node's parameter table (`Param`), in plain Python.

A config's parameters are written once, as `Param` rows next to the config that checks them
(e.g. `core.config.CONTROL_PARAMETERS`). From the rows the node declares its ROS parameters
(`ros.parameters`: descriptors, start-up values, run-time checks) and `scripts/parameter_docs.py`
writes the parameter tables of doc/nodes.md. No ROS import here, so a config in core/ can hold
its own rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from rbf_controller.core.validation import check_choice, check_int, check_real, describe_range


@dataclasses.dataclass(frozen=True)
class Param:
    """One parameter of a node.

    name: the ROS name (`nominal.mass`); field: the config attribute it fills ("" = name).
    default: its value when not given; a `rclpy.parameter.Parameter.Type` declares it without a
    value (read as None, e.g. a required list of topics). check, limits: the project's checker
    (`check_real`, `check_int`, `check_choice`) and its keyword arguments (`low`, `high`,
    `low_open`, `high_open`, `choices`): they make the descriptor's range and text, and `checked`.
    per_joint: one value for all joints or a list with one per joint (dynamically typed).
    constraints: further text for `additional_constraints`.
    """

    name: str
    default: Any
    description: str
    check: Callable | None = None
    limits: Mapping = dataclasses.field(default_factory=dict)
    read_only: bool = False
    lower_only: bool = False
    per_joint: bool = False
    field: str = ""
    constraints: str = ""

    @property
    def attribute(self) -> str:
        return self.field or self.name

    def checked(self, value):
        """`value` checked by the row's checker (for a scalar; per-joint values are the config's)."""
        return value if self.check is None else self.check(self.name, value, **self.limits)

    def allowed(self) -> str:
        """The allowed values as text: "(0, 1]", "integers [2, 1000]", "one of: a, b"."""
        if self.check is check_choice:
            return "one of: " + ", ".join(self.limits["choices"])
        if self.check in (check_real, check_int):
            text = describe_range(self.limits.get("low"), self.limits.get("high"),
                                   self.limits.get("low_open", False), self.limits.get("high_open", False))
            return ("integers " if self.check is check_int else "") + text
        return ""

    def full_description(self) -> str:
        """The description with what the flags add (as `ros2 param describe` shows it)."""
        description = self.description
        if self.per_joint:
            description += " (one value or one per joint)"
        if self.lower_only:
            description += "; at run time it may only be lowered"
        return description

    def constraints_text(self) -> str:
        """The allowed values and the further constraints, as one text."""
        return "; ".join(text for text in (self.allowed(), self.constraints) if text)


__all__ = ["Param"]
