"""The training step: loss, gradient and Adam update as one jitted, state-donating function, and
how a host batch reaches the device(s) it runs on.

    step = train_step.make_train_step(config)
    state, out = step(state, train_step.place_batch(train_step.train_batch(config, batch)))
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from vtjax import compiler, model
from vtjax import state as state_lib
from vtjax.config import Config


def make_train_step(config: Config):
    """The jitted update for `config`, shared by runs with the same `state.compile_key`."""
    return _make_train_step(state_lib.compile_key(config))


@functools.cache
def _make_train_step(config: Config):
    """The jitted update `(state, batch) -> (state, {"loss", "grad_norm", "finite"})`.

    The state is donated (updated in place). The step's randomness (Finn's scheduled-sampling
    draws) is `fold_in(state.rng, state.step)`. `finite` is false when the loss or any updated
    parameter is NaN or infinite, so the host can stop before saving a broken state.
    """
    train = config.train
    tx = state_lib.optimizer(config)

    def step(state: state_lib.TrainState, batch: dict):
        key = jax.random.fold_in(state.rng, state.step)
        count = None
        if train.schedule == "finn":
            count = model.finn_ground_truth_count(state.step, train.batch_size, train.schedule_k)
        loss, grads = jax.value_and_grad(model.loss)(
            state.params,
            config,
            batch,
            context_frames=train.context_frames,
            ground_truth_count=count,
            key=key,
        )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(params)])
        )
        new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
        return new_state, {"loss": loss, "grad_norm": optax.tree.norm(grads), "finite": finite}

    return compiler.jit(step, donate_argnums=0)


def train_batch(config: Config, batch: dict) -> dict:
    """The arrays the loss reads; the rest (trial names, masks) stays on the host."""
    keep = {config.model.target, "action", "vision_input"}
    if config.model.condition != "none":
        keep.add(config.model.condition)
    return {key: batch[key] for key in keep if key in batch}


def place_batch(batch: dict) -> dict:
    """The host batch `{name: [B, ...]}` as device arrays for the step."""
    return jax.device_put(batch)
