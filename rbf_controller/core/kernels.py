"""RBF activation kernels κ(ρ), chosen by name.

Each kernel maps the normalised distance ρ = (s̄ - c) / σ (dimensionless, any shape) to an
activation of the same shape. `none` is the baseline controller with no estimator: its
activations are all zero, so d^ = 0 and the weights never move (equivalent to η = 0).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Kernel = Callable[[np.ndarray], np.ndarray]


def gaussian(rho: np.ndarray) -> np.ndarray:
    """exp(-ρ²): smooth and localised; the usual default."""
    return np.exp(-np.square(rho))


def laplacian(rho: np.ndarray) -> np.ndarray:
    """exp(-|ρ|): localised, with a cusp (not differentiable) at the centre."""
    return np.exp(-np.abs(rho))


def imq(rho: np.ndarray) -> np.ndarray:
    """Inverse multiquadric 1 / sqrt(1 + ρ²): global support, decays only like 1/|ρ|."""
    return 1.0 / np.sqrt(1.0 + np.square(rho))


def none(rho: np.ndarray) -> np.ndarray:
    """No estimator: zero activations, hence d^ = 0 and no adaptation."""
    return np.zeros_like(rho, dtype=float)


KERNELS: dict[str, Kernel] = {"gaussian": gaussian, "laplacian": laplacian, "imq": imq, "none": none}
KERNEL_NAMES: tuple[str, ...] = tuple(KERNELS)


def kernel(name: str) -> Kernel:
    """The kernel called `name`; ValueError listing the valid names if there is none."""
    try:
        return KERNELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown kernel {name!r}; valid kernels: {', '.join(KERNEL_NAMES)}") from None
