"""A trained vision predictor as the planner's model: K candidate action sequences rolled out
from the current context in one jitted `jax.vmap` (docs/control.md, "The model").

The window the model sees is C context frames (the last C observations; at the start of an
episode frame 0 repeated, the finger at rest) followed by H planned steps. Its actions are the
TCP poses of the context and the planned poses (the last observed pose plus the cumulated
planned displacements in x, y; z and rotation held), turned into the run's action features
(`data.action_features`) and normalised with the run's statistics, as in training. The touch
input, ground truth in training, is unknown in the future: the last observed tactile frame is
held over the planned steps.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import compiler, data
from vtjax import config as config_lib
from vtjax.config import Config
from vtjax.control import costs
from vtjax.data import synth
from vtjax.errors import VtjaxError
from vtjax.model import multistep
from vtjax.run import checkpoint, restore, rundir
from vtjax.run import state as state_lib

COSTS = ("pixel", "image")


class ModelError(VtjaxError, ValueError):
    """A run that cannot plan (no action input, another target); the message says why."""


@dataclasses.dataclass(frozen=True)
class Foresight:
    """A trained run opened for planning: its parameters, config and action statistics."""

    params: Any
    config: Config
    stats: data.ActionStats
    workdir: pathlib.Path

    @property
    def context_frames(self) -> int:
        return self.config.train.context_frames

    @property
    def condition(self) -> str:
        return self.config.model.condition


def write_untrained_run(folder: pathlib.Path, config: Config) -> pathlib.Path:
    """A run directory holding a fresh, untrained checkpoint of `config` with neutral action
    statistics (mean 0, scale 1 mm of displacement): a model to time the planner with, or to
    test it on, without training one."""
    stats = data.ActionStats(
        np.zeros(6, np.float32),
        np.full(6, 1e-3, np.float32),
        tuple(synth.ACTION_NAMES),
        "displacement",
    )
    meta = {"step": 0, "config": config_lib.to_dict(config), "action_stats": stats.to_dict()}
    with checkpoint.Checkpoints(folder) as checkpoints:
        checkpoints.save("latest", 0, state_lib.init_state(config), meta)
    (folder / "config.json").write_text(json.dumps(config_lib.to_dict(config)))
    return folder


def open_model(workdir: str | pathlib.Path) -> Foresight:
    """The best checkpoint of a run, checked to be a vision predictor with an action input."""
    workdir = pathlib.Path(workdir)
    if not workdir.is_dir():
        raise rundir.RunDirError(f"--workdir {workdir}: no such folder; pass a trained run")
    saved = workdir / "config.json"
    if saved.is_file():  # checked before anything is restored
        check_model(config_lib.from_saved(json.loads(saved.read_text())), workdir)
    params, config, meta, _ = restore.restore_best(workdir)
    check_model(config, workdir)
    stats = data.ActionStats.from_dict(meta["action_stats"])
    return Foresight(params, config, stats, workdir)


def check_model(config: Config, workdir: pathlib.Path) -> None:
    """ModelError unless the run predicts vision from an action input of 6 pose dimensions."""
    model = config.model
    if not model.use_action:
        raise ModelError(
            f"{workdir}/config.json: model.use_action is false, so the model cannot tell one "
            "action sequence from another; plan with a run trained with model.use_action=true"
        )
    if model.target != "vision":
        raise ModelError(
            f"{workdir}/config.json: model.target is {model.target!r}; planning predicts the "
            "designated pixel in vision: use a run with model.target=vision"
        )
    if model.action_dim != 6:
        raise ModelError(
            f"{workdir}/config.json: model.action_dim is {model.action_dim}; the world's TCP "
            "pose has 6 dimensions (x, y, z, rotation vector)"
        )


def action_features(poses: jax.Array, form: str, mean, std) -> jax.Array:
    """`data.normalize_actions` in jax: poses `[T, 6]` -> normalised features `[T, 6]`."""
    if form == "displacement":
        poses = jnp.concatenate([jnp.zeros_like(poses[:1]), jnp.diff(poses, axis=0)])
    return (poses - mean) / std


def plan_rollout(params, config: Config, form: str, mean, std, context: dict, plan: jax.Array):
    """One candidate: predicted frames `[H, S, S, 3]`, kernels `[H, k, k, N]` and masks
    `[H, S, S, N + 1]` of the H planned steps from `context` (vision and tactile `[C, S, S, 3]`
    in [0, 1], pose `[C, 6]`, and for `model.condition_imprint` the world's no-contact
    "tactile_ref" `[S, S, 3]`) under plan `[H, 2]` (m per step in x, y)."""
    c, h = context["pose"].shape[0], plan.shape[0]
    steps = jnp.concatenate([plan, jnp.zeros((h, 4), plan.dtype)], axis=1)
    future = context["pose"][-1] + jnp.cumsum(steps, axis=0)
    actions = action_features(jnp.concatenate([context["pose"], future]), form, mean, std)
    vision = context["vision"]
    batch = {
        "vision": jnp.concatenate([vision, jnp.zeros((h, *vision.shape[1:]), vision.dtype)])[None],
        "action": actions[None],
    }
    if config.model.condition == "tactile":
        held = jnp.broadcast_to(context["tactile"][-1], (h, *vision.shape[1:]))
        batch["tactile"] = jnp.concatenate([context["tactile"], held])[None]
    if config.model.condition_imprint:
        batch["tactile_ref"] = context["tactile_ref"][None]
    predictions, aux = multistep.rollout(params, config, batch, context_frames=c, return_aux=True)
    return predictions[0, c - 1 :], aux["kernels"][0, c - 1 :], aux["masks"][0, c - 1 :]


def score(
    params,
    config: Config,
    form: str,
    cost: str,
    mean,
    std,
    context: dict,
    plans: jax.Array,
    target: dict,
    weights: dict,
):
    """Scores K candidate plans `[K, H, 2]` in one `jax.vmap` of `plan_rollout`.

    target: "prob" `[S, S]` (the designated pixel's distribution now), "goal" `[2]` (goal
    pixel), "goal_image" `[S, S, 3]` in [0, 1]. weights: "final", "stop" (the pixel cost's,
    `costs.path_cost`), "previous" `[2]`, "max_step", "magnitude", "smoothness" (the prior's,
    `costs.prior_cost`). Returns costs `[K]` (the `cost` term plus the prior) and the best
    candidate's index, predicted frames `[H, S, S, 3]` and designated-pixel distributions
    `[H, S, S]`."""

    def one(plan):
        predictions, kernels, masks = plan_rollout(params, config, form, mean, std, context, plan)

        def carry(prob, step):
            prob = costs.propagate_pixel(prob[None], step[0][None], step[1][None])[0]
            return prob, prob

        _, probs = jax.lax.scan(carry, target["prob"], (kernels, masks))
        if cost == "pixel":
            path = jnp.concatenate([target["prob"][None], probs])
            value = costs.path_cost(
                costs.expected_distance(probs, target["goal"]),
                costs.expected_position(path),
                weights["final"],
                weights["stop"],
            )
        else:
            value = costs.goal_image_cost(predictions, target["goal_image"])
        return value, predictions, probs

    values, predictions, probs = jax.vmap(one)(plans)
    values = values + costs.prior_cost(
        plans,
        weights["previous"],
        weights["max_step"],
        weights["magnitude"],
        weights["smoothness"],
    )
    best = jnp.argmin(values)
    return values, best, predictions[best], probs[best]


jit_score = compiler.jit(score, static_argnames=("config", "form", "cost"))
"""Jitted `score`: compiles once per config, cost and shapes (one benchmark run)."""


def as_context(frames: list, tactile_ref=None) -> dict:
    """The last C observations (a list of `world.Observation`) as float32 arrays, with the
    world's no-contact tactile frame `tactile_ref` `[S, S, 3]` uint8 when given (what
    `model.condition_imprint` reads the imprint against)."""
    context = {
        "vision": np.stack([o.vision for o in frames]).astype(np.float32) / 255.0,
        "tactile": np.stack([o.tactile for o in frames]).astype(np.float32) / 255.0,
        "pose": np.stack([o.pose for o in frames]).astype(np.float32),
    }
    if tactile_ref is not None:
        context["tactile_ref"] = tactile_ref.astype(np.float32) / 255.0
    return context
