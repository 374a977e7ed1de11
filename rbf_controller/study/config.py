"""The study file and its trials: what the kernel study runs, validated on construction.

No ROS here. Two plants (the study file's `model`): `single_link` (config/study.yaml), the
simulated joint against the one-joint controller, and `qarm4` (config/study_qarm4.yaml), the
4-DOF MuJoCo twin (`sim_plant.arm`) against the coupled controller. The offline closed loops
that run a study's trials are in `closed_loop` (`StudyConfig.simulate` calls them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sim_plant.joint import PlantConfig

from rbf_controller.core.config import ControllerConfig
from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.naming import CONTROLLER_ORDER, REFERENCE_ORDER, trial_name
from rbf_controller.core.params_file import read_yaml
from rbf_controller.core.trajectories import MAX_POINTS, ReferenceConfig, check_phase_lags, phase_lagged, point_count
from rbf_controller.core.validation import ConfigError, check_choice, check_real, refuse_unknown_keys


# The plants a study can run on (the study file's `model`), and the study file of each.
PLANT_MODELS = ("single_link", "qarm4")
STUDY_FILES = {"single_link": "study.yaml", "qarm4": "study_qarm4.yaml"}

if TYPE_CHECKING:
    from rbf_controller.core.trace import Trace


@dataclass(frozen=True)
class Trial:
    """One trial: a reference wave tracked by a controller that differs from the others only by kernel.

    phase_lags: per controlled joint, how many periods its wave lags the first's (() = none);
    `joint_references` are the waves each joint tracks.
    """

    reference_name: str
    reference: ReferenceConfig
    controller: ControllerConfig
    phase_lags: tuple[float, ...] = ()

    @property
    def kernel(self) -> str:
        return self.controller.kernel

    @property
    def name(self) -> str:
        return trial_name(self.reference_name, self.kernel)

    @property
    def joint_references(self) -> tuple[ReferenceConfig, ...]:
        """The wave of each controlled joint, in the controller's joint order."""
        if not self.phase_lags:
            return (self.reference,) * self.controller.n_joints
        return phase_lagged(self.reference, self.phase_lags)

    def trace_labels(self, joint: int = 0) -> dict[str, object]:
        """What the Trace of this trial's `joint` (index into the controller's joints) is labelled
        with, simulated or read from its bag: the kernel, the joint's name, the reference's name
        and shape, the joint's PWM limit [-] and μ."""
        return {"label": self.kernel, "joint": self.controller.joints[joint], "reference_name": self.reference_name,
                "shape": self.reference.shape, "pwm_limit": float(self.controller.pwm_limit[joint]),
                "weight_bound": float(self.controller.mu[joint])}


