"""Scores: MAE, moving-region MAE, SSIM and PSNR (`vtjax.eval.metric_registry`) of every predicted
step of every window of a split, for each ablation of `vtjax.eval.ablations` (the model and its
baselines `copy_last_frame` and `shuffled_action`, and the ablated inputs of the attribution).

`score_split` is the one pass over a split: each batch is rolled out once per ablation and
scored; the evaluators (`vtjax.eval.evaluation`) then average what they read, per step over windows
(`ScoredSplit.means`, metrics.json) or per trial (`vtjax.eval.attribution`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from vtjax import compiler, metrics
from vtjax.config import Config
from vtjax.eval import ablations as ablations_lib
from vtjax.eval.ablations import OTHER_CONDITION, OTHER_REFERENCE
from vtjax.model import multistep
from vtjax.progress import Progress
from vtjax.run import distributed, train_step
from vtjax.run import state as state_lib

MODEL_KEYS = (
    "vision",
    "tactile",
    "action",
    "vision_input",
    "occlusion_mask",
    "tactile_ref",
    OTHER_CONDITION,
    OTHER_REFERENCE,
)

DEFINITIONS = {
    **metrics.DEFINITIONS,
    "step": "step k scores predicted frame k of a window (k = 1..T-1); frame 0 and frames "
    "< context_frames are ground-truth inputs",
    "per_step": "mean over all windows of the split of the per-frame score at that step (for "
    "mae_moving, over the windows with a moving pixel)",
    "mean": "mean of the per-step values (every step weighs the same)",
    "copy_last_frame": ablations_lib.DEFINITIONS["copy_last_frame"],
    "shuffled_action": ablations_lib.DEFINITIONS["shuffled_action"],
    "inside/outside": "with occlusion: MAE and PSNR over the pixels inside (outside) the "
    "occluded box of each predicted frame, SSIM averaged over the SSIM-map positions whose "
    "window centre is inside (outside); frames with an empty region are left out",
}


# --------------------------------------------------------------------------------------------
# Per-batch scores (pure functions, jitted below)


def frame_scores(prediction: jax.Array, target: jax.Array) -> dict[str, jax.Array]:
    """MAE, SSIM and PSNR of every frame: `[B, S, H, W, C]` pairs → `{name: [B, S]}`."""
    return {
        "mae": metrics.mae(prediction, target),
        "ssim": metrics.ssim(prediction, target),
        "psnr": metrics.psnr(prediction, target),
    }


def moving_scores(prediction: jax.Array, frames: jax.Array) -> dict[str, jax.Array]:
    """Moving-region MAE of every predicted frame (`metrics.moving_mask`, one mask per window
    from its ground truth `frames` `[B, T, H, W, C]`; predictions `[B, T-1, H, W, C]`).

    Returns `{"mae_moving": [B, T-1], "mae_moving_n": [B, T-1]}`; `_n` is 1 where the window has
    a moving pixel, so windows without one are left out of the means.
    """
    moving = metrics.moving_mask(frames)  # [B, 1, H, W, 1]
    has_moving = jnp.any(moving > 0, axis=(-4, -3, -2, -1))  # [B]
    return {
        "mae_moving": metrics.masked_mae(prediction, frames[:, 1:], moving),
        "mae_moving_n": jnp.broadcast_to(has_moving[:, None], prediction.shape[:2]).astype(
            jnp.float32
        ),
    }


def region_scores(prediction, target, mask) -> dict[str, jax.Array]:
    """Scores inside and outside a region, `mask` `[B, S, H, W, 1]` (1 inside).

    Returns `{"mae_inside": [B, S], ..., "mae_inside_n": [B, S]}`; the `_n` entries are 1 where
    the region is non-empty for that frame, so empty regions can be left out of the means.
    """
    pad = metrics.SSIM_WINDOW // 2
    error = jnp.abs(prediction - target)
    ssim_map = metrics.ssim_map(prediction, target)
    channels = prediction.shape[-1]
    out = {}
    for name, region in (("inside", mask), ("outside", 1.0 - mask)):
        pixels = jnp.sum(region, axis=(-3, -2, -1)) * channels
        safe = jnp.maximum(pixels, 1.0)
        sq = jnp.sum(jnp.square(error) * region, axis=(-3, -2, -1)) / safe
        centre = region[..., pad:-pad, pad:-pad, :]
        positions = jnp.sum(centre, axis=(-3, -2, -1)) * channels
        out[f"mae_{name}"] = jnp.sum(error * region, axis=(-3, -2, -1)) / safe
        out[f"psnr_{name}"] = 10.0 * jnp.log10(1.0 / jnp.maximum(sq, metrics.MSE_FLOOR))
        out[f"ssim_{name}"] = jnp.sum(ssim_map * centre, axis=(-3, -2, -1)) / jnp.maximum(
            positions, 1.0
        )
        out[f"mae_{name}_n"] = out[f"psnr_{name}_n"] = (pixels > 0).astype(jnp.float32)
        out[f"ssim_{name}_n"] = (positions > 0).astype(jnp.float32)
    return out


def batch_scores(
    params, batch: dict, key, *, config: Config, context_frames: int, ablations: tuple[str, ...]
):
    """Scores of `ablations` on one batch: `({ablation: {score: [B, T-1]}}, the model's
    predictions)`, with `<score>_n` weights where a region may be empty (`moving_scores`,
    `region_scores`); "model" must be among `ablations`.

    The moving mask comes from the clean target frames, also under occlusion. With an
    "occlusion_mask" in the batch (and vision as the target), also inside/outside scores.
    """
    frames = batch[config.model.target]
    truth = frames[:, 1:]
    predictions = ablations_lib.predictions(
        params, config, batch, key, context_frames=context_frames, ablations=ablations
    )
    regions = "occlusion_mask" in batch and config.model.target == "vision"
    scores = {}
    for name, prediction in predictions.items():
        scores[name] = {**frame_scores(prediction, truth), **moving_scores(prediction, frames)}
        if regions:
            scores[name].update(region_scores(prediction, truth, batch["occlusion_mask"][:, 1:]))
    return scores, predictions["model"]


@functools.cache
def _jitted_batch_scores(
    config: Config, context_frames: int, ablations: tuple[str, ...], mesh: Mesh | None
):
    """`batch_scores` jitted; on a mesh, the batch and the predictions are split over `data`
    and the per-window scores (small) come back replicated, so every process reads them all."""
    fn = functools.partial(
        batch_scores, config=config, context_frames=context_frames, ablations=ablations
    )
    if mesh is None:
        return compiler.jit(fn)
    replicated, rows = distributed.replicated(mesh), distributed.rows(mesh)
    return compiler.jit(
        fn, in_shardings=(replicated, rows, replicated), out_shardings=(replicated, rows)
    )


# --------------------------------------------------------------------------------------------
# Looping over a split


def model_batch(batch: dict) -> dict:
    """The arrays of a data batch that the jitted functions read (drops trial names etc.)."""
    return {key: batch[key] for key in MODEL_KEYS if key in batch}


def pad_batch(batch: dict, size: int) -> tuple[dict, np.ndarray]:
    """Pads a short final batch to `size` windows by repeating its last one, so every batch
    has one shape and compiles once. Returns (batch, weights `[size]` with 0 for the padding)."""
    n = len(batch["action"])
    weights = np.zeros(size, np.float32)
    weights[:n] = 1.0
    if n == size:
        return batch, weights
    index = np.minimum(np.arange(size), n - 1)
    return {key: np.asarray(value)[index] for key, value in batch.items()}, weights


class WeightedSums:
    """Weighted sums of per-window scores per (group, step), in float64. A group is a trial for
    the attribution and the ceilings, and the whole split for the scores: one accumulation
    serves both, so the split's means and the per-trial ones are summed the same way."""

    def __init__(self, groups: int = 1):
        self.groups = groups
        self.sums: dict[tuple[str, str], np.ndarray] = {}
        self.counts: dict[tuple[str, str], np.ndarray] = {}

    def add(self, scores: dict, weights: np.ndarray, group: np.ndarray | None = None) -> None:
        """`scores` `{method: {score: [B, S]}}`, where `<score>_n` `[B, S]` (when present) weighs
        each window's `<score>` by how many pixels it covers; `weights` `[B]` (0 for padding);
        `group` `[B]` indices (default: every window in group 0)."""
        group = np.zeros(len(weights), np.int64) if group is None else group
        for method, values in scores.items():
            for name, value in values.items():
                if name.endswith("_n"):
                    continue
                w = weights[:, None] * np.asarray(values.get(name + "_n", 1.0))
                w = np.broadcast_to(w, value.shape)
                key = (method, name)
                if key not in self.sums:
                    self.sums[key] = np.zeros((self.groups, value.shape[1]))
                    self.counts[key] = np.zeros((self.groups, value.shape[1]))
                np.add.at(self.sums[key], group, value * w)
                np.add.at(self.counts[key], group, w)

    def means(self) -> dict[tuple[str, str], np.ndarray]:
        """`{(method, score): [G, S]}` weighted means; nan where a (group, step) had no
        weight (no window, or no frame with that region)."""
        return {
            key: np.where(count > 0, self.sums[key] / np.maximum(count, 1e-12), np.nan)
            for key, count in self.counts.items()
        }

    def per_step(self) -> dict[str, dict[str, list[float | None]]]:
        """`{method: {score: [value per step]}}` of group 0; None where no frame had that
        region."""
        out: dict[str, dict[str, list]] = {}
        for (method, name), values in self.means().items():
            steps = [None if np.isnan(v) else float(v) for v in values[0]]
            out.setdefault(method, {})[name] = steps
        return out


