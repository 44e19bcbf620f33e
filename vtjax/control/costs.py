"""Planning costs (docs/control.md, "Costs"): the designated pixel carried through CDNA's
kernels and masks (Finn & Levine 2017), a goal image, and the prior on action sequences.

Pixel positions are (row, col) in pixel units with pixel (i, j)'s centre at (i, j).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vtjax.model import cdna


def pixel_distribution(position, size: int) -> np.ndarray:
    """`[size, size]` float32 distribution of a designated pixel at the continuous `position`
    `[2]` (row, col): bilinear weights on the four nearest pixel centres (clipped to the
    image), summing to 1."""
    r, c = np.clip(np.asarray(position, dtype=np.float64), 0.0, size - 1.0)
    r0, c0 = min(int(np.floor(r)), size - 2), min(int(np.floor(c)), size - 2)
    fr, fc = r - r0, c - c0
    prob = np.zeros((size, size), np.float32)
    prob[r0, c0] = (1 - fr) * (1 - fc)
    prob[r0 + 1, c0] = fr * (1 - fc)
    prob[r0, c0 + 1] = (1 - fr) * fc
    prob[r0 + 1, c0 + 1] = fr * fc
    return prob


def propagate_pixel(prob: jax.Array, kernels: jax.Array, masks: jax.Array) -> jax.Array:
    """One CDNA step of the designated pixel's distribution `[B, H, W]`: moved by the step's
    normalised kernels `[B, k, k, N]` and blended by its masks `[B, H, W, N + 1]` exactly as the
    image is (`cdna.apply_kernels_shifted`, `cdna.composite`), so it follows the content of the
    pixel it started on. Probability pushed past the border is lost (zero padding)."""
    p = prob[..., None]
    moved = cdna.composite(p, cdna.apply_kernels_shifted(p, kernels), masks)
    return moved[..., 0]


def expected_distance(prob: jax.Array, goal: jax.Array) -> jax.Array:
    """Expected Euclidean distance (pixels) of the designated pixel `[..., H, W]` to the goal
    pixel `[2]`, under the distribution renormalised to the mass still in the image."""
    h, w = prob.shape[-2:]
    rows, cols = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    distance = jnp.sqrt((rows - goal[0]) ** 2 + (cols - goal[1]) ** 2)
    mass = jnp.maximum(prob.sum(axis=(-2, -1)), 1e-12)
    return (prob * distance).sum(axis=(-2, -1)) / mass


def expected_position(prob: jax.Array) -> jax.Array:
    """Expected (row, col) of the designated pixel `[..., H, W]` -> `[..., 2]`, under the
    distribution renormalised to the mass still in the image."""
    h, w = prob.shape[-2:]
    mass = jnp.maximum(prob.sum(axis=(-2, -1)), 1e-12)
    rows = (prob.sum(axis=-1) * jnp.arange(h)).sum(axis=-1) / mass
    cols = (prob.sum(axis=-2) * jnp.arange(w)).sum(axis=-1) / mass
    return jnp.stack([rows, cols], axis=-1)


def path_cost(distance, position, final_weight, stop_weight):
    """Cost of a plan from the designated point's predicted path, shared by every planner:
    the weighted mean of its distances to the goal after each predicted step `[..., H]`
    (pixels), the last step weighted `final_weight` times each other step (1: the plain
    average; large: the distance at the horizon's end), plus `stop_weight` times its motion
    over the last predicted step, |position[-1] - position[-2]| of the positions `[..., H + 1,
    2]` (pixels, the start first): a point still moving when the horizon ends will end
    elsewhere (a released ball rolls on). numpy or jax -> `[...]`."""
    xp = jnp if isinstance(distance, jax.Array) else np
    h = distance.shape[-1]
    weights = xp.concatenate([xp.ones(h - 1), xp.full(1, final_weight)])
    mean = (distance * weights).sum(-1) / weights.sum()
    last = position[..., -1, :] - position[..., -2, :]
    return mean + stop_weight * xp.sqrt((last**2).sum(-1))


def goal_image_cost(predictions: jax.Array, goal_image: jax.Array) -> jax.Array:
    """Goal-image cost of a plan: mean squared error of its last predicted frame `[S, S, 3]`
    (of `[H, S, S, 3]`, values in [0, 1]) against the goal image, x 1000 (so that it is of the
    order of a few units, like the prior)."""
    return 1000.0 * jnp.mean(jnp.square(predictions[-1] - goal_image))


def prior_cost(plans, previous, max_step: float, magnitude: float, smoothness: float):
    """The prior on action sequences `[K, H, 2]` (m per step): `magnitude` times the mean squared
    step and `smoothness` times the mean squared change between steps (the first against the
    `previous` executed step `[2]`), both in units of `max_step`; numpy or jax -> `[K]`."""
    xp = jnp if isinstance(plans, jax.Array) else np
    scaled = plans / max_step
    before = xp.broadcast_to(xp.asarray(previous)[None, None] / max_step, scaled[:, :1].shape)
    changes = xp.diff(xp.concatenate([before, scaled], axis=1), axis=1)
    return magnitude * (scaled**2).sum(-1).mean(-1) + smoothness * (changes**2).sum(-1).mean(-1)
