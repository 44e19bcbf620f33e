"""Pictures that explain single predictions: what the CDNA head did at every step.

The `Explain` evaluator (`vtjax.eval.evaluation`) rolls out the shown windows of a split (the
`eval.num_samples` windows of samples.png, `vtjax.eval.evaluation.choose_samples`) with the
evaluation protocol and `return_aux`, and writes one PNG per window to
`EVAL_DIR/explain/sample<i>_<trial>_<start>.png`: one column per predicted frame t+1 = 1..T-1,
and the rows

- `truth`, `prediction`: x_{t+1} and the model's x̂_{t+1};
- `mask 0 (x_t)`: the weight of the input frame x_t in the composite, and `mask n` (n = 1..N):
  the weight of x_t moved by kernel n, grey from 0 (black) to 1 (white); at every pixel the
  N + 1 masks sum to one (the softmax of the mask decoder);
- `kernel n`: the k x k CDNA kernel n, enlarged, grey from 0 (black) to the largest kernel value
  of the window (white; the label gives it as "max").

With CBAM attention in the rollout's aux ("spatial_attention" `[B, T-1, h, w, 1]`,
"channel_attention" `[B, T-1, C]`), two more rows: the spatial gate upsampled and overlaid on
the input frame x_t, and the channel gate as a heat strip (channel 0 at the top). Heat colours
are OpenCV's inferno map, 0 dark to 1 bright.

The functions below return RGB uint8 arrays; only `write_pictures` touches the disk.
"""

from __future__ import annotations

import errno
import math
import pathlib

import cv2
import numpy as np

from vtjax import model
from vtjax.eval import evaluation, scores
from vtjax.model import multistep
from vtjax.run import rundata, rundir

MIN_TILE = 64  # frames smaller than this are enlarged (nearest) to at least this height
GAP = 2  # black pixels between tiles
LABEL_WIDTH = 128
HEADER = 16
ATTENTION_KEYS = ("spatial_attention", "channel_attention")


def tile_scale(height: int) -> int:
    """The integer enlargement of an `height`-pixel frame in the pictures."""
    return max(1, math.ceil(MIN_TILE / height))


def grey(values: np.ndarray, scale: int) -> np.ndarray:
    """`[h, w]` values in [0, 1] -> `[h*scale, w*scale, 3]` uint8 grey, round(255 v), nearest."""
    levels = np.round(255 * np.clip(values, 0.0, 1.0)).astype(np.uint8)
    levels = np.repeat(np.repeat(levels, scale, axis=0), scale, axis=1)
    return np.repeat(levels[..., None], 3, axis=-1)


def colour(frame: np.ndarray, scale: int) -> np.ndarray:
    """An RGB frame `[h, w, 3]` in [0, 1] -> enlarged uint8 `[h*scale, w*scale, 3]`."""
    levels = np.round(255 * np.clip(frame, 0.0, 1.0)).astype(np.uint8)
    return np.repeat(np.repeat(levels, scale, axis=0), scale, axis=1)


