"""Configuration of the controller: one validated object, built from ROS parameters or YAML alike.

Parameter names are those of the ROS node (`lambda`, `nominal.mass`, ...); per-joint values may
be one number for all joints or a list with one entry per joint. Constructing a
`ControllerConfig` validates it, so `ControllerConfig.from_parameters(changes, base=running)` is
also the check a parameter change must pass before it is applied. The parameters are written
once, as the `Param` rows of `CONTROL_PARAMETERS` (name, default, range, flags, description):
the node declares them from it (`ros.parameters`) and scripts/parameter_docs.py writes
doc/nodes.md's table from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rbf_controller.core.control_law import ControllerCore
from rbf_controller.core.estimator import RBFEstimator
from rbf_controller.core.kernels import KERNEL_NAMES
from rbf_controller.core.model import MIN_MODEL_INERTIA, GravityLinks, LinkParameters, link_inertia
from rbf_controller.core.params_file import node_parameters
from rbf_controller.core.parameter_table import Param
from rbf_controller.core.validation import (
    ConfigError, check_choice, check_int, check_joint_names, check_real, per_joint, refuse_unknown_keys,
)

if TYPE_CHECKING:
    from rbf_controller.core.rigid_body import RigidBodyArm


def _range(low, high, low_open=False):
    return dict(low=low, high=high, low_open=low_open)


# The nominal model M^, f^: independent gravity-loaded links from the nominal.* parameters (the
# study's single link), or the coupled rigid-body model of a URDF (the whole arm, by Pinocchio).
MODELS = ("single_link", "urdf")


def _per_joint(name, field, default, limits, description, check=check_real, **flags) -> Param:
    return Param(name, default, description, check=check, limits=limits, per_joint=True, field=field, **flags)


# The controller's parameters, the one definition of their ROS names, defaults (ControllerConfig's
# field defaults are read from here), checkers, ranges, flags and descriptions: the node declares
# them (nodes.controller, ros.parameters), scripts/parameter_docs.py writes doc/nodes.md's table.
# The ranges of the per-joint values are physical, not float64's: every product the law forms
# (λ·e, η·s·dt, m·r², u/k_pwm) then stays far inside the float64 range, so no accepted value can
# make a NaN (a subnormal s_scale made 1/s_scale inf; a 1e308 mass made M^ inf and 0·inf NaN).
# Both ends are physical too: a QArm joint (0.1-5 kg links of 0.1-0.4 m, 5-40 N·m per PWM) or
# any lab joint (a 10 g finger link on a micro servo to a 1,000 kg, 10 m crane boom) fits with
# an order of magnitude to spare, and nothing outside describes a joint (pwm_limit 5e-324 and
# nominal.mass 1e-300 had been accepted). A quantity whose zero means something (η = 0 freezes
# the weights, no payload, a COM on the axis, a horizontal axis without gravity) keeps 0; one
# that must be positive gets a positive lower end, not an open 0. The study's configs (config/)
# and tune's search space (config/tune.yaml) lie well inside. The safety limits (lower_only)
# protect the motor: a running controller accepts a lower value, never a higher one, so the
# limits set at start-up hold whatever is changed later.
CONTROL_PARAMETERS = (
    Param("joints", ["shoulder_joint"], "joints to control, picked by name from joint_states; PWM is published "
          "in this order", constraints="distinct, non-empty names", read_only=True),
    Param("kernel", "gaussian", "RBF activation kernel; none = baseline without estimator",
          check=check_choice, limits=dict(choices=KERNEL_NAMES)),
    Param("rate_hz", 500.0, "nominal control rate [Hz]: the timer trigger's rate; with trigger "
          "joint_states the first step's dt and the timeout base until the rate is measured",
          check=check_real, limits=dict(low=1.0, high=10000.0), read_only=True),
    Param("model", "single_link", "nominal model M^, f^: single_link = independent gravity-loaded links "
          "from the nominal.* parameters; urdf = the coupled rigid-body model of the urdf file (Pinocchio; "
          "the nominal.* values but nominal.armature are then unused)",
          check=check_choice, limits=dict(choices=MODELS), read_only=True),
    Param("urdf", "qarm.urdf", "robot description for model urdf: a file of the package's urdf/ folder "
          "(qarm.urdf) or a path; the joints not controlled are locked at 0. A file that does not load, or a "
          "joint not in it, is refused at start, naming file, element and value",
          constraints="a file name or path", read_only=True),
    # λ: from a 10 s error time constant (0.1/s, slower than any use) to the 10 kHz top rate.
    _per_joint("lambda", "lam", 30.0, _range(0.1, 1e4), "Λ: error-dynamics bandwidth λ_i [1/s]"),
    _per_joint("eta", "eta", 10.0, _range(0.0, 1e6), "η: adaptation gain (0 freezes the weights)"),
    # μ is an acceleration: 1e-3 rad/s² estimates nothing a joint would feel; 1e6 is beyond any joint's.
    _per_joint("mu", "mu", 100.0, _range(1e-3, 1e6), "μ: bound on the weight norm ‖w_i‖ [rad/s²]"),
    _per_joint("neurons", "neurons", 6, dict(low=2, high=1000), "n_i: neurons per joint", check=check_int),
    # γ: at 0.01 neighbouring neurons (centres 2/(n-1) apart) do not overlap at all; at 100 all are flat.
    _per_joint("gamma", "gamma", 1.0, _range(0.01, 100.0), "γ: RBF width factor, σ = γ·2/(n-1)"),
    # s is a velocity error [rad/s]: 1 mrad/s is below any encoder's resolution over a step, 1e3 beyond any joint.
    _per_joint("s_scale", "s_scale", 1.0, _range(1e-3, 1e3), "normalisation s̄ = clip(s/s_scale, -1, 1) [rad/s]"),
    # From a micro servo (1 mN·m per unit duty) to an industrial joint (10 kN·m).
    _per_joint("torque_per_pwm", "torque_per_pwm", 40.0, _range(1e-3, 1e4), "estimate of motor torque per unit duty [N·m]"),
    # 1 % duty: below it no motor overcomes its own friction, and the joint is merely unpowered.
    _per_joint("pwm_limit", "pwm_limit", 1.0, _range(0.01, 1.0), "PWM saturation [-]", lower_only=True),
    # Input bounds: the QArm's widest joint (the base, ±170°) plus 30°; about three times the
    # fastest motion of the study (6.1 rad/s on a square step); reference accelerations. The ranges:
    # from 0.01 rad (0.6°), 0.01 rad/s, 0.1 rad/s² (a joint barely allowed to move) to a multi-turn
    # joint's 1,000 rad (160 turns), a spindle's 1e4 rad/s (95,000 rpm), 1e6 rad/s². (The reference
    # node checks against these tops: core.trajectories.widest_bounds.)
    _per_joint("max_position", "max_position", 3.5, _range(0.01, 1e3),
               "|q| and |q_ref| beyond this are refused (PWM 0) [rad]: the joint's limits plus a margin (the "
               "default: the QArm's widest joint, ±170°, plus 30°)", lower_only=True),
    _per_joint("max_velocity", "max_velocity", 20.0, _range(0.01, 1e4),
               "|q'| and |q_ref'| beyond this are refused (PWM 0) [rad/s] (the default: about 3 times the "
               "study's fastest motion, 6.1 rad/s)", lower_only=True),
    _per_joint("max_acceleration", "max_acceleration", 1000.0, _range(0.1, 1e6),
               "|q_ref''| beyond this is refused [rad/s²]", lower_only=True),
    # The joint's position limits (`joint_limits`): a reference must stay inside them less the
    # margin, and the limit guard cuts an outward command of a joint within the margin. With model
    # urdf the URDF's <limit> holds and these (and max_position) can only tighten it; otherwise
    # they are the limits (the defaults, ±1,000 rad, leave ±max_position). The margin: 0.05 rad
    # (2.9°) takes a joint at the URDF's 6 rad/s 8 ms to cross, 4 periods at 500 Hz after the guard
    # cut its drive in the first; up to 1 rad, and a joint's range less two margins must stay open.
    _per_joint("position_min", "position_min", -1e3, _range(-1e3, 1e3),
               "lower joint limit [rad]: references stay above it plus limit_margin; with model urdf the tighter "
               "of this and the URDF's", read_only=True),
    _per_joint("position_max", "position_max", 1e3, _range(-1e3, 1e3),
               "upper joint limit [rad]: references stay below it less limit_margin; with model urdf the tighter "
               "of this and the URDF's", read_only=True),
    _per_joint("limit_margin", "limit_margin", 0.05, _range(0.0, 1.0),
               "[rad] a reference closer than this to a joint limit is refused, and a joint closer than this "
               "(or beyond) commanded further outward gets PWM 0 (the limit guard)", read_only=True),
    # The nominal link: 1 g to 1 t, 1 mm to 10 m; an inertia about the COM up to 1 t at 1 m (0 for
    # a point mass); the same payload range as the link (0: none); 0 (a horizontal axis) to 2 g.
    _per_joint("nominal.mass", "nominal_mass", 5.0, _range(1e-3, 1e3), "nominal link mass m [kg]"),
    _per_joint("nominal.com_distance", "nominal_com_distance", 0.35, _range(0.0, 10.0),
               "nominal axis-to-COM distance r [m]"),
    _per_joint("nominal.link_length", "nominal_link_length", 0.7, _range(1e-3, 10.0),
               "nominal link length l [m]"),
    _per_joint("nominal.inertia", "nominal_inertia", 0.051, _range(0.0, 1e3), "nominal inertia about the COM I [kg·m²]"),
    _per_joint("nominal.payload_mass", "nominal_payload_mass", 0.0, _range(0.0, 1e3),
               "nominal payload at the tip m_p [kg]"),
    _per_joint("nominal.gravity", "gravity", 9.81, _range(0.0, 20.0), "gravity g [m/s²]"),
    # The motors' reflected rotor inertia J_rotor N² (model urdf only): the URDF holds the links,
    # not the gearmotors, and on the QArm's wrist the armature is most of what the joint moves.
    # Up to 100 kg·m²: a 1e-3 kg·m² rotor behind a 300:1 gear is 90.
    _per_joint("nominal.armature", "nominal_armature", 0.0, _range(0.0, 100.0),
               "model urdf: rotor inertia reflected to the joint, J_rotor N², added to M^'s diagonal [kg·m²]; "
               "refused with model single_link (add it to nominal.inertia there)"),
)
_ROWS = {param.attribute: param for param in CONTROL_PARAMETERS}  # by config field
PER_JOINT_FIELDS = tuple(field for field, param in _ROWS.items() if param.per_joint)
# A view of the rows: field -> (ROS name, checker, limits, description) of the per-joint values.
PER_JOINT_PARAMETERS = {field: (_ROWS[field].name, _ROWS[field].check, _ROWS[field].limits, _ROWS[field].description)
                        for field in PER_JOINT_FIELDS}


def _default(field: str):
    default = _ROWS[field].default
    return tuple(default) if isinstance(default, list) else default


@dataclass(frozen=True)
class ControllerConfig:
    """Validated controller settings; per-joint fields are tuples with one entry per joint.
    Defaults, ranges and ROS names: `CONTROL_PARAMETERS`."""

    joints: tuple = _default("joints")
    kernel: str = _default("kernel")
    rate_hz: float = _default("rate_hz")
    model: str = _default("model")
    urdf: str = _default("urdf")  # with model "urdf": a file of the package's urdf/ folder, or a path
    lam: tuple | float = _default("lam")
    eta: tuple | float = _default("eta")
    mu: tuple | float = _default("mu")
    neurons: tuple | int = _default("neurons")
    gamma: tuple | float = _default("gamma")
    s_scale: tuple | float = _default("s_scale")
    torque_per_pwm: tuple | float = _default("torque_per_pwm")
    pwm_limit: tuple | float = _default("pwm_limit")
    max_position: tuple | float = _default("max_position")
    max_velocity: tuple | float = _default("max_velocity")
    max_acceleration: tuple | float = _default("max_acceleration")
    position_min: tuple | float = _default("position_min")
    position_max: tuple | float = _default("position_max")
    limit_margin: tuple | float = _default("limit_margin")
    nominal_mass: tuple | float = _default("nominal_mass")
    nominal_com_distance: tuple | float = _default("nominal_com_distance")
    nominal_link_length: tuple | float = _default("nominal_link_length")
    nominal_inertia: tuple | float = _default("nominal_inertia")
    nominal_payload_mass: tuple | float = _default("nominal_payload_mass")
    gravity: tuple | float = _default("gravity")
    nominal_armature: tuple | float = _default("nominal_armature")

    def __post_init__(self) -> None:
        joints = check_joint_names(self.joints)  # the reference node checks its joints with it too
        object.__setattr__(self, "joints", joints)
        _ROWS["kernel"].checked(self.kernel)
        _ROWS["model"].checked(self.model)
        if not isinstance(self.urdf, str) or not self.urdf:
            raise ConfigError(f"urdf = {self.urdf!r} must be a file name or path")
        object.__setattr__(self, "rate_hz", _ROWS["rate_hz"].checked(self.rate_hz))
        for field, (name, check, limits, _) in PER_JOINT_PARAMETERS.items():
            object.__setattr__(self, field, per_joint(name, getattr(self, field), len(joints), check, **limits))
        if self.model == "urdf":
            self._check_rigid_body_model()  # refuses a file that does not load or lacks a joint, naming it
        for joint, link in zip(joints, self.nominal_links()):
            inertia = link_inertia(link.mass, link.com_distance, link.inertia, link.payload_mass, link.link_length)
            if not inertia >= MIN_MODEL_INERTIA:
                raise ConfigError(
                    f"nominal.mass = {link.mass:g}, nominal.com_distance = {link.com_distance:g}, nominal.inertia = "
                    f"{link.inertia:g} and nominal.payload_mass = {link.payload_mass:g} give {joint} a model inertia "
                    f"m r² + I + m_p l² = {inertia:g} kg·m²; allowed: >= {MIN_MODEL_INERTIA:g}")
        lower, upper = self.joint_limits()
        for joint, low, high, margin in zip(joints, lower, upper, self.limit_margin):
            if not low + margin < high - margin:
                raise ConfigError(
                    f"{joint}: the joint limits [{low:g}, {high:g}] rad (position_min, position_max, "
                    f"{'the URDF, ' if self.model == 'urdf' else ''}±max_position) less limit_margin {margin:g} rad "
                    "leave no room for a reference")
        if self.model != "urdf" and any(self.nominal_armature):
            raise ConfigError(f"nominal.armature = {list(self.nominal_armature)} applies to model urdf; with model "
                              f"{self.model} add it to nominal.inertia")

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def dt(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate_hz

    @classmethod
    def from_parameters(cls, parameters: dict, base: "ControllerConfig | None" = None) -> "ControllerConfig":
        """A config from ROS-named parameters, each overriding `base` (the defaults if None)."""
        by_ros_name = {param.name: field for field, param in _ROWS.items()}
        refuse_unknown_keys("controller", parameters, by_ros_name)
        changes = {by_ros_name[name]: value for name, value in parameters.items()}
        base = base or cls()
        if "joints" in changes and len(changes["joints"]) != base.n_joints:
            # A new joint count re-broadcasts the per-joint values that were given as one for all.
            base = dataclasses.replace(base, joints=changes["joints"], **{
                f: getattr(base, f)[0] for f in PER_JOINT_FIELDS if len(set(getattr(base, f))) == 1
            })
        return dataclasses.replace(base, **changes)

    @classmethod
    def from_params_file(cls, path, node_name: str = "controller", **overrides) -> "ControllerConfig":
        return cls.from_parameters({**node_parameters(path, node_name), **overrides})

    def as_parameters(self) -> dict:
        """The config as ROS-named parameters (scalars where every joint has the same value)."""
        values = {}
        for field, param in _ROWS.items():
            value = getattr(self, field)
            if param.per_joint:
                value = value[0] if len(set(value)) == 1 else list(value)
            values[param.name] = list(value) if isinstance(value, tuple) else value
        return values

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) [rad], shape (n_joints,): each joint's position limits, the tightest of
        position_min/position_max, ±max_position and, with model urdf, the URDF's <limit>."""
        lower = np.maximum(self.position_min, -np.asarray(self.max_position))
        upper = np.minimum(self.position_max, self.max_position)
        if self.model == "urdf":
            urdf_lower, urdf_upper = self._urdf_limits()
            lower, upper = np.maximum(lower, urdf_lower), np.minimum(upper, urdf_upper)
        return lower, upper

    def reference_window(self) -> tuple[np.ndarray, np.ndarray]:
        """(lowest, highest) [rad], shape (n_joints,): where a reference may go, the joint limits
        less limit_margin; also where the limit guard starts (`ControllerCore`)."""
        lower, upper = self.joint_limits()
        margin = np.asarray(self.limit_margin)
        return lower + margin, upper - margin

    def nominal_links(self) -> list[LinkParameters]:
        per_joint = zip(self.nominal_mass, self.nominal_com_distance, self.nominal_link_length,
                        self.nominal_inertia, self.nominal_payload_mass, self.gravity, strict=True)
        return [LinkParameters(*values) for values in per_joint]

    def _check_rigid_body_model(self) -> tuple[np.ndarray, np.ndarray]:
        """Build the URDF's model once for what it depends on (file, joints, armature), to refuse
        what does not load; returns the joints' URDF position limits (lower, upper) [rad]. A run-time change of a gain validates the whole config again, and
        rebuilding the Pinocchio model just to check the file it was built from at start-up was
        1.0 of the 1.4 ms of one validation on the arm (4 joints of qarm.urdf), on the control
        thread; an edited file (another size or modification time) is checked again."""
        from rbf_controller.paths import resolve_urdf
        path = resolve_urdf(self.urdf)
        try:
            status = path.stat()
            key = (str(path), status.st_mtime_ns, status.st_size, self.joints, self.nominal_armature)
        except OSError:
            key = None  # no such file: rigid_body_model says so
        if key is not None and key in _CHECKED_MODELS:
            return _CHECKED_MODELS[key]
        model = self.rigid_body_model()
        limits = (np.array(model.position_lower), np.array(model.position_upper))
        if key is not None:
            _CHECKED_MODELS[key] = limits
        return limits

    def _urdf_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) [rad] of the joints' URDF <limit>s, read once per file (as its check)."""
        return self._check_rigid_body_model()

    def model_key(self) -> tuple:
        """What the nominal model is built from (`MODEL_FIELDS`, and the URDF file's path, size and
        modification time with model urdf): two configs with equal keys build equal models, so a
        change of gains can keep the running model (building the URDF's is 1.1 ms on the arm)."""
        key = tuple(getattr(self, field) for field in MODEL_FIELDS)
        if self.model != "urdf":
            return key
        from rbf_controller.paths import resolve_urdf
        path = resolve_urdf(self.urdf)
        try:
            status = path.stat()
        except OSError:
            return (*key, str(path), None)
        return (*key, str(path), status.st_mtime_ns, status.st_size)

    def rigid_body_model(self) -> RigidBodyArm:
        """The URDF's coupled model of `joints` (the file's other joints locked at 0), with the
        motors' `nominal.armature` on M^'s diagonal."""
        # Pinocchio only for model urdf: importing it costs every single-link node about 0.13 s.
        from rbf_controller.core.rigid_body import RigidBodyArm
        from rbf_controller.paths import resolve_urdf  # where the package's files are: not a core concern
        return RigidBodyArm(resolve_urdf(self.urdf), self.joints, armature=self.nominal_armature)


