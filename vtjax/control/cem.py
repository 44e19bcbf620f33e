"""The cross-entropy method over action sequences (docs/control.md, "Planner").

A Gaussian over plans `[H, D]` (independent per step and dimension) is refitted to the
`elites` cheapest of `candidates` samples, `iterations` times. Samples are clipped to
[-max_step, max_step]; candidate 0 of every iteration is the current mean itself, so the
refitted distribution never loses the best plan found so far. Draws come from the numpy
generator passed in: a seeded planner plans the same way every time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class Settings:
    """CEM's sizes, the shape of the designated-pixel cost over the horizon
    (`costs.path_cost`) and the prior (`costs.prior_cost`; its weights are per unit of the
    cost). The defaults of `final_weight` and `stop_weight` give the plain horizon average."""

    horizon: int = 10
    candidates: int = 200
    iterations: int = 3
    elites: int = 20
    init_std: float = 0.5  # of max_step
    min_std: float = 0.05  # of max_step
    magnitude: float = 0.01
    smoothness: float = 0.05
    final_weight: float = 1.0  # the last step's distance, per unit of each other step's
    stop_weight: float = 0.0  # per pixel of motion over the last predicted step

    def __post_init__(self):
        if not 1 <= self.elites <= self.candidates:
            raise ValueError(f"elites {self.elites}: need 1 <= elites <= candidates (--elites)")
        if self.horizon < 1 or self.iterations < 1:
            raise ValueError("horizon and iterations must be at least 1")
        weights = ("final_weight", "stop_weight", "magnitude", "smoothness")
        negative = [w for w in weights if getattr(self, w) < 0]
        if negative:
            raise ValueError(
                f"{', '.join(negative)} must not be negative (--{negative[0].replace('_', '-')})"
            )


@dataclasses.dataclass(frozen=True)
class Result:
    """The cheapest plan `[H, D]` seen, its cost, the final mean `[H, D]` (to warm-start the
    next replanning) and whatever the scorer returned with the cheapest plan."""

    plan: np.ndarray
    cost: float
    mean: np.ndarray
    extra: Any


def optimise(
    score: Callable[[np.ndarray], tuple[np.ndarray, int, Any]],
    mean: np.ndarray,
    settings: Settings,
    max_step: float,
    rng: np.random.Generator,
) -> Result:
    """Minimise `score` over plans. `score(plans [K, H, D])` returns (costs `[K]`, index of the
    cheapest, extra of the cheapest); `mean` `[H, D]` starts the search."""
    mean = np.clip(np.asarray(mean, dtype=np.float64), -max_step, max_step)
    std = np.full_like(mean, settings.init_std * max_step)
    best_plan, best_cost, best_extra = mean, np.inf, None
    for _ in range(settings.iterations):
        noise = rng.standard_normal((settings.candidates, *mean.shape))
        plans = np.clip(mean + std * noise, -max_step, max_step)
        plans[0] = mean
        values, index, extra = score(plans)
        values = np.asarray(values, dtype=np.float64)
        if values[index] < best_cost:
            best_plan, best_cost, best_extra = plans[index].copy(), float(values[index]), extra
        elites = plans[np.argsort(values, kind="stable")[: settings.elites]]
        mean = elites.mean(axis=0)
        std = np.maximum(elites.std(axis=0), settings.min_std * max_step)
    return Result(best_plan, best_cost, mean, best_extra)


def shifted(mean: np.ndarray) -> np.ndarray:
    """Warm start after executing one step: the plan moved one step ahead, its last step
    repeated."""
    return np.concatenate([mean[1:], mean[-1:]])
