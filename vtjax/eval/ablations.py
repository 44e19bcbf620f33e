"""The inputs an evaluation removes, once: every rollout of a window that an evaluation scores.

An *ablation* is the intact model or a prediction with one input taken away, each rolled out
with the evaluation protocol (`eval.context_frames` ground-truth frames, then the model's own
predictions) on the same windows:

- `model`: the intact model;
- `condition_zeroed`: the condition sense's frames set to 0 (black) at every step;
- `condition_shuffled`: the condition frames of each window permuted in time;
- `condition_other_trial`: the condition frames of the same frame range of the next trial of the
  split (trial i gets trial (i + 1) mod N's frames), so the condition is realistic but describes
  another push;
- `shuffled_action`: each window's actions permuted in time, so they no longer describe the
  motion (the scores' baseline);
- `copy_last_frame`: no model at all: x_hat_k = the last ground-truth input frame as the model
  sees it, x_{min(k-1, c-1)} for c context frames (the scores' baseline).

The permutations draw from the window batch's key (`eval.seed`): the actions from the key
itself, the condition frames from the second half of its split. `vtjax.eval.scores` rolls out each
ablation once per batch and hands the scores to every evaluator that reads it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import model
from vtjax.config import Config
from vtjax.model import multistep

ABLATIONS = (
    "model",
    "condition_zeroed",
    "condition_shuffled",
    "condition_other_trial",
    "shuffled_action",
    "copy_last_frame",
)
ABLATED = ABLATIONS[1:]  # all but the intact model
CONDITION = ("condition_zeroed", "condition_shuffled", "condition_other_trial")
# The ablations of metrics.json: the model and the two baselines it must beat.
BASELINES = ("model", "copy_last_frame", "shuffled_action")
OTHER_CONDITION = "other_condition"  # the batch key of condition_other_trial's frames
OTHER_REFERENCE = "other_tactile_ref"  # and of its trials' no-contact tactile references

DEFINITIONS = {
    "copy_last_frame": "x_hat_k = the last ground-truth input frame x_{min(k-1, c-1)} for c "
    "context frames (x_0 when c = 1), as the model sees it (occluded when the inputs are)",
    "shuffled_action": "the same model with each window's action sequence randomly permuted in "
    "time (seed eval.seed); equals the model when model.use_action is false",
    "condition_zeroed": "the condition frames set to 0 at every step",
    "condition_shuffled": "each window's condition frames permuted in time (seed eval.seed)",
    "condition_other_trial": "the condition frames of the same frame range of the next trial "
    "of the split (trial i gets trial (i + 1) mod N), with that trial's no-contact tactile "
    "reference for model.condition_imprint",
}


def applicable(config: Config) -> tuple[str, ...]:
    """The ablations that change something for this model, in `ABLATIONS` order."""
    skip = set()
    if config.model.condition == "none":
        skip |= set(CONDITION)
    if not config.model.use_action:
        skip.add("shuffled_action")
    return tuple(name for name in ABLATIONS if name not in skip)


def copy_last_frame(target: jax.Array, context_frames: int) -> jax.Array:
    """The copy-last-frame prediction: `[B, T, H, W, C]` → `[B, T-1, H, W, C]`."""
    last_input = np.minimum(np.arange(target.shape[1] - 1), context_frames - 1)
    return target[:, last_input]


def permute_time(x: jax.Array, key: jax.Array) -> jax.Array:
    """Each sample of `x` `[B, T, ...]` permuted along time by its own random permutation."""
    b, t = x.shape[:2]
    order = jax.vmap(lambda k: jax.random.permutation(k, t))(jax.random.split(key, b))
    return jnp.take_along_axis(x, order.reshape(b, t, *([1] * (x.ndim - 2))), axis=1)


def with_condition(config: Config, batch: dict, frames: jax.Array, reference=None) -> dict:
    """`batch` whose condition sense is `frames` `[B, T, H, W, 3]` (occluded input included)
    and, when given, whose no-contact tactile reference is `reference` `[B, H, W, 3]`."""
    name = config.model.condition
    out = {**batch, name: frames}
    if name == "vision" and "vision_input" in batch:
        out["vision_input"] = frames
    if reference is not None:
        out["tactile_ref"] = reference
    return out


def predictions(
    params, config: Config, batch: dict, key, *, context_frames: int, ablations: tuple[str, ...]
) -> dict[str, jax.Array]:
    """`{ablation: [B, T-1, H, W, C]}` for `ablations` of one batch; condition_other_trial reads
    `batch[OTHER_CONDITION]` `[B, T, H, W, 3]` and, if there, `batch[OTHER_REFERENCE]`
    (`other_trial_condition`)."""
    seen, condition = multistep.model_inputs(config, batch)

    def roll(b):
        return model.rollout(params, config, b, context_frames=context_frames)

    make = {
        "model": lambda: roll(batch),
        "copy_last_frame": lambda: copy_last_frame(seen, context_frames),
        "shuffled_action": lambda: roll({**batch, "action": permute_time(batch["action"], key)}),
        "condition_zeroed": lambda: roll(with_condition(config, batch, jnp.zeros_like(condition))),
        "condition_shuffled": lambda: roll(
            with_condition(config, batch, permute_time(condition, jax.random.split(key)[1]))
        ),
        "condition_other_trial": lambda: roll(
            with_condition(config, batch, batch[OTHER_CONDITION], batch.get(OTHER_REFERENCE))
        ),
    }
    return {name: make[name]() for name in ablations}


def other_trial_condition(trials: list, config: Config, batch: dict) -> dict:
    """`{OTHER_CONDITION: [B, T, H, W, 3]}`, the condition frames of trial (i + 1) mod N of
    `trials` (the split's, in order) at each window's frames of `batch` ("trial" indices,
    "start" frames), and with `model.condition_imprint` `{OTHER_REFERENCE: [B, H, W, 3]}`,
    those trials' no-contact tactile references: another trial's touch, read against its own
    reference."""
    name = config.model.condition
    n, t = len(trials), config.data.seq_len
    frames, references = [], []
    for trial, start in zip(batch["trial"], batch["start"], strict=True):
        other = trials[(int(trial) + 1) % n]
        s = min(int(start), getattr(other, name).shape[0] - t)
        frames.append(getattr(other, name)[s : s + t])
        references.append(other.tactile_ref)
    out = {OTHER_CONDITION: np.stack(frames).astype(np.float32) / np.float32(255)}
    if config.model.condition_imprint:
        out[OTHER_REFERENCE] = np.stack(references).astype(np.float32) / np.float32(255)
    return out
