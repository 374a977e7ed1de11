"""Joint limits read from a URDF with the standard library alone (no Pinocchio), for code that
needs a joint's range but not its dynamics (the QArm driver's safety rules).

    lower, upper, velocity = joint_limits("urdf/qarm.urdf", ["shoulder_joint"])

`core.rigid_body` parses the whole model with Pinocchio (and checks every element); this reads
the <limit> of named joints only, with the same refusals for them (ConfigError naming the file,
the joint and the value).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rbf_controller.core.validation import ConfigError


def read_robot(source: Path) -> ElementTree.Element:
    """The root element of the URDF file `source` (ConfigError for a missing file or bad XML); the
    one reader of the file for these limits and for `core.rigid_body`'s whole-model check."""
    if not source.is_file():
        raise ConfigError(f"{source}: no such file")
    try:
        return ElementTree.parse(source).getroot()
    except ElementTree.ParseError as error:
        raise ConfigError(f"{source}: not XML ({error})") from None


def joint_limits(urdf: str | Path, joints: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lower [rad], upper [rad], velocity [rad/s]) of `joints`, shape (n,) each, in that order,
    from their <limit> elements in `urdf`."""
    source = Path(urdf)
    robot = read_robot(source)
    found = {joint.get("name"): joint for joint in robot.findall("joint")}
    lower, upper, velocity = [], [], []
    for name in joints:
        joint = found.get(name)
        if joint is None:
            raise ConfigError(f"{source}: no joint {name!r}; joints: {', '.join(found)}")
        limit = joint.find("limit")
        if limit is None:
            raise ConfigError(f"{source}: joint {name!r} has no <limit>")
        values = []
        for attribute, default in (("lower", "0"), ("upper", "0"), ("velocity", None)):
            text = limit.get(attribute, default)
            try:
                value = float(text)
            except (TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value):
                raise ConfigError(f"{source}: joint {name!r} <limit {attribute}={text!r}>: not a finite number")
            values.append(value)
        if not values[0] < values[1]:
            raise ConfigError(f"{source}: joint {name!r}: lower = {values[0]:g} is not below upper = {values[1]:g}")
        lower.append(values[0])
        upper.append(values[1])
        velocity.append(values[2])
    return np.array(lower), np.array(upper), np.array(velocity)


__all__ = ["joint_limits", "read_robot"]