def kernel_tile(kernel: np.ndarray, vmax: float, size: int) -> np.ndarray:
    """A `[k, k]` kernel as a `[size, size, 3]` tile: grey(kernel / vmax) enlarged by
    size // k and centred on black."""
    k = kernel.shape[0]
    factor = max(1, size // k)
    image = grey(kernel / max(vmax, 1e-12), factor)
    tile = np.zeros((size, size, 3), np.uint8)
    offset = (size - k * factor) // 2
    tile[offset : offset + k * factor, offset : offset + k * factor] = image
    return tile


def heat(values: np.ndarray) -> np.ndarray:
    """`[h, w]` values in [0, 1] -> `[h, w, 3]` RGB uint8 in the inferno colour map."""
    levels = np.round(255 * np.clip(values, 0.0, 1.0)).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def attention_overlay(frame: np.ndarray, spatial: np.ndarray, scale: int) -> np.ndarray:
    """The spatial gate `[h, w]` (a coarser grid than the frame `[H, W, 3]`) in heat colours,
    upsampled (nearest) and blended half and half with the frame; `[H*scale, W*scale, 3]`."""
    base = colour(frame, scale)
    size = (base.shape[1], base.shape[0])
    gate = cv2.resize(heat(spatial), size, interpolation=cv2.INTER_NEAREST)
    return cv2.addWeighted(base, 0.5, gate, 0.5, 0.0)


def channel_strip(channel: np.ndarray, size: int) -> np.ndarray:
    """The channel gate `[C]` as a `[size, size, 3]` heat strip, channel 0 at the top."""
    return cv2.resize(heat(channel[:, None]), (size, size), interpolation=cv2.INTER_NEAREST)


def cell_origin(row: int, column: int, tile: int) -> tuple[int, int]:
    """(y, x) of the top-left pixel of tile (`row`, `column`) in a `grid` picture."""
    return HEADER + row * (tile + GAP), LABEL_WIDTH + column * (tile + GAP)


def grid(rows: list[tuple[str, list[np.ndarray]]], columns: list[str]) -> np.ndarray:
    """Labelled rows of equal-size square tiles `[tile, tile, 3]` -> one RGB uint8 picture,
    row names on the left, column names on top."""
    tile = rows[0][1][0].shape[0]
    height = HEADER + len(rows) * (tile + GAP)
    width = LABEL_WIDTH + len(columns) * (tile + GAP)
    picture = np.zeros((height, width, 3), np.uint8)
    font, white = cv2.FONT_HERSHEY_SIMPLEX, (255, 255, 255)
    for c, name in enumerate(columns):
        _, x = cell_origin(0, c, tile)
        cv2.putText(picture, name, (x + 2, HEADER - 4), font, 0.35, white, 1, cv2.LINE_AA)
    for r, (name, tiles) in enumerate(rows):
        y, _ = cell_origin(r, 0, tile)
        cv2.putText(picture, name, (4, y + tile // 2), font, 0.35, white, 1, cv2.LINE_AA)
        for c, image in enumerate(tiles):
            y, x = cell_origin(r, c, tile)
            picture[y : y + tile, x : x + tile] = image
    return picture


def sample_rows(sample: dict) -> list[tuple[str, list[np.ndarray]]]:
    """The labelled rows of one window's picture (module doc).

    `sample`: "truth" `[T, H, W, 3]`, "prediction" and "inputs" (x_t as fed) `[T-1, H, W, 3]`,
    "masks" `[T-1, H, W, N+1]`, "kernels" `[T-1, k, k, N]`, optionally "spatial_attention"
    `[T-1, h, w, 1]` and "channel_attention" `[T-1, C]`.
    """
    scale = tile_scale(sample["truth"].shape[1])
    tile = sample["truth"].shape[1] * scale
    steps = range(len(sample["prediction"]))
    rows = [
        ("truth", [colour(sample["truth"][t + 1], scale) for t in steps]),
        ("prediction", [colour(sample["prediction"][t], scale) for t in steps]),
    ]
    masks, kernels = sample["masks"], sample["kernels"]
    for n in range(masks.shape[-1]):
        name = "mask 0 (x_t)" if n == 0 else f"mask {n}"
        rows.append((name, [grey(masks[t, ..., n], scale) for t in steps]))
    vmax = float(np.max(kernels))
    for n in range(kernels.shape[-1]):
        tiles = [kernel_tile(kernels[t, ..., n], vmax, tile) for t in steps]
        rows.append((f"kernel {n + 1} max {vmax:.3f}", tiles))
    if "spatial_attention" in sample:
        spatial = sample["spatial_attention"][..., 0]
        tiles = [attention_overlay(sample["inputs"][t], spatial[t], scale) for t in steps]
        rows.append(("CBAM spatial on x_t", tiles))
    if "channel_attention" in sample:
        tiles = [channel_strip(sample["channel_attention"][t], tile) for t in steps]
        rows.append(("CBAM channels", tiles))
    return rows


def sample_picture(sample: dict) -> np.ndarray:
    """One window's picture `[height, width, 3]` RGB uint8 (`sample_rows`)."""
    columns = [f"t+{t + 1}" for t in range(len(sample["prediction"]))]
    return grid(sample_rows(sample), columns)


def input_frames(seen: np.ndarray, predictions: np.ndarray, context_frames: int) -> np.ndarray:
    """The frame x_t the rollout fed at each step t = 0..T-2: `seen[:, t]` (the target as the
    model sees it, `[B, T, H, W, 3]`) for t < context_frames, else its own prediction
    `predictions[:, t-1]` (`[B, T-1, H, W, 3]`)."""
    fed = seen[:, :-1].copy()
    fed[:, context_frames:] = predictions[:, context_frames - 1 : -1]
    return fed


def shown_samples(params, config, iterator, windows: list[int], trial_names) -> list[dict]:
    """Rolls out the windows `windows` (indices in the iterator's order; `iterator` yields one
    window per batch) with aux and returns one `sample_rows` dict per window, plus "trial"
    and "start"."""
    batch = {}
    picked = [iterator.batch_at(0, index) for index in windows]
    for key in picked[0]:
        batch[key] = np.concatenate([p[key] for p in picked])
    context = config.eval.context_frames
    predictions, aux = model.jit_rollout(
        params, config, scores.model_batch(batch), context_frames=context, return_aux=True
    )
    predictions = np.asarray(predictions)
    seen, _ = multistep.model_inputs(config, batch)
    fed = input_frames(np.asarray(seen), predictions, context)
    extra = [key for key in ("masks", "kernels", *ATTENTION_KEYS) if key in aux]
    return [
        {
            "trial": trial_names[int(batch["trial"][i])],
            "start": int(batch["start"][i]),
            "truth": batch[config.model.target][i],
            "prediction": predictions[i],
            "inputs": fed[i],
            **{key: np.asarray(aux[key][i]) for key in extra},
        }
        for i in range(len(windows))
    ]


def write_pictures(folder: pathlib.Path, samples: list[dict]) -> list[pathlib.Path]:
    """`folder/sample<i>_<trial>_<start>.png` for every sample; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for index, sample in enumerate(samples):
        path = folder / f"sample{index}_{sample['trial']}_{sample['start']}.png"
        if not cv2.imwrite(str(path), cv2.cvtColor(sample_picture(sample), cv2.COLOR_RGB2BGR)):
            raise OSError(errno.EIO, f"OpenCV could not write {path.name}")
        paths.append(path)
    return paths


class Explain:
    """The evaluator of the explanation pictures: `<evaluation folder>/explain/`; its part of
    the report is `{"pictures": [paths]}`."""

    name = "explain"
    ablations = ()  # its own rollout of the shown windows, with aux

    @classmethod
    def from_config(cls, config):
        return cls()

    def run(self, opened, scored) -> dict:
        iterator = rundata.split_iterator(
            opened.config, opened.run_data, opened.split, batch_size=1
        )
        windows = evaluation.choose_samples(iterator.windows, opened.config.eval.num_samples)
        samples = shown_samples(
            opened.params, opened.config, iterator, windows, iterator.trial_names
        )
        folder = opened.destination / "explain"
        try:
            with rundir.replacing(folder) as staging:
                names = [path.name for path in write_pictures(staging, samples)]
        except OSError as err:
            raise rundir.write_error(folder, err, "Free space or pass another --out.") from None
        return {"pictures": [folder / name for name in names]}
