"""Independent numpy implementations of the model's equations, used as test oracles.

Written from the papers' formulas with plain loops over kernel taps; they share no code with
`vtjax`.
"""

from __future__ import annotations

import numpy as np


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def tf_same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
    out = int(np.ceil(size / stride))
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def conv_same(x, w, stride=1, bias=None):
    """TF "SAME" cross-correlation, x [B, H, W, C], w [kh, kw, C, O], float64 loops over taps."""
    x = np.asarray(x, np.float64)
    w = np.asarray(w, np.float64)
    b, h, wd, _ = x.shape
    kh, kw, _, o = w.shape
    pt, pb = tf_same_pads(h, kh, stride)
    pl, pr = tf_same_pads(wd, kw, stride)
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0)))
    ho, wo = int(np.ceil(h / stride)), int(np.ceil(wd / stride))
    out = np.zeros((b, ho, wo, o))
    for dy in range(kh):
        for dx in range(kw):
            patch = xp[:, dy : dy + stride * ho : stride, dx : dx + stride * wo : stride, :]
            out += patch @ w[dy, dx]
    if bias is not None:
        out += bias
    return out


def conv_transpose_same(x, w):
    """TF conv2d_transpose 3x3 stride 2 SAME: out[2i + a, 2j + b] += x[i, j] @ w[a, b], crop 2H."""
    x = np.asarray(x, np.float64)
    w = np.asarray(w, np.float64)
    b, h, wd, _ = x.shape
    k = w.shape[0]
    out = np.zeros((b, 2 * h + k, 2 * wd + k, w.shape[-1]))
    for i in range(h):
        for j in range(wd):
            for a in range(k):
                for c in range(k):
                    out[:, 2 * i + a, 2 * j + c] += x[:, i, j] @ w[a, c]
    return out[:, : 2 * h, : 2 * wd]


def layer_norm(x, scale, bias, eps):
    x = np.asarray(x, np.float64)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    var = ((x - mean) ** 2).mean(axis=(1, 2, 3), keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * scale + bias


def conv_lstm(params, x, c, h, eps):
    gates = conv_same(
        np.concatenate([x, h], -1), params["gates"]["kernel"], 1, params["gates"]["bias"]
    )
    n = c.shape[-1]
    i, j, f, o = (gates[..., k * n : (k + 1) * n] for k in range(4))
    c_new = c * sigmoid(f + 1.0) + sigmoid(i) * np.tanh(j)
    h_new = np.tanh(c_new) * sigmoid(o)
    out = layer_norm(h_new, params["norm"]["scale"], params["norm"]["bias"], eps)
    return out, c_new, h_new


def cbam(params, x, return_gates=False):
    x = np.asarray(x, np.float64)

    def mlp(v):
        hidden = np.maximum(
            v @ params["channel_mlp1"]["kernel"] + params["channel_mlp1"]["bias"], 0
        )
        return hidden @ params["channel_mlp2"]["kernel"] + params["channel_mlp2"]["bias"]

    channel_gate = sigmoid(mlp(x.mean(axis=(1, 2))) + mlp(x.max(axis=(1, 2))))
    x = x * channel_gate[:, None, None, :]
    descriptors = np.stack([x.mean(-1), x.max(-1)], -1)
    spatial = conv_same(descriptors, params["spatial"]["kernel"], 1, params["spatial"]["bias"])
    if return_gates:
        return x * sigmoid(spatial), channel_gate, sigmoid(spatial)
    return x * sigmoid(spatial)


def cdna_transform(frames, kernels):
    """Paper Eq. 6 per pixel: J_n(x, y) = sum_{k, l} m_n(k, l) I(x - k, y - l) over the k x k window
    centred on the pixel (zero outside), one loop iteration per output pixel."""
    frames = np.asarray(frames, np.float64)
    kernels = np.asarray(kernels, np.float64)
    b, h, w, c = frames.shape
    k, n = kernels.shape[1], kernels.shape[-1]
    r = k // 2
    out = np.zeros((b, n, h, w, c))
    for s in range(b):
        for y in range(h):
            for x in range(w):
                for dy in range(k):
                    for dx in range(k):
                        yy, xx = y + dy - r, x + dx - r
                        if 0 <= yy < h and 0 <= xx < w:
                            out[s, :, y, x, :] += kernels[s, dy, dx, :, None] * frames[s, yy, xx]
    return out
