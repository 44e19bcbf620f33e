"""Convolutional dynamic neural advection (Finn et al. 2016; Li & Thuruthel 2024 Eqs. 4-7).

The model predicts N normalised k x k kernels per sample; each is applied to the previous frame
(the same kernel on every colour channel, zero "SAME" padding, cross-correlation), and N + 1
softmax masks blend the N transformed frames with the previous frame itself (the static
background).

`apply_kernels` is the reference form, a per-sample depthwise convolution vmapped over the batch.
`apply_kernels_shifted` is an exact rewrite as k*k shifted slices weighted by the kernel taps; it
is the one the rollout uses, because on XLA CPU its gradient is several times faster than the
grouped convolution that the vmapped form lowers to (docs/model.md, "Speed-driven forms").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from vtjax.model import layers

RELU_SHIFT = 1e-12


def normalize_kernels(raw: jax.Array) -> jax.Array:
    """`[B, k, k, N]` raw kernels -> non-negative kernels that each sum to 1.

    k <- ReLU(k - 1e-12) + 1e-12, then divide by the sum over the k x k window (TF RELU_SHIFT):
    an all-negative kernel becomes uniform.
    """
    shifted = jax.nn.relu(raw - RELU_SHIFT) + RELU_SHIFT
    return shifted / jnp.sum(shifted, axis=(1, 2), keepdims=True)


def _depthwise_one(frame: jax.Array, kernels: jax.Array) -> jax.Array:
    """One sample: frame `[H, W, C]`, kernels `[k, k, N]` -> `[N, H, W, C]`."""
    k, _, n = kernels.shape
    # Channels as the batch of a one-channel image, the N kernels as output features.
    out = lax.conv_general_dilated(
        frame.transpose(2, 0, 1)[..., None],
        kernels.reshape(k, k, 1, n),
        window_strides=(1, 1),
        padding="SAME",
        dimension_numbers=layers.DIMENSIONS,
    )  # [C, H, W, N]
    return out.transpose(3, 1, 2, 0)


def apply_kernels(frames: jax.Array, kernels: jax.Array) -> jax.Array:
    """Transform frames `[B, H, W, C]` by normalised kernels `[B, k, k, N]` -> `[B, N, H, W, C]`.

    J_n[b, y, x, c] = sum_{dy, dx} kernels[b, dy, dx, n] * frames[b, y + dy - r, x + dx - r, c]
    with r = k // 2 (zero outside the frame): a per-sample depthwise convolution, vmapped over
    the batch.
    """
    return jax.vmap(_depthwise_one)(frames, kernels)


def apply_kernels_shifted(frames: jax.Array, kernels: jax.Array, dtype=jnp.float32) -> jax.Array:
    """Same as `apply_kernels`, written as an einsum over the k*k shifted copies of each frame,
    computed in `dtype`, float32 out."""
    k = kernels.shape[1]
    windows = layers.shifted_windows(frames.astype(dtype), k)  # [B, H, W, k*k, C]
    taps = kernels.reshape(kernels.shape[0], k * k, kernels.shape[-1])  # [B, k*k, N]
    return layers.einsum("bhwkc,bkn->bnhwc", windows, taps, dtype)


def composite(previous: jax.Array, transformed: jax.Array, masks: jax.Array) -> jax.Array:
    """Eq. 7: x_{t+1} = mask_0 * x_t + sum_n mask_n * J_n.

    previous `[B, H, W, C]`, transformed `[B, N, H, W, C]`, masks `[B, H, W, N + 1]` (softmax
    over the last axis) -> `[B, H, W, C]`.
    """
    background = masks[..., :1] * previous
    return background + jnp.einsum("bhwn,bnhwc->bhwc", masks[..., 1:], transformed)
