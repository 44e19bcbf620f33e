"""Model blocks as pure functions over explicit parameter pytrees (NHWC, float32).

Every block has an `init_*(key, ...) -> params` and an apply function `f(params, x, ...)`.
Weights are Glorot-uniform and biases zero (the TF-Slim defaults of the original CDNA code).

Mixed precision: the blocks with convolutions or matmuls take a `dtype` (the config's
`model.compute_dtype`). Their operands are cast to it inside the block and they accumulate and
return float32, so parameters, recurrent states, LayerNorm statistics, gate nonlinearities and
softmaxes stay float32 whatever the compute dtype; with float32 the casts are no-ops.

Why a custom VJP for convolutions: on XLA CPU, the autodiff gradient of a convolution inside a
`lax.scan` body keeps non-canonical dimension layouts and runs 30-50x slower than the same code
unrolled (jax-ml/jax#12868). `conv2d` computes the same function and the same gradients, but its
backward pass is built only from canonical NHWC/HWIO convolutions, which XLA runs on its fast path
in and out of loops. Likewise `conv_transpose2x` writes the stride-2 transposed convolution as four
stride-1 phase convolutions, exact, because `lax.conv_transpose` weight gradients are slow on CPU.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax
from jax.ad_checkpoint import checkpoint_name

from vtjax.model import winograd

Padding = tuple[tuple[int, int], tuple[int, int]]
DIMENSIONS = ("NHWC", "HWIO", "NHWC")
CONV_OUTPUT = "conv_output"
"""`checkpoint_name` of every convolution's output: the residuals the rollout keeps for the
backward pass (`vtjax.model.multistep.checkpointed`)."""


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TF/flax "SAME" padding of one axis: total = max((ceil(n/s)-1)s + k - n, 0), before = p//2.

    For stride 2 on even sizes this is asymmetric (5x5 -> (1, 2), 3x3 -> (0, 1)), unlike
    PyTorch's symmetric `padding=k//2`.
    """
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _conv(x, w, stride, padding, lhs_dilation=(1, 1), rhs_dilation=(1, 1)):
    """float32-accumulating convolution of operands of one dtype.

    When the input is smaller than the kernel in a spatial dimension (before any lhs
    dilation), XLA:CPU's algebraic simplifier swaps the two operands, which yields a
    convolution with reversed windows and non-canonical dimension labels that runs 4-7x slower
    than the canonical one (a 5x5 ConvLSTM gate convolution on a 4x4 feature map, as at the
    bottleneck of a 32x32 model). The input is then padded and dilated explicitly, behind an
    optimisation barrier so that XLA cannot fold the padding back into the window, and
    convolved VALID: the same sums, the canonical kernel.
    """
    if any(n < k for n, k in zip(x.shape[1:3], w.shape[:2], strict=True)):
        spatial = [(lo, hi, d - 1) for (lo, hi), d in zip(padding, lhs_dilation, strict=True)]
        pads = [(0, 0, 0), *spatial, (0, 0, 0)]  # (low, high, interior) for N, H, W, C
        x = lax.optimization_barrier(lax.pad(x, jnp.zeros((), x.dtype), pads))
        padding, lhs_dilation = ((0, 0), (0, 0)), (1, 1)
    return lax.conv_general_dilated(
        x,
        w,
        window_strides=(stride, stride),
        padding=padding,
        lhs_dilation=lhs_dilation,
        rhs_dilation=rhs_dilation,
        dimension_numbers=DIMENSIONS,
        preferred_element_type=jnp.float32,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x: jax.Array, w: jax.Array, stride: int, padding: Padding) -> jax.Array:
    """Cross-correlation `[B, H, W, C] * [kh, kw, C, O] -> [B, Ho, Wo, O]` with explicit padding.

    `padding` is `((top, bottom), (left, right))`. x and w share a dtype (float32 or bfloat16);
    the output is float32. Gradients equal autodiff's exactly; see the module docstring for why
    they are written by hand.
    """
    return _conv(x, w, stride, padding)