@dataclass(frozen=True)
class StudyConfig:
    """Everything a study run needs; validated on construction.

    model       the plant: single_link (`plant` a PlantConfig; the controller one joint) or qarm4
                (`plant` a sim_plant.arm.ArmConfig; the controller model urdf, joints of the arm)
    phase_lags  qarm4: per controlled joint, the lag of its wave [periods] in [0, 1); () = none
    """

    controller: ControllerConfig
    plant: object  # PlantConfig or ArmConfig, by model
    references: dict  # name -> ReferenceConfig, in table order
    kernels: tuple
    duration: float
    model: str = "single_link"
    phase_lags: tuple = ()

    def __post_init__(self) -> None:
        check_choice("model", self.model, PLANT_MODELS)
        if self.model == "single_link" and self.controller.n_joints != 1:
            raise ConfigError("the single-link study runs one joint; the controller config names "
                              f"{self.controller.n_joints}: {', '.join(self.controller.joints)}")
        if self.model == "qarm4":
            self._check_arm()
        elif self.phase_lags:
            raise ConfigError(f"phase_lags = {list(self.phase_lags)} apply to model qarm4 (several joints), not {self.model}")
        if abs(self.controller.dt - self.plant.sample_period) > 1e-12:
            raise ConfigError(f"controller rate_hz = {self.controller.rate_hz:g} and plant sample_period = "
                              f"{self.plant.sample_period:g} s disagree; the study runs them in lock-step")
        check_real("duration", self.duration, low=0.0, low_open=True)
        self._check_reference_points()
        if not self.kernels:
            raise ConfigError(f"kernels is empty; choose from {', '.join(KERNEL_NAMES)}")
        for name in self.kernels:
            if name not in KERNEL_NAMES:
                raise ConfigError(f"kernel {name!r} is not valid; allowed: {', '.join(KERNEL_NAMES)}")
        if not self.references:
            raise ConfigError(f"references is empty; choose from {', '.join(REFERENCE_ORDER)}")
        for name, reference in self.references.items():
            low, high = reference.limits()
            for joint, (position_min, position_max) in zip(self.controller.joints, self.joint_limits()):
                if low < position_min or high > position_max:
                    raise ConfigError(
                        f"reference {name} spans [{low:g}, {high:g}] rad, outside the joint limits of {joint} "
                        f"[{position_min:g}, {position_max:g}] rad")

    def _check_reference_points(self) -> None:
        """Refuse up front a duration whose reference trajectory (one point per control period,
        what node_trials has the reference node publish) the reference node would refuse, or
        that has no point: counted as the node counts it (`core.trajectories.point_count`)."""
        dt = self.controller.dt
        try:
            point_count(self.duration, dt)
        except ConfigError:
            points = self.duration / dt
            if points < MAX_POINTS:
                raise ConfigError(f"duration = {self.duration:g} s is less than one control period "
                                  f"({dt * 1e3:g} ms): a trial needs at least one sample") from None
            raise ConfigError(f"duration = {self.duration:.10g} s is {points:,.0f} reference points at {dt * 1e3:g} ms, "
                              f"more than the {MAX_POINTS:,} a reference trajectory may have "
                              f"(core.trajectories.MAX_POINTS: {MAX_POINTS * dt:g} s at this rate); lower duration") \
                from None

    def _check_arm(self) -> None:
        from sim_plant.arm import ArmConfig  # MuJoCo only for the arm

        if not isinstance(self.plant, ArmConfig):
            raise ConfigError(f"model qarm4 needs the arm twin's parameters (config/qarm4.yaml), got {type(self.plant).__name__}")
        if self.controller.model != "urdf":
            raise ConfigError(f"model qarm4: the controller's model must be urdf (the coupled arm), not {self.controller.model}")
        missing = [j for j in self.controller.joints if j not in self.plant.joint_names]
        if missing:
            raise ConfigError(f"controller joints {missing} are not joints of the arm twin: {', '.join(self.plant.joint_names)}")
        lags = tuple(self.phase_lags)
        if lags and len(lags) != self.controller.n_joints:
            raise ConfigError(f"phase_lags = {list(lags)} needs one value per controller joint "
                              f"({', '.join(self.controller.joints)})")
        object.__setattr__(self, "phase_lags", check_phase_lags(lags) if lags else ())

    def joint_limits(self) -> list[tuple[float, float]]:
        """[position_min, position_max] [rad] of each controlled joint in the plant."""
        if self.model == "single_link":
            return [(self.plant.position_min, self.plant.position_max)]
        from sim_plant.arm import build_model

        model = build_model(self.plant)
        return [tuple(float(v) for v in model.joint(name).range) for name in self.controller.joints]

    @classmethod
    def from_file(cls, path: str | Path) -> "StudyConfig":
        path = Path(path)
        document = read_yaml(path, "study file") or {}
        if not isinstance(document, dict):
            raise ConfigError(f"study file {path} must map keys to values; see config/study.yaml")
        refuse_unknown_keys("study", document, ("model", "controller_file", "plant_file", "plant", "phase_lags",
                                                "duration", "kernels", "references"))
        model = check_choice("model", document.get("model", "single_link"), PLANT_MODELS)
        references = {}
        for name, values in (document.get("references") or {}).items():
            values = dict(values)
            references[name] = ReferenceConfig.from_mapping({"shape": values.pop("shape", name), **values})
        if model == "qarm4":
            from sim_plant.arm import ArmConfig as plant_type  # MuJoCo only for the arm
        else:
            plant_type = PlantConfig
        # `plant`: values that replace the plant file's, e.g. the payload the controller does not know.
        plant_overrides = document.get("plant") or {}
        return cls(
            controller=ControllerConfig.from_params_file(path.parent / document.get("controller_file", "controller.yaml")),
            plant=plant_type.from_params_file(path.parent / document.get("plant_file", "plant.yaml"), **plant_overrides),
            references=references,
            kernels=tuple(document.get("kernels", CONTROLLER_ORDER)),
            duration=document.get("duration", 62.0),
            model=model,
            phase_lags=tuple(document.get("phase_lags") or ()),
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
            Trial(name, reference, dataclasses.replace(self.controller, kernel=kernel), self.phase_lags)
            for name, reference in self.references.items()
            for kernel in self.kernels
        ]

    @property
    def samples(self) -> int:
        return int(round(self.duration * self.controller.rate_hz))

    def simulate(self, progress: Callable[[int, int], None] | None = None) -> list[Trace]:
        """Every trial offline: one Trace per trial and controlled joint, trial-major."""
        from rbf_controller.study.closed_loop import simulate, simulate_arm  # the simulators only when a study runs

        trials = self.trials()
        if self.model == "qarm4":
            return simulate_arm(trials, self.plant, self.samples, progress)
        return simulate(trials, self.plant, self.samples, progress)
