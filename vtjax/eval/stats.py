"""Intervals over test trials and seeds, paired differences between configs, verdict rules.

The unit of evidence is a *test trial*: the windows cut from one trial overlap and share its
object, push and speed profile, so they are not independent samples. A score is first reduced to
one number per (seed, trial) (the mean over that trial's windows and predicted steps), giving an
array `[S, N]` for S seeds (independent trainings) and N test trials (the same trials for every
seed and config of a suite).

Intervals are percentile bootstraps that resample both sources of variation at once: trials with
replacement (N of N) and seeds with replacement (S of S), independently (a crossed bootstrap);
each resample's statistic is the mean over the drawn (seed, trial) cells. A paired difference
between configs A and B draws *one* set of trials for both (the pairing: the same test trials)
and seeds independently for each (their trainings are independent). The resamples use a fixed
seed, so a report is reproducible.

Verdicts on a paired improvement d of A over B (positive = A better, in the metric's units) with
interval [lo, hi] and a margin m >= 0 (a fraction of B's mean score, default 5 %):

- "better":           reproduced if lo > 0;   contradicted if hi < m;  else inconclusive.
- "at_least_as_good": reproduced if lo > -m;  contradicted if hi < -m; else inconclusive.
- "no_better":        reproduced if hi < m;   contradicted if lo > m;  else inconclusive.

"better" is contradicted by an interval below the margin, not only below 0: a gain that is
surely smaller than m is no gain worth the claim (the one-sided equivalence bound that
"no_better" is reproduced by), and more seeds would only narrow that interval around its
negligible mean. A gain that is both significant (lo > 0) and surely below m counts as
reproduced: the claim says A is better, and it is.

A comparison resting on fewer than `MIN_SEEDS` seeds of either config is inconclusive whatever
its interval: with one training per config the interval resamples test trials alone, so it
cannot tell the configs' difference from the difference between two trainings (measured:
a tactile model that ignores its vision input beat the same model without vision by more than
its one-seed interval; docs/experiments.md).

A finding of several comparisons is reproduced when all are, contradicted when any is, and
inconclusive otherwise.

How many seeds would decide an inconclusive comparison (`seeds_to_decide`) is a rough
projection, not a test: it splits the paired difference's variance into a between-trial part,
fixed by the N test trials, and a between-training part, which shrinks as 1/S, by the method of
moments of a two-way (seed, trial) random-effects model, and asks for which S the normal
interval's half-width would fall below the largest half-width at which an interval around the
mean is decided (`decision_distance`), if the mean stayed where it is. From two or three seeds
the between-training variance is itself uncertain by a factor of several, so the number is a
guide to the order of magnitude; when the between-trial part alone keeps the interval across the
bound, no number of seeds decides the comparison on these trials.
"""

from __future__ import annotations

import dataclasses
import math
import statistics

import numpy as np

LEVEL = 0.95
RESAMPLES = 4000
RESAMPLE_SEED = 0
MARGIN = 0.05
MIN_SEEDS = 2
MAX_PROJECTED_SEEDS = 100  # beyond this, seeds_to_decide says "more than"
EXPECTATIONS = ("better", "at_least_as_good", "no_better")
VERDICTS = ("reproduced", "contradicted", "inconclusive")
METHOD = (
    "percentile bootstrap, {resamples} resamples (seed {seed}), crossed over test trials and "
    "seeds: each resample draws N of the N test trials and S of the S seeds with replacement and "
    "takes the mean over the drawn (seed, trial) cells; a paired difference draws the same trials "
    "for both configs and seeds independently; scores per (seed, trial) are the mean over the "
    "trial's windows and predicted steps"
)


