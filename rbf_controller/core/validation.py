"""Validation of configuration values, shared by the YAML loaders and the ROS parameter callbacks.

Every refusal names the parameter, the value it was given and the range it must lie in, so a user
who mistypes a gain in a launch file or a `ros2 param set` learns what to change from one line.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any


class ConfigError(ValueError):
    """A configuration value was refused. The message says which, what it was and what is allowed."""


def describe_range(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    if low is not None and high is not None:
        return f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{'<' if high_open else '<='} {high:g}"
    return "any finite number"


def check_real(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Return `value` as a float if it is a finite real number inside the given range.

    Raises ConfigError naming `name`, the value and the allowed range otherwise. Booleans are
    refused: `True` silently becoming 1.0 gain is how typos in YAML files go unnoticed.
    """
    allowed = describe_range(low, high, low_open, high_open)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} = {value!r} is not a number; allowed: {allowed}")
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(f"{name} = {number!r} is not finite; allowed: {allowed}")
    too_low = low is not None and (number <= low if low_open else number < low)
    too_high = high is not None and (number >= high if high_open else number > high)
    if too_low or too_high:
        raise ConfigError(f"{name} = {number:g} is out of range; allowed: {allowed}")
    return number


def check_int(name: str, value: Any, *, low: int | None = None, high: int | None = None) -> int:
    """Return `value` as an int if it is an integer inside [low, high]; ConfigError otherwise."""
    allowed = describe_range(low, high, False, False)
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name} = {value!r} is not an integer; allowed: integers {allowed}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ConfigError(f"{name} = {value} is out of range; allowed: integers {allowed}")
    return int(value)


def check_choice(name: str, value: Any, choices: Iterable[str]) -> str:
    """Return `value` if it is one of `choices`; ConfigError listing the valid ones otherwise."""
    valid = tuple(choices)
    if value not in valid:
        raise ConfigError(f"{name} = {value!r} is not valid; allowed: {', '.join(valid)}")
    return value


def per_joint(name: str, value: Any, n_joints: int, check, **limits) -> tuple:
    """Broadcast a scalar to every joint, or check a sequence has one entry per joint.

    `check` is check_real or check_int; each entry is checked with `limits` and named `name[i]`.
    """
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        return (check(name, value, **limits),) * n_joints
    if len(value) != n_joints:
        raise ConfigError(
            f"{name} has {len(value)} entries but there are {n_joints} joints; "
            "give one value for all joints or one per joint"
        )
    return tuple(check(f"{name}[{i}]", item, **limits) for i, item in enumerate(value))


def check_joint_names(joints: Any) -> tuple[str, ...]:
    """`joints` as a tuple of names: a non-empty list of distinct, non-empty strings.

    The one rule for the joints a node drives or references (the controller's `joints`, the
    reference node's): an empty name matches no joint, and a name given twice would make two
    values claim one joint. ConfigError naming the list otherwise.
    """
    if isinstance(joints, str) or not isinstance(joints, Sequence) or not joints:
        raise ConfigError(f"joints = {joints!r} must be a non-empty list of joint names")
    if not all(isinstance(j, str) and j for j in joints) or len(set(joints)) != len(joints):
        raise ConfigError(f"joints = {list(joints)!r} must be distinct, non-empty names")
    return tuple(joints)


def refuse_unknown_keys(section: str, given: Mapping[str, Any], known: Iterable[str]) -> None:
    """Refuse keys a config section does not have: a misspelt key must not be silently ignored."""
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ConfigError(
            f"{section}: unknown key(s) {', '.join(unknown)}; known keys: {', '.join(sorted(known))}"
        )
