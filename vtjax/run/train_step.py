"""The training step: loss, gradient and Adam update as one jitted, state-donating function, and
how a host batch reaches the device(s) it runs on.

    step = train_step.make_train_step(config, mesh)
    state, out = step(state, train_step.place_batch(train_step.train_batch(config, rows), mesh))

With a mesh (`vtjax.run.distributed.make_mesh`) the state is replicated over the `data` axis and the
global batch split over it; `rows` is then this process's share of the global batch. Without
one, everything lives on the default device.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from vtjax import compiler, model
from vtjax.config import Config
from vtjax.run import distributed
from vtjax.run import state as state_lib


def make_train_step(config: Config, mesh: Mesh | None = None):
    """The jitted update for `config` on `mesh` (None: the default device), shared by runs
    with the same `state.compile_key` and mesh."""
    return _make_train_step(state_lib.compile_key(config), mesh)


@functools.cache
def _make_train_step(config: Config, mesh: Mesh | None):
    """The jitted update `(state, batch) -> (state, {"loss", "grad_norm", "finite"})`.

    The state is donated (updated in place). On a mesh, state and outputs are replicated and
    the batch is split over `data`; the loss is the mean over the global batch, so the gradient
    XLA reduces over the devices is that of one device seeing the whole batch. The step's
    randomness (Finn's scheduled-sampling draws) is `fold_in(state.rng, state.step)`. `finite`
    is false when the loss or any updated parameter is NaN or infinite, so the host can stop
    before saving a broken state.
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

    if mesh is None:
        return compiler.jit(step, donate_argnums=0)
    replicated = distributed.replicated(mesh)
    return compiler.jit(
        step,
        in_shardings=(replicated, distributed.rows(mesh)),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
    )


def train_batch(config: Config, batch: dict) -> dict:
    """The arrays the loss reads; the rest (trial names, masks) stays on the host, except the
    occlusion box when the loss weights it (`train.loss_region = "box"`), the contact
    targets of `model.contact_head` and the tactile reference of `model.condition_imprint`."""
    keep = {config.model.target, "action", "vision_input"}
    if config.model.condition != "none":
        keep.add(config.model.condition)
    if config.train.region_weight > 0 and config.train.loss_region == "box":
        keep.add("occlusion_mask")
    if config.model.contact_head:
        keep.add("contact_state")
    if config.model.condition_imprint:
        keep.add("tactile_ref")
    return {key: batch[key] for key in keep if key in batch}


def place_batch(batch: dict, mesh: Mesh | None = None) -> dict:
    """The host batch `{name: [B, ...]}` as device arrays for the step: on the default device,
    or, on a mesh, this process's rows of the global batch assembled into global arrays."""
    if mesh is None:
        return jax.device_put(batch)
    return distributed.place_batch(batch, mesh)