@dataclasses.dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap interval and the sizes behind it."""

    mean: float
    low: float
    high: float
    seeds: int
    trials: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _as_cells(scores) -> np.ndarray:
    """`[S, N]` float array of per-(seed, trial) scores; a 1-D input is one seed."""
    cells = np.asarray(scores, dtype=np.float64)
    if cells.ndim == 1:
        cells = cells[None]
    if cells.ndim != 2 or cells.size == 0:
        raise ValueError(f"scores must be [seeds, trials] and non-empty, got shape {cells.shape}")
    if not np.all(np.isfinite(cells)):
        raise ValueError("scores contain NaN or infinite values")
    return cells


def _draws(rng: np.random.Generator, count: int, resamples: int) -> np.ndarray:
    """`[resamples, count]` indices drawn with replacement from range(count)."""
    return rng.integers(0, count, size=(resamples, count))


def resampled_means(cells: np.ndarray, trials: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Mean of `cells` `[S, N]` over each resample's drawn seeds `[R, S]` and trials `[R, N]`:
    `[R]`. The mean over a crossed draw is the mean over drawn seeds of the per-seed means over
    the drawn trials."""
    per_seed = np.take_along_axis(cells[None], trials[:, None, :], axis=2).mean(axis=2)  # [R, S]
    return np.take_along_axis(per_seed, seeds, axis=1).mean(axis=1)


