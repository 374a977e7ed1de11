"""RBF activation kernels κ(ρ), chosen by name.

Each kernel maps the normalised distance ρ = (s̄ - c) / σ (dimensionless, any shape) to an
activation of the same shape. `none` is the baseline controller with no estimator: its
activations are all zero, so d^ = 0 and the weights never move (equivalent to η = 0).

Every kernel takes an optional `out` (float64, ρ's shape; ρ itself is allowed) that receives the
activations and is returned; without it a new array is returned and ρ is left alone. Either way
the operations, their order and so the values are those of the formula; the estimator evaluates
in place on its own ρ, which spares the temporaries.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Kernel = Callable[..., np.ndarray]


def gaussian(rho: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """exp(-ρ²): smooth and localised; the usual default."""
    square = np.square(rho, out)
    return np.exp(np.negative(square, square), out)


def laplacian(rho: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """exp(-|ρ|): localised, with a cusp (not differentiable) at the centre."""
    magnitude = np.abs(rho, out)
    return np.exp(np.negative(magnitude, magnitude), out)


def imq(rho: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Inverse multiquadric 1 / sqrt(1 + ρ²): global support, decays only like 1/|ρ|."""
    shifted = np.add(1.0, np.square(rho, out), out)  # without `out`, a new array of 1 + ρ²'s dtype
    return np.divide(1.0, np.sqrt(shifted, shifted), shifted)


def none(rho: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """No estimator: zero activations, hence d^ = 0 and no adaptation."""
    if out is None:
        return np.zeros_like(rho, dtype=float)
    out[...] = 0.0
    return out


KERNELS: dict[str, Kernel] = {"gaussian": gaussian, "laplacian": laplacian, "imq": imq, "none": none}
KERNEL_NAMES: tuple[str, ...] = tuple(KERNELS)


def kernel(name: str) -> Kernel:
    """The kernel called `name`; ValueError listing the valid names if there is none."""
    try:
        return KERNELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown kernel {name!r}; valid kernels: {', '.join(KERNEL_NAMES)}") from None
