"""vtjax (JAX, NHWC) against its PyTorch reference `vtjax.model.torch_ref` (NCHW), and the
conversion.

Every block (outputs and gradients); full 15-frame rollouts at 32 px, width 1/8, batch 2
(outputs to 1e-5 absolute, parameter gradients to 1e-4 relative); one Adam step and the losses
of 20 training steps; both conversion directions (bit-exact) and their error reports; the CLI
round trip through a run directory that evaluate.py scores. Rollout weights go from torch to
JAX through `vtjax.convert`; the block tests rearrange them by hand, so that a mistake in the key
map cannot hide one in a block.

JAX gradients compile at XLA's default optimisation level: at level 0 (what
`jax_disable_most_optimizations` sets) this model's rollout gradients drift by up to 1e-3
relative, while torch float32 and XLA's default both stay within 1e-5 of float64.
"""

import functools
import itertools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

torch = pytest.importorskip("torch")
# One thread: torch's OpenMP workers and XLA's thread pool spinning on the same 2 cores slow each
# other down by up to 100x.
torch.set_num_threads(1)

from vtjax import config as config_lib  # noqa: E402
from vtjax import convert, model  # noqa: E402
from vtjax.model import cdna, layers, torch_ref  # noqa: E402
from vtjax.model.multistep import ground_truth_mask  # noqa: E402
from vtjax.run import restore  # noqa: E402

B, T, SIZE = 2, 15, 32
FULL = bool(os.environ.get("VTJAX_FULL_PARITY"))
KEY = jax.random.key(2)  # scheduled sampling's draws


def tiny(size=SIZE, context_frames=4, **model_fields):
    return config_lib.replace(
        config_lib.Config(),
        data={"image_size": size, "seq_len": T},
        model={"width": 0.125, **model_fields},
        train={"context_frames": context_frames},
    )


def normal(rng, *shape, scale=1.0):
    return (scale * rng.standard_normal(shape)).astype(np.float32)


def make_batch(seed=0, size=SIZE):
    rng = np.random.default_rng(seed)
    frames = {k: rng.random((B, T, size, size, 3), np.float32) for k in ("vision", "tactile")}
    reference = rng.random((B, size, size, 3), np.float32)  # read by model.condition_imprint
    return {**frames, "action": normal(rng, B, T, 6), "tactile_ref": reference}


def random_weights(config, seed=0):
    """(torch_ref.Predictor, the same weights as JAX params): Glorot weights from torch's init
    (eager JAX initialisation is slow to start), random biases and norm parameters (not zeros,
    so that a misplaced one cannot go unnoticed)."""
    torch.manual_seed(seed)
    net = torch_ref.Predictor(config)
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, torch_ref.LayerNorm2d):
                module.weight.normal_(1.0, 0.1)
            if getattr(module, "bias", None) is not None:
                module.bias.normal_(0.0, 0.1)
    return net, convert.params_from_torch(net.state_dict(), config)


def random_jax_params(config, seed=0):
    """Random values in the shapes of `config`'s JAX parameters."""
    rng = np.random.default_rng(seed)
    flat = {path: normal(rng, *shape) for path, shape in convert.expected_shapes(config).items()}
    return traverse_util.unflatten_dict(flat, sep="/")


def to_nchw(x: np.ndarray):
    """NHWC numpy -> an NCHW torch leaf tensor that records its gradient."""
    return torch.tensor(np.moveaxis(x, -1, 1).copy(), requires_grad=True)


def to_nhwc(t) -> np.ndarray:
    return np.moveaxis(t.detach().numpy(), 1, -1)


def tensor(array):
    return torch.from_numpy(np.array(array, np.float32))


def oihw(kernel):
    """A JAX conv kernel [kh, kw, I, O] as a torch Conv2d weight [O, I, kh, kw]."""
    return tensor(np.asarray(kernel).transpose(3, 2, 0, 1))


def assert_close_relative(got, want, rtol, name=""):
    """max |got - want| <= rtol * max |want|, per tensor (entries near zero carry no relative
    precision of their own)."""
    got, want = np.asarray(got), np.asarray(want)
    scale = max(float(np.abs(want).max()), 1e-30)
    error = float(np.abs(got - want).max())
    assert error <= rtol * scale, f"{name}: max error {error:.3g}, scale {scale:.3g}"


