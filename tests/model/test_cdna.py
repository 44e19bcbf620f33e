"""CDNA advection, kernel normalisation, masks and the composite (paper Eqs. 4-7)."""

import jax
import jax.numpy as jnp
import numpy as np
import reference

from vtjax.model import cdna

RNG = np.random.default_rng(1)


def test_apply_kernels_matches_per_pixel_loop_of_eq6():
    frames = jnp.asarray(RNG.random((2, 9, 8, 3)), jnp.float32)
    kernels = cdna.normalize_kernels(jnp.asarray(RNG.standard_normal((2, 5, 5, 4)), jnp.float32))
    want = reference.cdna_transform(frames, kernels)
    np.testing.assert_allclose(cdna.apply_kernels(frames, kernels), want, atol=1e-6)


def test_shifted_form_equals_vmapped_depthwise_conv_values_and_gradients():
    frames = jnp.asarray(RNG.random((3, 16, 16, 3)), jnp.float32)
    kernels = cdna.normalize_kernels(jnp.asarray(RNG.standard_normal((3, 5, 5, 10)), jnp.float32))
    np.testing.assert_allclose(
        cdna.apply_kernels_shifted(frames, kernels), cdna.apply_kernels(frames, kernels), atol=1e-6
    )
    probe = jnp.asarray(RNG.standard_normal((3, 10, 16, 16, 3)), jnp.float32)

    def score(fn):
        return jax.grad(lambda f, k: jnp.sum(fn(f, k) * probe), (0, 1))(frames, kernels)

    for got, want in zip(score(cdna.apply_kernels_shifted), score(cdna.apply_kernels), strict=True):
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-5)


def test_normalised_kernels_are_non_negative_and_sum_to_one():
    raw = jnp.asarray(RNG.standard_normal((4, 5, 5, 10)) * 3, jnp.float32)
    k = np.asarray(cdna.normalize_kernels(raw))
    assert k.min() >= 0
    np.testing.assert_allclose(k.sum(axis=(1, 2)), 1.0, atol=1e-6)
    uniform = np.asarray(cdna.normalize_kernels(-jnp.ones((1, 5, 5, 1))))
    np.testing.assert_allclose(uniform, 1 / 25, rtol=1e-6)


def test_centred_delta_kernel_reproduces_the_frame():
    frames = jnp.asarray(RNG.random((2, 12, 12, 3)), jnp.float32)
    delta = np.full((2, 5, 5, 2), -1.0, np.float32)
    delta[:, 2, 2, :] = 1.0
    kernels = cdna.normalize_kernels(jnp.asarray(delta))
    for fn in (cdna.apply_kernels, cdna.apply_kernels_shifted):
        out = fn(frames, kernels)
        np.testing.assert_allclose(out[:, 0], frames, atol=1e-6)
        np.testing.assert_allclose(out[:, 1], frames, atol=1e-6)


def test_shifted_delta_moves_the_frame_by_one_pixel():
    frames = jnp.asarray(RNG.random((1, 10, 10, 3)), jnp.float32)
    delta = np.full((1, 5, 5, 1), -1.0, np.float32)
    delta[0, 2, 3, 0] = 1.0  # takes the pixel to the right: the image moves left
    out = np.asarray(cdna.apply_kernels_shifted(frames, cdna.normalize_kernels(jnp.asarray(delta))))
    np.testing.assert_allclose(out[0, 0, :, :-1], np.asarray(frames)[0, :, 1:], atol=1e-6)
    np.testing.assert_allclose(out[0, 0, :, -1], 0.0, atol=1e-6)


def test_background_mask_reproduces_previous_frame_and_masks_blend():
    previous = jnp.asarray(RNG.random((2, 8, 8, 3)), jnp.float32)
    transformed = jnp.asarray(RNG.random((2, 4, 8, 8, 3)), jnp.float32)
    masks = jnp.zeros((2, 8, 8, 5)).at[..., 0].set(1.0)
    np.testing.assert_allclose(cdna.composite(previous, transformed, masks), previous, atol=0)
    logits = jnp.asarray(RNG.standard_normal((2, 8, 8, 5)), jnp.float32)
    soft = jax.nn.softmax(logits, axis=-1)
    np.testing.assert_allclose(np.asarray(soft).sum(-1), 1.0, atol=1e-6)
    want = np.asarray(soft)[..., :1] * np.asarray(previous) + np.einsum(
        "bhwn,bnhwc->bhwc", np.asarray(soft)[..., 1:], np.asarray(transformed)
    )
    np.testing.assert_allclose(cdna.composite(previous, transformed, soft), want, atol=1e-6)
