"""The kernel study, run offline: the core controller against the simulated joint.

No ROS here. Trials are independent, so they are simulated side by side as lanes of one
vectorised controller bank and one plant with as many copies: the arithmetic of each lane is
exactly that of a single trial (same operations, same order, same noise), only numpy's
per-call overhead is shared. That is what makes the 12 × 31,000 steps take seconds.

Timing convention (the same as the nodes' lock-step mode): at t_k = k·dt the plant is measured,
the controller computes PWM_k from that measurement and the reference at t_k, and the plant
holds PWM_k over [t_k, t_k + dt).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from sim_plant.joint import PlantConfig, SimulatedJoint

from rbf_controller.core.config import ControllerConfig, build_controller
from rbf_controller.core.control_law import ControlStep
from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.state_layout import STAMP_FIELD, STATE_FIELDS
from rbf_controller.core.trace import Trace
from rbf_controller.core.trajectories import ReferenceConfig, sample
from rbf_controller.core.validation import ConfigError, check_real, refuse_unknown_keys
from rbf_controller.core.velocity import FilteredDifference
from rbf_controller.study.naming import CONTROLLER_ORDER, REFERENCE_ORDER, trial_name


@dataclass(frozen=True)
class Trial:
    """One trial: a reference wave tracked by a controller that differs from the others only by kernel."""

    reference_name: str
    reference: ReferenceConfig
    controller: ControllerConfig

    @property
    def kernel(self) -> str:
        return self.controller.kernel

    @property
    def name(self) -> str:
        return trial_name(self.reference_name, self.kernel)

    def trace_labels(self) -> dict[str, object]:
        """What a Trace of this trial is labelled with, simulated or read from its bag: the
        kernel, the reference's name and shape, the PWM limit [-] and μ."""
        return {"label": self.kernel, "reference_name": self.reference_name, "shape": self.reference.shape,
                "pwm_limit": float(self.controller.pwm_limit[0]), "weight_bound": float(self.controller.mu[0])}


@dataclass(frozen=True)
class StudyConfig:
    """Everything a study run needs; validated on construction."""

    controller: ControllerConfig
    plant: PlantConfig
    references: dict  # name -> ReferenceConfig, in table order
    kernels: tuple
    duration: float

    def __post_init__(self) -> None:
        if self.controller.n_joints != 1:
            raise ConfigError("the study runs one joint; the controller config names "
                              f"{self.controller.n_joints}: {', '.join(self.controller.joints)}")
        if abs(self.controller.dt - self.plant.sample_period) > 1e-12:
            raise ConfigError(f"controller rate_hz = {self.controller.rate_hz:g} and plant sample_period = "
                              f"{self.plant.sample_period:g} s disagree; the study runs them in lock-step")
        check_real("duration", self.duration, low=0.0, low_open=True)
        if not self.kernels:
            raise ConfigError(f"kernels is empty; choose from {', '.join(KERNEL_NAMES)}")
        for name in self.kernels:
            if name not in KERNEL_NAMES:
                raise ConfigError(f"kernel {name!r} is not valid; allowed: {', '.join(KERNEL_NAMES)}")
        if not self.references:
            raise ConfigError(f"references is empty; choose from {', '.join(REFERENCE_ORDER)}")
        for name, reference in self.references.items():
            low, high = reference.limits()
            if low < self.plant.position_min or high > self.plant.position_max:
                raise ConfigError(
                    f"reference {name} spans [{low:g}, {high:g}] rad, outside the joint limits "
                    f"[{self.plant.position_min:g}, {self.plant.position_max:g}] rad")

    @classmethod
    def from_file(cls, path: str | Path) -> "StudyConfig":
        path = Path(path)
        try:
            document = yaml.safe_load(path.read_text()) or {}
        except OSError as error:
            raise ConfigError(f"cannot read study file {path}: {error.strerror}") from None
        refuse_unknown_keys("study", document, ("controller_file", "plant_file", "duration", "kernels", "references"))
        references = {}
        for name, values in (document.get("references") or {}).items():
            values = dict(values)
            references[name] = ReferenceConfig.from_mapping({"shape": values.pop("shape", name), **values})
        return cls(
            controller=ControllerConfig.from_params_file(path.parent / document.get("controller_file", "controller.yaml")),
            plant=PlantConfig.from_params_file(path.parent / document.get("plant_file", "plant.yaml")),
            references=references,
            kernels=tuple(document.get("kernels", CONTROLLER_ORDER)),
            duration=document.get("duration", 62.0),
        )

    def subset(self, kernels: Sequence[str] | None = None, references: Sequence[str] | None = None,
               duration: float | None = None) -> "StudyConfig":
        """The same study restricted to some kernels and references, or with another trial length."""
        chosen = self.references
        if references is not None:
            unknown = [r for r in references if r not in self.references]
            if unknown:
                raise ConfigError(f"reference(s) {', '.join(unknown)} not in the study; "
                                  f"allowed: {', '.join(self.references)}")
            chosen = {name: self.references[name] for name in references}
        return dataclasses.replace(
            self, references=chosen,
            kernels=tuple(kernels) if kernels is not None else self.kernels,
            duration=duration if duration is not None else self.duration,
        )

    def trials(self) -> list[Trial]:
        """Reference-major: every kernel on the first reference, then the next reference."""
        return [
            Trial(name, reference, dataclasses.replace(self.controller, kernel=kernel))
            for name, reference in self.references.items()
            for kernel in self.kernels
        ]

    @property
    def samples(self) -> int:
        return int(round(self.duration * self.controller.rate_hz))


