"""Public model API: parameters, rollout, loss.

    params = vtjax.model.init_params(config, jax.random.key(0))
    predictions = vtjax.model.rollout(params, config, batch, context_frames=4)  # [B, T-1, H, W, 3]
    value, grads = vtjax.model.loss_and_grad(params, config, batch, context_frames=4)

The blocks live in `vtjax.model.layers` and `vtjax.model.cdna`, the per-step network in
`vtjax.model.predictor`, the scanned rollout and the loss in `vtjax.model.multistep`.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import traverse_util

from vtjax.model.multistep import finn_ground_truth_count, jit_rollout, loss, loss_and_grad, rollout
from vtjax.model.predictor import init_params, step, zero_state

__all__ = [
    "finn_ground_truth_count",
    "init_params",
    "jit_rollout",
    "loss",
    "loss_and_grad",
    "param_count",
    "param_shapes",
    "rollout",
    "step",
    "zero_state",
]


def param_count(params: dict) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(params)))


def param_shapes(params: dict) -> dict[str, tuple[int, ...]]:
    """`{"target_encoder/lstm1/gates/kernel": (5, 5, 64, 128), ...}` in a stable order."""
    flat = traverse_util.flatten_dict(params, sep="/")
    return {name: tuple(flat[name].shape) for name in sorted(flat)}
