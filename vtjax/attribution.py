"""What each input contributes to a trained model: per-trial scores under input ablations.

`attribute(workdir)` rolls out every window of a split (the evaluation protocol:
`eval.context_frames` ground-truth frames, then the model's own predictions) for the intact model
and for these variants, all on the same windows:

- `condition_zeroed`: the condition sense's frames set to 0 (black) at every step;
- `condition_shuffled`: the condition frames of each window permuted in time (seed `eval.seed`);
- `condition_other_trial`: the condition frames of the same frame range of the next trial of the
  split (trial i gets trial (i + 1) mod N's frames), so the condition is realistic but describes
  another push;
- `shuffled_action`: each window's actions permuted in time (the evaluation baseline);
- `copy_last_frame`: the last ground-truth input frame (the evaluation baseline).

Variants that do not apply (no condition, no action) are left out. Every predicted frame is
scored with MAE, SSIM, PSNR, the moving-region MAE (`vtjax.metrics.moving_mask`) and, with
occlusion, the scores inside and outside the box. Scores are averaged per (trial, step) over the
trial's windows, then per trial over the steps: the per-trial numbers are the unit of the
intervals in `vtjax.stats` (windows of one trial are correlated).

Writes `attribution.json` to the run's evaluation folder (`DIR/eval/` for the run's own split and
occlusion); its contract (read by `vtjax.suite`):

    {"split", "trials": [name], "windows": [per trial], "steps", "context_frames",
     "occluded", "target", "condition", "use_action", "checkpoint": {"kind", "step"},
     "variants": {variant: {score: {"per_trial_step": [[value or null per step] per trial],
                                    "per_trial": [value or null per trial], "mean": value}}},
     "differences": {variant: {score: {"mean", "low", "high", "seeds", "trials"}}},
     "definitions": {...}}

`differences` are the variant's score minus the intact model's (positive MAE difference: the
variant is worse, so the model uses what the variant removes), with a bootstrap interval over
trials (`vtjax.stats.improvement`, one seed).
"""

from __future__ import annotations

import functools
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import compiler, evaluation, model, rollout, scores, stats
from vtjax import run as run_lib
from vtjax import state as state_lib
from vtjax.config import Config
from vtjax.progress import Progress

# The attribution (and the explanation pictures) restore and score a run in one process; a
# multi-host run's CLIs print this instead.
SINGLE_PROCESS_ONLY = (
    "attribution skipped: it runs in a single process; score it with "
    "python evaluate.py --workdir {workdir}"
)
VARIANTS = (
    "model",
    "condition_zeroed",
    "condition_shuffled",
    "condition_other_trial",
    "shuffled_action",
    "copy_last_frame",
)
LOWER_IS_BETTER = {"mae": True, "ssim": False, "psnr": False, "mae_moving": True}
DEFINITIONS = {
    **scores.DEFINITIONS,
    "condition_zeroed": "the condition frames set to 0 at every step",
    "condition_shuffled": "each window's condition frames permuted in time (seed eval.seed)",
    "condition_other_trial": "the condition frames of the same frame range of the next trial "
    "of the split (trial i gets trial (i + 1) mod N)",
    "per_trial_step": "mean over a trial's windows of the score at that step (null: no window "
    "of the trial had the region)",
    "per_trial": "mean over steps of per_trial_step",
    "mean": "mean over trials of per_trial",
    "differences": "variant minus model per trial; mean and 95 % percentile-bootstrap interval "
    "over trials",
}


def applicable(config: Config) -> tuple[str, ...]:
    """The variants that change something for this model."""
    skip = set()
    if config.model.condition == "none":
        skip |= {"condition_zeroed", "condition_shuffled", "condition_other_trial"}
    if not config.model.use_action:
        skip.add("shuffled_action")
    return tuple(v for v in VARIANTS if v not in skip)


def permute_time(x: jax.Array, key: jax.Array) -> jax.Array:
    """Each sample of `x` `[B, T, ...]` permuted along time by its own random permutation."""
    b, t = x.shape[:2]
    order = jax.vmap(lambda k: jax.random.permutation(k, t))(jax.random.split(key, b))
    return jnp.take_along_axis(x, order.reshape(b, t, *([1] * (x.ndim - 2))), axis=1)


def with_condition(config: Config, batch: dict, frames: jax.Array) -> dict:
    """`batch` whose condition sense is `frames` `[B, T, H, W, 3]` (occluded input included)."""
    name = config.model.condition
    out = {**batch, name: frames}
    if name == "vision" and "vision_input" in batch:
        out["vision_input"] = frames
    return out


