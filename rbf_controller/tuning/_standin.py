"""A stand-in for the tuning core (space, evaluate, robustness), for the `tune` CLI's tests ONLY.

It has the interface of `rbf_controller.tuning.space`, `.evaluate` and `.robustness` and cheap,
deterministic objectives computed from the candidate values (no simulation), so the CLI's
storage, resumption, distribution and output logic can be tested in seconds. `test/tune_fake.py`
installs it where the real modules are missing, and always replaces `evaluate` and
`evaluate_study_tuning` by the fake ones. Nothing in the package imports it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from rbf_controller.core.config import ControllerConfig, PER_JOINT_PARAMETERS
from rbf_controller.core.validation import ConfigError

OBJECTIVES = ("tracking_deg", "overshoot_pct", "settling_s", "effort_ratio")
WEIGHT_NAMES = ("tracking", "overshoot", "settling", "effort")

DEFAULT_VARIABLES = {  # name: (low, high, log)
    "eta": (1.0, 100.0, True),
    "gamma": (0.3, 3.0, True),
    "neurons": (3, 15, False),
    "mu": (10.0, 1000.0, True),
    "s_scale": (0.1, 10.0, True),
}
INTEGER_VARIABLES = ("neurons",)
_FIELD = {"lambda": "lam"}  # variable name -> ControllerConfig field where they differ


@dataclass(frozen=True)
class Variable:
    name: str
    low: float
    high: float
    log: bool
    integer: bool


@dataclass(frozen=True)
class RobustnessSpec:
    draws: int = 8
    seed: int = 0
    payload_mass: tuple = (0.0, 0.5)
    friction_scale: tuple = (0.5, 2.0)
    torque_per_pwm_scale: tuple = (0.9, 1.1)
    noise: bool = True
    position_noise_std: float = 0.0005
    velocity_noise_std: float = 0.005


@dataclass(frozen=True)
class Weights:
    tracking: float = 1.0
    overshoot: float = 1.0
    settling: float = 1.0
    effort: float = 1.0

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, name) for name in WEIGHT_NAMES])


def _variables(ranges: dict) -> tuple:
    return tuple(Variable(name, low, high, bool(log), name in INTEGER_VARIABLES) for name, (low, high, log) in ranges.items())


@dataclass(frozen=True)
class SearchSpace:
    """The real space's interface (variables a tuple of Variable, weights a Weights), reading
    the same file layout: tune_lambda, space {name: {low, high, log}}, robustness, weights."""

    variables: tuple = _variables(DEFAULT_VARIABLES)
    tune_lambda: bool = False
    robustness: RobustnessSpec = RobustnessSpec()
    weights: Weights = Weights()

    def __post_init__(self) -> None:
        for v in self.variables:
            field_name = _FIELD.get(v.name, v.name)
            if field_name not in PER_JOINT_PARAMETERS:
                raise ConfigError(f"space: {v.name} is not a controller parameter")
            if not v.low < v.high:
                raise ConfigError(f"space.{v.name}: [{v.low:g}, {v.high:g}] is empty or reversed")
            _, _, limits, _ = PER_JOINT_PARAMETERS[field_name]
            for value in (v.low, v.high):
                if value < limits["low"] or value > limits["high"] or (limits.get("low_open") and value == limits["low"]):
                    raise ConfigError(f"space.{v.name} = {value:g} is outside what the controller accepts")

    @property
    def names(self) -> tuple:
        return tuple(v.name for v in self.variables)

    @classmethod
    def from_mapping(cls, document: dict) -> "SearchSpace":
        ranges = dict(DEFAULT_VARIABLES)
        tune_lambda = bool(document.get("tune_lambda", False))
        for name, spec in (document.get("space") or {}).items():
            if name != "lambda" or tune_lambda:
                ranges[name] = (spec["low"], spec["high"], bool(spec.get("log", False)))
        robustness = RobustnessSpec(**(document.get("robustness") or {}))
        weights = Weights(**(document.get("weights") or {}))
        return cls(_variables(ranges), tune_lambda, robustness, weights)

    @classmethod
    def from_file(cls, path) -> "SearchSpace":
        path = Path(path)
        if not path.is_file():  # the stand-in's default space when config/tune.yaml is not there yet
            return cls()
        return cls.from_mapping(yaml.safe_load(path.read_text()) or {})

    def controller_config(self, base: ControllerConfig, kernel: str, values: dict) -> ControllerConfig:
        changes = {_FIELD.get(name, name): (int(v) if name in INTEGER_VARIABLES else float(v)) for name, v in values.items()}
        return dataclasses.replace(base, kernel=kernel, **changes)


_KERNEL_OFFSET = {"gaussian": 0.0, "laplacian": 0.3, "imq": 0.6}


def _objectives(kernel: str, values: dict, plant_index: int) -> np.ndarray:
    offset = _KERNEL_OFFSET.get(kernel, 1.0)
    eta, gamma = math.log10(values["eta"]), math.log(values["gamma"])
    scale = 1.0 + 0.05 * math.sin(3.0 * plant_index + offset) if plant_index >= 0 else 1.0
    tracking = 0.2 + (eta - 2.0) ** 2 + 0.3 * gamma ** 2 + 0.1 * offset
    overshoot = 1.0 + eta + 0.1 * values["neurons"] + offset
    settling = 0.5 + 0.2 * abs(math.log10(values["mu"]) - 2.0) + 0.05 * values["s_scale"] + 0.1 * offset
    effort = 1.0 + 0.05 * eta + 0.01 * gamma ** 2
    return scale * np.array([tracking, overshoot, settling, effort])


def evaluate(study, kernel: str, candidates: list[dict], plants=None, space=None, duration=None, *,
             workers: int = 1) -> np.ndarray:
    """(n_candidates, n_plants, 4); n_plants = 1 for the nominal plant (plants None)."""
    delay = float(os.environ.get("TUNE_FAKE_DELAY", "0"))
    if delay:
        time.sleep(delay)
    indices = [-1] if plants is None else range(len(plants))
    return np.array([[_objectives(kernel, c, p) for p in indices] for c in candidates])


def evaluate_study_tuning(study, kernel: str, plants=None, space=None, duration=None) -> np.ndarray:
    shared = {"eta": 10.0, "gamma": 1.0, "neurons": 6, "mu": 100.0, "s_scale": 1.0}
    return evaluate(study, kernel, [shared], plants, space=space)[0]


def plant_draws(base_plant, spec, count: int | None = None, seed: int | None = None) -> list:
    count = spec.draws if count is None else count
    return [dataclasses.replace(base_plant) for _ in range(count)]


def bootstrap_wins(scores_a, scores_b, samples: int = 2000, seed: int = 0) -> float:
    """How often a bootstrap resample of the plants has a's mean score below b's (lower wins)."""
    a, b = np.asarray(scores_a, float), np.asarray(scores_b, float)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(a), size=(samples, len(a)))
    return float(np.mean(a[picks].mean(axis=1) < b[picks].mean(axis=1)))


def interval(scores, level: float = 0.95):
    scores = np.asarray(scores, float)
    low, high = np.quantile(scores, [(1 - level) / 2, (1 + level) / 2])
    return float(scores.mean()), float(low), float(high)
