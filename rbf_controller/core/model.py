"""Rigid-body model of gravity-loaded revolute joints: M(q) q'' + k(q, q') = h(q, q') + u.

The study's 1-DOF QArm joint (doc/method.md, "Model and nominal model") is `M = m r² + I`,
`k = 0`, `h = m r g sin(q)`, with q measured from the upright position so gravity pulls the
link away from q = 0. `GravityLinks` is a bank of such joints that do not interact, vectorised
over the joint axis: the controller uses it as its nominal model (M^, f^) and the simulated plant as its rigid-body part. A payload
at the link tip adds `m_p l²` to the inertia and `m_p l g sin(q)` to the gravity torque.

A coupled n-DOF arm would return a full (n, n) inertia matrix from `inertia`; `control_law`
accepts both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# The smallest link inertia m r² + I + m_p l² a config may give [kg·m²]: u = M^ (...) with M^ = 0
# commands nothing whatever the error, and the simulated joint divides by it.
MIN_MODEL_INERTIA = 1e-6


@dataclass(frozen=True)
class LinkParameters:
    """Physical parameters of one link (SI).

    mass [kg], com_distance r [m] (axis to centre of mass), link_length l [m] (axis to tip, where a
    payload sits), inertia I [kg·m²] about the centre of mass, payload_mass [kg], gravity g [m/s²].
    """

    mass: float
    com_distance: float
    link_length: float
    inertia: float
    payload_mass: float = 0.0
    gravity: float = 9.81


def link_inertia(mass, com_distance, inertia, payload_mass, link_length):
    """m r² + I + m_p l² [kg·m²]: the link's inertia about its axis, a payload at the tip included."""
    return mass * com_distance**2 + inertia + payload_mass * link_length**2


class GravityLinks:
    """Independent gravity-loaded links, one per joint; arrays have shape (n_joints,)."""

    coupled = False  # each joint's torque depends on its own state only

    def __init__(self, links: Sequence[LinkParameters]) -> None:
        mass = np.array([p.mass for p in links])
        r = np.array([p.com_distance for p in links])
        length = np.array([p.link_length for p in links])
        payload = np.array([p.payload_mass for p in links])
        gravity = np.array([p.gravity for p in links])
        self._inertia = link_inertia(mass, r, np.array([p.inertia for p in links]), payload, length)
        self._gravity_torque_peak = (mass * r + payload * length) * gravity
        self._inverse_inertia = 1.0 / self._inertia
        self._gravity_acceleration_peak = self._gravity_torque_peak * self._inverse_inertia

    @property
    def gravity_acceleration_peak(self) -> np.ndarray:
        """m r g / M (payload included) [rad/s²], shape (n_joints,): f = this · sin(q)."""
        return self._gravity_acceleration_peak

    def inertia(self, q: np.ndarray) -> np.ndarray:
        """M(q) [kg·m²], shape (n_joints,): the diagonal of a decoupled inertia matrix."""
        return self._inertia

    def inverse_inertia(self, q: np.ndarray) -> np.ndarray:
        """M(q)^-1 [1/(kg·m²)], shape (n_joints,)."""
        return self._inverse_inertia

    def external_torque(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """h(q, q') - k(q, q') [N·m], shape (n_joints,): gravity; no Coriolis for one link."""
        return self._gravity_torque_peak * np.sin(q)

    def drift_acceleration(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """f = M^-1 (h - k) [rad/s²], shape (n_joints,)."""
        return self._gravity_acceleration_peak * np.sin(q)
