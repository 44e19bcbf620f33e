"""Metrics against independent computations: scikit-image SSIM (Wang settings), numpy MAE/PSNR."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from vtjax import metrics


def skimage_ssim(x: np.ndarray, y: np.ndarray) -> float:
    return structural_similarity(
        x.astype(np.float64),
        y.astype(np.float64),
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=-1,
    )


def pairs(shape, seed=0):
    """Random frames and noisy, blurred-ish versions of them, both in [0, 1]."""
    rng = np.random.default_rng(seed)
    x = rng.random(shape).astype(np.float32)
    smooth = (x + np.roll(x, 1, axis=-2) + np.roll(x, 1, axis=-3)) / 3
    y = np.clip(smooth + 0.05 * rng.standard_normal(shape), 0, 1).astype(np.float32)
    return x, y


@pytest.mark.parametrize("shape", [(2, 3, 32, 32, 3), (1, 2, 64, 48, 3), (3, 11, 17, 1)])
def test_ssim_equals_skimage_wang_per_frame(shape):
    x, y = pairs(shape)
    ours = np.asarray(metrics.ssim(jnp.asarray(x), jnp.asarray(y)))
    assert ours.shape == shape[:-3]
    flat_x, flat_y = x.reshape(-1, *shape[-3:]), y.reshape(-1, *shape[-3:])
    reference = np.array([skimage_ssim(a, b) for a, b in zip(flat_x, flat_y, strict=True)])
    np.testing.assert_allclose(ours.reshape(-1), reference, atol=1e-4, rtol=0)


def test_ssim_on_structured_images_and_extremes():
    ramp = np.linspace(0, 1, 40, dtype=np.float32)
    x = np.stack(np.broadcast_arrays(ramp[:, None], ramp[None, :], ramp[:, None] * 0.5), -1)
    y = np.clip(x[::-1] * 0.9 + 0.05, 0, 1)
    assert abs(float(metrics.ssim(x, y)) - skimage_ssim(x, y)) < 1e-4
    assert float(metrics.ssim(x, x)) == pytest.approx(1.0, abs=1e-6)
    assert float(metrics.ssim(x, 1.0 - x)) < 0.5


def test_ssim_rejects_images_smaller_than_the_window():
    with pytest.raises(ValueError, match="at least 11x11"):
        metrics.ssim(jnp.zeros((8, 8, 3)), jnp.zeros((8, 8, 3)))


def test_mae_and_psnr_equal_numpy_per_step():
    x, y = pairs((4, 14, 32, 32, 3), seed=1)
    mae = np.asarray(metrics.mae(x, y))
    psnr = np.asarray(metrics.psnr(x, y))
    assert mae.shape == psnr.shape == (4, 14)
    diff = x.astype(np.float64) - y.astype(np.float64)
    np.testing.assert_allclose(mae, np.abs(diff).mean(axis=(2, 3, 4)), rtol=1e-5)
    mse = np.square(diff).mean(axis=(2, 3, 4))
    np.testing.assert_allclose(psnr, 10 * np.log10(1.0 / mse), rtol=1e-5)
    # Per-step curves are the batch means of the per-sample scores.
    np.testing.assert_allclose(mae.mean(0), np.abs(diff).mean(axis=(0, 2, 3, 4)), rtol=1e-5)


def test_psnr_of_an_exact_prediction_is_capped_not_infinite():
    x, _ = pairs((2, 16, 16, 3))
    assert np.asarray(metrics.psnr(x, x)) == pytest.approx(100.0)


def test_metrics_work_under_jit_with_the_same_values():
    x, y = pairs((2, 5, 32, 32, 3), seed=2)
    eager = [np.asarray(f(x, y)) for f in (metrics.mae, metrics.ssim, metrics.psnr)]
    jitted = jax.jit(lambda a, b: (metrics.mae(a, b), metrics.ssim(a, b), metrics.psnr(a, b)))
    for e, j in zip(eager, jitted(x, y), strict=True):
        np.testing.assert_allclose(e, np.asarray(j), rtol=1e-6)


def test_moving_region_mae_equals_a_direct_loop():
    rng = np.random.default_rng(3)
    frames = np.full((2, 5, 16, 16, 3), 0.5, np.float32)
    frames += rng.uniform(-3 / 255, 3 / 255, frames.shape).astype(np.float32)  # still: noise
    frames[0, 2:, 4:8, 5:9, 1] += 0.2  # a patch that changes in one channel
    frames[1, 4, 10:12, :, :] -= 0.1
    prediction = rng.random((2, 4, 16, 16, 3)).astype(np.float32)
    mask = np.asarray(metrics.moving_mask(jnp.asarray(frames)))
    ours = np.asarray(metrics.masked_mae(prediction, frames[:, 1:], mask))
    for b in range(2):
        moving = np.zeros((16, 16), bool)
        for i in range(16):
            for j in range(16):
                change = max(
                    abs(float(frames[b, t, i, j, c]) - float(frames[b, 0, i, j, c]))
                    for t in range(5)
                    for c in range(3)
                )
                moving[i, j] = change > 8 / 255
        assert moving.sum() == (16 if b == 0 else 32)
        np.testing.assert_array_equal(mask[b, 0, :, :, 0], moving.astype(np.float32))
        for k in range(4):
            errors = [
                abs(float(prediction[b, k, i, j, c]) - float(frames[b, k + 1, i, j, c]))
                for i in range(16)
                for j in range(16)
                for c in range(3)
                if moving[i, j]
            ]
            assert ours[b, k] == pytest.approx(np.mean(errors), rel=1e-5)


def test_masked_mae_of_an_empty_mask_is_zero():
    x = jnp.ones((3, 8, 8, 3))
    assert np.all(np.asarray(metrics.masked_mae(x, 0 * x, jnp.zeros((3, 8, 8, 1)))) == 0.0)
