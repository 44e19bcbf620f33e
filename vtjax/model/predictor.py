"""The per-step multimodal CDNA predictor: one time step, pure functions.

At step t the model sees the previous target frame x_t (ground truth or its own prediction), the
condition frame at t (the other sense, always ground truth) and the action of the predicted frame
t+1. It encodes both senses with ConvLSTM encoders, fuses them, appends the tiled action, and
predicts CDNA kernels and masks that turn x_t into x_{t+1}.

Sizes for an H x W input (the paper: 256 x 256); every channel count is multiplied by
`model.width`:
- target encoder: enc0 conv5x5/2 -> 32, LN, ReLU | ConvLSTM 32 | ConvLSTM 32 | enc1 conv3x3/2 -> 32,
  ReLU | ConvLSTM 64 | ConvLSTM 64 | enc2 conv3x3/2 -> 64, ReLU  => [H/8, W/8, 64]; enc0 and enc1
  are the decoder's skips.
- condition encoder: enc0 conv5x5/2 -> 32, LN, ReLU | ConvLSTM 32 | enc1 conv3x3/2 -> 32, ReLU |
  ConvLSTM 64 | enc2 conv3x3/2 -> 64, ReLU  => [H/8, W/8, 64].
- fusion of concat(target, condition): `concat` (as is), `conv` (conv3x3 -> 128, ReLU) or
  `convlstm_cbam` (`fusion_lstm_layers` ConvLSTM 128, then CBAM).
- bottleneck: concat the action tiled over H/8 x W/8 (if used), conv1x1 -> 64, ReLU = f_c.
- CDNA head: dense flatten(f_c) -> N k k, ReLU-shift normalisation, applied to x_t.
- mask decoder: convT3x3/2 -> 64, ReLU | ConvLSTM 64 | concat enc1 | convT3x3/2 -> 96, ReLU |
  ConvLSTM 32 | concat enc0 | convT3x3/2 -> 64, LN, ReLU | conv1x1 -> N + 1 | softmax.
- composite: x_{t+1} = mask_0 x_t + sum_n mask_n J_n (no "from scratch" image; all N kernels used).

Off by default (docs/model.md, section 8): `model.condition_next` also feeds the condition frame
t + 1 (6 input channels), `model.condition_skip` adds the condition encoder's enc0 and enc1 to the
decoder's skips, `model.condition_range` also feeds each pixel's range over the condition frames so
far, `model.condition_pool` appends the condition latent's spatial mean and max to the action at
the bottleneck, `model.condition_imprint` appends there the tactile imprint's depth now and deepest
so far (`multistep.imprint_steps`), `model.cbam_min_hidden` floors CBAM's hidden width, and
`model.generated_image` adds Finn et al.'s "from scratch" image (conv1x1 -> 3 of the decoder's last
features, sigmoid) as one more composited candidate with its own mask N + 1, so the model can paint
what no kernel can move from x_t (a contact that appears on a flat gel), and `model.contact_head`
adds an auxiliary head on f_c (spatial mean and max, dense -> 2) that predicts the predicted
frame's contact logit and indentation (mm), so that the fused latent has to carry the contact state
(a departure from the paper; its loss is `multistep.contact_loss`).

Decisions where the paper is silent (also in the README): LayerNorm eps 1e-5 (1e-12 for TF
parity via `model.layer_norm_epsilon`); one fusion ConvLSTM by default (Figure 2's caption says
two: `model.fusion_lstm_layers`); CBAM without BatchNorm, spatial descriptors ordered
[mean, max]; convolutions followed by LayerNorm carry no bias (TF-Slim's rule).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vtjax.config import Config
from vtjax.model import cdna, layers, winograd

# Encoder stages: (kind, name, kernel, base channels, layer-normed). "conv" stages have stride 2.
TARGET_ENCODER = (
    ("conv", "enc0", 5, 32, True),
    ("lstm", "lstm1", 5, 32, False),
    ("lstm", "lstm2", 5, 32, False),
    ("conv", "enc1", 3, 32, False),
    ("lstm", "lstm3", 5, 64, False),
    ("lstm", "lstm4", 5, 64, False),
    ("conv", "enc2", 3, 64, False),
)
CONDITION_ENCODER = (
    ("conv", "enc0", 5, 32, True),
    ("lstm", "lstm1", 5, 32, False),
    ("conv", "enc1", 3, 32, False),
    ("lstm", "lstm2", 5, 64, False),
    ("conv", "enc2", 3, 64, False),
)
# Mask decoder stages: "up" is a 3x3 stride-2 transposed conv; "skip" appends an encoder output.
MASK_DECODER = (
    ("up", "up1", 3, 64, False),
    ("lstm", "lstm1", 5, 64, False),
    ("skip", "enc1", 0, 0, False),
    ("up", "up2", 3, 96, False),
    ("lstm", "lstm2", 5, 32, False),
    ("skip", "enc0", 0, 0, False),
    ("up", "up3", 3, 64, True),
)
LATENT_CHANNELS = 64
IMPRINT_FEATURES = 2  # `model.condition_imprint`: the imprint's depth now and deepest so far
FUSION_CHANNELS = 128


def scaled(base: int, width: float) -> int:
    """A channel count multiplied by the width factor (at least 1)."""
    return max(1, round(base * width))


def _stage_shapes(stages, size: int, in_channels: int, width: float, skips=None):
    """Walks a stage list: yields (stage, input channels, output channels, input resolution)."""
    channels, resolution = in_channels, size
    for stage in stages:
        kind, name, _, base, _ = stage
        if kind == "skip":
            out, out_resolution = channels + skips[name], resolution
        else:
            out = scaled(base, width)
            out_resolution = {"conv": -(-resolution // 2), "up": 2 * resolution}.get(
                kind, resolution
            )
        yield stage, channels, out, resolution
        channels, resolution = out, out_resolution


def _init_stages(key, stages, size, in_channels, width, skips=None) -> dict:
    params = {}
    for stage, cin, cout, _ in _stage_shapes(stages, size, in_channels, width, skips):
        kind, name, kernel, _, normed = stage
        key, sub = jax.random.split(key)
        if kind in ("conv", "up"):
            params[name] = layers.init_conv(sub, kernel, cin, cout, bias=not normed)
            if normed:
                params[name + "_norm"] = layers.init_layer_norm(cout)
        elif kind == "lstm":
            params[name] = layers.init_conv_lstm(sub, cin, cout, kernel)
    return params


def _zero_stage_states(stages, batch, size, in_channels, width, skips=None) -> dict:
    return {
        stage[1]: layers.conv_lstm_zero_state(batch, resolution, resolution, cout)
        for stage, _, cout, resolution in _stage_shapes(stages, size, in_channels, width, skips)
        if stage[0] == "lstm"
    }


def _run_stages(params, stages, x, states, epsilon, dtype, algorithm, skips=None):
    """Applies a stage list (convolutions in `dtype`, the ConvLSTM gates by `algorithm`);
    `states` None is the zero state of every ConvLSTM (`layers.conv_lstm`).
    Returns (output, new LSTM states, outputs of the conv stages)."""
    new_states, conv_outputs = {}, {}
    for kind, name, _, _, normed in stages:
        if kind == "lstm":
            x, new_states[name] = layers.conv_lstm(
                params[name],
                x,
                None if states is None else states[name],
                epsilon,
                dtype=dtype,
                algorithm=algorithm,
            )
            continue
        if kind == "skip":
            x = jnp.concatenate([x, skips[name]], axis=-1)
            continue
        if kind == "conv":
            x = layers.conv(params[name], x, stride=2, dtype=dtype)
        else:
            x = layers.conv_transpose2x(params[name], x, dtype)
        if normed:
            x = layers.layer_norm(params[name + "_norm"], x, epsilon)
        x = jax.nn.relu(x)
        conv_outputs[name] = x
    return x, new_states, conv_outputs


def _skip_encoders(model) -> tuple:
    """The encoders whose conv stages feed the mask decoder's skips: the target encoder's, and
    with `model.condition_skip` also the condition encoder's (concatenated after it)."""
    return (TARGET_ENCODER, CONDITION_ENCODER) if model.condition_skip else (TARGET_ENCODER,)