def variant_predictions(
    params, config: Config, batch: dict, other: jax.Array, key, *, context: int, variants
):
    """`{variant: [B, T-1, H, W, 3]}`; `other` `[B, T, H, W, 3]` is another trial's condition."""
    seen, condition = rollout.model_inputs(config, batch)
    action_key, condition_key = jax.random.split(key)

    def roll(b):
        return model.rollout(params, config, b, context_frames=context)

    make = {
        "model": lambda: roll(batch),
        "copy_last_frame": lambda: scores.copy_last_frame(seen, context),
        "shuffled_action": lambda: roll(
            {**batch, "action": scores.shuffle_actions(batch["action"], action_key)}
        ),
        "condition_zeroed": lambda: roll(with_condition(config, batch, jnp.zeros_like(condition))),
        "condition_shuffled": lambda: roll(
            with_condition(config, batch, permute_time(condition, condition_key))
        ),
        "condition_other_trial": lambda: roll(with_condition(config, batch, other)),
    }
    return {variant: make[variant]() for variant in variants}


def batch_attribution(params, batch: dict, other, key, *, config: Config, context: int, variants):
    """`{variant: {score: [B, T-1]}}` with `<score>_n` weights (1 where the region exists)."""
    truth_frames = batch[config.model.target]
    truth = truth_frames[:, 1:]
    regions = "occlusion_mask" in batch and config.model.target == "vision"
    out = {}
    for variant, prediction in variant_predictions(
        params, config, batch, other, key, context=context, variants=variants
    ).items():
        frame = {
            **scores.frame_scores(prediction, truth),
            **scores.moving_scores(prediction, truth_frames),
        }
        if regions:
            frame.update(scores.region_scores(prediction, truth, batch["occlusion_mask"][:, 1:]))
        out[variant] = frame
    return out


@functools.cache
def _jitted(config: Config, context: int, variants: tuple[str, ...]):
    return compiler.jit(
        functools.partial(batch_attribution, config=config, context=context, variants=variants)
    )


class TrialAccumulator:
    """Weighted sums of per-window scores per (trial, step)."""

    def __init__(self, trials: int, steps: int):
        self.shape = (trials, steps)
        self.sums: dict[tuple[str, str], np.ndarray] = {}
        self.counts: dict[tuple[str, str], np.ndarray] = {}

    def add(self, batch_scores: dict, trial: np.ndarray, weights: np.ndarray) -> None:
        """`batch_scores` `{variant: {score: [B, S]}}`, `trial` `[B]` indices, `weights`
        `[B]`."""
        for variant, values in batch_scores.items():
            for name, value in values.items():
                if name.endswith("_n"):
                    continue
                w = weights[:, None] * np.asarray(values.get(name + "_n", 1.0))
                w = np.broadcast_to(w, value.shape)
                key = (variant, name)
                if key not in self.sums:
                    self.sums[key] = np.zeros(self.shape)
                    self.counts[key] = np.zeros(self.shape)
                np.add.at(self.sums[key], trial, value * w)
                np.add.at(self.counts[key], trial, w)

    def result(self) -> dict:
        """`{variant: {score: {"per_trial_step", "per_trial", "mean"}}}` (None where empty)."""
        out: dict = {}
        for (variant, name), total in self.sums.items():
            count = self.counts[(variant, name)]
            per_step = np.where(count > 0, total / np.maximum(count, 1e-12), np.nan)
            present = np.any(count > 0, axis=1)
            per_trial = np.full(len(per_step), np.nan)
            per_trial[present] = np.nanmean(per_step[present], axis=1)
            out.setdefault(variant, {})[name] = {
                "per_trial_step": _nullable(per_step),
                "per_trial": _nullable(per_trial),
                "mean": float(np.nanmean(per_trial)) if present.any() else None,
            }
        return out


def _nullable(values: np.ndarray):
    if values.ndim > 1:
        return [_nullable(v) for v in values]
    return [None if np.isnan(v) else float(v) for v in values]


def other_trial_condition(iterator, config: Config, batch: dict) -> np.ndarray:
    """The condition frames `[B, T, H, W, 3]` of trial (i + 1) mod N at each window's frames."""
    name = config.model.condition
    n, t = len(iterator.trials), config.data.seq_len
    frames = []
    for trial, start in zip(batch["trial"], batch["start"], strict=True):
        other = iterator.trials[(int(trial) + 1) % n]
        s = min(int(start), getattr(other, name).shape[0] - t)
        frames.append(getattr(other, name)[s : s + t])
    return np.stack(frames).astype(np.float32) / np.float32(255)


def _values(per_trial: list) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in per_trial], dtype=np.float64)


