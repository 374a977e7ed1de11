"""What `tune` searches over, the plants it scores robustness on, and the default weighting.

Read from a YAML file (config/tune.yaml) with three sections, every key required (as the plant
file: the one place the values live is the file, each with a comment saying why):

    tune_lambda: false           # true: λ is a decision variable too (space.lambda)
    space:                       # per variable {low, high, log}; names as the controller's parameters
      eta, gamma, mu, s_scale    # floats
      neurons                    # integer
      lambda                     # only read with tune_lambda: true (else λ stays the controller's)
    robustness: {draws, seed, payload_mass: [lo, hi], friction_scale: [lo, hi],
                 torque_per_pwm_scale: [lo, hi], noise, position_noise_std, velocity_noise_std}
    weights: {tracking, overshoot, settling, effort}

Every refusal is one ConfigError line naming the variable, the values and the allowed range. A
range must be non-empty (low < high), finite, and inside what `core.config.PER_JOINT_PARAMETERS`
accepts for that parameter, so no candidate the optimiser draws can be refused by the controller;
a log range needs low > 0.

No optuna here: the `tune` command turns `SearchSpace.variables` into its suggestions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbf_controller.core.config import PER_JOINT_PARAMETERS, ControllerConfig
from rbf_controller.core.params_file import read_yaml
from rbf_controller.core.validation import ConfigError, check_int, check_real, describe_range, refuse_unknown_keys

# The decision variables, by the controller's parameter names, in the order candidates list them.
TUNED_VARIABLES = ("eta", "gamma", "neurons", "mu", "s_scale")
LAMBDA = "lambda"
INTEGER_VARIABLES = ("neurons",)
# The objectives' names in the weights section, in the order of evaluate.OBJECTIVES.
WEIGHT_NAMES = ("tracking", "overshoot", "settling", "effort")
ROBUSTNESS_KEYS = ("draws", "seed", "payload_mass", "friction_scale", "torque_per_pwm_scale", "noise",
                   "position_noise_std", "velocity_noise_std")
# Physical ranges of the robustness factors: a scale must stay positive (a plant with no friction
# at 0 is allowed, negative friction is not); payload and noise as the plant file accepts them.
_ROBUSTNESS_RANGES = {
    "payload_mass": dict(low=0.0, high=1e4),
    "friction_scale": dict(low=0.0, high=100.0),
    "torque_per_pwm_scale": dict(low=0.0, low_open=True, high=100.0),
}
_BY_ROS_NAME = {ros: (field, check, limits) for field, (ros, check, limits, _) in PER_JOINT_PARAMETERS.items()}


@dataclass(frozen=True)
class Variable:
    """One decision variable: the controller parameter `name` in [low, high], sampled uniformly
    in its logarithm when `log`; `integer` for a count (neurons)."""

    name: str
    low: float | int
    high: float | int
    log: bool
    integer: bool

    def contains(self, value) -> bool:
        return self.low <= value <= self.high


@dataclass(frozen=True)
class RobustnessSpec:
    """The uncertain plants (`robustness.plant_draws`): each draw replaces the plant file's
    payload_mass [kg] by a value uniform in `payload_mass`, multiplies viscous and Coulomb
    friction by one factor uniform in `friction_scale` and torque_per_pwm by one uniform in
    `torque_per_pwm_scale`; with `noise`, sensor noise of these stds [rad], [rad/s], a distinct
    noise_seed per draw. `draws` plants from `seed` by default."""

    draws: int
    seed: int
    payload_mass: tuple[float, float]
    friction_scale: tuple[float, float]
    torque_per_pwm_scale: tuple[float, float]
    noise: bool
    position_noise_std: float
    velocity_noise_std: float

    @classmethod
    def from_mapping(cls, values: Mapping) -> "RobustnessSpec":
        values = _section("robustness", values, ROBUSTNESS_KEYS)
        if not isinstance(values["noise"], bool):
            raise ConfigError(f"robustness.noise = {values['noise']!r} must be true or false")
        ranges = {name: _interval(f"robustness.{name}", values[name], **limits)
                  for name, limits in _ROBUSTNESS_RANGES.items()}
        return cls(
            draws=check_int("robustness.draws", values["draws"], low=1, high=100_000),
            seed=check_int("robustness.seed", values["seed"], low=0, high=2**63),
            noise=values["noise"],
            position_noise_std=check_real("robustness.position_noise_std", values["position_noise_std"], low=0.0,
                                          high=1e3),
            velocity_noise_std=check_real("robustness.velocity_noise_std", values["velocity_noise_std"], low=0.0,
                                          high=1e3),
            **ranges,
        )


@dataclass(frozen=True)
class Weights:
    """The default weighting of a front's "best point", one non-negative weight per objective
    (not all zero), in evaluate.OBJECTIVES order by `vector`."""

    tracking: float
    overshoot: float
    settling: float
    effort: float

    @classmethod
    def from_mapping(cls, values: Mapping) -> "Weights":
        values = _section("weights", values, WEIGHT_NAMES)
        weights = cls(**{name: check_real(f"weights.{name}", values[name], low=0.0, high=1e6) for name in WEIGHT_NAMES})
        if not any(weights.vector()):
            raise ConfigError("weights are all 0; give at least one objective a positive weight")
        return weights

    def vector(self) -> np.ndarray:
        """(4,) the weights of tracking_deg, overshoot_pct, settling_s, effort_ratio."""
        return np.array([getattr(self, name) for name in WEIGHT_NAMES])


@dataclass(frozen=True)
class SearchSpace:
    """The decision variables of every kernel (one space for all, so the fronts compare), the
    robustness plants and the default weights. Built by `from_file` / `from_mapping`."""

    variables: tuple[Variable, ...]
    tune_lambda: bool
    robustness: RobustnessSpec
    weights: Weights

    @property
    def names(self) -> tuple[str, ...]:
        """The variables' names, in candidate order (TUNED_VARIABLES, then lambda when tuned)."""
        return tuple(v.name for v in self.variables)

    def variable(self, name: str) -> Variable:
        for v in self.variables:
            if v.name == name:
                return v
        raise KeyError(name)

    @classmethod
    def from_file(cls, path: str | Path) -> "SearchSpace":
        document = read_yaml(path, "tuning file")
        if not isinstance(document, dict):
            raise ConfigError(f"tuning file {path} must hold the sections tune_lambda, space, robustness, weights")
        return cls.from_mapping(document)

    @classmethod
    def from_mapping(cls, document: Mapping) -> "SearchSpace":
        document = _section("tuning file", document, ("tune_lambda", "space", "robustness", "weights"))
        tune_lambda = document["tune_lambda"]
        if not isinstance(tune_lambda, bool):
            raise ConfigError(f"tune_lambda = {tune_lambda!r} must be true or false")
        space = document["space"]
        if not isinstance(space, Mapping) or not space:
            raise ConfigError(f"space is empty; give a range {{low, high, log}} for each of "
                              f"{', '.join(TUNED_VARIABLES)}")
        # lambda may stay in the file when it is not tuned (the default file keeps its range).
        required = TUNED_VARIABLES + ((LAMBDA,) if tune_lambda else ())
        refuse_unknown_keys("space", space, TUNED_VARIABLES + (LAMBDA,))
        missing = [name for name in required if name not in space]
        if missing:
            raise ConfigError(f"space: missing range(s) for {', '.join(missing)}")
        variables = tuple(_variable(name, space[name]) for name in required)
        return cls(variables, tune_lambda, RobustnessSpec.from_mapping(document["robustness"]),
                   Weights.from_mapping(document["weights"]))

    def controller_config(self, base: ControllerConfig, kernel: str, values: Mapping) -> ControllerConfig:
        """`base` with `kernel` and the candidate's `values` ({name: value}, exactly this space's
        names): a one-joint study controller, or every joint of `base` given the same value."""
        refuse_unknown_keys("candidate", values, self.names)
        missing = [name for name in self.names if name not in values]
        if missing:
            raise ConfigError(f"candidate: missing value(s) for {', '.join(missing)}")
        parameters = {name: (int(values[name]) if name in INTEGER_VARIABLES else float(values[name]))
                      for name in self.names}
        return ControllerConfig.from_parameters({**parameters, "kernel": kernel}, base=base)

    def values_of(self, controller: ControllerConfig) -> dict:
        """The candidate that is `controller`'s own tuning ({name: value} of its first joint),
        e.g. the study's shared tuning to mark on the fronts."""
        parameters = controller.as_parameters()
        values = {}
        for name in self.names:
            value = parameters[name]
            values[name] = value[0] if isinstance(value, list) else value
        return values


