"""Multi-step rollout with context-frame teacher forcing, and the training loss.

A window of T frames gives T-1 predictions. `lax.scan` runs the per-step predictor over
t = 0..T-2 with every ConvLSTM state in the carry. The input frame at step t is ground truth for
t < `context_frames` and the model's own previous prediction afterwards. With Finn et al.'s
scheduled sampling, after the context a given number of randomly chosen samples of the batch
(a fresh subset at every step) still get the ground-truth frame; that number is a traced
argument, so changing it never recompiles. With `model.peel_first_step`, step 0, where every
ConvLSTM state is zero, runs before the scan with the state None (`predictor.step`), which
skips the zero hidden half of its gate convolutions, and the scan runs steps 1..T-2.

The scan body is rematerialised (`checkpointed`): the backward pass keeps only each step's
inputs and convolution outputs and recomputes the elementwise work between them, because on
CPU writing and reading hundreds of per-step residual stacks cost more than recomputing them
(docs/speed.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from vtjax import compiler, metrics
from vtjax.config import Config
from vtjax.model import layers, predictor


def model_inputs(config: Config, batch: dict):
    """Input frames `[B, T, H, W, 3]` of the target and the condition (None without one).

    Occluded vision frames (`batch["vision_input"]`) are what the model sees when present; the
    clean `batch["vision"]` stays the prediction target.
    """

    def sense(name):
        if name == "vision" and "vision_input" in batch:
            return batch["vision_input"]
        return batch[name]

    condition = config.model.condition
    return sense(config.model.target), None if condition == "none" else sense(condition)


def condition_steps(config: Config, condition: jax.Array) -> jax.Array:
    """The condition input of each step, `[B, T, H, W, 3]` -> `[B, T-1, H, W, 3C]` with C =
    `predictor.condition_channels(model) / 3`: frame t at step t; with `model.condition_next`
    also frame t + 1 (the condition is ground truth at every step, so the predicted step's is
    known); with `model.condition_change` also each of those frames minus the window's first
    (what changed since then, on channels after the frames); with `model.condition_range` last
    each pixel's range, max minus min, over the window's condition frames up to the newest fed
    one (t, or t + 1 with `condition_next`): what the sense has felt so far, held after it
    ends, such as an imprint after the release (docs/model.md, section 8)."""
    model = config.model
    steps = condition.shape[1] - 1
    frames = [condition[:, :steps]]
    if model.condition_next:
        frames.append(condition[:, 1:])
    if model.condition_change:
        frames += [frame - condition[:, :1] for frame in frames]
    if model.condition_range:
        # an associative scan, not lax.cummax: XLA lowers that to a T-wide reduce-window, which
        # it spends seconds constant-folding when the condition is constant (zeroed)
        newest = slice(model.condition_next, model.condition_next + steps)
        held_max = lax.associative_scan(jnp.maximum, condition, axis=1)[:, newest]
        held_min = lax.associative_scan(jnp.minimum, condition, axis=1)[:, newest]
        frames.append(held_max - held_min)
    return jnp.concatenate(frames, axis=-1) if len(frames) > 1 else frames[0]


IMPRINT_UNIT = 0.02
"""The unit of `imprint_steps`: an RMS difference of 0.02 (frames in [0, 1]) from the no-contact
reference, about the most that sensor noise and lighting give without contact; in-contact DIGIT
frames of the built-in data are 0.7-3 units (docs/model.md, section 8)."""


def imprint_steps(config: Config, condition: jax.Array, reference: jax.Array) -> jax.Array:
    """`model.condition_imprint`'s two numbers per step, `[B, T, H, W, 3]` tactile frames and the
    trial's no-contact reference `[B, H, W, 3]` -> `[B, T-1, 2]`: the imprint's depth in the
    newest fed frame (t, or t + 1 with `model.condition_next`), the RMS over pixels and
    channels of that frame minus the reference in `IMPRINT_UNIT`s, and the deepest so far in
    the window, held after a release (docs/model.md, section 8)."""
    steps = condition.shape[1] - 1
    difference = condition - reference[:, None]
    depth = jnp.sqrt(jnp.mean(jnp.square(difference), axis=(2, 3, 4))) / IMPRINT_UNIT
    held = lax.associative_scan(jnp.maximum, depth, axis=1)
    newest = slice(config.model.condition_next, config.model.condition_next + steps)
    return jnp.stack([depth[:, newest], held[:, newest]], axis=-1)


def ground_truth_mask(
    steps: int, batch: int, context_frames: int, ground_truth_count=None, key=None
) -> jax.Array:
    """`[steps, B]` bool: which samples get the ground-truth input frame at each step.

    All samples for t < context_frames; afterwards exactly `ground_truth_count` samples chosen by a
    fresh random permutation per step (Finn's schedule), or none when the count is None.
    """
    t = jnp.arange(steps)[:, None]
    in_context = jnp.broadcast_to(t < context_frames, (steps, batch))
    if ground_truth_count is None:
        return in_context
    if key is None:
        raise ValueError("scheduled sampling needs a PRNG key: pass key=...")
    ranks = jax.vmap(lambda k: jax.random.permutation(k, batch))(jax.random.split(key, steps))
    return in_context | (ranks < ground_truth_count)


def finn_ground_truth_count(step, batch_size: int, k: float) -> jax.Array:
    """round(B k / (k + exp(step / k))) as int32 (TF rounds half to even, as jnp.round does)."""
    step = jnp.asarray(step, jnp.float32)
    return jnp.round(batch_size * k / (k + jnp.exp(step / k))).astype(jnp.int32)


def rollout(
    params: dict,
    config: Config,
    batch: dict,
    *,
    context_frames: int,
    ground_truth_count=None,
    key=None,
    return_aux: bool = False,
):
    """Predicts frames 1..T-1 of the target sense: `[B, T-1, H, W, 3]`.

    batch holds `[B, T, H, W, 3]` frames under "vision"/"tactile" (and optionally "vision_input")
    and `[B, T, A]` actions under "action"; with `model.condition_imprint` also each window's
    no-contact tactile reference `[B, H, W, 3]` under "tactile_ref". The action fed at step t
    is that of frame t + `model.action_offset`. With `return_aux` true, also returns per-step
    "masks" `[B, T-1, H, W, N+1]`, "kernels" `[B, T-1, k, k, N]` and the fused "latent" f_c
    `[B, T-1, H/8, W/8, C]` (with CBAM fusion also its "channel_attention" and
    "spatial_attention" gates, with `model.contact_head` "contact" `[B, T-1, 2]`,
    `vtjax.model.predictor.step`); `return_aux` a tuple of those names returns only them (the
    loss keeps "contact" alone). `model.unroll` unrolls the loop (same numbers, longer compile).
    """
    model = config.model
    frames, condition = model_inputs(config, batch)
    b, t = frames.shape[:2]
    steps = t - 1
    offset = model.action_offset
    actions = batch["action"][:, offset : offset + steps] if model.use_action else None

    def time_major(x):
        return None if x is None else jnp.swapaxes(x, 0, 1)

    imprint = None
    if model.condition_imprint:
        imprint = imprint_steps(config, condition, batch["tactile_ref"])
    xs = (
        time_major(frames[:, :steps]),
        time_major(None if condition is None else condition_steps(config, condition)),
        time_major(actions),
        time_major(imprint),
        ground_truth_mask(steps, b, context_frames, ground_truth_count, key),
    )

    def body(carry, inputs):
        state, previous = carry
        ground_truth, condition_frame, action, imprint, use_ground_truth = inputs
        frame = jnp.where(use_ground_truth[:, None, None, None], ground_truth, previous)
        prediction, state, aux = predictor.step(
            params, config, state, frame, condition_frame, action, imprint
        )
        if isinstance(return_aux, tuple):
            aux = {name: aux[name] for name in return_aux}
        return (state, prediction), (prediction, aux if return_aux else None)

    body = checkpointed(body, model.remat)
    previous = jnp.zeros_like(frames[:, 0])
    carry = (predictor.zero_state(config, b), previous)
    if model.peel_first_step:  # step 0 from the zero state without its zero half (docs/speed.md)
        carry, first = body((None, previous), jax.tree.map(lambda x: x[0], xs))
        xs = jax.tree.map(lambda x: x[1:], xs)
    scanned = steps - model.peel_first_step
    _, outputs = lax.scan(body, carry, xs, unroll=max(1, scanned) if model.unroll else 1)
    if model.peel_first_step:
        outputs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, outputs)
    predictions, aux = outputs
    predictions = time_major(predictions)
    if return_aux:
        return predictions, jax.tree.map(time_major, aux)
    return predictions


def checkpointed(body, remat: bool):
    """`body` rematerialised for the backward pass: saving only its inputs with `remat`
    (`model.remat`, the least memory), else its inputs and every convolution output
    (`layers.CONV_OUTPUT`), so that the backward pass recomputes elementwise operations but no
    convolution. Same values and gradients as `body` itself."""
    policy = None if remat else jax.checkpoint_policies.save_only_these_names(layers.CONV_OUTPUT)
    return jax.checkpoint(body, policy=policy)


def loss_weights(config: Config, batch: dict) -> jax.Array | None:
    """Per-pixel loss weights 1 + `train.region_weight` * region, broadcastable against the
    predictions `[B, T-1, H, W, 3]`: the region is the target's moving region
    (`metrics.moving_mask` of the window's ground-truth target frames, `[B, 1, H, W, 1]`, what
    evaluation scores) or the occlusion box of each predicted frame (`[B, T-1, H, W, 1]`).
    None with a zero weight (the paper's plain MSE)."""
    train = config.train
    if train.region_weight == 0:
        return None
    if train.loss_region == "moving":
        region = metrics.moving_mask(batch[config.model.target])
    else:
        region = batch["occlusion_mask"][:, 1:]
    return 1.0 + train.region_weight * region


def frame_errors(predictions: jax.Array, targets: jax.Array, weights=None) -> jax.Array:
    """Mean squared error of each frame `[B, T-1, H, W, C]` -> `[B, T-1]`; with `weights`
    (`[B, T-1 or 1, H, W, 1]`), the weighted mean sum_i w_i e_i^2 / sum_i w_i over the
    frame's pixels and channels i."""
    squared = jnp.square(predictions - targets)
    if weights is None:
        return jnp.mean(squared, axis=(2, 3, 4))
    weights = jnp.broadcast_to(weights, squared.shape[:-1] + (1,))
    total = jnp.sum(weights, axis=(2, 3, 4)) * squared.shape[-1]
    return jnp.sum(weights * squared, axis=(2, 3, 4)) / total


def loss(
    params: dict,
    config: Config,
    batch: dict,
    *,
    context_frames: int,
    ground_truth_count=None,
    key=None,
) -> jax.Array:
    """Mean squared error over the predicted frames (paper Eq. 2), averaged over batch, pixels,
    channels and steps. With `train.loss_after_context`, only frames t >= context_frames count
    (Finn's loss); with `train.region_weight`, each frame's error is the weighted mean of
    `frame_errors` (`loss_weights`)."""
    contact_head = config.model.contact_head
    predictions = rollout(
        params,
        config,
        batch,
        context_frames=context_frames,
        ground_truth_count=ground_truth_count,
        key=key,
        return_aux=("contact",) if contact_head else False,
    )
    if contact_head:
        predictions, aux = predictions
    targets = batch[config.model.target][:, 1:]
    per_step = jnp.mean(frame_errors(predictions, targets, loss_weights(config, batch)), axis=0)
    if contact_head:
        contact = contact_loss(aux["contact"], batch["contact_state"][:, 1:])
        per_step = per_step + config.train.contact_weight * jnp.mean(contact, axis=0)
    if config.train.loss_after_context:
        per_step = per_step[context_frames - 1 :]
    return jnp.mean(per_step)


def contact_loss(predicted: jax.Array, state: jax.Array) -> jax.Array:
    """The contact head's loss per predicted frame `[B, T-1]`: the binary cross-entropy of the
    contact logit `predicted[..., 0]` against state.csv's contact (0 or 1) plus the squared error
    of the indentation `predicted[..., 1]` in mm; predicted and state `[B, T-1, 2]`."""
    logit, indentation = predicted[..., 0], predicted[..., 1]
    contact, target_indentation = state[..., 0], state[..., 1]
    cross_entropy = jnp.logaddexp(0.0, logit) - contact * logit
    return cross_entropy + jnp.square(indentation - target_indentation)


loss_and_grad = compiler.jit(jax.value_and_grad(loss), static_argnames=("config", "context_frames"))
"""Jitted (loss, d loss / d params); compiles once per shape and config."""

jit_rollout = compiler.jit(rollout, static_argnames=("config", "context_frames", "return_aux"))
"""Jitted `rollout` (`config`, `context_frames` and `return_aux` static)."""
