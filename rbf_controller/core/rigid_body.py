"""Rigid-body dynamics of an arm from its URDF, by Pinocchio: M(q) q'' + k(q, q') = h(q, q') + u.

`RigidBodyArm` is the coupled n-joint counterpart of `core.model.GravityLinks` (doc/method.md,
"Model and nominal model"): the controller's nominal model M^(q), bias^(q, q') for any subset of
an arm's revolute joints, in the controller's joint order, the other joints locked at given
positions (their links then move with their parents, `pin.buildReducedModel`). Arrays are per
controlled joint, shape (n,) or (n, n), angles [rad], rates [rad/s], torques [N·m].

    inertia(q)                  M(q) [kg·m²], by CRBA, symmetrised
    bias(q, q')                 k - h = C(q, q') q' + g(q) [N·m], by RNEA at q'' = 0
    gravity(q)                  g(q) = bias(q, 0) [N·m], the torque that holds the arm at rest
    forward_dynamics(q, q', u)  q'' = M^-1 (u - bias) [rad/s²], by ABA
    drift_acceleration(q, q')   f = M^-1 (h - k) = forward_dynamics(q, q', 0) [rad/s²]
    torque(q, q', q'')          u = M(q) q'' + bias(q, q') [N·m], by one RNEA pass

so the torque that produces q'' is u = M(q) q'' + bias(q, q'). `torque` is what
`core.control_law.control_torque` calls when a model has it: u = M^ (...) + bias^, the same as
M^ (-f^ + ...) in exact arithmetic without forming M^ or calling ABA (the two differ by 4e-15 of
the largest torque over 300 random states, test/test_arm_controller.py). Sign convention: bias is the
torque the joints must supply, the opposite of the project's h - k. For one link rotating about
+y with its centre of mass at distance r on the link's +z axis (upright at q = 0, as the
project's q is measured), gravity(q) = -m r g sin(q) = -GravityLinks.external_torque(q): the
URDF angle and the project's q are the same angle.

Bad input is refused at construction with one line naming the file, the element and the value
(ConfigError): the XML is checked first (xml.etree), because Pinocchio's parser reports only
"does not contain a valid URDF model".

Cost: inertia(q) + bias(q, q') for the QArm's 4 joints take 3.8 µs per pair of calls (median
of 5 timeit runs of 20 000 pairs; p99 of single pairs 4-8 µs), up to twice that while other jobs
load the 2-core development machine; `python -m rbf_controller.core.rigid_body` prints the
figures. Each call allocates only the array it returns (plus one gather when the controller's
joint order is not the URDF's). One object holds one Pinocchio workspace: one object per thread.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from rbf_controller.core.urdf_limits import read_robot
from rbf_controller.core.validation import ConfigError, check_real

# URDF joint types with one coordinate that can be locked at a position [rad or m]; a continuous
# joint is stored by Pinocchio as (cos, sin).
LOCKABLE_TYPES = ("revolute", "continuous", "prismatic")
MOVABLE_TYPES = LOCKABLE_TYPES + ("floating", "planar")


def _element(tag: str, attributes: Mapping[str, str]) -> str:
    return "<" + " ".join([tag, *(f'{k}="{v}"' for k, v in attributes.items())]) + ">"


def _numbers(source: Path, where: str, element, attribute: str, count: int, default: str | None = None):
    """The `count` floats of `element`'s `attribute`; ConfigError naming them if not finite."""
    text = element.get(attribute, default)
    if text is None:
        raise ConfigError(f"{source}: {where} {_element(element.tag, element.attrib)} has no {attribute}")
    try:
        values = [float(item) for item in text.split()]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        wanted = f"{count} finite numbers" if count > 1 else "a finite number"
        raise ConfigError(f"{source}: {where} {_element(element.tag, element.attrib)}: {attribute} = "
                          f"{text!r} is not {wanted}")
    return values


def _check_origin(source: Path, where: str, parent) -> None:
    origin = parent.find("origin")
    if origin is not None:
        _numbers(source, where, origin, "xyz", 3, "0 0 0")
        _numbers(source, where, origin, "rpy", 3, "0 0 0")