def _conv2d_fwd(x, w, stride, padding):
    return _conv(x, w, stride, padding), (x, w)


def _conv2d_bwd(stride, padding, residuals, g):
    x, w = residuals
    g = g.astype(x.dtype)  # both backward convolutions compute in the forward's dtype
    kh, kw = w.shape[:2]
    (pt, pb), (pl, pr) = padding
    _, h, wd, _ = x.shape
    _, ho, wo, _ = g.shape
    # Rows/columns of the padded input that no output reads (a stride that overshoots).
    extra_h = h + pt + pb - (stride * (ho - 1) + kh)
    extra_w = wd + pl + pr - (stride * (wo - 1) + kw)
    # dw[a, b, c, o] = sum_{n, i, j} xp[n, s*i + a, s*j + b, c] * g[n, i, j, o]: a VALID conv with
    # channels as batch, batch as features and g as an rhs-dilated kernel. xp is padded (or
    # cropped) to exactly the rows the outputs read, so the result is exactly [C, kh, kw, O].
    xp = lax.pad(
        x,
        jnp.zeros((), x.dtype),
        ((0, 0, 0), (pt, pb - extra_h, 0), (pl, pr - extra_w, 0), (0, 0, 0)),
    )
    dw = _conv(
        xp.transpose(3, 1, 2, 0),
        g.transpose(1, 2, 0, 3),
        1,
        ((0, 0), (0, 0)),
        rhs_dilation=(stride, stride),
    ).transpose(1, 2, 0, 3)
    dw = dw.astype(w.dtype)
    # dx: correlate the lhs-dilated cotangent with the flipped, in/out-swapped kernel. The
    # padding is the forward one transposed, so the output is exactly x's size: a padded-then-
    # cropped convolution computes rows that are thrown away and runs ~1.3x slower on XLA CPU.
    dx = _conv(
        g,
        jnp.flip(w, (0, 1)).transpose(0, 1, 3, 2),
        1,
        ((kh - 1 - pt, kh - 1 + extra_h - pb), (kw - 1 - pl, kw - 1 + extra_w - pr)),
        lhs_dilation=(stride, stride),
    ).astype(x.dtype)
    return dx, dw


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def glorot_uniform(key: jax.Array, shape: tuple[int, ...], fan_in: int, fan_out: int) -> jax.Array:
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    # Drawn flat and reshaped: XLA:CPU compiles a multi-dimensional threefry draw in seconds
    # (4 s for a [5, 5, 3, 8] kernel against 0.4 s flat), which made initialisation the
    # slowest step of a small run.
    flat = jax.random.uniform(key, (math.prod(shape),), jnp.float32, -limit, limit)
    return flat.reshape(shape)


def init_conv(
    key: jax.Array, kernel: int, in_channels: int, out_channels: int, bias: bool = True
) -> dict:
    """Params of a `kernel x kernel` convolution: `{"kernel": [k, k, I, O], "bias": [O]}`."""
    receptive = kernel * kernel
    params = {
        "kernel": glorot_uniform(
            key,
            (kernel, kernel, in_channels, out_channels),
            receptive * in_channels,
            receptive * out_channels,
        )
    }
    if bias:
        params["bias"] = jnp.zeros((out_channels,), jnp.float32)
    return params