def _skip_channels(model) -> dict:
    """Channels of each skip of the mask decoder, read from the encoders' stage tables."""
    names = [stage[1] for stage in MASK_DECODER if stage[0] == "skip"]
    return {
        name: sum(
            scaled(base, model.width)
            for encoder in _skip_encoders(model)
            for _, stage_name, _, base, _ in encoder
            if stage_name == name
        )
        for name in names
    }


def num_masks(model) -> int:
    """Composited candidates: x_t, the N kernels' images and, with `model.generated_image`,
    the generated image."""
    return model.num_kernels + 1 + model.generated_image


def condition_channels(model) -> int:
    """Input channels of the condition encoder: the condition frame of step t, with
    `model.condition_next` also that of the predicted step t + 1, and with
    `model.condition_change` each of them minus the window's first frame too, and with
    `model.condition_range` the range of each pixel over the frames so far
    (`multistep.condition_steps`)."""
    fed = (1 + model.condition_next) * (1 + model.condition_change)
    return 3 * (fed + model.condition_range)


def _fusion_stages(model) -> tuple:
    return tuple(
        ("lstm", f"lstm{i + 1}", 5, FUSION_CHANNELS, False) for i in range(model.fusion_lstm_layers)
    )


def fused_channels(model) -> int:
    """Channels of the fusion output (before the action is appended)."""
    latent = scaled(LATENT_CHANNELS, model.width) * (1 + (model.condition != "none"))
    return latent if model.fusion == "concat" else scaled(FUSION_CHANNELS, model.width)