def _check_inertial(source: Path, link) -> None:
    """A link's mass finite and > 0, its inertia finite and positive definite."""
    inertial = link.find("inertial")
    if inertial is None:  # a massless frame: Pinocchio gives it zero inertia
        return
    where = f'link "{link.get("name")}" <inertial>'
    _check_origin(source, where, inertial)
    mass_element = inertial.find("mass")
    if mass_element is None:
        raise ConfigError(f"{source}: {where} has no <mass>")
    (mass,) = _numbers(source, where, mass_element, "value", 1)
    if not mass > 0.0:
        raise ConfigError(f"{source}: {where} {_element('mass', mass_element.attrib)}: mass = {mass:g} kg; "
                          "allowed: > 0")
    inertia_element = inertial.find("inertia")
    if inertia_element is None:
        raise ConfigError(f"{source}: {where} has no <inertia>")
    ixx, ixy, ixz, iyy, iyz, izz = (
        _numbers(source, where, inertia_element, name, 1)[0] for name in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
    principal = np.linalg.eigvalsh(np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]))
    if not principal[0] > 0.0:
        raise ConfigError(f"{source}: {where} {_element('inertia', inertia_element.attrib)}: not positive definite "
                          f"(principal moments {', '.join(f'{p:.3g}' for p in principal)} kg·m²); allowed: all > 0")
    # A rigid body's principal moments obey I1 + I2 >= I3; MuJoCo refuses a body that does not.
    if principal[0] + principal[1] < principal[2] * (1.0 - 1e-12):
        raise ConfigError(f"{source}: {where} {_element('inertia', inertia_element.attrib)}: principal moments "
                          f"{', '.join(f'{p:.3g}' for p in principal)} kg·m² violate I1 + I2 >= I3, no rigid body has them")


def _check_joint(source: Path, joint, links: set[str]) -> None:
    """Parent and child links exist; origin and axis finite; a movable joint's limits valid."""
    name, kind = joint.get("name"), joint.get("type")
    where = f'joint "{name}"'
    if kind not in MOVABLE_TYPES + ("fixed",):
        raise ConfigError(f"{source}: {_element('joint', joint.attrib)}: type = {kind!r} is not a URDF joint type")
    for role in ("parent", "child"):
        element = joint.find(role)
        link = None if element is None else element.get("link")
        if link not in links:
            raise ConfigError(f"{source}: {where} <{role} link={link!r}>: no such link; its links: "
                              f"{', '.join(sorted(links))}")
    _check_origin(source, where, joint)
    if kind == "fixed":
        return
    axis = joint.find("axis")
    if axis is not None and not any(_numbers(source, where, axis, "xyz", 3)):
        raise ConfigError(f"{source}: {where} {_element('axis', axis.attrib)}: the axis is zero")
    if kind not in ("revolute", "prismatic"):
        return
    limit = joint.find("limit")
    if limit is None:
        raise ConfigError(f"{source}: {_element('joint', joint.attrib)} has no <limit>; a {kind} joint needs one")
    (lower,) = _numbers(source, where, limit, "lower", 1, "0")
    (upper,) = _numbers(source, where, limit, "upper", 1, "0")
    if not lower < upper:
        raise ConfigError(f"{source}: {where} {_element('limit', limit.attrib)}: lower = {lower:g} is not below "
                          f"upper = {upper:g}")
    for attribute in ("effort", "velocity"):
        (value,) = _numbers(source, where, limit, attribute, 1)
        if value < 0.0:
            raise ConfigError(f"{source}: {where} {_element('limit', limit.attrib)}: {attribute} = {value:g}; "
                              "allowed: >= 0")


def _read_urdf(source: Path) -> dict[str, ElementTree.Element]:
    """Check the whole file; return its joints by name, in file order."""
    robot = read_robot(source)
    if robot.tag != "robot":
        raise ConfigError(f"{source}: the root element is <{robot.tag}>, not <robot>")
    links = set()
    for link in robot.findall("link"):
        if link.get("name") in links:
            raise ConfigError(f"{source}: two links named {link.get('name')!r}")
        links.add(link.get("name"))
        _check_inertial(source, link)
    joints = {}
    for joint in robot.findall("joint"):  # direct children: <transmission> has <joint> elements too
        if joint.get("name") in joints:
            raise ConfigError(f"{source}: two joints named {joint.get('name')!r}")
        _check_joint(source, joint, links)
        joints[joint.get("name")] = joint
    return joints


