"""The per-step predictor and the scanned rollout at tiny sizes (32 px, width 1/8)."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtjax import config as C
from vtjax import model
from vtjax.model import multistep, predictor

B, T, SIZE = 2, 6, 32


def tiny(**model_fields):
    return C.replace(
        C.Config(),
        data={"image_size": SIZE, "seq_len": T},
        model={"width": 0.125, **model_fields},
        train={"context_frames": 2},
    )


def make_batch(seed=0, batch=B, steps=T):
    rng = np.random.default_rng(seed)
    return {
        "vision": jnp.asarray(rng.random((batch, steps, SIZE, SIZE, 3)), jnp.float32),
        "tactile": jnp.asarray(rng.random((batch, steps, SIZE, SIZE, 3)), jnp.float32),
        "action": jnp.asarray(rng.standard_normal((batch, steps, 6)), jnp.float32),
    }


# One predictor step, and its vector-Jacobian product, each compiled once: the oracle below
# loops over them in Python (with the gradient of the whole unrolled loop compiled as one
# program instead, 48 s of compilation, the test took 56 s against 47 s).
jit_step = jax.jit(predictor.step, static_argnums=1)


@functools.partial(jax.jit, static_argnums=1)
def step_vjp(params, config, state, frame, condition, action, cotangents):
    """Cotangents of (params, state, frame) for `cotangents` of (prediction, next state)."""

    def step(p, s, x):
        prediction, next_state, _ = predictor.step(p, config, s, x, condition, action)
        return prediction, next_state

    return jax.vjp(step, params, state, frame)[1](cotangents)


def loop_loss_and_grad(params, config, batch, context_frames):
    """The rollout's oracle: a plain Python loop over time calling the per-step predictor, then
    backpropagation through time written out, from the last step back to the first. No scan,
    checkpointing or rollout code of the model. Returns (MSE, its gradient, predictions
    `[B, T-1, H, W, 3]`)."""
    target, condition = batch[config.model.target], config.model.condition
    state = predictor.zero_state(config, target.shape[0])
    inputs, predictions = [], []
    for t in range(target.shape[1] - 1):
        frame = target[:, t] if t < context_frames else predictions[-1]
        cond = None if condition == "none" else batch[condition][:, t]
        action = batch["action"][:, t + 1] if config.model.use_action else None
        inputs.append((state, frame, cond, action))
        prediction, state, _ = jit_step(params, config, state, frame, cond, action)
        predictions.append(prediction)
    error = jnp.stack(predictions, axis=1) - target[:, 1:]
    d_predictions = 2.0 * error / error.size  # d mean(error^2) / d prediction
    d_params = jax.tree.map(jnp.zeros_like, params)
    d_state = jax.tree.map(jnp.zeros_like, state)
    d_frame = jnp.zeros_like(predictions[0])  # reaches the previous prediction when it is fed back
    for t in reversed(range(len(predictions))):
        d_prediction = d_predictions[:, t] + (d_frame if t + 1 >= context_frames else 0.0)
        d_step, d_state, d_frame = step_vjp(params, config, *inputs[t], (d_prediction, d_state))
        d_params = jax.tree.map(jnp.add, d_params, d_step)
    return jnp.mean(jnp.square(error)), d_params, jnp.stack(predictions, axis=1)


@pytest.fixture(scope="module")
def default_setup():
    config = tiny()
    return config, model.init_params(config, jax.random.key(0)), make_batch()


@pytest.fixture(scope="module")
def short_setup(default_setup):
    """Two prediction steps, one fed the ground truth and one the model's own prediction
    (context 1): both paths of the scan, and the fewest steps an unrolled oracle or rollout
    (whose programs compile slowly) needs. The float32 gradient, unrolled and bfloat16 tests
    share its compiled programs."""
    config, params, _ = default_setup
    return config, params, make_batch(2, steps=3)


def test_scanned_rollout_equals_python_loop_outputs_and_gradients(short_setup):
    config, params, batch = short_setup
    want_value, want_grads, looped = loop_loss_and_grad(params, config, batch, 1)
    scanned = model.jit_rollout(params, config, batch, context_frames=1)
    np.testing.assert_allclose(scanned, looped, atol=1e-5)
    value, grads = model.loss_and_grad(params, config, batch, context_frames=1)
    np.testing.assert_allclose(value, want_value, rtol=1e-5)
    flat_got = jax.tree.leaves_with_path(grads)
    flat_want = dict(jax.tree.leaves_with_path(want_grads))
    for path, g in flat_got:
        w = flat_want[path]
        scale = float(jnp.max(jnp.abs(w))) + 1e-12
        assert float(jnp.max(jnp.abs(g - w))) <= 1e-5 * max(1.0, scale) + 1e-7, path


@functools.partial(jax.jit, static_argnums=1)
def rollout_mse_and_grad(params, config, batch):
    """(MSE of the rollout with context 1, (predictions, aux)), d MSE / d params: one program."""

    def mse(p):
        predictions, aux = model.rollout(p, config, batch, context_frames=1, return_aux=True)
        return jnp.mean(jnp.square(predictions - batch["vision"][:, 1:])), (predictions, aux)

    return jax.value_and_grad(mse, has_aux=True)(params)


def test_peeled_first_step_equals_the_scan_over_every_step(short_setup):
    """`model.peel_first_step` (step 0 from the None state, outside the scan) against the
    existing path, the scan over every step from `predictor.zero_state` (itself checked
    against the Python loop above): predictions, loss and gradients, and the first step's aux
    against one predictor step from the zero state."""
    config, params, batch = short_setup
    peeled = C.replace(config, model={"peel_first_step": True})
    (value, (predictions, aux)), grads = rollout_mse_and_grad(params, peeled, batch)
    np.testing.assert_allclose(
        predictions, model.jit_rollout(params, config, batch, context_frames=1), atol=1e-5
    )
    state = predictor.zero_state(config, batch["vision"].shape[0])
    _, _, want_aux = jit_step(
        params, config, state, batch["vision"][:, 0], batch["tactile"][:, 0], batch["action"][:, 1]
    )
    for name, want in want_aux.items():
        np.testing.assert_allclose(aux[name][:, 0], want, atol=1e-5, err_msg=name)
    want_value, want_grads = model.loss_and_grad(params, config, batch, context_frames=1)
    np.testing.assert_allclose(value, want_value, rtol=1e-6)
    flat_want = dict(jax.tree.leaves_with_path(want_grads))
    for path, g in jax.tree.leaves_with_path(grads):
        w = flat_want[path]
        scale = float(jnp.max(jnp.abs(w))) + 1e-12
        assert float(jnp.max(jnp.abs(g - w))) <= 1e-5 * max(1.0, scale) + 1e-7, path


def test_rollout_backward_recomputes_no_convolution_unless_remat(short_setup, monkeypatch):
    """The checkpointed scan body keeps its convolution outputs for the backward pass: its
    gradient program holds as many convolutions as that of the plain body (the gradients
    themselves are checked against the Python loop above); `model.remat` recomputes them."""
    config, params, batch = short_setup

    def convolutions(config):
        grad = jax.jit(jax.grad(model.loss), static_argnames=("config", "context_frames"))
        text = grad.lower(params, config, batch, context_frames=1).as_text()
        return text.count("stablehlo.convolution")

    saved = convolutions(config)
    recomputed = convolutions(C.replace(config, model={"remat": True}))
    monkeypatch.setattr(multistep, "checkpointed", lambda body, remat: body)
    plain = convolutions(config)
    assert saved == plain < recomputed, (saved, plain, recomputed)


def test_unrolled_rollout_equals_scanned(short_setup):
    config, params, batch = short_setup
    unrolled = C.replace(config, model={"unroll": True})
    np.testing.assert_allclose(
        model.jit_rollout(params, unrolled, batch, context_frames=1),
        model.jit_rollout(params, config, batch, context_frames=1),
        atol=1e-5,
    )


@pytest.mark.parametrize("context_frames", [1, 3])
def test_teacher_forcing_feeds_exactly_the_context_frames(default_setup, context_frames):
    config, params, batch = default_setup
    base = model.jit_rollout(params, config, batch, context_frames=context_frames)
    noise = jnp.asarray(np.random.default_rng(5).random(batch["vision"].shape[2:]), jnp.float32)
    for frame in range(T):
        perturbed = dict(batch, vision=batch["vision"].at[:, frame].add(noise))
        out = model.jit_rollout(params, config, perturbed, context_frames=context_frames)
        changed = np.abs(np.asarray(out - base)).max(axis=(0, 2, 3, 4)) > 1e-6
        if frame < context_frames:
            # a ground-truth input at step `frame` changes that prediction and all later ones
            assert not changed[:frame].any() and changed[frame:].all(), (frame, changed)
        else:
            assert not changed.any(), (frame, changed)


def test_condition_and_action_reach_the_prediction(default_setup):
    config, params, batch = default_setup
    base = model.jit_rollout(params, config, batch, context_frames=2)
    for key in ("tactile", "action"):
        other = dict(batch, **{key: batch[key][::-1]})
        out = model.jit_rollout(params, config, other, context_frames=2)
        assert float(jnp.max(jnp.abs(out - base))) > 1e-6, key


def test_vision_input_replaces_vision_as_input_only():
    config = tiny(target="tactile", condition="vision")
    params = model.init_params(config, jax.random.key(3))
    batch = make_batch(1)
    occluded = dict(batch, vision_input=batch["vision"] * 0)
    zeroed = dict(batch, vision=batch["vision"] * 0)
    np.testing.assert_allclose(
        model.jit_rollout(params, config, occluded, context_frames=2),
        model.jit_rollout(params, config, zeroed, context_frames=2),
        atol=1e-6,
    )


COMBINATIONS = [
    (target, condition, use_action, fusion)
    for target, condition, use_action, fusion in itertools.product(
        ("vision", "tactile"), ("none", "vision", "tactile"), (True, False), C.FUSIONS
    )
    if condition != target
]


@pytest.mark.parametrize("target,condition,use_action,fusion", COMBINATIONS)
def test_shapes_for_every_ablation(target, condition, use_action, fusion):
    config = tiny(target=target, condition=condition, use_action=use_action, fusion=fusion)
    params = model.init_params(config, jax.random.key(0))
    assert ("condition_encoder" in params) == (condition != "none")
    assert len([k for k in params["target_encoder"] if k.startswith("lstm")]) == 4
    out = jax.eval_shape(
        lambda p, b: model.rollout(p, config, b, context_frames=2, return_aux=True),
        params,
        make_batch(),
    )
    predictions, aux = out
    assert predictions.shape == (B, T - 1, SIZE, SIZE, 3)
    assert aux["masks"].shape == (B, T - 1, SIZE, SIZE, 11)
    assert aux["kernels"].shape == (B, T - 1, 5, 5, 10)
    assert aux["latent"].shape == (B, T - 1, SIZE // 8, SIZE // 8, 8)
    if fusion == "convlstm_cbam":  # CBAM over the 128w fusion channels
        assert aux["channel_attention"].shape == (B, T - 1, 16)
        assert aux["spatial_attention"].shape == (B, T - 1, SIZE // 8, SIZE // 8, 1)
    else:
        assert "channel_attention" not in aux and "spatial_attention" not in aux


def test_paper_model_parameter_names_and_sizes():
    config = C.replace(C.Config(), data={"image_size": 256})
    shapes = jax.eval_shape(lambda k: model.init_params(config, k), jax.random.key(0))
    names = model.param_shapes(shapes)
    assert names["target_encoder/lstm1/gates/kernel"] == (5, 5, 64, 128)
    assert names["condition_encoder/lstm2/gates/kernel"] == (5, 5, 96, 256)
    assert names["fusion/lstm1/gates/kernel"] == (5, 5, 256, 512)
    # CDNA dense layer: flatten of the 32 x 32 x 64 bottleneck to 10 kernels of 5 x 5
    assert names["cdna_kernels/kernel"] == (32 * 32 * 64, 250)
    assert names["mask_decoder/logits/kernel"] == (1, 1, 64, 11)
    assert "bias" not in shapes["target_encoder"]["enc0"]  # conv followed by LayerNorm


def test_masks_sum_to_one_and_kernels_normalised(default_setup):
    config, params, batch = default_setup
    _, aux = model.jit_rollout(params, config, batch, context_frames=2, return_aux=True)
    np.testing.assert_allclose(np.asarray(aux["masks"]).sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(aux["kernels"]).sum((2, 3)), 1.0, atol=1e-5)
    assert float(aux["kernels"].min()) >= 0


def test_finn_schedule_counts_follow_the_published_curve():
    counts = [int(model.finn_ground_truth_count(s, 32, 900.0)) for s in (0, 5000, 6000, 9851)]
    want = [round(32 * 900 / (900 + np.exp(s / 900))) for s in (0, 5000, 6000, 9851)]
    assert counts == want
    assert counts[0] == 32 and counts[-1] == 0


def test_scheduled_sampling_exact_count_and_no_retrace(default_setup):
    from vtjax.model.multistep import ground_truth_mask

    mask = np.asarray(ground_truth_mask(5, 8, 2, jnp.int32(3), jax.random.key(0)))
    assert mask[:2].all()
    assert (mask[2:].sum(axis=1) == 3).all()
    assert len({tuple(row) for row in mask[2:]}) > 1  # a fresh subset per step

    config, params, batch = default_setup
    fn = jax.jit(model.loss, static_argnames=("config", "context_frames"))
    values = [
        fn(
            params,
            config,
            batch,
            context_frames=2,
            ground_truth_count=jnp.int32(n),
            key=jax.random.key(n),
        )
        for n in (0, 1, 2)
    ]
    assert fn._cache_size() == 1
    assert len({float(v) for v in values}) > 1


# Mixed precision: measured at this size on a 5-step rollout, the bf16 rollout differs from
# float32 by at most ~2e-3 (mean ~3e-4) on [0, 1] pixels and the gradient by ~3.5e-2 relative
# (global norm); the tolerances below leave a factor of about 3 (the 2 steps tested drift less).
BF16_ROLLOUT_ATOL = 1e-2
BF16_GRAD_RTOL = 0.1


def test_bfloat16_rollout_and_gradients_are_close_to_float32(short_setup):
    config, params, batch = short_setup
    mixed = C.replace(config, model={"compute_dtype": "bfloat16"})
    want = model.jit_rollout(params, config, batch, context_frames=1)
    got = model.jit_rollout(params, mixed, batch, context_frames=1)
    assert got.dtype == jnp.float32
    difference = float(jnp.max(jnp.abs(got - want)))
    assert 0 < difference < BF16_ROLLOUT_ATOL  # bf16 is really used, and close
    hlo = model.jit_rollout.lower(params, mixed, batch, context_frames=1).as_text()
    assert "convolution" in hlo and "bf16" in hlo

    value, grads = model.loss_and_grad(params, config, batch, context_frames=1)
    mixed_value, mixed_grads = model.loss_and_grad(params, mixed, batch, context_frames=1)
    np.testing.assert_allclose(mixed_value, value, rtol=1e-2)
    assert {leaf.dtype for leaf in jax.tree.leaves(mixed_grads)} == {jnp.dtype(jnp.float32)}
    flat, flat_mixed = jax.tree.leaves(grads), jax.tree.leaves(mixed_grads)
    error = sum(float(jnp.sum(jnp.square(a - b))) for a, b in zip(flat, flat_mixed, strict=True))
    norm = sum(float(jnp.sum(jnp.square(a))) for a in flat)
    assert (error / norm) ** 0.5 < BF16_GRAD_RTOL


def test_bfloat16_training_lowers_the_loss(short_setup):
    import optax

    config, params, batch = short_setup
    mixed = C.replace(config, model={"compute_dtype": "bfloat16"})
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    losses = []
    for _ in range(6):
        value, grads = model.loss_and_grad(params, mixed, batch, context_frames=1)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        losses.append(float(value))
    assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype(jnp.float32)}
    assert all(b < a for a, b in itertools.pairwise(losses)), losses  # every step lowers it
    assert losses[-1] < 0.97 * losses[0], losses


# --------------------------------------------------------------------------------------------
# Options for using the condition sense (docs/model.md, section 8)


def moving_square_batch(steps=4, seed=7):
    """Vision frames of a grey background with a bright 4 x 4 square moving 3 px per frame,
    so only part of each window moves; random tactile frames and actions."""
    batch = make_batch(seed, steps=steps)
    vision = np.full((B, steps, SIZE, SIZE, 3), 0.5, np.float32)
    for b, t in itertools.product(range(B), range(steps)):
        y, x = 4 + 5 * b, 2 + 3 * t
        vision[b, t, y : y + 4, x : x + 4] = 1.0
    return dict(batch, vision=jnp.asarray(vision))


@pytest.mark.parametrize("region", ["moving", "box"])
def test_region_weighted_loss_equals_the_weighted_mse_by_hand(region):
    """The loss with `train.region_weight` is, per predicted frame, sum(w e^2) / sum(w) over
    pixels and channels with w = 1 + weight on the region; then the mean over windows and the
    scored steps. The box case also scores only frames after the context."""
    steps, weight, context = 4, 3.0, 2
    batch = moving_square_batch(steps)
    box = np.zeros((B, steps, SIZE, SIZE, 1), np.float32)
    for t in range(steps):
        box[:, t, 10 + t : 20, 8 : 24 - t] = 1.0  # a box that changes per frame
    batch["occlusion_mask"] = jnp.asarray(box)
    config = C.replace(
        tiny(),
        data={"seq_len": steps, "occlude": region == "box"},
        train={
            "region_weight": weight,
            "loss_region": region,
            "loss_after_context": region == "box",
        },
    )
    params = model.init_params(config, jax.random.key(1))
    plain = C.replace(config, train={"region_weight": 0.0})
    with jax.disable_jit():  # op by op: three compilations of the rollout would cost more
        predictions = np.asarray(model.rollout(params, config, batch, context_frames=context))
        value = model.loss(params, config, batch, context_frames=context)
        plain_value = model.loss(params, plain, batch, context_frames=context)

    target = np.asarray(batch["vision"])
    if region == "moving":  # the evaluation's definition, written out in numpy
        moving = np.any(np.abs(target - target[:, :1]) > 8 / 255, axis=(1, 4))  # [B, H, W]
        assert 0 < moving.mean() < 0.2  # a part of the frame: the weights are not uniform
        area = np.repeat(moving[:, None], steps - 1, axis=1)
    else:
        area = box[:, 1:, ..., 0] > 0
    first = context - 1 if region == "box" else 0
    frame_losses = []
    for b, t in itertools.product(range(B), range(first, steps - 1)):
        w = np.where(area[b, t], 1.0 + weight, 1.0)[..., None] * np.ones(3)
        e2 = (predictions[b, t] - target[b, t + 1]) ** 2
        frame_losses.append((w * e2).sum() / w.sum())
    np.testing.assert_allclose(value, np.mean(frame_losses), rtol=1e-5)
    unweighted = np.mean((predictions[:, first:] - target[:, 1 + first :]) ** 2)
    np.testing.assert_allclose(plain_value, unweighted, rtol=1e-5)
    assert abs(float(value) - unweighted) > 1e-3 * unweighted  # the weight changed the loss


def test_the_train_batch_keeps_the_box_only_for_a_box_weighted_loss():
    from vtjax.run import train_step

    batch = {**make_batch(), "occlusion_mask": np.zeros((B, T, SIZE, SIZE, 1), np.float32)}
    base = C.replace(tiny(), data={"occlude": True})
    box = C.replace(base, train={"region_weight": 1.0, "loss_region": "box"})
    assert "occlusion_mask" in train_step.train_batch(box, batch)
    for config in (base, C.replace(base, train={"region_weight": 1.0})):
        assert "occlusion_mask" not in train_step.train_batch(config, batch)


@pytest.mark.parametrize("condition_next", [False, True])
def test_condition_change_feeds_each_frames_change_since_the_windows_first(condition_next):
    """`multistep.condition_steps` against the channels built by hand in numpy: step t reads
    frame t (and t + 1), then the same frames minus frame 0."""
    condition = np.random.default_rng(9).random((B, T, 4, 4, 3)).astype(np.float32)
    config = tiny(condition_next=condition_next, condition_change=True)
    got = np.asarray(multistep.condition_steps(config, jnp.asarray(condition)))
    for t in range(T - 1):
        fed = [condition[:, t]] + ([condition[:, t + 1]] if condition_next else [])
        want = np.concatenate(fed + [frame - condition[:, 0] for frame in fed], axis=-1)
        np.testing.assert_allclose(got[:, t], want, atol=1e-7, err_msg=f"step {t}")


@pytest.mark.parametrize("condition_next", [False, True])
def test_condition_range_holds_each_pixels_range_so_far(condition_next):
    """`model.condition_range` against a direct loop: after the frames, step t reads each
    pixel's max minus min over condition frames 0..t (0..t+1 with `condition_next`), so a
    pulse that ends stays in the range at every later step."""
    condition = np.zeros((B, T, 4, 4, 3), np.float32)
    condition[:, 1, 2, 1] = 0.5  # an imprint on frame 1 only, then the gel is blank again
    condition += np.random.default_rng(10).random(condition.shape).astype(np.float32) * 0.01
    config = tiny(condition_next=condition_next, condition_range=True)
    got = np.asarray(multistep.condition_steps(config, jnp.asarray(condition)))
    assert got.shape[-1] == predictor.condition_channels(config.model)
    for t in range(T - 1):
        newest = t + condition_next
        want = np.zeros((B, 4, 4, 3), np.float32)
        for b, y, x, c in np.ndindex(want.shape):
            values = [condition[b, s, y, x, c] for s in range(newest + 1)]
            want[b, y, x, c] = max(values) - min(values)
        np.testing.assert_allclose(got[:, t, ..., -3:], want, atol=1e-7, err_msg=f"step {t}")
        held = got[:, t, 2, 1, -3:]
        assert np.all(held > 0.45) if newest >= 1 else np.all(held < 0.02), f"step {t}"


@pytest.mark.parametrize("condition_next", [False, True])
def test_imprint_steps_are_the_rms_from_the_reference_now_and_deepest_so_far(condition_next):
    """`model.condition_imprint` against a direct loop: step t reads the newest fed frame's
    (t, or t + 1 with `condition_next`) root-mean-square difference from the trial's reference
    over pixels and channels, in units of 0.02, and the largest of those over frames
    0..newest, so an imprint that ends is still held at every later step."""
    rng = np.random.default_rng(11)
    reference = rng.random((B, 4, 4, 3)).astype(np.float32)
    condition = np.repeat(reference[:, None], T, axis=1)
    condition[:, 1, 1:3, 1:3] += 0.3  # an imprint on frame 1 only
    condition[:, 2, 1:3, 1:3] += 0.1  # a shallower one on frame 2
    condition += rng.normal(0, 0.005, condition.shape).astype(np.float32)
    config = tiny(condition_next=condition_next, condition_imprint=True)
    got = np.asarray(multistep.imprint_steps(config, jnp.asarray(condition), reference))
    assert got.shape == (B, T - 1, 2)
    for b, t in np.ndindex(B, T - 1):
        depths = []
        for s in range(t + condition_next + 1):
            squares = [
                (condition[b, s, y, x, c] - reference[b, y, x, c]) ** 2
                for y, x, c in np.ndindex(4, 4, 3)
            ]
            depths.append(np.sqrt(sum(squares) / len(squares)) / 0.02)
        np.testing.assert_allclose(got[b, t], [depths[-1], max(depths)], rtol=1e-5)
    # the imprint of frame 1 (RMS 0.3 over a quarter of the pixels: 7.5 units) is held
    held = got[:, 1 - condition_next :, 1]
    np.testing.assert_allclose(held, 7.5, rtol=0.05)


def test_condition_imprint_reads_the_reference_and_reaches_the_prediction():
    """The imprint joins the bottleneck's input (2 more input channels), so the prediction
    depends on the tactile reference with `model.condition_imprint` and not without it (the
    frames themselves unchanged)."""
    batch = make_batch(7, steps=3)
    reference = jnp.asarray(np.random.default_rng(8).random((B, SIZE, SIZE, 3)), jnp.float32)
    changed = {}
    for imprint in (False, True):
        config = tiny(condition_imprint=imprint)
        params = model.init_params(config, jax.random.key(9))
        inputs = predictor.fused_channels(config.model) + 6 + (2 if imprint else 0)
        assert params["bottleneck"]["kernel"].shape[2] == inputs
        with jax.disable_jit():
            outs = [
                model.rollout(params, config, {**batch, "tactile_ref": r}, context_frames=1)
                for r in (reference, 1.0 - reference)
            ]
        changed[imprint] = float(jnp.abs(outs[0] - outs[1]).max())
    assert changed[False] == 0.0
    assert changed[True] > 1e-6


@pytest.mark.parametrize("condition_next", [False, True])
def test_condition_next_feeds_the_predicted_steps_condition_frame(condition_next):
    """With `model.condition_next` the prediction of step t (frame t + 1) depends on the
    condition frames 0..t+1, without it on 0..t: perturbing condition frame k changes the
    predictions of steps >= k - 1, or >= k, and no earlier one (frame T-1 included)."""
    steps = 4
    config = tiny(condition_next=condition_next)
    params = model.init_params(config, jax.random.key(2))
    batch = make_batch(3, steps=steps)
    noise = jnp.asarray(np.random.default_rng(4).random((SIZE, SIZE, 3)), jnp.float32)
    with jax.disable_jit():  # op by op: no compilation for a forward check
        base = model.rollout(params, config, batch, context_frames=1)
        for frame in range(steps):
            perturbed = dict(batch, tactile=batch["tactile"].at[:, frame].add(noise))
            out = model.rollout(params, config, perturbed, context_frames=1)
            changed = np.abs(np.asarray(out - base)).max(axis=(0, 2, 3, 4)) > 1e-6
            first = frame - 1 if condition_next else frame
            want = np.arange(steps - 1) >= first
            np.testing.assert_array_equal(changed, want, err_msg=f"condition frame {frame}")


@functools.partial(jax.jit, static_argnums=0)
def one_step_loss_grad(config, params, batch):
    """d (one predictor step's MSE) / d params."""
    state = predictor.zero_state(config, B)
    condition = multistep.condition_steps(config, batch["tactile"])[:, 0]

    def one_step(p):
        prediction, _, _ = predictor.step(
            p, config, state, batch["vision"][:, 0], condition, batch["action"][:, 1]
        )
        return jnp.mean(jnp.square(prediction - batch["vision"][:, 1]))

    return jax.grad(one_step)(params)


def test_condition_skip_reaches_the_mask_decoder_when_the_fusion_path_is_cut():
    """With the condition encoder's last conv zeroed, its latent is 0 and the fusion sees
    nothing of the condition: the gradient reaching the condition encoder's first conv is then
    zero without `model.condition_skip` and nonzero with it (through the skips alone)."""
    batch = make_batch(5, steps=2)
    norms = {}
    for skip in (False, True):
        config = tiny(condition_skip=skip, width=0.25, fusion="concat")
        params = model.init_params(config, jax.random.key(6))
        enc2 = params["condition_encoder"]["enc2"]
        cut = {**params["condition_encoder"], "enc2": jax.tree.map(jnp.zeros_like, enc2)}
        for name, p in (("whole", params), ("cut", {**params, "condition_encoder": cut})):
            grads = one_step_loss_grad(config, p, batch)
            norms[skip, name] = float(jnp.abs(grads["condition_encoder"]["enc0"]["kernel"]).max())
    assert norms[False, "whole"] > 0 and norms[True, "whole"] > 0  # the fusion path's gradient
    assert norms[False, "cut"] == 0  # the cut removes it
    assert norms[True, "cut"] > 0  # the skip carries one of its own


def test_condition_pool_reaches_the_bottleneck_when_the_fusion_path_is_cut():
    """With `fusion="concat"` and the bottleneck's weights on the condition latent zeroed, the
    fused features carry nothing of the condition: the gradient reaching the condition
    encoder's first conv is then zero without `model.condition_pool` and nonzero with it (its
    latent's spatial mean and max join the action's inputs to the bottleneck)."""
    batch = make_batch(5, steps=2)
    norms = {}
    for pool in (False, True):
        config = tiny(condition_pool=pool, width=0.25, fusion="concat")
        params = model.init_params(config, jax.random.key(6))
        latent = predictor.scaled(predictor.LATENT_CHANNELS, 0.25)
        kernel = params["bottleneck"]["kernel"]
        assert kernel.shape[2] == 2 * latent + config.model.action_dim + 2 * latent * pool
        cut = {**params["bottleneck"], "kernel": kernel.at[:, :, latent : 2 * latent].set(0.0)}
        for name, p in (("whole", params), ("cut", {**params, "bottleneck": cut})):
            grads = one_step_loss_grad(config, p, batch)
            norms[pool, name] = float(jnp.abs(grads["condition_encoder"]["enc0"]["kernel"]).max())
    assert norms[False, "whole"] > 0 and norms[True, "whole"] > 0
    assert norms[False, "cut"] == 0  # the cut removes the fused path
    assert norms[True, "cut"] > 0  # the pooled vector carries a path of its own


def test_generated_image_paints_what_no_kernel_can_move_from_the_previous_frame():
    """Every candidate of the paper's composite is a convex mix of x_t's neighbours, so a flat
    x_t of 0.2 can give nothing above 0.2 (the kernels' zero padding can darken the border,
    never brighten it). With `model.generated_image`, mask logits that put all weight on the
    last candidate and an image head of bias b give sigmoid(b) at every pixel, the formula,
    whatever x_t shows; and the mask count is N + 2."""
    batch = make_batch(7, steps=2)
    frame = jnp.full_like(batch["vision"][:, 0], 0.2)
    outputs = {}
    for generated in (False, True):
        config = tiny(generated_image=generated, width=0.25)
        params = model.init_params(config, jax.random.key(8))
        state = predictor.zero_state(config, B)
        prediction, _, aux = predictor.step(
            params, config, state, frame, batch["tactile"][:, 0], batch["action"][:, 1]
        )
        assert aux["masks"].shape[-1] == config.model.num_kernels + 1 + generated
        outputs[generated] = (params, config, state, prediction)
    assert float(outputs[False][3].max()) <= 0.2 + 1e-6  # nothing brighter than x_t is reachable
    params, config, state, _ = outputs[True]
    decoder = dict(params["mask_decoder"])
    n = config.model.num_kernels + 2
    decoder["logits"] = {
        "kernel": jnp.zeros_like(decoder["logits"]["kernel"]),
        "bias": jnp.where(jnp.arange(n) == n - 1, 50.0, -50.0),
    }
    bias = jnp.array([1.5, -0.5, 0.0])
    decoder["image"] = {"kernel": jnp.zeros_like(decoder["image"]["kernel"]), "bias": bias}
    prediction, _, _ = predictor.step(
        {**params, "mask_decoder": decoder},
        config,
        state,
        frame,
        batch["tactile"][:, 0],
        batch["action"][:, 1],
    )
    expected = np.broadcast_to(1 / (1 + np.exp(-np.asarray(bias))), prediction.shape)
    np.testing.assert_allclose(prediction, expected, atol=1e-6)


def shapes_of(config):
    init = functools.partial(model.init_params, config)
    return model.param_shapes(jax.eval_shape(init, jax.random.key(0)))


def test_condition_fields_set_the_input_and_skip_channels():
    """Width 0.25: the condition encoder reads 3 channels per fed frame (t, t + 1 with
    `condition_next`) and as many again with `condition_change`; the decoder's up2 / up3 read
    the decoder's 16 / 8 channels plus the 8-channel target skip, plus 8 condition channels."""
    for next_, change, condition_skip in itertools.product((False, True), repeat=3):
        config = tiny(
            width=0.25, condition_next=next_, condition_change=change, condition_skip=condition_skip
        )
        shapes = shapes_of(config)
        channels = 3 * (2 if next_ else 1) * (2 if change else 1)
        assert shapes["condition_encoder/enc0/kernel"] == (5, 5, channels, 8)
        extra = 8 if condition_skip else 0
        assert shapes["mask_decoder/up2/kernel"] == (3, 3, 16 + 8 + extra, 24)
        assert shapes["mask_decoder/up3/kernel"] == (3, 3, 8 + 8 + extra, 16)


@pytest.mark.parametrize(
    "width,min_hidden,hidden",
    [(0.25, 1, 2), (0.25, 4, 4), (1.0, 1, 8), (1.0, 4, 8), (1.0, 12, 12)],
)
def test_cbam_min_hidden_sets_the_channel_mlp_width(width, min_hidden, hidden):
    """max(128w // 16, cbam_min_hidden): 32 // 16 = 2 at width 0.25, 128 // 16 = 8 at 1.0."""
    config = tiny(width=width, cbam_min_hidden=min_hidden)
    shapes = shapes_of(config)
    channels = round(128 * width)
    assert shapes["fusion/cbam/channel_mlp1/kernel"] == (channels, hidden)
    assert shapes["fusion/cbam/channel_mlp2/kernel"] == (hidden, channels)


def test_contact_head_loss_adds_the_weighted_cross_entropy_and_squared_indentation():
    """`model.contact_head`'s loss against a direct computation: a Python loop over the
    predictor's steps (context teacher forcing), the head applied by hand to each step's latent
    f_c (spatial mean and max, then the dense layer, in numpy), and the binary cross-entropy
    -y log s - (1 - y) log(1 - s) of s = sigmoid(logit) plus the squared indentation error,
    weighted by train.contact_weight and added to the MSE. The other parameters are the ones
    the model has without the head."""
    steps, context, weight = 4, 2, 0.7
    config = C.replace(
        tiny(contact_head=True, fusion="concat"),
        data={"seq_len": steps},
        train={"contact_weight": weight},
    )
    params = model.init_params(config, jax.random.key(3))
    without = model.init_params(C.replace(config, model={"contact_head": False}), jax.random.key(3))
    assert jax.tree.structure({**without, "contact_head": params["contact_head"]}) == (
        jax.tree.structure(params)
    )
    for path, value in jax.tree.leaves_with_path(without):
        np.testing.assert_array_equal(value, functools.reduce(lambda t, k: t[k.key], path, params))
    rng = np.random.default_rng(5)
    contact = (rng.random((B, steps)) < 0.5).astype(np.float32)
    indentation = (rng.random((B, steps)) * 1.5).astype(np.float32)
    batch = {**make_batch(6, steps=steps), "contact_state": np.stack([contact, indentation], -1)}
    with jax.disable_jit():
        value = model.loss(params, config, batch, context_frames=context)
        state = predictor.zero_state(config, B)
        previous, total = None, 0.0
        head = {k: np.asarray(v, np.float64) for k, v in params["contact_head"].items()}
        for t in range(steps - 1):
            frame = batch["vision"][:, t] if t < context else previous
            previous, state, aux = predictor.step(
                params, config, state, frame, batch["tactile"][:, t], batch["action"][:, t + 1]
            )
            mse = float(np.mean(np.square(np.asarray(previous) - batch["vision"][:, t + 1])))
            latent = np.asarray(aux["latent"], np.float64)
            pooled = np.concatenate([latent.mean(axis=(1, 2)), latent.max(axis=(1, 2))], -1)
            logit, guess = (pooled @ head["kernel"] + head["bias"]).T
            s, y = 1 / (1 + np.exp(-logit)), contact[:, t + 1]
            bce = -y * np.log(s) - (1 - y) * np.log(1 - s)
            total += mse + weight * np.mean(bce + np.square(guess - indentation[:, t + 1]))
    np.testing.assert_allclose(float(value), total / (steps - 1), rtol=1e-5)


def test_a_frozen_condition_encoder_gets_no_update_and_the_rest_gets_adams():
    import optax

    from vtjax.run import state as state_lib

    config = C.replace(tiny(condition="tactile"), train={"freeze_condition_encoder": True})
    # the model's parameter tree, filled with numpy draws: the optimizer reads only the shapes
    shapes = jax.eval_shape(lambda key: model.init_params(config, key), jax.random.key(0))
    rng = np.random.default_rng(0)
    params, grads = (
        jax.tree.map(lambda x: rng.standard_normal(x.shape).astype(np.float32), shapes)
        for _ in range(2)
    )
    frozen = state_lib.optimizer(config)  # what the train step and init_state use
    adam = optax.adam(config.train.learning_rate)
    opt_state, plain_state = frozen.init(params), adam.init(params)
    frozen_update, adam_update = jax.jit(frozen.update), jax.jit(adam.update)
    for _ in range(3):  # Adam's moments build up over steps; the frozen branch must stay at 0
        updates, opt_state = frozen_update(grads, opt_state, params)
        expected, plain_state = adam_update(grads, plain_state, params)
        for branch in params:
            for got, want in zip(
                jax.tree.leaves(updates[branch]), jax.tree.leaves(expected[branch]), strict=True
            ):
                if branch == "condition_encoder":
                    np.testing.assert_array_equal(got, np.zeros_like(want))
                    assert np.abs(want).max() > 0  # plain Adam would move it
                else:
                    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
    with pytest.raises(C.ConfigError, match="freeze_condition_encoder"):
        C.replace(tiny(condition="none"), train={"freeze_condition_encoder": True})
