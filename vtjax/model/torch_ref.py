"""A PyTorch reference of the vtjax predictor (NCHW), for parity checks and checkpoint exchange.

    model = vtjax.model.torch_ref.Predictor(config)
    predictions = model(frames, condition, actions, context_frames=4)   # [B, T-1, 3, H, W]
    batch = vtjax.model.torch_ref.to_torch_batch(batch)
    value = vtjax.model.torch_ref.loss(model, batch, context_frames=4)

The same architecture as `vtjax.model.predictor` (docs/model.md), written with standard torch layers
in channels-first layout. Where TensorFlow semantics differ from torch defaults the layers say so:
stride-2 "SAME" convolutions pad asymmetrically (`Conv2dSame`), the 3x3/2 transposed convolution
places its taps as TF's `conv2d_transpose` does (`ConvTranspose2dSame`), and LayerNorm normalises
(C, H, W) jointly with one scale per channel (`LayerNorm2d`). The CDNA dense layer reads the
bottleneck flattened in torch's (C, H, W) order and its output is `[B, N, k, k]` (kernel index
slowest); `vtjax.convert` permutes those weights to and from the JAX layout.

torch is imported here only, so the rest of vtjax works without it
(`pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu`).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vtjax.config import Config

RELU_SHIFT = 1e-12
MOVING_THRESHOLD = 8.0 / 255.0  # vtjax.metrics.MOVING_THRESHOLD


def tf_same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """(before, after) padding of TF "SAME" on one axis: the extra pixel goes after."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class Conv2dSame(nn.Conv2d):
    """`nn.Conv2d` with TF "SAME" padding, for strided convolutions.

    On even sizes, stride 2 pads (1, 2) for 5x5 and (0, 1) for 3x3; torch's symmetric
    `padding=k // 2` would shift the output by one input pixel.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        top, bottom = tf_same_padding(x.shape[-2], self.kernel_size[0], self.stride[0])
        left, right = tf_same_padding(x.shape[-1], self.kernel_size[1], self.stride[1])
        return super().forward(F.pad(x, (left, right, top, bottom)))


class ConvTranspose2dSame(nn.ConvTranspose2d):
    """TF `conv2d_transpose(padding="SAME")`: `[B, I, H, W] -> [B, O, sH, sW]`.

    TF puts tap a of input pixel i at output 2i + a; `padding=1, output_padding=1` would put it
    at 2i + a - 1. So: no padding, then keep the first sH rows and sW columns.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        y = super().forward(x)
        return y[..., : self.stride[0] * height, : self.stride[1] * width]


class LayerNorm2d(nn.Module):
    """LayerNorm over (C, H, W) jointly per sample, with a scale and shift per channel.

    That is TF's `layer_norm` on NHWC; `nn.LayerNorm((C, H, W))` would learn one per element.
    """

    def __init__(self, channels: int, eps: float):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.layer_norm(x, x.shape[1:], eps=self.eps)
        return x * self.weight[:, None, None] + self.bias[:, None, None]


class ConvLSTMCell(nn.Module):
    """Finn et al.'s convolutional LSTM: gates i, j, f, o from one conv of concat(x, h).

    `forward(x [B, I, H, W], state)` returns (LayerNorm(h'), (c', h')); the state is None at the
    start of a sequence (zeros) and the recurrent h stays un-normalised.
    """

    def __init__(self, in_channels: int, hidden: int, eps: float, kernel_size: int = 5):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel_size, padding="same")
        self.norm = LayerNorm2d(hidden, eps)

    def forward(self, x: torch.Tensor, state=None):
        if state is None:
            zeros = x.new_zeros(x.shape[0], self.hidden, *x.shape[-2:])
            state = (zeros, zeros)
        c, h = state
        i, j, f, o = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        # The forget bias of 1 sits inside the sigmoid, not in the conv's bias init.
        c = c * torch.sigmoid(f + 1.0) + torch.sigmoid(i) * torch.tanh(j)
        h = torch.tanh(c) * torch.sigmoid(o)
        return self.norm(h), (c, h)