def conv(
    params: dict, x: jax.Array, stride: int = 1, dtype=jnp.float32, algorithm: str = "direct"
) -> jax.Array:
    """TF "SAME" convolution `[B, H, W, I] -> [B, ceil(H/s), ceil(W/s), O]` (+ bias if present),
    computed in `dtype`, float32 out.

    `algorithm` is `model.conv_algorithm`: "direct" (`conv2d`), "winograd" or "auto"
    (`vtjax.model.winograd.tile_size` decides per convolution from its shape; docs/speed.md).
    Winograd takes autodiff's gradient, not `conv2d`'s custom VJP: it runs no convolution.
    """
    kh, kw = params["kernel"].shape[:2]
    m = winograd.tile_size(algorithm, kh, stride, *x.shape[1:], dtype)
    if m is not None and kh == kw:
        y = winograd.conv2d_same(x.astype(dtype), params["kernel"].astype(dtype), m)
    else:
        padding = (same_padding(x.shape[1], kh, stride), same_padding(x.shape[2], kw, stride))
        y = conv2d(x.astype(dtype), params["kernel"].astype(dtype), stride, padding)
    if "bias" in params:
        y = y + params["bias"]
    return checkpoint_name(y, CONV_OUTPUT)


def conv_transpose2x(params: dict, x: jax.Array, dtype=jnp.float32) -> jax.Array:
    """3x3 stride-2 "SAME" transposed convolution `[B, H, W, I] -> [B, 2H, 2W, O]` in `dtype`.

    Same function as TF `conv2d_transpose` and `lax.conv_transpose(..., "SAME",
    transpose_kernel=True)`: out[2i + a, 2j + b] += x[i, j] @ kernel[a, b] for a, b in 0..2,
    cropped to 2H x 2W. `params["kernel"]` is `[3, 3, I, O]` (PyTorch's ConvTranspose2d weight
    `[I, O, 3, 3]` transposed by (2, 3, 0, 1), no flip).

    Written as four stride-1 phase convolutions: even output rows take taps a = 2 (from row i-1)
    and a = 0 (row i), odd rows take a = 1; likewise for columns. The outputs interleave by reshape.
    """
    w = params["kernel"].astype(dtype)
    x = x.astype(dtype)
    taps = {0: jnp.stack([w[2], w[0]]), 1: w[1:2]}  # per phase: kernel rows, by input offset -1, 0
    pads = {0: (1, 0), 1: (0, 0)}
    phases = []
    for row in (0, 1):
        row_taps = taps[row]
        cols = []
        for col in (0, 1):
            kernel = row_taps[:, [2, 0]] if col == 0 else row_taps[:, 1:2]
            cols.append(conv2d(x, kernel, 1, (pads[row], pads[col])))
        phases.append(jnp.stack(cols, axis=3))
    b, h, wd, _ = x.shape
    y = jnp.stack(phases, axis=2).reshape(b, 2 * h, 2 * wd, w.shape[-1])
    if "bias" in params:
        y = y + params["bias"]
    return checkpoint_name(y, CONV_OUTPUT)


def init_layer_norm(channels: int) -> dict:
    """Per-channel scale (ones) and bias (zeros), as TF `layer_norm(begin_params_axis=-1)`."""
    return {
        "scale": jnp.ones((channels,), jnp.float32),
        "bias": jnp.zeros((channels,), jnp.float32),
    }


def layer_norm(params: dict, x: jax.Array, epsilon: float) -> jax.Array:
    """Normalise `[B, H, W, C]` over (H, W, C) jointly per sample; scale and bias are `[C]`."""
    mean = jnp.mean(x, axis=(1, 2, 3), keepdims=True)
    variance = jnp.mean(jnp.square(x - mean), axis=(1, 2, 3), keepdims=True)
    return (x - mean) * lax.rsqrt(variance + epsilon) * params["scale"] + params["bias"]


def init_conv_lstm(key: jax.Array, in_channels: int, channels: int, kernel: int = 5) -> dict:
    """ConvLSTM params: a gate conv over concat([x, h]) -> 4C (order i, j, f, o), a LayerNorm."""
    return {
        "gates": init_conv(key, kernel, in_channels + channels, 4 * channels),
        "norm": init_layer_norm(channels),
    }


def conv_lstm_zero_state(batch: int, height: int, width: int, channels: int):
    """The (c, h) state `([B, H, W, C], [B, H, W, C])` a sequence starts from."""
    zeros = jnp.zeros((batch, height, width, channels), jnp.float32)
    return zeros, zeros


