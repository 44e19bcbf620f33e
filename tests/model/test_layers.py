"""Blocks against independent numpy implementations and against JAX's own autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from jax import lax

from vtjax.model import layers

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


def _plain_conv(x, w, stride, padding):
    return lax.conv_general_dilated(
        x, w, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


# (size, kernel, stride, padding): every form the model uses (SAME at stride 2 is asymmetric,
# the transposed convolution's phases use 1x1/1x2/2x1/2x2 kernels with one-sided padding), and
# paddings whose last rows no output reads (VALID at stride 2 on an even size) or that crop.
CONV_CASES = [
    (16, 5, 2, "same"),
    (16, 3, 2, "same"),
    (17, 3, 2, "same"),
    (17, 4, 2, "same"),
    (8, 5, 1, "same"),
    (9, 3, 1, "same"),
    (8, 1, 1, "same"),
    (6, 2, 1, ((1, 0), (1, 0))),
    (6, 2, 1, ((1, 0), (0, 0))),
    (6, 1, 1, ((0, 0), (0, 0))),
    (16, 3, 2, ((0, 0), (0, 0))),
    (9, 5, 2, ((2, 1), (0, 3))),
    (9, 3, 1, ((0, 2), (1, 0))),
    # Inputs smaller than the kernel (a 32x32 model's 4x4 bottleneck, the stride-2 input
    # gradient of an 8x8 map): conv2d pads them explicitly (`layers._conv`).
    (4, 5, 1, "same"),
    (2, 3, 1, "same"),
    (8, 5, 2, "same"),
    (4, 5, 2, "same"),
]


def _padding(size, kernel, stride, padding):
    if padding == "same":
        return (layers.same_padding(size, kernel, stride),) * 2
    return padding


@pytest.mark.parametrize("size,kernel,stride,padding", CONV_CASES)
def test_conv2d_custom_vjp_equals_autodiff(size, kernel, stride, padding):
    x = rand(2, size, size, 3)
    w = rand(kernel, kernel, 3, 5)
    padding = _padding(size, kernel, stride, padding)
    probe = rand(*_plain_conv(x, w, stride, padding).shape)
    np.testing.assert_allclose(
        layers.conv2d(x, w, stride, padding), _plain_conv(x, w, stride, padding), atol=1e-5
    )

    def plain(x, w):
        return jnp.sum(_plain_conv(x, w, stride, padding) * probe)

    def custom(x, w):
        return jnp.sum(layers.conv2d(x, w, stride, padding) * probe)

    want = jax.grad(plain, argnums=(0, 1))(x, w)
    got = jax.grad(custom, argnums=(0, 1))(x, w)
    for g, e in zip(got, want, strict=True):
        np.testing.assert_allclose(g, e, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("size,kernel,stride", [(4, 5, 1), (8, 5, 2), (4, 5, 2)])
def test_conv2d_keeps_canonical_convolutions_when_the_input_is_smaller_than_the_kernel(
    size, kernel, stride
):
    """XLA:CPU swaps the operands of a convolution whose input is smaller than its kernel into
    a slow form with reversed windows; every convolution of conv2d's value and gradients stays
    in the canonical NHWC/HWIO form instead."""
    x = rand(2, size, size, 8)
    w = rand(kernel, kernel, 8, 4)
    padding = _padding(size, kernel, stride, "same")

    def loss(x, w):
        return jnp.sum(jnp.sin(layers.conv2d(x, w, stride, padding)))

    text = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(x, w).compile().as_text()
    convolutions = [line for line in text.splitlines() if " convolution(" in line]
    assert len(convolutions) == 3  # forward, input gradient, weight gradient
    for line in convolutions:
        assert "rhs_reversal" not in line and "dim_labels=b01f_01io->b01f" in line, line


@pytest.mark.parametrize("size,kernel,stride,padding", CONV_CASES)
def test_conv2d_custom_vjp_equals_autodiff_inside_scan(size, kernel, stride, padding):
    """A recurrence through the convolution (as in a ConvLSTM), differentiated through
    `lax.scan` under jit, against the same scan of the plain convolution."""
    padding = _padding(size, kernel, stride, padding)
    x0 = rand(2, size, size, 3)
    w = rand(kernel, kernel, 3, 3)
    out_shape = _plain_conv(x0, w, stride, padding).shape
    xs = rand(3, *out_shape)  # per-step inputs added to the output
    probe = rand(*out_shape)

    def loss(conv_fn):
        def run(x0, w, xs):
            def body(h, x_t):
                out = jnp.tanh(conv_fn(h, w, stride, padding) + x_t)
                # Feed back at the input's size (crop/pad the output to it).
                nxt = (
                    jnp.zeros_like(h)
                    .at[:, : out.shape[1], : out.shape[2], :]
                    .set(out[:, : h.shape[1], : h.shape[2], :])
                )
                return nxt, out

            _, outs = lax.scan(body, x0, xs)
            return jnp.sum(outs * probe)

        return jax.jit(jax.grad(run, argnums=(0, 1, 2)))

    got = loss(layers.conv2d)(x0, w, xs)
    want = loss(_plain_conv)(x0, w, xs)
    for g, e in zip(got, want, strict=True):
        np.testing.assert_allclose(g, e, atol=1e-4, rtol=1e-4)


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


def test_conv_lstm_from_the_none_state_equals_the_zero_state_in_values_and_gradients():
    """State None (a sequence's first step: the gates convolve x with the x-part of the kernel
    only) against the explicit zero state through the full [x, h] convolution: outputs, new
    state, and the gradients of the parameters (the hidden half of the kernel gets zero from
    both) and of x."""
    params = layers.init_conv_lstm(jax.random.key(1), 3, 4)
    params["gates"]["bias"] = rand(16)
    params["norm"] = {"scale": rand(4), "bias": rand(4)}
    x, weights = rand(2, 8, 8, 3), rand(3, 2, 8, 8, 4)
    zeros = layers.conv_lstm_zero_state(2, 8, 8, 4)

    def total(params, x, state):
        out, (c, h) = layers.conv_lstm(params, x, state, 1e-5)
        return jnp.sum(jnp.stack([out, c, h]) * weights)

    got = jax.value_and_grad(total, argnums=(0, 1))(params, x, None)
    want = jax.value_and_grad(total, argnums=(0, 1))(params, x, zeros)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6)
    np.testing.assert_array_equal(got[1][0]["gates"]["kernel"][:, :, 3:], 0.0)
    for g, w in zip(jax.tree.leaves(got[1]), jax.tree.leaves(want[1]), strict=True):
        # Float32 sums in another order: to 1e-5 of the leaf's largest entry.
        np.testing.assert_allclose(g, w, atol=1e-5 * float(jnp.max(jnp.abs(w))))


def _plain_gate_activations(gates, forget_bias):
    i, j, f, o = jnp.split(gates, 4, axis=-1)
    return jnp.concatenate(
        [jax.nn.sigmoid(i), jnp.tanh(j), jax.nn.sigmoid(f + forget_bias), jax.nn.sigmoid(o)], -1
    )


@pytest.mark.parametrize("forget_bias", [1.0, 0.0])
def test_gate_activations_equal_the_plain_form_in_values_and_gradients(forget_bias):
    """One sigmoid with per-gate affine maps against sigmoid/tanh per gate: values, and the
    gradient of a weighted sum by autodiff of each, alone and as the body of a `lax.scan`
    (large pre-activations included, where tanh and sigmoid saturate)."""
    gates = 4 * rand(3, 2, 5, 5, 12)  # [T, B, H, W, 4C]
    weights = rand(2, 5, 5, 12)

    def total(activations, x):
        def body(carry, g):
            return carry + jnp.sum(activations(g, forget_bias) * weights * carry), None

        return lax.scan(body, jnp.ones(()), x)[0]

    np.testing.assert_allclose(
        layers.gate_activations(gates, forget_bias),
        _plain_gate_activations(gates, forget_bias),
        atol=3e-7,
    )
    for loss in (
        lambda act: lambda x: jnp.sum(act(x, forget_bias) * weights),
        lambda act: lambda x: total(act, x),
    ):
        ours = jax.grad(loss(layers.gate_activations))(gates)
        plain = jax.grad(loss(_plain_gate_activations))(gates)
        np.testing.assert_allclose(ours, plain, rtol=1e-5, atol=1e-6 * float(jnp.abs(plain).max()))


def test_cbam_matches_numpy_equations():
    params = layers.init_cbam(jax.random.key(2), 32, reduction=16)
    params["channel_mlp1"]["bias"] = rand(2)
    params["channel_mlp2"]["bias"] = rand(32)
    params["spatial"]["bias"] = rand(1)
    x = rand(2, 6, 7, 32)
    np.testing.assert_allclose(layers.cbam(params, x), reference.cbam(params, x), atol=1e-5)
    out, gates = layers.cbam(params, x, return_gates=True)
    want, channel, spatial = reference.cbam(params, x, return_gates=True)
    np.testing.assert_allclose(out, want, atol=1e-5)
    np.testing.assert_allclose(gates["channel_attention"], channel, atol=1e-6)
    assert gates["spatial_attention"].shape == (2, 6, 7, 1)
    np.testing.assert_allclose(gates["spatial_attention"], spatial, atol=1e-6)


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