def differences(variants: dict) -> dict:
    """Per variant and score: variant minus model over the trials where both exist."""
    out: dict = {}
    for variant, by_score in variants.items():
        if variant == "model":
            continue
        for name, value in by_score.items():
            ablated = _values(value["per_trial"])
            intact = _values(variants["model"][name]["per_trial"])
            both = ~np.isnan(ablated) & ~np.isnan(intact)
            if not both.any():
                continue
            # The improvement of the model over the variant, lower-is-better: variant - model.
            gap = stats.improvement(intact[both], ablated[both])
            out.setdefault(variant, {})[name] = gap.as_dict()
    return out


def attribute(
    workdir: str | pathlib.Path,
    *,
    split: str | None = None,
    occlude: bool | None = None,
    out: str | pathlib.Path | None = None,
    data_root: str | pathlib.Path | None = None,
    variants: tuple[str, ...] | None = None,
) -> dict:
    """Scores every applicable variant of a run's best checkpoint on a split, per trial.

    Writes `attribution.json` under `out` (default: the run's evaluation folder, as
    `vtjax.evaluation.evaluate` picks it) and returns its contents (module docstring).
    `data_root` is where the run's dataset is now, when it moved since training.
    """
    opened = evaluation.open_split(
        workdir, split=split, occlude=occlude, out=out, data_root=data_root
    )
    params, config, meta, names = opened.params, opened.config, opened.meta, opened.names
    chosen = applicable(config) if variants is None else tuple(variants)
    unknown = [v for v in chosen if v not in applicable(config)]
    if unknown:
        raise ValueError(f"variants {unknown} do not apply to this model: {applicable(config)}")
    iterator = run_lib.split_iterator(config, opened.run_data, opened.split)
    fn = _jitted(state_lib.compile_key(config), config.eval.context_frames, chosen)
    key = jax.random.PRNGKey(config.eval.seed)
    steps = config.data.seq_len - 1
    accumulator = TrialAccumulator(len(names), steps)
    windows = np.zeros(len(names), np.int64)
    batch_size = config.eval.batch_size
    condition = config.model.condition
    progress = Progress(len(iterator), f"attribution {opened.split}", unit="batches")
    for index, raw in enumerate(iter(iterator)):
        n = len(raw["action"])
        other = (
            other_trial_condition(iterator, config, raw)
            if condition != "none"
            else np.zeros((n, 1), np.float32)
        )
        padded, weights = scores.pad_batch({**raw, "other": other}, batch_size)
        batch_scores = fn(
            params,
            scores.model_batch(padded),
            padded["other"],
            jax.random.fold_in(key, index),
        )
        trial = np.asarray(padded["trial"])
        accumulator.add(jax.device_get(batch_scores), trial, weights)
        np.add.at(windows, np.asarray(raw["trial"]), 1)
        progress.update(index + 1, force=index + 1 == len(iterator))
    progress.close()
    results = accumulator.result()
    report = {
        "split": opened.split,
        "trials": names,
        "windows": windows.tolist(),
        "steps": steps,
        "context_frames": config.eval.context_frames,
        "occluded": config.data.occlude,
        "target": config.model.target,
        "condition": condition,
        "use_action": config.model.use_action,
        "checkpoint": {"kind": opened.kind, "step": meta["step"]},
        "config": config.name,
        "variants": results,
        "differences": differences(results),
        "definitions": DEFINITIONS,
    }
    path = opened.destination / "attribution.json"
    try:
        run_lib.write_atomically(path, json.dumps(report, indent=1))
    except OSError as err:
        raise run_lib.write_error(path, err, "Free space or pass another --out.") from None
    return report


SCORE_LABELS = {"mae": "MAE", "mae_moving": "moving MAE", "ssim": "SSIM", "psnr": "PSNR"}


def format_table(report: dict, names: tuple[str, ...] = ("mae", "mae_moving")) -> str:
    """Markdown lines: per variant, the mean of each score in `names` and its difference to
    the intact model with the 95 % interval over trials."""
    header = "".join(f" {SCORE_LABELS.get(n, n)} | minus model (95 % CI) |" for n in names)
    lines = [
        f"attribution, {report['split']} split: {len(report['trials'])} trials, means over "
        "trials; minus model > 0 on MAE: the model uses what the variant removes",
        "| variant |" + header,
        "| --- |" + " --- | --- |" * len(names),
    ]
    for variant, by_score in report["variants"].items():
        cells = []
        for name in names:
            mean = by_score.get(name, {}).get("mean")
            gap = report["differences"].get(variant, {}).get(name)
            cells.append("n/a" if mean is None else f"{mean:.5f}")
            cells.append(
                "" if gap is None else f"{gap['mean']:+.5f} [{gap['low']:+.5f}, {gap['high']:+.5f}]"
            )
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
