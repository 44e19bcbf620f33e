"""Winograd convolutions (vtjax.model.winograd) against direct ones: the transforms, the 2-D
convolution and its gradients in and out of `lax.scan`, and a tiny model under "auto"."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from vtjax import config as C
from vtjax import model
from vtjax.model import predictor, winograd

# Float32 error bounds, max |error| / max |float64 reference| of the output and of both
# gradients (docs/speed.md gives the measured errors: up to 3e-6 for m = 2 and 1.3e-5 for
# m = 4, against about 5e-7 for XLA's direct convolution).
BOUND = {2: 1e-5, 4: 5e-5}


@pytest.mark.parametrize(("m", "r"), [(2, 3), (4, 3), (2, 5), (4, 5), (3, 5)])
def test_transforms_compute_a_1d_correlation(m, r):
    a_t, g, b_t = winograd.transforms(m, r)
    alpha = m + r - 1
    assert a_t.shape == (m, alpha) and g.shape == (alpha, r) and b_t.shape == (alpha, alpha)
    rng = np.random.default_rng(m * 10 + r)
    for _ in range(3):
        d, k = rng.standard_normal(m + r - 1), rng.standard_normal(r)
        want = [sum(d[i + j] * k[j] for j in range(r)) for i in range(m)]
        np.testing.assert_allclose(a_t @ ((g @ k) * (b_t @ d)), want, rtol=0, atol=1e-12)
    assert np.all(b_t == np.round(b_t)), "B^T keeps integer entries, the fractions are in G"


def reference_conv(x, w):
    return lax.conv_general_dilated(
        x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def value_and_grads(conv, x, w, g):
    y, pullback = jax.vjp(conv, x, w)
    return (y, *pullback(g))


def float64_value_and_grads(conv, x, w, g):
    with jax.enable_x64():
        args = [jnp.asarray(np.asarray(a), jnp.float64) for a in (x, w, g)]
        return [np.asarray(v) for v in jax.jit(value_and_grads, static_argnums=0)(conv, *args)]


def assert_within(got, want, bound):
    for name, a, b in zip(("y", "dx", "dw"), got, want, strict=True):
        error = np.abs(np.asarray(a, np.float64) - b).max() / np.abs(b).max()
        assert error <= bound, f"{name}: relative error {error:.3g} > {bound:.1g}"


def random_operands(seed, lhs, rhs):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.standard_normal(lhs), jnp.float32)
    w = jnp.asarray(rng.standard_normal(rhs) / np.sqrt(np.prod(rhs[:3])), jnp.float32)
    g = jnp.asarray(rng.standard_normal((*lhs[:3], rhs[3])), jnp.float32)
    return x, w, g


# Shapes of the model's gate convolutions (a 32x32 quarter-width model: 16x16 and 8x8 maps, 16
# to 64 input channels; its 4x4 fusion map, smaller than the kernel) and odd sizes, whose edge
# tiles overhang the map; 3x3 as the conv fusion's.
SHAPES = [
    ((2, 16, 16, 16), (5, 5, 16, 32)),
    ((2, 8, 8, 24), (5, 5, 24, 64)),
    ((2, 4, 4, 64), (5, 5, 64, 128)),
    ((1, 7, 9, 5), (5, 5, 5, 8)),
    ((1, 11, 6, 8), (3, 3, 8, 16)),
]


@pytest.mark.parametrize("m", [2, 4])
@pytest.mark.parametrize(("lhs", "rhs"), SHAPES)
def test_winograd_equals_direct_convolution(m, lhs, rhs):
    x, w, g = random_operands(sum(lhs) + m, lhs, rhs)
    want = float64_value_and_grads(reference_conv, x, w, g)
    got = jax.jit(value_and_grads, static_argnums=0)(
        lambda a, b: winograd.conv2d_same(a, b, m), x, w, g
    )
    assert got[0].dtype == jnp.float32 and got[0].shape == want[0].shape
    assert_within(got, want, BOUND[m])


@pytest.mark.parametrize("m", [2, 4])
def test_winograd_gradients_inside_scan(m):
    """A 3-step recurrence h' = tanh(conv([x_t, h])) through `lax.scan`: the loss's gradients
    w.r.t. the inputs and the kernel match those of the float64 direct convolution."""
    rng = np.random.default_rng(m)
    xs = jnp.asarray(rng.standard_normal((3, 2, 9, 8, 4)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((5, 5, 8, 4)) / 10, jnp.float32)

    def loss(conv, xs, w):
        def body(h, x):
            h = jnp.tanh(conv(jnp.concatenate([x, h], -1), w))
            return h, h

        _, hs = lax.scan(body, jnp.zeros_like(xs[0]), xs)
        return jnp.sum(hs**2), hs

    def value_and_grad(conv, xs, w):
        (_, hs), grads = jax.value_and_grad(lambda a, b: loss(conv, a, b), (0, 1), has_aux=True)(
            xs, w
        )
        return (hs, *grads)

    got = jax.jit(value_and_grad, static_argnums=0)(
        lambda a, b: winograd.conv2d_same(a, b, m), xs, w
    )
    with jax.enable_x64():
        want = jax.jit(value_and_grad, static_argnums=0)(
            reference_conv, jnp.asarray(np.asarray(xs), jnp.float64), jnp.asarray(w, jnp.float64)
        )
        want = [np.asarray(v) for v in want]
    assert_within(got, want, BOUND[m])


def test_tile_size_rule():
    f32 = jnp.float32
    assert winograd.tile_size("direct", 5, 1, 32, 32, 64, f32) is None
    assert winograd.tile_size("winograd", 5, 1, 4, 4, 8, f32) == winograd.TILE
    assert winograd.tile_size("winograd", 5, 2, 32, 32, 64, f32) is None  # stride 2: direct
    assert winograd.tile_size("winograd", 1, 1, 32, 32, 64, f32) is None  # 1x1: a matmul
    assert winograd.tile_size("auto", 5, 1, 16, 16, 64, f32) == winograd.TILE
    assert winograd.tile_size("auto", 5, 1, 8, 8, 64, f32) is None
    assert winograd.tile_size("auto", 5, 1, 16, 16, 32, f32) is None
    assert winograd.tile_size("auto", 5, 1, 16, 16, 64, jnp.bfloat16) is None
    with pytest.raises(C.ConfigError, match="model.conv_algorithm='fast'"):
        C.replace(C.Config(), model={"conv_algorithm": "fast"})


def test_conv_algorithms_lists_every_gate():
    config = C.replace(C.Config(), model={"conv_algorithm": "auto"})  # 64x64, width 1
    chosen = predictor.conv_algorithms(config)
    shapes = jax.eval_shape(lambda key: model.init_params(config, key), jax.random.key(0))
    names = {k.removesuffix("/kernel") for k in model.param_shapes(shapes)}
    assert set(chosen) == {k for k in names if k.endswith("/gates")}
    # The 32x32 and 16x16 maps (64-128 input channels) take Winograd, the 8x8 one (the
    # fusion's) not; the quickstart's gates (16-32 input channels) are all direct.
    winograd_layers = {k for k, v in chosen.items() if v == "winograd F(4x4,5x5)"}
    assert winograd_layers == set(chosen) - {"fusion/lstm1/gates"}
    assert chosen["fusion/lstm1/gates"] == "direct"
    quickstart = C.replace(C.load("configs/quickstart"), model={"conv_algorithm": "auto"})
    assert set(predictor.conv_algorithms(quickstart).values()) == {"direct"}


def test_winograd_model_matches_direct():
    """A 32x32 width-1/8 model, 5 frames: "winograd" (on every gate; "auto" picks a subset of
    them, none at this size) gives the rollout of "direct" to 1e-5 and the gradients of a random
    functional of it to 1e-4 of each parameter's largest entry (the parity tolerances), in one
    compiled program per config. Without condition and fusion layers, to compile fast: its
    gates run on 16x16, 8x8 maps (the 4x4 one is in `SHAPES`). With the CBAM fusion, the one
    scalar leaf of the spatial gate's bias differed by 1.7e-4 of itself (docs/speed.md)."""
    size, steps = 32, 5
    direct = C.replace(
        C.Config(),
        data={"image_size": size, "seq_len": steps},
        model={"width": 0.125, "condition": "none", "fusion": "concat"},
        train={"context_frames": 2},
    )
    auto = C.replace(direct, model={"conv_algorithm": "winograd"})
    assert set(predictor.conv_algorithms(auto).values()) == {"winograd F(4x4,5x5)"}
    rng = np.random.default_rng(0)
    batch = {
        "vision": jnp.asarray(rng.random((2, steps, size, size, 3)), jnp.float32),
        "tactile": jnp.asarray(rng.random((2, steps, size, size, 3)), jnp.float32),
        "action": jnp.asarray(rng.standard_normal((2, steps, 6)), jnp.float32),
    }
    cotangent = jnp.asarray(rng.standard_normal((2, steps - 1, size, size, 3)), jnp.float32)
    params = model.init_params(direct, jax.random.key(1))

    def run(config):
        def predict(p):
            return model.rollout(p, config, batch, context_frames=2)

        predictions, pullback = jax.vjp(predict, params)
        return predictions, pullback(cotangent)[0]

    run = jax.jit(run, static_argnums=0)
    (pred_d, grads_d), (pred_a, grads_a) = run(direct), run(auto)
    np.testing.assert_allclose(pred_a, pred_d, rtol=0, atol=1e-5)
    for (path, a), b in zip(
        jax.tree_util.tree_leaves_with_path(grads_a), jax.tree.leaves(grads_d), strict=True
    ):
        scale = np.abs(b).max()
        assert np.abs(a - b).max() <= 1e-4 * scale, jax.tree_util.keystr(path)