# What the offline trial records per step, by name: the measurement and the step's outputs.
_MEASURED = ("position", "velocity")
_STEP_OUTPUTS = tuple(name for name in STATE_FIELDS if name in ControlStep._fields)


def simulate(trials: Sequence[Trial], plant_config: PlantConfig, samples: int,
             progress: Callable[[int, int], None] | None = None,
             velocity_cutoff_hz: float | None = None) -> list[Trace]:
    """Run `trials` side by side for `samples` control periods; one Trace per trial, in order.

    Each Trace holds every field of the controller's state (`state_layout.STATE_FIELDS`), one
    (samples,) array each, as the controller node publishes them: stamp = k·dt [s], the
    reference and its velocity, the position and velocity the controller saw, and its outputs.
    It is labelled by `Trial.trace_labels`; its origin is the Trial.

    `progress(done, total)` is called every 5 % of the samples. With `velocity_cutoff_hz` the
    controller does not see the plant's velocity but estimates it from the measured positions
    (`core.velocity.FilteredDifference`), as the controller node does for a position-only driver;
    the recorded velocity is then that estimate.
    """
    # Lanes are ordered by kernel so that each kernel is evaluated on one contiguous block.
    order = sorted(range(len(trials)), key=lambda i: KERNEL_NAMES.index(trials[i].kernel))
    lanes = [trials[i] for i in order]
    core = build_controller([t.controller for t in lanes])
    plant = SimulatedJoint(plant_config, lanes=len(lanes))
    dt = core.dt
    time = np.arange(samples) * dt
    reference_samples = [sample(t.reference, time) for t in lanes]
    ref_position, ref_velocity, ref_acceleration = (
        np.ascontiguousarray(np.stack([r[j] for r in reference_samples], axis=1)) for j in range(3)
    )
    log = {name: np.empty((samples, len(lanes))) for name in (*_MEASURED, *_STEP_OUTPUTS)}
    state = plant.initial_state()
    weights = core.estimator.initial_weights()
    estimator = FilteredDifference(velocity_cutoff_hz) if velocity_cutoff_hz is not None else None
    velocity_state = estimator.initial_state(len(lanes)) if estimator is not None else None
    report_every = max(1, samples // 20)
    for k in range(samples):
        measured = plant.measure(state)
        velocity = measured.velocity
        if estimator is not None:
            velocity_state, velocity = estimator.update(velocity_state, measured.position, dt)
        weights, out = core.step(weights, measured.position, velocity,
                                 ref_position[k], ref_velocity[k], ref_acceleration[k])
        log["position"][k] = measured.position
        log["velocity"][k] = velocity
        for name in _STEP_OUTPUTS:
            log[name][k] = getattr(out, name)
        state = plant.step(state, out.pwm)
        if progress is not None and (k + 1) % report_every == 0:
            progress(k + 1, samples)
    traces: list[Trace | None] = [None] * len(trials)
    for lane, index in enumerate(order):
        trial = trials[index]
        recorded = {STAMP_FIELD: time, "reference": ref_position[:, lane], "reference_velocity": ref_velocity[:, lane],
                    **{name: log[name][:, lane] for name in log}}
        traces[index] = Trace({name: recorded[name] for name in STATE_FIELDS}, joint=trial.controller.joints[0],
                              origin=trial, **trial.trace_labels())
    return traces