# The fields the nominal model depends on (`rigid_body_model`, `nominal_links`).
MODEL_FIELDS = ("model", "urdf", "joints", "nominal_mass", "nominal_com_distance", "nominal_link_length",
                "nominal_inertia", "nominal_payload_mass", "gravity", "nominal_armature")
# What `ControllerConfig._check_rigid_body_model` found loadable: (path, mtime_ns, size, joints,
# armature) keys -> the joints' URDF limits (lower, upper), a handful per process.
_CHECKED_MODELS: dict = {}


def build_controller(configs: Sequence[ControllerConfig], model=None) -> ControllerCore:
    """The controller of the joints of `configs`, side by side (one config is one controller).

    Several configs make a bank of independent controllers at one common rate; the offline
    study runs its trials this way, each trial a one-joint config with its own kernel.
    `model`: a nominal model already built for configs of the same `model_key` (the controller
    node keeps its running one across a change of gains), used instead of building one.
    """
    rates = {c.rate_hz for c in configs}
    if len(rates) != 1:
        raise ConfigError(f"controllers stacked together need one rate; got {sorted(rates)}")

    def stacked(field):
        return [value for c in configs for value in getattr(c, field)]

    estimator = RBFEstimator(
        kernels=[c.kernel for c in configs for _ in c.joints],
        neurons=stacked("neurons"), gamma=stacked("gamma"), eta=stacked("eta"),
        mu=stacked("mu"), s_scale=stacked("s_scale"),
    )
    if any(c.model == "urdf" for c in configs):
        if len(configs) != 1:
            raise ConfigError("a controller with model urdf cannot be stacked with others: its joints are coupled")
        model = configs[0].rigid_body_model() if model is None else model
    elif model is None:
        model = GravityLinks([link for c in configs for link in c.nominal_links()])
    windows = [c.reference_window() for c in configs]
    return ControllerCore(
        model, stacked("lam"), stacked("torque_per_pwm"), stacked("pwm_limit"), estimator, configs[0].dt,
        max_position=stacked("max_position"), max_velocity=stacked("max_velocity"),
        position_guard=tuple(np.concatenate([window[side] for window in windows]) for side in (0, 1)),
    )


def carried_weights(weights: np.ndarray, old: ControllerConfig, new: ControllerConfig,
                    estimator: RBFEstimator) -> np.ndarray:
    """The weights (n_joints, neurons) a controller keeps when its config changes from `old` to
    `new` (`estimator`: the new one). A change of kernel or neurons resets them to zero (they
    were learned for other basis functions); a smaller mu scales them back into the new ball
    (just inside it); any other change keeps them."""
    if new.kernel != old.kernel or new.neurons != old.neurons:
        return estimator.initial_weights()
    norms = np.linalg.norm(weights, axis=1)
    limit = estimator.mu * (1.0 - 1e-12)
    shrink = np.where(norms > limit, limit / np.where(norms > 0, norms, 1.0), 1.0)
    return weights * shrink[:, None]