class RigidBodyArm:
    """M(q), bias(q, q'), g(q) and q''(q, q', u) of `joints` of the arm in `urdf` (module docstring).

    urdf: path of the robot description. joints: the controlled joints, in the controller's
    order, any non-empty subset of the file's revolute joints. locked_positions: position
    [rad or m] of every other movable joint, by name (default 0; each inside its limits).
    gravity: g [m/s²], along the world's -z. armature: per controlled joint, the motor's rotor
    inertia reflected through its gearing [kg·m²] (≥ 0), added to M(q)'s diagonal; default none.

    Attributes (read-only, controller order): joints; position_lower, position_upper [rad],
    velocity_limit [rad/s], effort_limit [N·m], each shape (n,), as the URDF's <limit> gives them;
    locked_positions (name -> position of each locked joint); urdf; gravity_acceleration [m/s²].
    """

    __slots__ = ("urdf", "joints", "locked_positions", "gravity_acceleration", "position_lower", "position_upper",
                 "velocity_limit", "effort_limit", "_model", "_data", "_to_model", "_from_model",
                 "_strictly_lower", "_zero")
    coupled = True  # every joint's torque depends on the whole arm's state (M(q), k(q, q'))

    def __init__(self, urdf: str | Path, joints: Sequence[str], locked_positions: Mapping[str, float] | None = None,
                 gravity: float = 9.81, armature: Sequence[float] | None = None) -> None:
        source = Path(urdf)
        elements = _read_urdf(source)
        if isinstance(joints, str):  # tuple("base_joint") would be its letters
            raise ConfigError(f"{source}: joints = {joints!r} is a string; give a list of joint names")
        joints = tuple(joints)
        if not joints:
            raise ConfigError(f"{source}: joints = [] is empty; give at least one of its revolute joints")
        described = ", ".join(f"{name} ({element.get('type')})" for name, element in elements.items())
        for name in joints:
            if name not in elements:
                raise ConfigError(f"{source}: no joint {name!r}; its joints: {described}")
            if elements[name].get("type") != "revolute":
                raise ConfigError(f"{source}: {_element('joint', elements[name].attrib)} is not revolute; "
                                  "a controlled joint must be")
        if len(set(joints)) != len(joints):
            raise ConfigError(f"{source}: joints = {list(joints)} names a joint twice")
        gravity = check_real("gravity", gravity, low=0.0)

        try:
            full = pin.buildModelFromUrdf(str(source))
        except (RuntimeError, ValueError) as error:
            raise ConfigError(f"{source}: Pinocchio cannot load it: {str(error).splitlines()[0]}") from None
        locked = self._locked(source, elements, full, joints, dict(locked_positions or {}))
        reference = pin.neutral(full)
        for name, position in locked.items():
            joint = full.joints[full.getJointId(name)]
            if joint.nq == 2:  # continuous: (cos, sin)
                reference[joint.idx_q:joint.idx_q + 2] = math.cos(position), math.sin(position)
            else:
                reference[joint.idx_q] = position
        model = pin.buildReducedModel(full, [full.getJointId(name) for name in locked], reference) if locked else full
        model.gravity = pin.Motion(np.array([0.0, 0.0, -gravity]), np.zeros(3))
        if armature is not None:
            if isinstance(armature, str) or len(armature) != len(joints):
                raise ConfigError(f"{source}: armature = {armature!r} needs one value per joint of {list(joints)}")
            reflected = np.zeros(model.nv)
            for name, value in zip(joints, armature):
                reflected[model.joints[model.getJointId(name)].idx_v] = check_real(
                    f"{source}: armature of {name}", value, low=0.0)
            model.armature = reflected  # CRBA and ABA add it to M's diagonal

        # Controller order <-> Pinocchio's tree order: q_model = q[_to_model], out = out_model[_from_model].
        from_model = np.array([model.joints[model.getJointId(name)].idx_v for name in joints])
        identity = bool((from_model == np.arange(len(joints))).all())
        limits = [elements[name].find("limit") for name in joints]

        def read_only(values):
            array = np.array(values, dtype=float)
            array.flags.writeable = False
            return array

        set_ = object.__setattr__
        set_(self, "urdf", source)
        set_(self, "joints", joints)
        set_(self, "locked_positions", MappingProxyType(locked))
        set_(self, "gravity_acceleration", gravity)
        set_(self, "position_lower", read_only([float(limit.get("lower", "0")) for limit in limits]))
        set_(self, "position_upper", read_only([float(limit.get("upper", "0")) for limit in limits]))
        set_(self, "velocity_limit", read_only([float(limit.get("velocity")) for limit in limits]))
        set_(self, "effort_limit", read_only([float(limit.get("effort")) for limit in limits]))
        set_(self, "_model", model)
        set_(self, "_data", model.createData())
        set_(self, "_to_model", None if identity else np.argsort(from_model))
        set_(self, "_from_model", None if identity else from_model)
        set_(self, "_strictly_lower", np.tril(np.ones((len(joints), len(joints)), dtype=bool), -1))
        set_(self, "_zero", np.zeros(len(joints)))

    @staticmethod
    def _locked(source, elements, full, joints, given) -> dict[str, float]:
        """Every movable joint not controlled, with its checked lock position, in tree order."""
        for name in given:
            if name not in elements or elements[name].get("type") == "fixed" or name in joints:
                raise ConfigError(f"{source}: locked_positions names {name!r}, not one of its movable joints "
                                  f"outside joints = {list(joints)}")
        locked = {}
        for name in full.names[1:]:
            if name in joints:
                continue
            kind = elements[name].get("type")
            if kind not in LOCKABLE_TYPES:
                raise ConfigError(f"{source}: {_element('joint', elements[name].attrib)} cannot be locked at a "
                                  f"position; control a subset of an arm whose other joints are {LOCKABLE_TYPES}")
            position = check_real(f"{source}: locked_positions[{name!r}]", given.get(name, 0.0))
            limit = elements[name].find("limit")
            if kind != "continuous":
                lower, upper = float(limit.get("lower", "0")), float(limit.get("upper", "0"))
                if not lower <= position <= upper:
                    raise ConfigError(f"{source}: locked joint {name!r} at {position:g} is outside its limits "
                                      f"[{lower:g}, {upper:g}]; give its position in locked_positions")
            locked[name] = position
        return locked

    def __setattr__(self, name, value):
        raise AttributeError(f"RigidBodyArm is frozen; cannot set {name}")

    def __delattr__(self, name):
        raise AttributeError(f"RigidBodyArm is frozen; cannot delete {name}")

    def __repr__(self) -> str:
        return (f"RigidBodyArm({str(self.urdf)!r}, joints={list(self.joints)}, "
                f"locked_positions={dict(self.locked_positions)}, gravity={self.gravity_acceleration:g})")

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def _in_model_order(self, values: np.ndarray) -> np.ndarray:
        return values if self._to_model is None else values[self._to_model]

    def _in_controller_order(self, values: np.ndarray) -> np.ndarray:
        return values if self._from_model is None else values[self._from_model]

    def inertia(self, q: np.ndarray) -> np.ndarray:
        """M(q) [kg·m²], shape (n, n), symmetric positive definite; q [rad], shape (n,)."""
        inertia = pin.crba(self._model, self._data, self._in_model_order(q))
        # CRBA computes the upper triangle; some bindings return the lower one unset.
        np.copyto(inertia, inertia.T, where=self._strictly_lower)
        if self._from_model is None:
            return inertia
        return inertia.take(self._from_model, 0).take(self._from_model, 1)

    def bias(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """k - h = C(q, q') q' + g(q) [N·m], shape (n,): the torque for q'' = 0 at (q [rad], q' [rad/s])."""
        return self._in_controller_order(
            pin.rnea(self._model, self._data, self._in_model_order(q), self._in_model_order(q_dot), self._zero))

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) = bias(q, 0) [N·m], shape (n,): the torque that holds the arm at rest at q [rad]."""
        return self._in_controller_order(
            pin.computeGeneralizedGravity(self._model, self._data, self._in_model_order(q)))

    def forward_dynamics(self, q: np.ndarray, q_dot: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """q'' = M(q)^-1 (u - bias(q, q')) [rad/s²], shape (n,), for joint torques u [N·m], shape (n,)."""
        return self._in_controller_order(
            pin.aba(self._model, self._data, self._in_model_order(q), self._in_model_order(q_dot),
                    self._in_model_order(torque)))

    def drift_acceleration(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """f = M(q)^-1 (h - k) [rad/s²], shape (n,): the acceleration with no joint torque."""
        return self.forward_dynamics(q, q_dot, self._zero)

    def torque(self, q: np.ndarray, q_dot: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
        """u = M(q) q'' + bias(q, q') [N·m], shape (n,): the torque that gives the acceleration q''
        [rad/s²], shape (n,), at (q [rad], q' [rad/s]). Inverse dynamics by one RNEA pass: M(q)
        is never formed."""
        return self._in_controller_order(
            pin.rnea(self._model, self._data, self._in_model_order(q), self._in_model_order(q_dot),
                     self._in_model_order(acceleration)))


def _print_timing() -> None:
    import timeit

    from rbf_controller.paths import urdf_file

    arm = RigidBodyArm(urdf_file("qarm.urdf"), ("base_joint", "shoulder_joint", "arm_joint", "wrist_joint"))
    q, q_dot = np.array([0.3, -0.4, 0.5, 1.0]), np.array([0.5, -1.0, 0.7, 2.0])

    def pair():
        arm.inertia(q)
        arm.bias(q, q_dot)

    number = 20_000
    median = sorted(timeit.repeat(pair, number=number, repeat=5))[2] / number
    singles = np.array(timeit.repeat(pair, number=1, repeat=20_000))
    print(f"inertia + bias, 4 joints: {median * 1e6:.1f} µs per pair (median of 5 x {number}); "
          f"single pairs p50 {np.percentile(singles, 50) * 1e6:.1f} µs, p99 {np.percentile(singles, 99) * 1e6:.1f} µs")


if __name__ == "__main__":
    _print_timing()
