"""Robustness of a tuning: plants the controller's model does not know, and paired statistics.

`plant_draws` makes seeded plant variations (`space.RobustnessSpec`); a candidate scored on
them by `evaluate.evaluate(..., plants=draws)` gives per draw one number per objective.
`interval` summarises such a series as its mean with a percentile-bootstrap interval, and
`bootstrap_wins` says how often one kernel beats another on it, resampling the draws with the
two series paired (the same plants for both), so a ranking that flips under uncertainty shows
up as a share near 0.5 rather than as noise. Pure numpy.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sim_plant.joint import PlantConfig

from rbf_controller.tuning.space import RobustnessSpec

# noise_seed range of PlantConfig: [0, 2**63]
_SEED_LIMIT = 2**63


def plant_draws(base: PlantConfig, spec: RobustnessSpec, count: int | None = None,
                seed: int | None = None) -> list[PlantConfig]:
    """`count` plants (default spec.draws) from `base`, seeded by `seed` (default spec.seed):
    payload_mass uniform in spec.payload_mass [kg] (replacing base's), viscous and Coulomb
    friction times one factor uniform in spec.friction_scale, torque_per_pwm times one uniform
    in spec.torque_per_pwm_scale. With spec.noise, sensor noise of spec's stds and a distinct
    noise_seed per draw (base's noise otherwise). The same arguments give the same plants."""
    count = spec.draws if count is None else int(count)
    seed = spec.seed if seed is None else int(seed)
    if count < 0:
        raise ValueError(f"count = {count} must be >= 0")
    rng = np.random.default_rng(seed)
    payload = rng.uniform(*spec.payload_mass, size=count)
    friction = rng.uniform(*spec.friction_scale, size=count)
    torque = rng.uniform(*spec.torque_per_pwm_scale, size=count)
    noise_seeds = _distinct_seeds(rng, count)
    draws = []
    for i in range(count):
        changes = dict(payload_mass=float(payload[i]),
                       viscous_friction=base.viscous_friction * float(friction[i]),
                       coulomb_friction=base.coulomb_friction * float(friction[i]),
                       torque_per_pwm=base.torque_per_pwm * float(torque[i]))
        if spec.noise:
            changes.update(position_noise_std=spec.position_noise_std, velocity_noise_std=spec.velocity_noise_std,
                           noise_seed=int(noise_seeds[i]))
        draws.append(dataclasses.replace(base, **changes))
    return draws


def _distinct_seeds(rng: np.random.Generator, count: int) -> list[int]:
    seeds: list[int] = []
    while len(seeds) < count:  # a repeat among 2**63 values is all but impossible; redraw it anyway
        seed = int(rng.integers(0, _SEED_LIMIT))
        if seed not in seeds:
            seeds.append(seed)
    return seeds


def _paired(scores_a, scores_b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _series("scores_a", scores_a), _series("scores_b", scores_b)
    if a.shape != b.shape:
        raise ValueError(f"scores_a has {a.size} draws but scores_b {b.size}; they are paired by draw")
    return a, b


def _series(name: str, scores) -> np.ndarray:
    array = np.asarray(scores, dtype=float)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array (one score per plant draw), got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} has non-finite scores")
    return array


def bootstrap_wins(scores_a, scores_b, samples: int = 2000, seed: int = 0) -> float:
    """The share of bootstrap resamples of the plant draws in which kernel a's mean score is
    lower (better: every objective is minimised) than kernel b's, in [0, 1]; ties count half.

    scores_a, scores_b: (n_draws,) one metric per draw, paired (draw i is the same plant for
    both): each resample picks n_draws draws with replacement and applies them to both series.
    """
    a, b = _paired(scores_a, scores_b)
    rows = np.random.default_rng(seed).integers(0, a.size, size=(int(samples), a.size))
    mean_a, mean_b = a[rows].mean(axis=1), b[rows].mean(axis=1)
    return float(np.mean(mean_a < mean_b) + 0.5 * np.mean(mean_a == mean_b))


def interval(scores, level: float = 0.95, samples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """(mean, low, high) of a (n_draws,) series: its mean and the percentile-bootstrap interval
    of the mean at `level` (resampling the draws with replacement, seeded)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level = {level!r} must be in (0, 1)")
    values = _series("scores", scores)
    rows = np.random.default_rng(seed).integers(0, values.size, size=(int(samples), values.size))
    means = values[rows].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(values.mean()), float(low), float(high)