def _section(name: str, values, keys) -> dict:
    """`values` as a dict with exactly `keys`; one-line ConfigError otherwise."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{name} must be a mapping with {', '.join(keys)}; got {values!r}")
    refuse_unknown_keys(name, values, keys)
    missing = [key for key in keys if key not in values]
    if missing:
        raise ConfigError(f"{name}: missing {', '.join(missing)}")
    return dict(values)


def _interval(name: str, values, **limits) -> tuple[float, float]:
    """[low, high] of a robustness factor: two finite numbers, low <= high (equal fixes the
    factor), inside `limits`."""
    allowed = describe_range(limits.get("low"), limits.get("high"), limits.get("low_open", False), False)
    if isinstance(values, (str, bytes)) or not isinstance(values, (list, tuple)) or len(values) != 2:
        raise ConfigError(f"{name} = {values!r} must be [low, high]; allowed: within {allowed}")
    low, high = values
    for value in (low, high):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{name} = {list(values)!r} must be two finite numbers; allowed: within {allowed}")
    if low > high:
        raise ConfigError(f"{name} = [{low:g}, {high:g}] is reversed (low > high); allowed: within {allowed}")
    try:
        check_real(name, low, **limits)
        check_real(name, high, **limits)
    except ConfigError:
        raise ConfigError(f"{name} = [{low:g}, {high:g}] is out of range; allowed: within {allowed}") from None
    return float(low), float(high)


def _variable(name: str, spec) -> Variable:
    """One `space` entry {low, high, log} as a Variable, refused in one line when it is not a
    non-empty finite range inside what the controller accepts for `name`."""
    field, check, limits = _BY_ROS_NAME[name]
    integer = name in INTEGER_VARIABLES
    kind = "integers" if integer else "numbers"
    allowed = describe_range(limits.get("low"), limits.get("high"), limits.get("low_open", False),
                             limits.get("high_open", False))
    if not isinstance(spec, Mapping):
        raise ConfigError(f"space.{name} = {spec!r} must be {{low, high, log}}; allowed: {kind} in {allowed}")
    spec = _section(f"space.{name}", spec, ("low", "high", "log"))
    low, high, log = spec["low"], spec["high"], spec["log"]
    shown = f"space.{name} = [{low!r}, {high!r}]"
    if not isinstance(log, bool):
        raise ConfigError(f"space.{name}.log = {log!r} must be true or false")
    for value in (low, high):
        numeric = not isinstance(value, bool) and isinstance(value, (int, float))
        if not numeric or not math.isfinite(value):
            raise ConfigError(f"{shown}: low and high must be finite {kind}; allowed: {kind} in {allowed}")
        if integer and not float(value).is_integer():
            raise ConfigError(f"{shown}: {name} is a count, low and high must be integers; "
                              f"allowed: {kind} in {allowed}")
    if low > high:
        raise ConfigError(f"{shown} is reversed (low > high); allowed: {kind} in {allowed}")
    if low == high:
        raise ConfigError(f"{shown} is empty (low == high); give low < high, or fix {name} in the "
                          f"controller config; allowed: {kind} in {allowed}")
    try:
        check(name, int(low) if integer else low, **limits)
        check(name, int(high) if integer else high, **limits)
    except ConfigError:
        raise ConfigError(f"{shown} is outside what the controller accepts for {name}: {kind} in {allowed}") from None
    if log and not low > 0:
        raise ConfigError(f"{shown} with log: true needs low > 0; allowed: {kind} in {allowed}")
    if integer:
        return Variable(name, int(low), int(high), log, True)
    return Variable(name, float(low), float(high), log, False)
