"""The train state: what one optimisation step reads and writes, and what a checkpoint holds."""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax

from vtjax import config as config_lib
from vtjax import model
from vtjax.config import Config


@flax.struct.dataclass
class TrainState:
    """`step` counts the updates applied so far (int32 scalar); `rng` is the run's base PRNG key
    (raw uint32[2]); the key of update `step` is `fold_in(rng, step)`, so no key is threaded
    through the loop and resuming at any step reproduces the same randomness."""

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array


FROZEN = "condition_encoder"  # the params branch that train.freeze_condition_encoder freezes


def optimizer(config: Config) -> optax.GradientTransformation:
    """Adam with a constant learning rate (the paper uses 1e-3); with
    `train.freeze_condition_encoder`, zero updates for the condition encoder's parameters."""
    adam = optax.adam(config.train.learning_rate)
    if not config.train.freeze_condition_encoder:
        return adam

    def labels(params):
        return {
            branch: jax.tree.map(lambda _, b=branch: FROZEN if b == FROZEN else "adam", tree)
            for branch, tree in params.items()
        }

    return optax.multi_transform({"adam": adam, FROZEN: optax.set_to_zero()}, labels)


def init_state(config: Config, params: Any = None, step: int = 0) -> TrainState:
    """A fresh optimiser state and the run's key from `train.seed`, with fresh parameters, or
    with `params` at `step` (a converted checkpoint: `vtjax.convert.write_run`)."""
    root = jax.random.PRNGKey(config.train.seed)
    init_key, rng = jax.random.split(root)
    if params is None:
        params = model.init_params(config, init_key)
    state = TrainState(
        step=jnp.asarray(step, jnp.int32),
        params=params,
        opt_state=optimizer(config).init(params),
        rng=rng,
    )
    # Committed to the device like the arrays Orbax restores: jit caches by committedness, so
    # a fresh and a resumed run then share one compiled step.
    return jax.device_put(state, jax.devices()[0])


def abstract_state(config: Config) -> TrainState:
    """Shapes and dtypes of `init_state(config)`, computed without allocating anything."""
    return jax.eval_shape(lambda: init_state(config))


def compile_key(config: Config) -> Config:
    """`config` with the fields that no compiled function reads (those marked bookkeeping or
    host-only in `vtjax.config`) at their defaults, so runs that differ only in those share
    compiled code, e.g. a run and its resumption with a larger `train.steps`."""
    return config_lib.reset(config, config_lib.BOOKKEEPING, config_lib.HOST)