def conv_lstm(
    params: dict,
    x: jax.Array,
    state,
    epsilon: float,
    forget_bias: float = 1.0,
    dtype=jnp.float32,
    algorithm: str = "direct",
):
    """One ConvLSTM step (Finn et al.'s `basic_conv_lstm_cell`).

    x `[B, H, W, I]`, state (c, h) `[B, H, W, C]`, or None for the zero state a sequence starts
    from. Gates i, j, f, o from a 5x5 SAME conv of concat([x, h]) (computed in `dtype` by
    `algorithm`, see `conv`); c' = c sigmoid(f + 1) + sigmoid(i) tanh(j), h' = tanh(c')
    sigmoid(o). Returns (LayerNorm(h'), (c', h')): the recurrent h stays un-normalised; the
    state is float32. With state None (c = h = 0) the gates convolve x alone with the x-part of
    the kernel, `kernel[:, :, :I]`: the same sums without the zero half (docs/speed.md).
    """
    if state is None:
        gate_params = {**params["gates"], "kernel": params["gates"]["kernel"][:, :, : x.shape[-1]]}
        gates = conv(gate_params, x.astype(dtype), 1, dtype, algorithm)
    else:
        c, h = state
        xh = jnp.concatenate([x.astype(dtype), h.astype(dtype)], -1)
        gates = conv(params["gates"], xh, 1, dtype, algorithm)
    i, j, f, o = jnp.split(gate_activations(gates, forget_bias), 4, axis=-1)
    c_new = i * j if state is None else c * f + i * j
    h_new = jnp.tanh(c_new) * o
    return layer_norm(params["norm"], h_new, epsilon), (c_new, h_new)


def gate_activations(gates: jax.Array, forget_bias: float) -> jax.Array:
    """`[B, H, W, 4C]` gate pre-activations (order i, j, f, o) -> sigmoid(i), tanh(j),
    sigmoid(f + forget_bias), sigmoid(o), same shape.

    Written as one sigmoid over all 4C channels with per-channel affine maps, using
    tanh(x) = 2 sigmoid(2x) - 1: every channel then has the same elementwise form, so XLA
    computes the activations once. With a different function per gate, the gradient's
    concatenation of the four gate gradients compiled to one large kernel with a branch of
    transcendental functions per gate; this form takes about 10 % off the train step's compile
    time (docs/speed.md). The two forms differ by float32 rounding (about 1e-7).
    """
    channels = gates.shape[-1] // 4

    def per_gate(i, j, f, o):
        return jnp.repeat(jnp.array([i, j, f, o], jnp.float32), channels)

    scale = per_gate(1.0, 2.0, 1.0, 1.0)
    return scale * jax.nn.sigmoid(scale * gates + per_gate(0.0, 0.0, forget_bias, 0.0)) + per_gate(
        0.0, -1.0, 0.0, 0.0
    )


def init_dense(key: jax.Array, in_features: int, out_features: int) -> dict:
    return {
        "kernel": glorot_uniform(key, (in_features, out_features), in_features, out_features),
        "bias": jnp.zeros((out_features,), jnp.float32),
    }


def einsum(spec: str, a: jax.Array, b: jax.Array, dtype=jnp.float32) -> jax.Array:
    """`jnp.einsum(spec, a, b)` on operands cast to `dtype`, returned as float32.

    (XLA:CPU has no bf16 x bf16 -> f32 dot, so a bf16 product is rounded to bf16 before the
    cast back, as under PyTorch's autocast.)
    """
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype)).astype(jnp.float32)


def dense(params: dict, x: jax.Array, dtype=jnp.float32) -> jax.Array:
    """`[B, I] -> [B, O]`, the matmul in `dtype`, float32 out."""
    return einsum("bi,io->bo", x, params["kernel"], dtype) + params["bias"]