def init_params(config: Config, key: jax.Array) -> dict:
    """All parameters of the predictor for `config` (image size from `config.data.image_size`).

    Keys read like paths: `target_encoder/lstm1/gates/kernel`, `cdna_kernels/kernel`, ...
    """
    model, size = config.model, config.data.image_size
    width = model.width
    keys = dict(
        zip(
            ("target", "condition", "fusion", "bottleneck", "kernels", "decoder"),
            jax.random.split(key, 6),
            strict=True,
        )
    )
    params = {"target_encoder": _init_stages(keys["target"], TARGET_ENCODER, size, 3, width)}
    latent = scaled(LATENT_CHANNELS, width)
    if model.condition != "none":
        params["condition_encoder"] = _init_stages(
            keys["condition"], CONDITION_ENCODER, size, condition_channels(model), width
        )
    concat_channels = latent * (1 + (model.condition != "none"))
    if model.fusion == "conv":
        params["fusion"] = {
            "conv": layers.init_conv(
                keys["fusion"], 3, concat_channels, scaled(FUSION_CHANNELS, width)
            )
        }
    elif model.fusion == "convlstm_cbam":
        k_lstm, k_cbam = jax.random.split(keys["fusion"])
        params["fusion"] = _init_stages(
            k_lstm, _fusion_stages(model), size // 8, concat_channels, width
        )
        params["fusion"]["cbam"] = layers.init_cbam(
            k_cbam,
            scaled(FUSION_CHANNELS, width),
            model.cbam_reduction,
            min_hidden=model.cbam_min_hidden,
        )
    bottleneck_in = fused_channels(model) + (model.action_dim if model.use_action else 0)
    bottleneck_in += 2 * latent * model.condition_pool + IMPRINT_FEATURES * model.condition_imprint
    params["bottleneck"] = layers.init_conv(keys["bottleneck"], 1, bottleneck_in, latent)
    n_taps = model.num_kernels * model.kernel_size**2
    params["cdna_kernels"] = layers.init_dense(keys["kernels"], (size // 8) ** 2 * latent, n_taps)
    k_dec, k_logits = jax.random.split(keys["decoder"])
    decoder = _init_stages(k_dec, MASK_DECODER, size // 8, latent, width, _skip_channels(model))
    decoder["logits"] = layers.init_conv(k_logits, 1, scaled(64, width), num_masks(model))
    if model.generated_image:
        decoder["image"] = layers.init_conv(
            jax.random.fold_in(k_logits, 1), 1, scaled(64, width), 3
        )
    params["mask_decoder"] = decoder
    if model.contact_head:  # its own key, so that the other parameters stay those without it
        params["contact_head"] = layers.init_dense(jax.random.fold_in(key, 1), 2 * latent, 2)
    return params


def zero_state(config: Config, batch: int) -> dict:
    """The recurrent state of every ConvLSTM at the start of a sequence (all zeros)."""
    model, size, width = config.model, config.data.image_size, config.model.width
    state = {"target_encoder": _zero_stage_states(TARGET_ENCODER, batch, size, 3, width)}
    if model.condition != "none":
        state["condition_encoder"] = _zero_stage_states(
            CONDITION_ENCODER, batch, size, condition_channels(model), width
        )
    if model.fusion == "convlstm_cbam":
        concat_channels = scaled(LATENT_CHANNELS, width) * (1 + (model.condition != "none"))
        state["fusion"] = _zero_stage_states(
            _fusion_stages(model), batch, size // 8, concat_channels, width
        )
    state["mask_decoder"] = _zero_stage_states(
        MASK_DECODER, batch, size // 8, scaled(LATENT_CHANNELS, width), width, _skip_channels(model)
    )
    return state


def conv_algorithms(config: Config) -> dict[str, str]:
    """How each stride-1 3x3-or-larger convolution runs under `model.conv_algorithm`:
    `{"target_encoder/lstm1/gates": "winograd F(4x4,5x5)" or "direct", ...}`, what a run's
    metadata records (`vtjax.model.winograd.tile_size` decides; the others are always direct)."""
    model, size, width = config.model, config.data.image_size, config.model.width
    dtype = jnp.dtype(model.compute_dtype)

    def choice(resolution: int, kernel: int, channels: int) -> str:
        algorithm = model.conv_algorithm
        m = winograd.tile_size(algorithm, kernel, 1, resolution, resolution, channels, dtype)
        return winograd.describe(m, kernel)

    def lstm_stages(prefix, stages, resolution, in_channels, skips=None):
        shapes = _stage_shapes(stages, resolution, in_channels, width, skips)
        return {  # a gate convolution's input is [x, h]: cin + cout channels
            f"{prefix}/{stage[1]}/gates": choice(res, stage[2], cin + cout)
            for stage, cin, cout, res in shapes
            if stage[0] == "lstm"
        }

    latent = scaled(LATENT_CHANNELS, width)
    concat_channels = latent * (1 + (model.condition != "none"))
    out = lstm_stages("target_encoder", TARGET_ENCODER, size, 3)
    if model.condition != "none":
        out |= lstm_stages("condition_encoder", CONDITION_ENCODER, size, condition_channels(model))
    if model.fusion == "conv":
        out["fusion/conv"] = choice(size // 8, 3, concat_channels)
    elif model.fusion == "convlstm_cbam":
        out |= lstm_stages("fusion", _fusion_stages(model), size // 8, concat_channels)
    out |= lstm_stages("mask_decoder", MASK_DECODER, size // 8, latent, _skip_channels(model))
    return out


def step(params: dict, config: Config, state: dict, frame, condition_frame, action, imprint=None):
    """One prediction step.

    frame `[B, H, W, 3]` (x_t), condition_frame `[B, H, W, 3]` or None (with
    `model.condition_next` `[B, H, W, 6]`: the condition frames t and t + 1 on channels; see
    `multistep.condition_steps` for every option),
    action `[B, A]` or None, imprint `[B, 2]` with `model.condition_imprint`
    (`multistep.imprint_steps`), else None. `state` is `zero_state`'s structure, or None for
    the zero state of a sequence's first step: the ConvLSTM gates then skip the convolution of
    the zero hidden half (`layers.conv_lstm`), the same values.
    Returns (prediction x_{t+1} `[B, H, W, 3]`, new state, aux) with aux = {"masks":
    `[B, H, W, N+1]` (`[B, H, W, N+2]` with `model.generated_image`, the last weighting the
    generated image), "kernels": `[B, k, k, N]`, "latent": f_c `[B, H/8, W/8, 64w]`}, and with
    the ConvLSTM + CBAM fusion also CBAM's gates "channel_attention" `[B, 128w]` and
    "spatial_attention" `[B, H/8, W/8, 1]`, and with `model.contact_head` "contact" `[B, 2]`
    (the predicted frame's contact logit and indentation in mm).
    """
    model = config.model
    eps = model.layer_norm_epsilon
    dtype = jnp.dtype(model.compute_dtype)
    algorithm = model.conv_algorithm
    new_state = {}

    def stage_state(name):
        return None if state is None else state[name]

    target_latent, new_state["target_encoder"], skips = _run_stages(
        params["target_encoder"],
        TARGET_ENCODER,
        frame,
        stage_state("target_encoder"),
        eps,
        dtype,
        algorithm,
    )
    fused = target_latent
    if model.condition != "none":
        condition_latent, new_state["condition_encoder"], condition_skips = _run_stages(
            params["condition_encoder"],
            CONDITION_ENCODER,
            condition_frame,
            stage_state("condition_encoder"),
            eps,
            dtype,
            algorithm,
        )
        fused = jnp.concatenate([target_latent, condition_latent], axis=-1)
        if model.condition_pool:  # beside the action, past the fusion (docs/model.md, section 8)
            bypass = [jnp.mean(condition_latent, (1, 2)), jnp.max(condition_latent, (1, 2))]
        if model.condition_skip:
            skips = {
                name: jnp.concatenate([skips[name], condition_skips[name]], axis=-1)
                for name in _skip_channels(model)
            }
    if model.fusion == "conv":
        fused = jax.nn.relu(
            layers.conv(params["fusion"]["conv"], fused, dtype=dtype, algorithm=algorithm)
        )
    elif model.fusion == "convlstm_cbam":
        fused, new_state["fusion"], _ = _run_stages(
            params["fusion"],
            _fusion_stages(model),
            fused,
            stage_state("fusion"),
            eps,
            dtype,
            algorithm,
        )
        fused, attention = layers.cbam(params["fusion"]["cbam"], fused, dtype, return_gates=True)
    vectors = ([action] if model.use_action else []) + (bypass if model.condition_pool else [])
    if model.condition_imprint:
        vectors.append(imprint)
    if vectors:
        b, h, w, _ = fused.shape
        vector = jnp.concatenate(vectors, axis=-1).astype(fused.dtype)
        tiled = jnp.broadcast_to(vector[:, None, None, :], (b, h, w, vector.shape[-1]))
        fused = jnp.concatenate([fused, tiled], axis=-1)
    latent = jax.nn.relu(layers.conv(params["bottleneck"], fused, dtype=dtype))

    k, n = model.kernel_size, model.num_kernels
    raw = layers.dense(params["cdna_kernels"], latent.reshape(latent.shape[0], -1), dtype)
    kernels = cdna.normalize_kernels(raw.reshape(-1, k, k, n))
    transformed = cdna.apply_kernels_shifted(frame, kernels, dtype)

    decoded, new_state["mask_decoder"], _ = _run_stages(
        params["mask_decoder"],
        MASK_DECODER,
        latent,
        stage_state("mask_decoder"),
        eps,
        dtype,
        algorithm,
        skips,
    )
    logits = layers.conv(params["mask_decoder"]["logits"], decoded, dtype=dtype)
    masks = jax.nn.softmax(logits, axis=-1)
    if model.generated_image:
        image = jax.nn.sigmoid(layers.conv(params["mask_decoder"]["image"], decoded, dtype=dtype))
        transformed = jnp.concatenate([transformed, image[:, None].astype(transformed.dtype)], 1)
    prediction = cdna.composite(frame, transformed, masks)
    aux = {"masks": masks, "kernels": kernels, "latent": latent}
    if model.fusion == "convlstm_cbam":
        aux.update(attention)
    if model.contact_head:
        pooled = jnp.concatenate([jnp.mean(latent, axis=(1, 2)), jnp.max(latent, axis=(1, 2))], -1)
        aux["contact"] = layers.dense(params["contact_head"], pooled, dtype)
    return prediction, new_state, aux