class ChannelGate(nn.Module):
    """CBAM channel attention: x * sigmoid(MLP(avgpool x) + MLP(maxpool x)), one shared MLP."""

    def __init__(self, channels: int, reduction: int, min_hidden: int = 1):
        super().__init__()
        hidden = max(min_hidden, channels // reduction)
        self.mlp = nn.Sequential(
            nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = self.mlp(x.mean(dim=(2, 3))) + self.mlp(x.amax(dim=(2, 3)))
        return x * torch.sigmoid(gate)[:, :, None, None]


class SpatialGate(nn.Module):
    """CBAM spatial attention: x * sigmoid(conv7x7([mean_c x, max_c x])), BN-free, biased."""

    def __init__(self, kernel_size: int = 7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size, padding="same")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        descriptors = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], 1)
        return x * torch.sigmoid(self.conv(descriptors))


class CBAM(nn.Module):
    """Woo et al. 2018: channel gate, then spatial gate, on `[B, C, H, W]`."""

    def __init__(self, channels: int, reduction: int, min_hidden: int = 1):
        super().__init__()
        self.channel_gate = ChannelGate(channels, reduction, min_hidden)
        self.spatial_gate = SpatialGate()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.spatial_gate(self.channel_gate(x))


class TargetEncoder(nn.Module):
    """The predicted sense's encoder (four ConvLSTMs): `[B, 3, H, W] -> [B, 64w, H/8, W/8]`.

    Also returns the H/2 and H/4 conv features, the mask decoder's skips.
    """

    def __init__(self, ch, eps: float):
        super().__init__()
        self.conv0 = Conv2dSame(3, ch(32), 5, stride=2, bias=False)
        self.norm0 = LayerNorm2d(ch(32), eps)
        self.lstm1 = ConvLSTMCell(ch(32), ch(32), eps)
        self.lstm2 = ConvLSTMCell(ch(32), ch(32), eps)
        self.conv1 = Conv2dSame(ch(32), ch(32), 3, stride=2)
        self.lstm3 = ConvLSTMCell(ch(32), ch(64), eps)
        self.lstm4 = ConvLSTMCell(ch(64), ch(64), eps)
        self.conv2 = Conv2dSame(ch(64), ch(64), 3, stride=2)

    def forward(self, x: torch.Tensor, state=None):
        s1, s2, s3, s4 = state or (None,) * 4
        skip0 = F.relu(self.norm0(self.conv0(x)))
        x, s1 = self.lstm1(skip0, s1)
        x, s2 = self.lstm2(x, s2)
        skip1 = F.relu(self.conv1(x))
        x, s3 = self.lstm3(skip1, s3)
        x, s4 = self.lstm4(x, s4)
        return F.relu(self.conv2(x)), (skip0, skip1), (s1, s2, s3, s4)


class ConditionEncoder(nn.Module):
    """The other sense's lighter encoder (two ConvLSTMs): `[B, I, H, W] -> [B, 64w, H/8, W/8]`
    (I = 3, or 6 with the next condition frame).

    Also returns its H/2 and H/4 conv features (the decoder's skips with `condition_skip`).
    """

    def __init__(self, ch, eps: float, in_channels: int = 3):
        super().__init__()
        self.conv0 = Conv2dSame(in_channels, ch(32), 5, stride=2, bias=False)
        self.norm0 = LayerNorm2d(ch(32), eps)
        self.lstm1 = ConvLSTMCell(ch(32), ch(32), eps)
        self.conv1 = Conv2dSame(ch(32), ch(32), 3, stride=2)
        self.lstm2 = ConvLSTMCell(ch(32), ch(64), eps)
        self.conv2 = Conv2dSame(ch(64), ch(64), 3, stride=2)

    def forward(self, x: torch.Tensor, state=None):
        s1, s2 = state or (None, None)
        skip0 = F.relu(self.norm0(self.conv0(x)))
        x, s1 = self.lstm1(skip0, s1)
        skip1 = F.relu(self.conv1(x))
        x, s2 = self.lstm2(skip1, s2)
        return F.relu(self.conv2(x)), (skip0, skip1), (s1, s2)


class ConcatFusion(nn.Module):
    """Paper baseline 1: the concatenated latents as they are."""

    def forward(self, z: torch.Tensor, state=None):
        return z, state