def _bounds(values: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(values, [tail, 1.0 - tail])
    return float(low), float(high)


def interval(
    scores, *, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = RESAMPLE_SEED
) -> Interval:
    """Mean of per-(seed, trial) `scores` `[S, N]` with its crossed-bootstrap interval."""
    cells = _as_cells(scores)
    rng = np.random.default_rng(seed)
    trials = _draws(rng, cells.shape[1], resamples)
    seeds = _draws(rng, cells.shape[0], resamples)
    low, high = _bounds(resampled_means(cells, trials, seeds), level)
    return Interval(float(cells.mean()), low, high, cells.shape[0], cells.shape[1])


def improvement(
    a,
    b,
    *,
    higher_is_better: bool = False,
    relative: bool = False,
    same_runs: bool = False,
    level: float = LEVEL,
    resamples: int = RESAMPLES,
    seed: int = RESAMPLE_SEED,
) -> Interval:
    """How much config A improves on config B, scored on the same N test trials.

    `a` `[Sa, N]`, `b` `[Sb, N]`. The improvement is mean(b) - mean(a) for a lower-is-better
    score (mean(a) - mean(b) when `higher_is_better`); with `relative` it is divided by mean(b)
    (so 0.3 = A's error is 30 % below B's). Trials are drawn once per resample for both; seeds
    independently, or once for both with `same_runs` (A and B are two scorings of the same
    trained runs, e.g. a model and its ablated input). `seeds` in the result is min(Sa, Sb).
    """
    a, b = _as_cells(a), _as_cells(b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(
            f"paired scores need the same test trials: {a.shape[1]} trials against {b.shape[1]}"
        )
    rng = np.random.default_rng(seed)
    trials = _draws(rng, a.shape[1], resamples)
    seeds_a = _draws(rng, a.shape[0], resamples)
    if same_runs and a.shape[0] != b.shape[0]:
        raise ValueError(f"same_runs needs as many seeds for both: {a.shape[0]} and {b.shape[0]}")
    seeds_b = seeds_a if same_runs else _draws(rng, b.shape[0], resamples)

    def gain(mean_a, mean_b):
        difference = mean_a - mean_b if higher_is_better else mean_b - mean_a
        return difference / mean_b if relative else difference

    draws = gain(resampled_means(a, trials, seeds_a), resampled_means(b, trials, seeds_b))
    low, high = _bounds(draws, level)
    point = float(gain(a.mean(), b.mean()))
    return Interval(point, low, high, min(a.shape[0], b.shape[0]), a.shape[1])


def verdict(
    expect: str, low: float, high: float, margin: float = 0.0, seeds: int = MIN_SEEDS
) -> str:
    """The verdict on an improvement interval [low, high] of A over B, from `seeds` seeds of the
    config with fewer (module docstring)."""
    rules = {  # expectation -> (reproduced when, contradicted when)
        "better": (low > 0, high < margin),
        "at_least_as_good": (low > -margin, high < -margin),
        "no_better": (high < margin, low > margin),
    }
    if expect not in rules:
        raise ValueError(f"expect={expect!r}: choose one of {EXPECTATIONS}")
    reproduced, contradicted = rules[expect]
    if seeds < MIN_SEEDS:
        return "inconclusive"
    return "reproduced" if reproduced else "contradicted" if contradicted else "inconclusive"


def combine(verdicts: list[str]) -> str:
    """One verdict for a finding made of several comparisons."""
    if not verdicts:
        return "inconclusive"
    if "contradicted" in verdicts:
        return "contradicted"
    return "reproduced" if all(v == "reproduced" for v in verdicts) else "inconclusive"


def decision_distance(expect: str, mean: float, margin: float) -> float:
    """The largest interval half-width at which an interval centred on `mean` would be decided
    by the rules of `verdict`: the distance from `mean` to the farthest bound on the side that
    a narrower interval would clear (0 when `mean` sits on the only bound)."""
    # expectation -> (bounds the low end must exceed, bounds the high end must stay under)
    bounds = {
        "better": ((0.0,), (margin,)),
        "at_least_as_good": ((-margin,), (-margin,)),
        "no_better": ((margin,), (margin,)),
    }
    if expect not in bounds:
        raise ValueError(f"expect={expect!r}: choose one of {EXPECTATIONS}")
    lows, highs = bounds[expect]
    return float(max([0.0] + [mean - b for b in lows] + [b - mean for b in highs]))


def variance_components(cells) -> tuple[float, float, float]:
    """Method-of-moments variances of `cells` `[S, N]` under score = mean + seed + trial +
    residual: (between seeds, between trials, residual), each >= 0. Needs S >= 2 and N >= 2."""
    cells = _as_cells(cells)
    seeds, trials = cells.shape
    if seeds < 2 or trials < 2:
        raise ValueError(f"variance components need 2 seeds and 2 trials, got shape {cells.shape}")
    seed_means, trial_means = cells.mean(axis=1), cells.mean(axis=0)
    residual = cells - seed_means[:, None] - trial_means[None, :] + cells.mean()
    residual_var = float(np.sum(residual**2) / ((seeds - 1) * (trials - 1)))
    seed_var = max(0.0, float(np.var(seed_means, ddof=1)) - residual_var / trials)
    trial_var = max(0.0, float(np.var(trial_means, ddof=1)) - residual_var / seeds)
    return seed_var, trial_var, residual_var


@dataclasses.dataclass(frozen=True)
class SeedProjection:
    """`seeds_to_decide`'s answer. `seeds`: the seeds per config that would decide the
    comparison (None when no number would on these trials; `MAX_PROJECTED_SEEDS` with
    `more_than` when more would be needed). `needed_half_width`: the half-width that deciding
    needs (`decision_distance`). `trial_variance` and `seed_variance`: the two parts of the mean
    gain's variance, between trials (over N trials, fixed) and between trainings (times S seeds
    per config), so `half_width(S)` is the projected interval's half-width."""

    seeds: int | None
    more_than: bool
    needed_half_width: float
    trial_variance: float
    seed_variance: float
    z: float

    def half_width(self, seeds: float = math.inf) -> float:
        return self.z * math.sqrt(self.trial_variance + self.seed_variance / seeds)

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "trial_half_width": self.half_width()}


def seeds_to_decide(a, b, expect: str, margin: float, *, level: float = LEVEL) -> SeedProjection:
    """Seeds per config at which A's improvement over B (`[Sa, N]`, `[Sb, N]`, lower is better,
    trained independently) would be decided, projected from the variance components of each
    config and of their per-trial difference (module docstring). Pass higher-is-better scores
    negated."""
    a, b = _as_cells(a), _as_cells(b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired scores need the same test trials: {a.shape} against {b.shape}")
    trials = a.shape[1]
    z = statistics.NormalDist().inv_cdf(0.5 + level / 2)
    needed = decision_distance(expect, float(b.mean() - a.mean()), margin)
    seed_a, _, residual_a = variance_components(a)
    seed_b, _, residual_b = variance_components(b)
    difference = b.mean(axis=0) - a.mean(axis=0)  # [N]: the pairing removes shared trial effects
    noise = residual_a / a.shape[0] + residual_b / b.shape[0]
    trial_variance = max(0.0, float(np.var(difference, ddof=1)) - noise) / trials
    seed_variance = seed_a + seed_b + (residual_a + residual_b) / trials
    projection = SeedProjection(None, False, needed, trial_variance, seed_variance, z)
    room = (needed / z) ** 2 - trial_variance
    if room <= 0:
        return projection
    # the first S with half_width(S) < needed
    count = max(MIN_SEEDS, math.floor(seed_variance / room) + 1)
    if count > MAX_PROJECTED_SEEDS:
        return dataclasses.replace(projection, seeds=MAX_PROJECTED_SEEDS, more_than=True)
    return dataclasses.replace(projection, seeds=count)