def _mean(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def summarise(per_step: dict[str, dict[str, list]]) -> dict[str, dict[str, Any]]:
    """Adds `<score>_mean` next to every per-step list."""
    out = {}
    for method, values in per_step.items():
        out[method] = dict(values)
        for name, steps in values.items():
            out[method][f"{name}_mean"] = _mean(steps)
    return out


@dataclasses.dataclass
class BatchScores:
    """The per-window scores of one batch: `scores` `{ablation: {score: [B, T-1]}}` (numpy,
    with `_n` weights), `weights` `[B]` (0 for padding) and `trial` `[B]` indices."""

    scores: dict
    weights: np.ndarray
    trial: np.ndarray


@dataclasses.dataclass
class ScoredSplit:
    """What the one pass over a split computed: every batch's scores, in iteration order, the
    number of windows and the shown samples (`score_split`)."""

    batches: list[BatchScores]
    windows: int
    samples: list[dict]

    def means(self, ablations: Sequence[str]) -> dict[str, dict[str, Any]]:
        """`{ablation: {score: [per step], score_mean: float}}`: means over the windows."""
        accumulator = WeightedSums()
        for batch in self.batches:
            accumulator.add({name: batch.scores[name] for name in ablations}, batch.weights)
        return summarise(accumulator.per_step())


def score_split(
    params,
    config: Config,
    batches: Iterable[dict],
    *,
    context_frames: int,
    ablations: tuple[str, ...] = ablations_lib.BASELINES,
    trials: list | None = None,
    shown: Iterable[int] = (),
    trial_names: list[str] | None = None,
    total: int | None = None,
    label: str = "eval",
    mesh: Mesh | None = None,
) -> ScoredSplit:
    """Rolls out every batch once per ablation of `ablations` (which include "model") and
    scores every window; `trials` are the split's trials, which condition_other_trial reads.

    `shown` are window indices in iteration order; each shown sample is a dict with "trial" (a
    name from `trial_names`), "start", "truth" `[T, H, W, C]` and "prediction" `[T-1, H, W, C]`
    (numpy, the model's), and for a model with a condition sense "condition" `[T, H, W, C]`: its
    frames as the model received them (occluded vision where the inputs are).

    On a `mesh` (`params` replicated on it) every process iterates the same whole batches:
    each is padded to a size that splits over the devices (`distributed.padded_size`; the
    padding weighs 0) and each process places its rows, so every process returns the same
    scores. All processes of the run must call this together; only process 0 shows progress.
    """
    fn = _jitted_batch_scores(state_lib.compile_key(config), context_frames, ablations, mesh)
    key = jax.random.PRNGKey(config.eval.seed)
    other_trial = "condition_other_trial" in ablations
    shown = set(shown)
    scored = ScoredSplit([], 0, [])
    shows_progress = total and distributed.is_main_process()
    progress = Progress(total, label, unit="batches") if shows_progress else None
    batch_size = None
    for index, raw in enumerate(batches):
        if batch_size is None:
            batch_size = len(raw["action"])
            if mesh is not None:
                batch_size = distributed.padded_size(batch_size, mesh)
        if other_trial:
            raw = {**raw, **ablations_lib.other_trial_condition(trials, config, raw)}
        padded, weights = pad_batch(raw, batch_size)
        if mesh is None:
            batch = train_step.place_batch(model_batch(padded))
        else:
            batch = train_step.place_batch(
                distributed.local_rows(model_batch(padded), batch_size), mesh
            )
        # A host key: on a mesh, jit replicates it onto every process's devices.
        window_key = np.asarray(jax.random.fold_in(key, index))
        scores, predictions = fn(params, batch, window_key)
        rows = np.asarray(padded["trial"]) if "trial" in padded else np.zeros(batch_size, int)
        scored.batches.append(BatchScores(jax.device_get(scores), weights, rows))
        n = len(raw["action"])
        picked = [i for i in range(n) if scored.windows + i in shown]
        if picked:
            predictions = distributed.gather(predictions)  # [B, T-1, H, W, C] on every process
            _, condition = multistep.model_inputs(config, raw)
            for i in picked:
                trial = int(raw["trial"][i])
                sample = {
                    "trial": trial_names[trial] if trial_names else str(trial),
                    "start": int(raw["start"][i]),
                    "truth": np.asarray(raw[config.model.target][i]),
                    "prediction": predictions[i],
                }
                if condition is not None:
                    sample["condition"] = np.asarray(condition[i])
                scored.samples.append(sample)
        scored.windows += n
        if progress:
            progress.update(index + 1, force=index + 1 == total, windows=scored.windows)
    if progress:
        progress.close()
    return scored