def shifted_windows(x: jax.Array, kernel: int) -> jax.Array:
    """Zero-padded "SAME" neighbourhoods `[B, H, W, C] -> [B, H, W, k*k, C]`.

    Entry `[b, y, x, dy*k + dx, c]` is `x[b, y + dy - k//2, x + dx - k//2, c]` (0 outside), the
    operand of a cross-correlation written as an einsum.
    """
    r = kernel // 2
    _, h, w, _ = x.shape
    xp = jnp.pad(x, ((0, 0), (r, r), (r, r), (0, 0)))
    return jnp.stack(
        [xp[:, dy : dy + h, dx : dx + w, :] for dy in range(kernel) for dx in range(kernel)],
        axis=3,
    )


def cbam_hidden(channels: int, reduction: int, min_hidden: int = 1) -> int:
    """Hidden width of CBAM's channel MLP: C // r, at least `min_hidden`."""
    return max(min_hidden, channels // reduction)


def init_cbam(
    key: jax.Array,
    channels: int,
    reduction: int = 16,
    spatial_kernel: int = 7,
    min_hidden: int = 1,
) -> dict:
    """CBAM params: a shared channel MLP C -> max(C // r, min_hidden) -> C (biased) and a
    k x k 2 -> 1 spatial conv."""
    hidden = cbam_hidden(channels, reduction, min_hidden)
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "channel_mlp1": init_dense(k1, channels, hidden),
        "channel_mlp2": init_dense(k2, hidden, channels),
        "spatial": init_conv(k3, spatial_kernel, 2, 1),
    }


def cbam(params: dict, x: jax.Array, dtype=jnp.float32, return_gates: bool = False):
    """Convolutional block attention (Woo et al. 2018) on `[B, H, W, C]`, BN-free.

    Channel gate Mc = sigmoid(MLP(avgpool x) + MLP(maxpool x)); x' = Mc * x. Spatial gate
    Ms = sigmoid(conv7x7([mean_c x', max_c x']) + b); out = Ms * x'. BN-free so training and
    evaluation compute the same function; the spatial conv is an einsum over shifted windows.
    The MLP and the spatial einsum compute in `dtype`; pooling and gates stay float32.
    With `return_gates`, returns `(out, {"channel_attention": Mc [B, C],
    "spatial_attention": Ms [B, H, W, 1]})`, what `vtjax.eval.explain` draws.
    """
    w1, b1 = params["channel_mlp1"]["kernel"], params["channel_mlp1"]["bias"]
    w2, b2 = params["channel_mlp2"]["kernel"], params["channel_mlp2"]["bias"]
    pooled = jnp.stack([jnp.mean(x, axis=(1, 2)), jnp.max(x, axis=(1, 2))])  # [2, B, C]
    hidden = jax.nn.relu(einsum("pbc,ch->pbh", pooled, w1, dtype) + b1)
    logits = einsum("pbh,hc->bc", hidden, w2, dtype) + 2 * b2
    channel_gate = jax.nn.sigmoid(logits)
    x = x * channel_gate[:, None, None, :]

    spatial_kernel = params["spatial"]["kernel"]  # [k, k, 2, 1]
    k = spatial_kernel.shape[0]
    descriptors = jnp.stack([jnp.mean(x, axis=-1), jnp.max(x, axis=-1)], axis=-1)  # [B, H, W, 2]
    windows = shifted_windows(descriptors.astype(dtype), k)  # [B, H, W, k*k, 2]
    weights = spatial_kernel.reshape(k * k, 2)
    gate = einsum("bhwkc,kc->bhw", windows, weights, dtype) + params["spatial"]["bias"][0]
    spatial_gate = jax.nn.sigmoid(gate)[..., None]
    out = x * spatial_gate
    if return_gates:
        return out, {"channel_attention": channel_gate, "spatial_attention": spatial_gate}
    return out
