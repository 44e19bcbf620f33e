"""Frame metrics: MAE, SSIM and PSNR on `[..., H, W, C]` images in [0, 1].

Every function reduces only the last three axes, so one call on predictions `[B, T-1, H, W, C]`
gives per-sample, per-step scores `[B, T-1]`; averaging over axis 0 gives the per-step curves of
the paper's Figures 5, 7 and 9. All are jnp functions, usable inside `jax.jit`.

SSIM is Wang et al. (2004) exactly as scikit-image computes it with
`structural_similarity(x, y, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
data_range=1.0, channel_axis=-1)`: an 11x11 Gaussian window (sigma 1.5), valid positions only,
population (co)variances, K1 = 0.01, K2 = 0.03, data range 1.0, the mean of the SSIM map per
channel, then the mean over channels. Note that scikit-image's *defaults* differ (7x7 uniform
window, sample covariance) and that float images without `data_range` get a range of 2.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
DATA_RANGE = 1.0
# MSE floor for PSNR: a frame predicted exactly (copy-last-frame on a static scene) would give
# an infinite PSNR and make every mean infinite; the floor caps PSNR at 100 dB.
MSE_FLOOR = 1e-10
# A pixel is "moving" in a window when its ground truth departs from the window's first frame by
# more than this in some channel at some step: 8 of 255 grey levels, above the synthetic data's
# per-frame noise and LED flicker at every size (docs/experiments.md) and below the contrast of the
# finger and object edges.
MOVING_THRESHOLD = 8.0 / 255.0

DEFINITIONS = {
    "scale": "pixel values in [0, 1] (uint8 / 255); RGB channels",
    "mae": "mean |x - x_hat| over H, W and C of one frame",
    "ssim": (
        f"Wang et al. 2004: {SSIM_WINDOW}x{SSIM_WINDOW} Gaussian window, sigma {SSIM_SIGMA}, "
        f"valid positions only (no padding), population (co)variances, K1 {SSIM_K1}, "
        f"K2 {SSIM_K2}, data range {DATA_RANGE}; mean of the SSIM map per channel, then mean "
        "over channels; equals skimage.metrics.structural_similarity(gaussian_weights=True, "
        "sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1)"
    ),
    "psnr": f"10 log10({DATA_RANGE}^2 / MSE) of one frame, MSE floored at {MSE_FLOOR:g} "
    "(PSNR <= 100 dB)",
    "window": f"SSIM window {SSIM_WINDOW}x{SSIM_WINDOW}, Gaussian sigma {SSIM_SIGMA}",
    "data_range": DATA_RANGE,
    "moving_mask": f"pixel (i, j) of a window of ground-truth frames x_0..x_{{T-1}} is moving "
    f"when max over t and channels of |x_t(i, j) - x_0(i, j)| > {MOVING_THRESHOLD:.6f} "
    "(8/255); one mask per window, the same for every step",
    "mae_moving": "mean |x - x_hat| over the moving pixels (all channels) of one frame; windows "
    "with no moving pixel are left out of the means",
}


def mae(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Mean absolute error per image: `[..., H, W, C]` → `[...]`."""
    return jnp.mean(jnp.abs(prediction - target), axis=(-3, -2, -1))


def mse(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Mean squared error per image: `[..., H, W, C]` → `[...]`."""
    return jnp.mean(jnp.square(prediction - target), axis=(-3, -2, -1))


def psnr(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Peak signal-to-noise ratio in dB per image, data range 1: `[..., H, W, C]` → `[...]`."""
    error = jnp.maximum(mse(prediction, target), MSE_FLOOR)
    return 10.0 * jnp.log10(DATA_RANGE**2 / error)


def _gaussian_band(size: int) -> np.ndarray:
    """`[size - 10, size]` matrix whose rows are the normalised 11-tap Gaussian at each valid
    position, so `band @ x` is the valid 1-D Gaussian filter along that axis."""
    radius = SSIM_WINDOW // 2
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / SSIM_SIGMA) ** 2)
    taps /= taps.sum()
    out = size - 2 * radius
    band = np.zeros((out, size), np.float32)
    for i in range(out):
        band[i, i : i + SSIM_WINDOW] = taps
    return band


def _filter(x: jax.Array, rows: np.ndarray, cols: np.ndarray) -> jax.Array:
    """Separable valid Gaussian filter of `[..., H, W, C]` → `[..., H-10, W-10, C]`.

    A banded matmul rather than a convolution: exact, shape-generic over leading axes, and
    HIGHEST precision keeps TF32 on GPUs from breaking the 1e-4 agreement with scikit-image.
    """
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("ih,...hwc->...iwc", rows, x, precision=hi)
    return jnp.einsum("jw,...iwc->...ijc", cols, x, precision=hi)


def ssim_map(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Local SSIM at every valid window position: `[..., H, W, C]` → `[..., H-10, W-10, C]`.

    The value at (i, j) belongs to the window centred on pixel (i + 5, j + 5).
    """
    height, width = prediction.shape[-3], prediction.shape[-2]
    if min(height, width) < SSIM_WINDOW:
        raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} pixels")
    rows, cols = _gaussian_band(height), _gaussian_band(width)
    x = prediction.astype(jnp.float32)
    y = target.astype(jnp.float32)
    mu_x, mu_y = _filter(x, rows, cols), _filter(y, rows, cols)
    var_x = _filter(x * x, rows, cols) - mu_x * mu_x
    var_y = _filter(y * y, rows, cols) - mu_y * mu_y
    cov = _filter(x * y, rows, cols) - mu_x * mu_y
    c1 = (SSIM_K1 * DATA_RANGE) ** 2
    c2 = (SSIM_K2 * DATA_RANGE) ** 2
    numerator = (2 * mu_x * mu_y + c1) * (2 * cov + c2)
    denominator = (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    return numerator / denominator


def ssim(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Mean SSIM per image (per channel, then over channels): `[..., H, W, C]` → `[...]`."""
    return jnp.mean(ssim_map(prediction, target), axis=(-3, -2, -1))


def moving_mask(frames: jax.Array, threshold: float = MOVING_THRESHOLD) -> jax.Array:
    """Pixels whose ground truth changes over a window: `[..., T, H, W, C]` → `[..., 1, H, W, 1]`
    (1.0 moving, 0.0 still), broadcastable against the `[..., T-1, H, W, C]` predictions."""
    change = jnp.abs(frames - frames[..., :1, :, :, :])
    moving = jnp.max(change, axis=(-4, -1), keepdims=True) > threshold
    return moving[..., :1, :, :, :].astype(jnp.float32)


def masked_mae(prediction: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """MAE over the pixels where `mask` `[..., H, W, 1]` is 1: `[..., H, W, C]` → `[...]`;
    0.0 where the mask is empty (pair it with `jnp.any(mask)` to leave those out)."""
    mask = jnp.broadcast_to(mask, prediction.shape[:-1] + (1,))
    pixels = jnp.sum(mask, axis=(-3, -2, -1)) * prediction.shape[-1]
    error = jnp.sum(jnp.abs(prediction - target) * mask, axis=(-3, -2, -1))
    return error / jnp.maximum(pixels, 1.0)
