"""Blocks against independent numpy implementations and against JAX's own autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from jax import lax

from vtjax import layers

RNG = np.random.default_rng(0)


def rand(*shape):
    return jnp.asarray(RNG.standard_normal(shape), jnp.float32)


@pytest.mark.parametrize(
    "size,kernel,stride", [(16, 5, 2), (16, 3, 2), (17, 3, 2), (8, 5, 1), (9, 7, 1)]
)
def test_conv_matches_tf_same_reference(size, kernel, stride):
    x = rand(2, size, size, 3)
    params = {"kernel": rand(kernel, kernel, 3, 4), "bias": rand(4)}
    got = layers.conv(params, x, stride)
    want = reference.conv_same(x, params["kernel"], stride, params["bias"])
    np.testing.assert_allclose(got, want, atol=2e-5)


@pytest.mark.parametrize(
    "size,kernel,stride", [(16, 5, 2), (16, 3, 2), (17, 4, 2), (8, 5, 1), (9, 3, 1)]
)
def test_conv2d_custom_vjp_equals_autodiff(size, kernel, stride):
    x = rand(2, size, size, 3)
    w = rand(kernel, kernel, 3, 5)
    padding = (layers.same_padding(size, kernel, stride), layers.same_padding(size, kernel, stride))
    probe = rand(*layers.conv2d(x, w, stride, padding).shape)

    def plain(x, w):
        out = lax.conv_general_dilated(
            x, w, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
        return jnp.sum(out * probe)

    def custom(x, w):
        return jnp.sum(layers.conv2d(x, w, stride, padding) * probe)

    want = jax.grad(plain, argnums=(0, 1))(x, w)
    got = jax.grad(custom, argnums=(0, 1))(x, w)
    for g, e in zip(got, want, strict=True):
        np.testing.assert_allclose(g, e, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("size", [4, 5, 8])
def test_conv_transpose2x_matches_lax_and_reference(size):
    x = rand(2, size, size, 3)
    params = {"kernel": rand(3, 3, 3, 4)}
    got = layers.conv_transpose2x(params, x)
    assert got.shape == (2, 2 * size, 2 * size, 4)
    np.testing.assert_allclose(got, reference.conv_transpose_same(x, params["kernel"]), atol=2e-5)
    # lax.conv_transpose with transpose_kernel=True takes the forward conv's kernel: [k, k, O, I].
    via_lax = lax.conv_transpose(
        x,
        params["kernel"].transpose(0, 1, 3, 2),
        (2, 2),
        "SAME",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        transpose_kernel=True,
    )
    np.testing.assert_allclose(got, via_lax, atol=2e-5)


def test_conv_transpose2x_gradients_equal_lax_autodiff():
    x = rand(2, 6, 6, 3)
    w = rand(3, 3, 3, 4)
    probe = rand(2, 12, 12, 4)

    def ours(x, w):
        return jnp.sum(layers.conv_transpose2x({"kernel": w}, x) * probe)

    def theirs(x, w):
        out = lax.conv_transpose(
            x,
            w.transpose(0, 1, 3, 2),
            (2, 2),
            "SAME",
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
            transpose_kernel=True,
        )
        return jnp.sum(out * probe)

    for g, e in zip(jax.grad(ours, (0, 1))(x, w), jax.grad(theirs, (0, 1))(x, w), strict=True):
        np.testing.assert_allclose(g, e, atol=1e-4, rtol=1e-5)


def test_same_padding_is_asymmetric_for_stride_two():
    assert layers.same_padding(64, 5, 2) == (1, 2)
    assert layers.same_padding(64, 3, 2) == (0, 1)
    assert layers.same_padding(64, 5, 1) == (2, 2)


def test_layer_norm_matches_numpy():
    x = rand(3, 5, 6, 4) * 3 + 1
    params = {"scale": rand(4), "bias": rand(4)}
    got = layers.layer_norm(params, x, 1e-5)
    np.testing.assert_allclose(
        got, reference.layer_norm(x, params["scale"], params["bias"], 1e-5), atol=1e-5
    )


def test_conv_lstm_cell_matches_numpy_equations():
    params = layers.init_conv_lstm(jax.random.key(1), 3, 4)
    params["gates"]["bias"] = rand(16)
    params["norm"] = {"scale": rand(4), "bias": rand(4)}
    x, c, h = rand(2, 8, 8, 3), rand(2, 8, 8, 4), rand(2, 8, 8, 4)
    out, (c_new, h_new) = layers.conv_lstm(params, x, (c, h), 1e-5)
    want_out, want_c, want_h = reference.conv_lstm(params, x, c, h, 1e-5)
    np.testing.assert_allclose(c_new, want_c, atol=1e-5)
    np.testing.assert_allclose(h_new, want_h, atol=1e-5)
    np.testing.assert_allclose(out, want_out, atol=1e-4)


def test_cbam_matches_numpy_equations():
    params = layers.init_cbam(jax.random.key(2), 32, reduction=16)
    params["channel_mlp1"]["bias"] = rand(2)
    params["channel_mlp2"]["bias"] = rand(32)
    params["spatial"]["bias"] = rand(1)
    x = rand(2, 6, 7, 32)
    np.testing.assert_allclose(layers.cbam(params, x), reference.cbam(params, x), atol=1e-5)


def test_cbam_hidden_width_is_at_least_one():
    params = layers.init_cbam(jax.random.key(0), 8, reduction=16)
    assert params["channel_mlp1"]["kernel"].shape == (8, 1)


def test_init_is_glorot_uniform_with_zero_bias():
    params = layers.init_conv(jax.random.key(0), 5, 64, 128)
    limit = np.sqrt(6.0 / (25 * 64 + 25 * 128))
    kernel = np.asarray(params["kernel"])
    assert np.abs(kernel).max() <= limit
    assert np.abs(kernel).max() > 0.95 * limit  # uniform over the whole range
    assert abs(kernel.std() - limit / np.sqrt(3)) < 0.02 * limit
    assert not np.any(params["bias"])


def test_dense_matches_matmul():
    params = {"kernel": rand(7, 3), "bias": rand(3)}
    x = rand(4, 7)
    np.testing.assert_allclose(
        layers.dense(params, x),
        np.asarray(x) @ np.asarray(params["kernel"]) + params["bias"],
        atol=1e-5,
    )