class ConvFusion(nn.Module):
    """Paper baseline 2: conv3x3 -> 128w, ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding="same")

    def forward(self, z: torch.Tensor, state=None):
        return F.relu(self.conv(z)), state


class ConvLSTMCBAMFusion(nn.Module):
    """The proposed fusion: ConvLSTM(s) of 128w channels, then CBAM."""

    def __init__(
        self,
        in_channels: int,
        channels: int,
        layers: int,
        reduction: int,
        eps: float,
        min_hidden: int = 1,
    ):
        super().__init__()
        sizes = [in_channels] + [channels] * layers
        self.lstms = nn.ModuleList(ConvLSTMCell(cin, channels, eps) for cin in sizes[:-1])
        self.cbam = CBAM(channels, reduction, min_hidden)

    def forward(self, z: torch.Tensor, state=None):
        state = state or (None,) * len(self.lstms)
        new_state = []
        for lstm, s in zip(self.lstms, state, strict=True):
            z, s = lstm(z, s)
            new_state.append(s)
        return self.cbam(z), tuple(new_state)


class MaskDecoder(nn.Module):
    """f_c `[B, 64w, H/8, W/8]` -> softmax masks `[B, num_masks, H, W]` and, with
    `generated_image`, the generated image `[B, 3, H, W]` (else None), with encoder skips
    (`skip_encoders` of them concatenated at each, 32w channels each)."""

    def __init__(
        self, ch, num_masks: int, eps: float, skip_encoders: int = 1, generated_image=False
    ):
        super().__init__()
        skip = skip_encoders * ch(32)
        self.deconv1 = ConvTranspose2dSame(ch(64), ch(64), 3, stride=2)
        self.lstm1 = ConvLSTMCell(ch(64), ch(64), eps)
        self.deconv2 = ConvTranspose2dSame(ch(64) + skip, ch(96), 3, stride=2)
        self.lstm2 = ConvLSTMCell(ch(96), ch(32), eps)
        self.deconv3 = ConvTranspose2dSame(ch(32) + skip, ch(64), 3, stride=2, bias=False)
        self.norm3 = LayerNorm2d(ch(64), eps)
        self.masks = nn.Conv2d(ch(64), num_masks, 1)
        self.image = nn.Conv2d(ch(64), 3, 1) if generated_image else None

    def forward(self, x: torch.Tensor, skips, state=None):
        skip0, skip1 = skips
        s1, s2 = state or (None, None)
        x, s1 = self.lstm1(F.relu(self.deconv1(x)), s1)
        x, s2 = self.lstm2(F.relu(self.deconv2(torch.cat([x, skip1], 1))), s2)
        x = F.relu(self.norm3(self.deconv3(torch.cat([x, skip0], 1))))
        image = None if self.image is None else torch.sigmoid(self.image(x))
        return torch.softmax(self.masks(x), dim=1), image, (s1, s2)


def normalize_kernels(raw: torch.Tensor) -> torch.Tensor:
    """`[B, N, k, k]` -> non-negative kernels summing to 1 (Finn's ReLU shift of 1e-12)."""
    shifted = F.relu(raw - RELU_SHIFT) + RELU_SHIFT
    return shifted / shifted.sum(dim=(2, 3), keepdim=True)


def cdna_transform(frames: torch.Tensor, kernels: torch.Tensor) -> torch.Tensor:
    """Sample b's N kernels `[B, N, k, k]` applied to its frame `[B, C, H, W]`: `[B, N, C, H, W]`.

    The usual grouped-convolution trick: colour channels become the batch, samples become
    groups, so one `F.conv2d` applies sample b's kernels to sample b only (zero "SAME" padding).
    """
    b, c, h, w = frames.shape
    n, k = kernels.shape[1], kernels.shape[-1]
    out = F.conv2d(
        frames.transpose(0, 1), kernels.reshape(b * n, 1, k, k), padding=k // 2, groups=b
    )
    return out.reshape(c, b, n, h, w).permute(1, 2, 0, 3, 4)


def composite(previous: torch.Tensor, transformed: torch.Tensor, masks: torch.Tensor):
    """Eq. 7: mask 0 keeps the previous frame (static background), mask n takes J_n.

    previous `[B, C, H, W]`, transformed `[B, N, C, H, W]`, masks `[B, N + 1, H, W]`.
    """
    return masks[:, :1] * previous + (masks[:, 1:, None] * transformed).sum(dim=1)


class Predictor(nn.Module):
    """The multimodal CDNA predictor for `config` (`config.data.image_size` fixes the dense layer).

    `step` predicts one frame; `forward` rolls out a window with teacher forcing.
    """

    def __init__(self, config: Config):
        super().__init__()
        m = config.model
        self.condition = m.condition
        self.condition_next = m.condition_next
        self.condition_change = m.condition_change
        self.condition_range = m.condition_range
        self.condition_pool = m.condition_pool
        self.condition_imprint = m.condition_imprint
        self.condition_skip = m.condition_skip
        self.use_action = m.use_action
        self.action_offset = m.action_offset
        self.kernel_size = m.kernel_size
        self.num_kernels = m.num_kernels

        def ch(base: int) -> int:
            return max(1, round(base * m.width))

        eps = m.layer_norm_epsilon
        self.target_encoder = TargetEncoder(ch, eps)
        latent = ch(64)
        if m.condition != "none":
            channels = 3 * ((1 + m.condition_next) * (1 + m.condition_change) + m.condition_range)
            self.condition_encoder = ConditionEncoder(ch, eps, channels)
            latent += ch(64)
        if m.fusion == "concat":
            self.fusion, fused = ConcatFusion(), latent
        elif m.fusion == "conv":
            self.fusion, fused = ConvFusion(latent, ch(128)), ch(128)
        else:
            self.fusion = ConvLSTMCBAMFusion(
                latent, ch(128), m.fusion_lstm_layers, m.cbam_reduction, eps, m.cbam_min_hidden
            )
            fused = ch(128)
        vector = (m.action_dim if m.use_action else 0) + 2 * ch(64) * m.condition_pool
        vector += 2 * m.condition_imprint
        self.bottleneck = nn.Conv2d(fused + vector, ch(64), 1)
        side = config.data.image_size // 8
        self.cdna_fc = nn.Linear(ch(64) * side * side, m.num_kernels * m.kernel_size**2)
        self.mask_decoder = MaskDecoder(
            ch, m.num_kernels + 1 + m.generated_image, eps, 1 + m.condition_skip, m.generated_image
        )
        self.contact_head = nn.Linear(2 * ch(64), 2) if m.contact_head else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Glorot-uniform weights and zero biases, the TF-Slim defaults the JAX model uses."""
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.ConvTranspose2d | nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def step(self, frame, condition_frame, action, state=None, imprint=None):
        """x_t `[B, 3, H, W]` (+ condition `[B, 3, H, W]`, or `[B, 6, H, W]` with frames t and
        t + 1 when `condition_next`; action `[B, A]`) -> x_{t+1}.

        Returns (prediction `[B, 3, H, W]`, new state, aux) with aux = {"masks" `[B, N+1, H, W]`
        (N+2 with `generated_image`),
        "kernels" `[B, N, k, k]`, "latent" f_c `[B, 64w, H/8, W/8]`}, with `contact_head` also
        "contact" `[B, 2]` (contact logit, indentation in mm); state None starts a sequence.
        imprint `[B, 2]`: with `condition_imprint`, the imprint's depth now and deepest so far.
        """
        state, new_state, vectors = state or {}, {}, [action] if self.use_action else []
        z, skips, new_state["target"] = self.target_encoder(frame, state.get("target"))
        if self.condition != "none":
            c, condition_skips, new_state["condition"] = self.condition_encoder(
                condition_frame, state.get("condition")
            )
            z = torch.cat([z, c], dim=1)
            if self.condition_pool:
                vectors += [c.mean(dim=(2, 3)), c.amax(dim=(2, 3))]
            if self.condition_skip:
                skips = tuple(
                    torch.cat(pair, dim=1) for pair in zip(skips, condition_skips, strict=True)
                )
        z, new_state["fusion"] = self.fusion(z, state.get("fusion"))
        if self.condition_imprint:
            vectors.append(imprint)
        if vectors:
            vector = torch.cat(vectors, dim=1)
            z = torch.cat([z, vector[:, :, None, None].expand(-1, -1, *z.shape[-2:])], dim=1)
        latent = F.relu(self.bottleneck(z))

        k = self.kernel_size
        raw = self.cdna_fc(latent.flatten(1)).view(-1, self.num_kernels, k, k)
        kernels = normalize_kernels(raw)
        transformed = cdna_transform(frame, kernels)
        masks, image, new_state["decoder"] = self.mask_decoder(latent, skips, state.get("decoder"))
        if image is not None:  # the generated image is the last candidate (mask N + 1)
            transformed = torch.cat([transformed, image[:, None]], dim=1)
        prediction = composite(frame, transformed, masks)
        aux = {"masks": masks, "kernels": kernels, "latent": latent}
        if self.contact_head is not None:
            pooled = torch.cat([latent.mean(dim=(2, 3)), latent.amax(dim=(2, 3))], dim=1)
            aux["contact"] = self.contact_head(pooled)
        return prediction, new_state, aux

    def forward(
        self,
        frames: torch.Tensor,
        condition: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        *,
        context_frames: int = 1,
        ground_truth_mask: torch.Tensor | None = None,
        return_contact: bool = False,
        reference: torch.Tensor | None = None,
    ):
        """Predicts frames 1..T-1 of a window: frames `[B, T, 3, H, W]` -> `[B, T-1, 3, H, W]`
        (with `return_contact`, also the contact head's outputs `[B, T-1, 2]`).

        condition `[B, T, 3, H, W]` and actions `[B, T, A]` when the config uses them; the action
        fed at step t is that of frame t + `action_offset`, the condition that of frame t (and
        of frame t + 1 with `condition_next`, and their changes since frame 0 with
        `condition_change`, and each pixel's range over frames 0 to the newest fed one with
        `condition_range`); with `condition_imprint`, `reference` `[B, 3, H, W]` is the
        no-contact tactile frame the imprint's depth is read against. `ground_truth_mask`
        `[T-1, B]` (bool) says which samples get the ground-truth frame at each step, the others
        their previous prediction; by default all samples for t < `context_frames` and none
        afterwards. Pass a random subset after the context for Finn's scheduled sampling.
        """
        b, t = frames.shape[:2]
        if ground_truth_mask is None:
            ground_truth_mask = context_mask(t - 1, b, context_frames, frames.device)
        state, prediction, predictions, contacts = None, torch.zeros_like(frames[:, 0]), [], []
        if self.condition_imprint:  # RMS from the reference in multistep.IMPRINT_UNIT
            depth = (condition - reference[:, None]).square().mean(dim=(2, 3, 4)).sqrt() / 0.02
        for i in range(t - 1):
            use_truth = ground_truth_mask[i].view(b, 1, 1, 1)
            frame = torch.where(use_truth, frames[:, i], prediction)
            condition_frame = None
            if condition is not None:
                fed = [condition[:, i]] + ([condition[:, i + 1]] if self.condition_next else [])
                if self.condition_change:
                    fed += [fed_frame - condition[:, 0] for fed_frame in fed]
                if self.condition_range:
                    so_far = condition[:, : i + 2 if self.condition_next else i + 1]
                    fed.append(so_far.amax(dim=1) - so_far.amin(dim=1))
                condition_frame = torch.cat(fed, dim=1)
            imprint = None
            if self.condition_imprint:
                newest = i + self.condition_next
                imprint = torch.stack([depth[:, newest], depth[:, : newest + 1].amax(dim=1)], 1)
            prediction, state, aux = self.step(
                frame,
                condition_frame,
                actions[:, i + self.action_offset] if self.use_action else None,
                state,
                imprint,
            )
            predictions.append(prediction)
            contacts.append(aux.get("contact"))
        if return_contact:
            return torch.stack(predictions, dim=1), torch.stack(contacts, dim=1)
        return torch.stack(predictions, dim=1)


def context_mask(steps: int, batch: int, context_frames: int, device=None) -> torch.Tensor:
    """`[steps, B]` bool, true for t < context_frames: plain context-frame teacher forcing."""
    t = torch.arange(steps, device=device)[:, None]
    return (t < context_frames).expand(steps, batch)


BATCH_KEYS = (
    "vision",
    "tactile",
    "vision_input",
    "occlusion_mask",
    "action",
    "contact_state",
    "tactile_ref",
)


def to_torch_batch(batch: dict) -> dict[str, torch.Tensor]:
    """The arrays of a vtjax batch that the model and its loss read, as float32 tensors: NHWC
    frames `[B, T, H, W, 3]` (and masks `[B, T, H, W, 1]`) become NCHW `[B, T, 3, H, W]`, the
    tactile reference `[B, H, W, 3]` becomes `[B, 3, H, W]`; actions `[B, T, A]` and the contact
    targets `[B, T, 2]` stay as they are."""
    out = {}
    for key in BATCH_KEYS:
        if key in batch:
            tensor = torch.as_tensor(np.asarray(batch[key]), dtype=torch.float32)
            if tensor.ndim == 5:
                tensor = tensor.permute(0, 1, 4, 2, 3)
            elif key == "tactile_ref":
                tensor = tensor.permute(0, 3, 1, 2)
            out[key] = tensor.contiguous()
    return out


def rollout(
    model: Predictor,
    batch: dict[str, torch.Tensor],
    config: Config,
    *,
    context_frames: int,
    ground_truth_mask: torch.Tensor | None = None,
    return_contact: bool = False,
):
    """The model's predictions `[B, T-1, 3, H, W]` for a `to_torch_batch` batch (with
    `return_contact`, also the contact head's outputs `[B, T-1, 2]`).

    Occluded vision frames (`batch["vision_input"]`) are what the model sees when present; the
    clean `batch["vision"]` stays the target.
    """

    def sense(name):
        return batch.get("vision_input", batch[name]) if name == "vision" else batch[name]

    m = config.model
    return model(
        sense(m.target),
        None if m.condition == "none" else sense(m.condition),
        batch.get("action"),
        context_frames=context_frames,
        ground_truth_mask=ground_truth_mask,
        return_contact=return_contact,
        reference=batch.get("tactile_ref"),
    )


def loss(
    model: Predictor,
    batch: dict[str, torch.Tensor],
    config: Config,
    *,
    context_frames: int,
    ground_truth_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean squared error over the predicted frames (paper Eq. 2); with
    `train.loss_after_context`, only frames t >= context_frames count; with
    `train.region_weight`, each frame's error is weighted by 1 + weight * region (the moving
    region or the occlusion box), normalised by the sum of the weights; with
    `model.contact_head`, each frame's term adds `train.contact_weight` times the batch mean of
    the contact logit's binary cross-entropy plus the indentation's squared error (mm)."""
    contact_head = config.model.contact_head
    predictions = rollout(
        model,
        batch,
        config,
        context_frames=context_frames,
        ground_truth_mask=ground_truth_mask,
        return_contact=contact_head,
    )
    if contact_head:
        predictions, contact = predictions
    targets = batch[config.model.target]
    squared = (predictions - targets[:, 1:]).square()
    weights = torch.ones_like(squared[:, :, :1])
    t = config.train
    if t.region_weight > 0:
        if t.loss_region == "moving":
            change = (targets - targets[:, :1]).abs().amax(dim=(1, 2), keepdim=True)
            region = (change > MOVING_THRESHOLD).float()  # [B, 1, 1, H, W]
        else:
            region = batch["occlusion_mask"][:, 1:]  # [B, T-1, 1, H, W]
        weights = weights + t.region_weight * region
    weights = weights.expand_as(squared)
    per_step = ((weights * squared).sum(dim=(2, 3, 4)) / weights.sum(dim=(2, 3, 4))).mean(dim=0)
    if contact_head:
        state = batch["contact_state"][:, 1:]
        bce = F.binary_cross_entropy_with_logits(contact[..., 0], state[..., 0], reduction="none")
        squared_mm = (contact[..., 1] - state[..., 1]).square()
        per_step = per_step + t.contact_weight * (bce + squared_mm).mean(dim=0)
    if t.loss_after_context:
        per_step = per_step[context_frames - 1 :]
    return per_step.mean()