def jax_vjp(fn, cotangent, *args):
    """(fn(*args), gradients of sum(fn(*args) * cotangent) w.r.t. each argument), jitted."""

    def forward_and_backward(*args):
        out, vjp = jax.vjp(fn, *args)
        return out, vjp(jnp.asarray(cotangent))

    return jax.jit(forward_and_backward)(*args)


def torch_backward(out, cotangent_nhwc: np.ndarray) -> None:
    """Backpropagates sum(out * cotangent) from an NCHW output."""
    cotangent = torch.from_numpy(np.moveaxis(cotangent_nhwc, -1, 1).copy())
    (out * cotangent).sum().backward()


# --------------------------------------------------------------------------------------------
# Blocks


@pytest.mark.parametrize(
    "kernel,stride,size",
    [(5, 1, 16), (1, 1, 8), (7, 1, 9), (5, 2, 16), (3, 2, 16), (5, 2, 15), (3, 2, 15)],
)
def test_convolution(kernel, stride, size):
    rng = np.random.default_rng(kernel * 100 + stride * 10 + size)
    x, b = normal(rng, 2, size, size, 4), normal(rng, 6)
    w = normal(rng, kernel, kernel, 4, 6, scale=1 / (2 * kernel))  # unit-scale outputs
    cotangent = normal(rng, 2, -(-size // stride), -(-size // stride), 6)
    out, (dx, dw) = jax_vjp(
        lambda x, w: layers.conv({"kernel": w, "bias": b}, x, stride), cotangent, x, w
    )
    # torch_ref uses nn.Conv2d(padding="same") at stride 1, where torch's padding is TF's.
    if stride == 1:
        conv = torch.nn.Conv2d(4, 6, kernel, padding="same")
    else:
        conv = torch_ref.Conv2dSame(4, 6, kernel, stride=stride)
    conv.weight.data, conv.bias.data = oihw(w), tensor(b)
    xt = to_nchw(x)
    yt = conv(xt)
    torch_backward(yt, cotangent)
    np.testing.assert_allclose(out, to_nhwc(yt), atol=1e-5)
    assert_close_relative(dx, to_nhwc(xt.grad), 1e-5, "dx")
    assert_close_relative(dw, conv.weight.grad.numpy().transpose(2, 3, 1, 0), 1e-5, "dw")


def test_symmetric_padding_is_not_tf_same_at_stride_2():
    """The pitfall `Conv2dSame` exists for: torch's padding=k//2 shifts the output."""
    rng = np.random.default_rng(1)
    x, w = normal(rng, 1, 16, 16, 2), normal(rng, 5, 5, 2, 3)
    want = layers.conv({"kernel": w}, x, 2)
    conv = torch.nn.Conv2d(2, 3, 5, stride=2, padding=2, bias=False)
    conv.weight.data = oihw(w)
    assert np.abs(to_nhwc(conv(to_nchw(x))) - np.asarray(want)).max() > 1e-2


@pytest.mark.parametrize("size", [4, 5])
def test_transposed_convolution(size):
    rng = np.random.default_rng(size)
    x, w, b = normal(rng, 2, size, size, 4), normal(rng, 3, 3, 4, 6, scale=0.3), normal(rng, 6)
    cotangent = normal(rng, 2, 2 * size, 2 * size, 6)
    out, (dx, dw) = jax_vjp(
        lambda x, w: layers.conv_transpose2x({"kernel": w, "bias": b}, x), cotangent, x, w
    )
    deconv = torch_ref.ConvTranspose2dSame(4, 6, 3, stride=2)
    deconv.weight.data = tensor(w.transpose(2, 3, 0, 1))  # [I, O, 3, 3], no flip
    deconv.bias.data = tensor(b)
    xt = to_nchw(x)
    yt = deconv(xt)
    torch_backward(yt, cotangent)
    assert yt.shape[-2:] == (2 * size, 2 * size)
    np.testing.assert_allclose(out, to_nhwc(yt), atol=1e-5)
    assert_close_relative(dx, to_nhwc(xt.grad), 1e-5, "dx")
    assert_close_relative(dw, deconv.weight.grad.numpy().transpose(2, 3, 0, 1), 1e-5, "dw")


@pytest.mark.parametrize("eps", [1e-5, 1e-12])
def test_layer_norm(eps):
    rng = np.random.default_rng(2)
    x = 3.0 + normal(rng, 2, 6, 5, 4, scale=2.0)
    scale, bias = normal(rng, 4), normal(rng, 4)
    cotangent = normal(rng, *x.shape)
    out, (dx, dscale, dbias) = jax_vjp(
        lambda x, s, b: layers.layer_norm({"scale": s, "bias": b}, x, eps),
        cotangent,
        x,
        scale,
        bias,
    )
    norm = torch_ref.LayerNorm2d(4, eps)
    norm.weight.data, norm.bias.data = tensor(scale), tensor(bias)
    xt = to_nchw(x)
    yt = norm(xt)
    torch_backward(yt, cotangent)
    np.testing.assert_allclose(out, to_nhwc(yt), atol=1e-5)
    assert_close_relative(dx, to_nhwc(xt.grad), 1e-4, "dx")
    assert_close_relative(dscale, norm.weight.grad.numpy(), 1e-5, "dscale")
    assert_close_relative(dbias, norm.bias.grad.numpy(), 1e-5, "dbias")


def test_conv_lstm_cell_two_steps():
    rng = np.random.default_rng(3)
    gates = {"kernel": normal(rng, 5, 5, 7, 16, scale=0.2), "bias": normal(rng, 16)}
    params = {"gates": gates, "norm": {"scale": normal(rng, 4), "bias": normal(rng, 4)}}
    cell = torch_ref.ConvLSTMCell(3, 4, eps=1e-5)
    cell.gates.weight.data, cell.gates.bias.data = oihw(gates["kernel"]), tensor(gates["bias"])
    cell.norm.weight.data = tensor(params["norm"]["scale"])
    cell.norm.bias.data = tensor(params["norm"]["bias"])
    state, torch_state = layers.conv_lstm_zero_state(2, 8, 8, 4), None
    for _ in range(2):
        x = normal(rng, 2, 8, 8, 3)
        out, state = layers.conv_lstm(params, x, state, 1e-5)
        torch_out, torch_state = cell(to_nchw(x), torch_state)
        np.testing.assert_allclose(out, to_nhwc(torch_out), atol=1e-5)
        for got, want in zip(state, torch_state, strict=True):  # c and the un-normalised h
            np.testing.assert_allclose(got, to_nhwc(want), atol=1e-5)


def test_cbam():
    rng = np.random.default_rng(4)
    params = {
        "channel_mlp1": {"kernel": normal(rng, 16, 4), "bias": normal(rng, 4)},
        "channel_mlp2": {"kernel": normal(rng, 4, 16), "bias": normal(rng, 16)},
        "spatial": {"kernel": normal(rng, 7, 7, 2, 1, scale=0.3), "bias": normal(rng, 1)},
    }
    x, cotangent = normal(rng, 2, 6, 6, 16), normal(rng, 2, 6, 6, 16)
    out, (dparams, dx) = jax_vjp(layers.cbam, cotangent, params, x)
    module = torch_ref.CBAM(16, reduction=4)
    mlp = module.channel_gate.mlp
    for layer, name in ((mlp[0], "channel_mlp1"), (mlp[2], "channel_mlp2")):
        layer.weight.data, layer.bias.data = (
            tensor(params[name]["kernel"].T),
            tensor(params[name]["bias"]),
        )
    spatial = module.spatial_gate.conv
    spatial.weight.data, spatial.bias.data = (
        oihw(params["spatial"]["kernel"]),
        tensor(params["spatial"]["bias"]),
    )
    xt = to_nchw(x)
    yt = module(xt)
    torch_backward(yt, cotangent)
    np.testing.assert_allclose(out, to_nhwc(yt), atol=1e-5)
    assert_close_relative(dx, to_nhwc(xt.grad), 1e-4, "dx")
    assert_close_relative(dparams["channel_mlp1"]["kernel"], mlp[0].weight.grad.numpy().T, 1e-4)
    assert_close_relative(
        dparams["spatial"]["kernel"], spatial.weight.grad.numpy().transpose(2, 3, 1, 0), 1e-4
    )


def test_cdna_kernels_from_the_dense_layer_and_advection():
    """flatten(NHWC) @ kernel -> [B, k, k, N] in JAX equals flatten(NCHW) -> Linear -> [B, N, k, k]
    with the converted weights; the kernels then transform the frame alike."""
    rng = np.random.default_rng(5)
    side, channels, k, n = 4, 8, 5, 10
    latent = np.maximum(normal(rng, 2, side, side, channels), 0)
    dense = {
        "kernel": normal(rng, side * side * channels, k * k * n),
        "bias": normal(rng, k * k * n),
    }
    frames = rng.random((2, 12, 12, 3), np.float32)
    raw = layers.dense(dense, jnp.asarray(latent.reshape(2, -1))).reshape(2, k, k, n)
    kernels = cdna.normalize_kernels(raw)
    linear = torch.nn.Linear(side * side * channels, k * k * n)
    linear.weight.data = tensor(convert.cdna_kernel_to_torch(dense["kernel"], side, k, n))
    linear.bias.data = tensor(convert.cdna_bias_to_torch(dense["bias"], side, k, n))
    torch_raw = linear(to_nchw(latent).flatten(1)).view(2, n, k, k)
    torch_kernels = torch_ref.normalize_kernels(torch_raw)
    np.testing.assert_allclose(
        kernels, torch_kernels.detach().numpy().transpose(0, 2, 3, 1), atol=1e-6
    )

    torch_out = torch_ref.cdna_transform(to_nchw(frames), torch_kernels)  # [B, N, C, H, W]
    want = torch_out.detach().numpy().transpose(0, 1, 3, 4, 2)
    np.testing.assert_allclose(cdna.apply_kernels_shifted(frames, kernels), want, atol=1e-5)
    np.testing.assert_allclose(cdna.apply_kernels(frames, kernels), want, atol=1e-5)


def test_masks_and_composite():
    rng = np.random.default_rng(6)
    logits = {"kernel": normal(rng, 1, 1, 8, 11), "bias": normal(rng, 11)}
    features, previous = normal(rng, 2, 6, 6, 8), rng.random((2, 6, 6, 3), np.float32)
    transformed = rng.random((2, 10, 6, 6, 3), np.float32)
    masks = jax.nn.softmax(layers.conv(logits, features), axis=-1)
    out = cdna.composite(previous, transformed, masks)
    conv = torch.nn.Conv2d(8, 11, 1)
    conv.weight.data, conv.bias.data = oihw(logits["kernel"]), tensor(logits["bias"])
    torch_masks = torch.softmax(conv(to_nchw(features)), dim=1)
    torch_transformed = tensor(transformed.transpose(0, 1, 4, 2, 3))
    torch_out = torch_ref.composite(to_nchw(previous), torch_transformed, torch_masks)
    np.testing.assert_allclose(masks, to_nhwc(torch_masks), atol=1e-6)
    np.testing.assert_allclose(out, to_nhwc(torch_out), atol=1e-6)


# --------------------------------------------------------------------------------------------
# Full rollouts


class Case(NamedTuple):
    target: str
    condition: str
    use_action: bool
    fusion: str
    context: int = 4
    count: int | None = None  # None: context teacher forcing; n: Finn's scheduled sampling
    occluded: bool = False
    check: str = "outputs"  # "outputs" (op by op) or "jit" (compiled outputs and gradients)
    fields: tuple = ()  # other model fields

    def config(self):
        return tiny(
            context_frames=self.context,
            target=self.target,
            condition=self.condition,
            use_action=self.use_action,
            fusion=self.fusion,
            **dict(self.fields),
        )


# Every (target, condition, use_action) once, every fusion with and without a condition and an
# action; the other settings spread over the cases. Compiling a JAX gradient (10-40 s on 2 cores)
# is most of this file's time, so two cases compile outputs and gradients: the paper's model
# (it also trains below) and the smallest one, with scheduled sampling. The others compare
# outputs, run op by op. VTJAX_FULL_PARITY=1 compiles outputs and gradients for every case and
# for the other 16 of the product.
CASES = [
    Case("vision", "tactile", True, "convlstm_cbam", check="jit"),
    Case(
        "tactile",
        "vision",
        False,
        "conv",
        1,
        occluded=True,
        fields=(("layer_norm_epsilon", 1e-12),),
    ),
    Case("vision", "none", True, "concat", 4, 1, check="jit", fields=(("action_offset", 0),)),
    Case("tactile", "none", False, "convlstm_cbam", 4, 1, fields=(("fusion_lstm_layers", 2),)),
    Case("vision", "tactile", False, "concat"),
    Case("vision", "none", False, "conv", 1, 1, occluded=True),
    Case("tactile", "vision", True, "conv", 4, 1),
    Case("tactile", "none", True, "convlstm_cbam", 1),
    # the options for using the condition sense (docs/model.md, section 8)
    Case(
        "vision",
        "tactile",
        True,
        "convlstm_cbam",
        fields=(
            ("condition_next", True),
            ("condition_change", True),
            ("condition_range", True),
            ("condition_pool", True),
            ("condition_imprint", True),
            ("condition_skip", True),
            ("cbam_min_hidden", 4),
        ),
    ),
    Case(
        "tactile",
        "vision",
        False,
        "conv",
        1,
        occluded=True,
        fields=(("condition_next", True), ("generated_image", True)),
    ),
]
# The rest of the full product, collected only when asked for (VTJAX_FULL_PARITY=1).
REST = [
    Case(*combination, check="jit")
    for combination in itertools.product(
        config_lib.MODALITIES, config_lib.CONDITIONS, (True, False), config_lib.FUSIONS
    )
    if FULL and combination[0] != combination[1] and combination not in {c[:4] for c in CASES}
]


def case_id(case: Case) -> str:
    action = "action" if case.use_action else "no_action"
    return f"{case.target}-{case.condition}-{action}-{case.fusion}"


@functools.partial(jax.jit, static_argnames=("config", "context_frames"))
def jit_rollout_and_grads(params, config, batch, context_frames, count, key):
    """((MSE, predictions `[B, T-1, H, W, 3]`), d MSE / d params) of one window."""

    def objective(p):
        predictions = model.rollout(
            p, config, batch, context_frames=context_frames, ground_truth_count=count, key=key
        )
        target = batch[config.model.target][:, 1:]
        return jnp.mean(jnp.square(predictions - target)), predictions

    return jax.value_and_grad(objective, has_aux=True)(params)


def torch_rollout(net, config, batch, context_frames, mask):
    """(MSE, predictions `[B, T-1, H, W, 3]`) of `torch_ref`."""
    torch_batch = torch_ref.to_torch_batch(batch)
    predictions = torch_ref.rollout(
        net, torch_batch, config, context_frames=context_frames, ground_truth_mask=mask
    )
    targets = torch_batch[config.model.target][:, 1:]
    value = (predictions - targets).square().mean()
    return value, predictions.detach().numpy().transpose(0, 1, 3, 4, 2)


def occlude(batch):
    """The vision input with a box of zeros, as the data pipeline's occlusion does."""
    vision_input = batch["vision"].copy()
    vision_input[:, :, 8:20, 10:24] = 0
    return {**batch, "vision_input": vision_input}


def leaf(tree, path):
    return functools.reduce(lambda node, key: node[key.key], path, tree)


@pytest.mark.parametrize(
    "case",
    [*CASES, *REST],
    ids=case_id,
)
def test_rollout_outputs_and_gradients(case):
    config = case.config()
    net, params = random_weights(config, 1)
    batch = occlude(make_batch()) if case.occluded else make_batch()
    count = None if case.count is None else jnp.int32(case.count)
    mask = None
    if count is not None:
        mask = torch.tensor(np.asarray(ground_truth_mask(T - 1, B, case.context, count, KEY)))
    torch_value, torch_predictions = torch_rollout(net, config, batch, case.context, mask)

    if case.check == "outputs" and not FULL:
        with jax.disable_jit():  # op by op: each small op compiles once for all cases
            predictions = model.rollout(
                params,
                config,
                batch,
                context_frames=case.context,
                ground_truth_count=count,
                key=KEY,
            )
        np.testing.assert_allclose(predictions, torch_predictions, atol=1e-5)
        return
    (value, predictions), grads = jit_rollout_and_grads(
        params, config, batch, case.context, count, KEY
    )
    np.testing.assert_allclose(predictions, torch_predictions, atol=1e-5)
    np.testing.assert_allclose(value, torch_value.item(), rtol=1e-5)
    torch_value.backward()
    torch_grads = convert.params_from_torch(
        {name: p.grad for name, p in net.named_parameters()}, config
    )
    for path, grad in jax.tree.leaves_with_path(grads):
        assert_close_relative(grad, leaf(torch_grads, path), 1e-4, jax.tree_util.keystr(path))


@pytest.mark.parametrize("region", ["moving", "box"])
def test_region_weighted_losses_agree(region):
    """`train.region_weight`'s loss in both frameworks, on a window where a square moves over a
    still background (the moving region is part of the frame) and with a per-frame box."""
    config = config_lib.replace(
        tiny(fusion="concat"),
        data={"occlude": region == "box"},
        train={"region_weight": 2.0, "loss_region": region, "loss_after_context": True},
    )
    net, params = random_weights(config, 2)
    batch = make_batch(4)
    vision = np.full_like(batch["vision"], 0.25)
    box = np.zeros(vision.shape[:-1] + (1,), np.float32)
    for t in range(T):
        vision[:, t, 6:12, t : t + 6] = 0.9
        box[:, t, 4 + t // 2 : 26, 3:20] = 1.0
    batch = occlude({**batch, "vision": vision, "occlusion_mask": box})
    with jax.disable_jit():
        value = model.loss(params, config, batch, context_frames=4)
    torch_value = torch_ref.loss(net, torch_ref.to_torch_batch(batch), config, context_frames=4)
    np.testing.assert_allclose(value, torch_value.item(), rtol=1e-5)


def test_contact_head_losses_and_gradients_agree():
    """`model.contact_head` in both frameworks: the key map fits it, and the loss (MSE plus the
    weighted contact cross-entropy and squared indentation) and the head's gradients agree."""
    config = config_lib.replace(
        tiny(fusion="concat", contact_head=True), train={"contact_weight": 0.5}
    )
    net, params = random_weights(config, 3)
    shapes = {key: tuple(value.shape) for key, value in net.state_dict().items()}
    assert shapes == convert.expected_torch_shapes(config)
    rng = np.random.default_rng(6)
    contact = (rng.random((B, T)) < 0.5).astype(np.float32)
    state = np.stack([contact, rng.random((B, T)).astype(np.float32)], axis=-1)
    batch = {**make_batch(5), "contact_state": state}
    with jax.disable_jit():
        value, grads = jax.value_and_grad(model.loss)(params, config, batch, context_frames=4)
    torch_value = torch_ref.loss(net, torch_ref.to_torch_batch(batch), config, context_frames=4)
    np.testing.assert_allclose(value, torch_value.item(), rtol=1e-5)
    torch_value.backward()
    torch_grads = convert.params_from_torch(
        {name: p.grad for name, p in net.named_parameters()}, config
    )
    for name in ("kernel", "bias"):
        assert_close_relative(
            grads["contact_head"][name], torch_grads["contact_head"][name], 1e-4, name
        )


# --------------------------------------------------------------------------------------------
# Training


@jax.jit
def adam_update(params, opt_state, grads):
    updates, opt_state = optax.adam(1e-3).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


@pytest.fixture(scope="module")
def twenty_steps():
    """20 Adam steps (lr 1e-3) of both frameworks on one fixed batch from the same weights.

    The paper's model of CASES[0], so the JAX gradient compiled there serves here too. Returns
    the losses of each framework, the initial parameters, JAX's first gradient and both
    parameter sets after step 1 (as JAX pytrees).
    """
    config = CASES[0].config()
    batch = make_batch(3)
    net, params = random_weights(config, 4)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    torch_batch = torch_ref.to_torch_batch(batch)
    opt_state = optax.adam(1e-3).init(params)
    run = {"jax_losses": [], "torch_losses": [], "initial": params}
    for step in range(20):
        (value, _), grads = jit_rollout_and_grads(params, config, batch, 4, None, KEY)
        params, opt_state = adam_update(params, opt_state, grads)
        optimizer.zero_grad()
        torch_value = torch_ref.loss(net, torch_batch, config, context_frames=4)
        torch_value.backward()
        optimizer.step()
        run["jax_losses"].append(float(value))
        run["torch_losses"].append(torch_value.item())
        if step == 0:
            run["jax_first_grads"] = grads
            run["jax_after_one"] = params
            run["torch_after_one"] = convert.params_from_torch(net.state_dict(), config)
    return run


def test_one_adam_step_gives_the_same_parameters(twenty_steps):
    """Adam's first step is lr g / (|g| + eps), so where |g| is near eps a gradient difference
    within the parity tolerance (1e-4 of the tensor's largest entry) moves the step by up to
    lr eps d / (|g| - d + eps)^2: each entry may differ by that bound (from JAX's gradient)
    plus 1 % of the learning rate."""
    lr, eps = 1e-3, 1e-8
    moved = 0.0
    for path, value in jax.tree.leaves_with_path(twenty_steps["jax_after_one"]):
        g = np.abs(np.asarray(leaf(twenty_steps["jax_first_grads"], path)))
        d = 1e-4 * g.max()
        sensitivity = np.where(g > d, lr * eps * d / (np.maximum(g - d, 0) + eps) ** 2, 2 * lr)
        allowed = 1e-5 + np.minimum(sensitivity, 2 * lr)
        difference = np.abs(value - leaf(twenty_steps["torch_after_one"], path))
        worst = np.argmax(difference - allowed)
        assert np.all(difference <= allowed), (
            jax.tree_util.keystr(path),
            difference.flat[worst],
            g.flat[worst],
        )
        moved = max(moved, float(np.abs(value - leaf(twenty_steps["initial"], path)).max()))
    assert moved > 0.9e-3  # the step of size lr was taken


def test_twenty_training_steps_give_the_same_losses(twenty_steps):
    jax_losses, torch_losses = twenty_steps["jax_losses"], twenty_steps["torch_losses"]
    np.testing.assert_allclose(jax_losses, torch_losses, rtol=1e-4)
    assert jax_losses[-1] < 0.9 * jax_losses[0]  # it learns, so agreeing is not trivial


# --------------------------------------------------------------------------------------------
# Conversion


def all_configs():
    return [case.config() for case in CASES + REST]


def test_the_key_map_fits_every_ablation():
    for config in all_configs():
        net = torch_ref.Predictor(config)
        shapes = {key: tuple(value.shape) for key, value in net.state_dict().items()}
        assert shapes == convert.expected_torch_shapes(config), config.model


@pytest.mark.parametrize("case", CASES[:4], ids=case_id)
def test_both_directions_round_trip_exactly(case):
    config = case.config()
    params = random_jax_params(config, 5)
    back = convert.params_from_torch(convert.params_to_torch(params, config), config)
    assert jax.tree.structure(back) == jax.tree.structure(params)
    for path, value in jax.tree.leaves_with_path(params):
        np.testing.assert_array_equal(leaf(back, path), value)

    state_dict = torch_ref.Predictor(config).state_dict()  # torch's own initialisation
    again = convert.params_to_torch(convert.params_from_torch(state_dict, config), config)
    assert list(again) == list(state_dict)
    for key, value in state_dict.items():
        assert torch.equal(again[key], value), key


def test_params_from_torch_names_every_bad_key():
    config = CASES[0].config()
    state_dict = torch_ref.Predictor(config).state_dict()
    del state_dict["mask_decoder.masks.bias"]
    state_dict["fusion.lstms.1.gates.weight"] = torch.zeros(3)
    state_dict["cdna_fc.weight"] = state_dict["cdna_fc.weight"].T
    with pytest.raises(convert.KeyMismatchError) as caught:
        convert.params_from_torch(state_dict, config)
    error = caught.value
    assert error.missing == ["mask_decoder.masks.bias"]
    assert error.unexpected == ["fusion.lstms.1.gates.weight"]
    assert error.wrong_shape == [("cdna_fc.weight", (128, 250), (250, 128))]
    for text in ("missing: mask_decoder.masks.bias", "unexpected: fusion.lstms.1.gates.weight"):
        assert text in str(error)
    assert "wrong shape: cdna_fc.weight is (128, 250), expected (250, 128)" in str(error)


def test_a_checkpoint_of_another_ablation_or_a_wrapped_model_is_refused_by_name():
    with_condition, without = CASES[0].config(), Case("vision", "none", True, "concat").config()
    with pytest.raises(convert.KeyMismatchError) as caught:
        convert.params_from_torch(torch_ref.Predictor(without).state_dict(), with_condition)
    assert "missing: condition_encoder.lstm1.gates.weight" in str(caught.value)
    assert "unexpected" not in str(caught.value)  # the concat fusion just lacks modules

    wrapped = {f"module.{k}": v for k, v in torch_ref.Predictor(without).state_dict().items()}
    with pytest.raises(convert.KeyMismatchError, match="unwrap the DataParallel"):
        convert.params_from_torch(wrapped, without)


def test_params_to_torch_names_every_bad_parameter():
    config = CASES[0].config()
    params = random_jax_params(config)
    params["bottleneck"]["kernel"] = params["bottleneck"]["kernel"][..., :3]
    del params["fusion"]["cbam"]["spatial"]["bias"]
    params["target_encoder"]["enc0"]["bias"] = jnp.zeros(4)
    with pytest.raises(convert.KeyMismatchError) as caught:
        convert.params_to_torch(params, config)
    error = caught.value
    assert error.missing == ["fusion/cbam/spatial/bias"]
    assert error.unexpected == ["target_encoder/enc0/bias"]
    assert [key for key, _, _ in error.wrong_shape] == ["bottleneck/kernel"]


def test_cli_from_torch_makes_a_run_that_evaluate_scores_and_to_torch_gives_it_back(tmp_path):
    from _run_helpers import ROOT, load_cli, overrides

    sets = overrides(tmp_path / "synthetic")
    config = config_lib.load(ROOT / "configs" / "quickstart.json", sets)
    state_dict = torch_ref.Predictor(config).state_dict()
    torch.save(state_dict, tmp_path / "model.pt")  # a bare state_dict, as torch users save
    run, back = tmp_path / "run", tmp_path / "back.pt"
    set_args = [arg for text in sets for arg in ("--set", text)]
    command = ["from-torch", str(tmp_path / "model.pt"), "--config", "configs/quickstart"]
    assert convert.main([*command, "--workdir", str(run), *set_args]) == 0

    params, restored, meta, _ = restore.restore_best(run)
    assert restored == config and meta["step"] == 0
    for path, value in jax.tree.leaves_with_path(convert.params_from_torch(state_dict, config)):
        np.testing.assert_array_equal(leaf(params, path), value)
    assert load_cli("evaluate").main(["--workdir", str(run)]) == 0
    assert (run / "eval" / "metrics.json").is_file()

    assert convert.main(["to-torch", "--workdir", str(run), str(back)]) == 0
    checkpoint = torch.load(back, weights_only=True)
    assert checkpoint["config"] == config_lib.to_dict(config)
    assert checkpoint["action_stats"] == meta["action_stats"]
    for key, value in state_dict.items():
        assert torch.equal(checkpoint["state_dict"][key], value), key
    # and back again: the stored config and statistics make --config unnecessary
    assert convert.main(["from-torch", str(back), "--workdir", str(tmp_path / "again")]) == 0
    assert restore.restore_best(tmp_path / "again")[2]["action_stats"] == meta["action_stats"]
