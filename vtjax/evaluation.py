"""Evaluation protocol, baselines, reports and prediction without future frames.

Protocol (docs/model.md, "Evaluation"): every window of the split is rolled out with only its first
`eval.context_frames` frames (1 by default, as in the paper) given as ground truth; the other
frames are the model's own predictions. Each predicted step k = 1..T-1 is scored with MAE, SSIM
and PSNR (`vtjax.metrics`), averaged over windows, and the per-step values are averaged again
for the means. Two baselines are scored on the same windows:

- `copy_last_frame`: x_hat_k = the last ground-truth input frame as the model sees it,
  x_{min(k-1, c-1)} for c context frames (x_0 for the default c = 1; occluded when the inputs
  are);
- `shuffled_action`: the same model and parameters, with each window's action sequence randomly
  permuted in time (seed `eval.seed`), so the actions no longer describe the motion.

`evaluate()` writes `DIR/eval/` (or `DIR/eval-<split>[-occluded]/`): metrics.json,
per_step.csv, per_step.png, samples.png and one GIF per shown sample.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import pathlib
from collections.abc import Iterable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import checkpoint, data, metrics, model, rollout
from vtjax import config as config_lib
from vtjax import state as state_lib
from vtjax.config import Config
from vtjax.data import format as data_format
from vtjax.progress import Progress

METHODS = ("model", "copy_last_frame", "shuffled_action")
SCORES = ("mae", "ssim", "psnr")
REGION_COLUMNS = ("mae_inside", "mae_outside", "ssim_inside", "ssim_outside")
MODEL_KEYS = ("vision", "tactile", "action", "vision_input", "occlusion_mask")

DEFINITIONS = {
    **metrics.DEFINITIONS,
    "step": "step k scores predicted frame k of a window (k = 1..T-1); frame 0 and frames "
    "< context_frames are ground-truth inputs",
    "per_step": "mean over all windows of the split of the per-frame score at that step",
    "mean": "mean of the per-step values (every step weighs the same)",
    "copy_last_frame": "x_hat_k = the last ground-truth input frame x_{min(k-1, c-1)} for c "
    "context frames (x_0 when c = 1), as the model sees it (occluded when the inputs are)",
    "shuffled_action": "the same model with each window's action sequence randomly permuted in "
    "time (seed eval.seed); equals the model when model.use_action is false",
    "inside/outside": "with occlusion: MAE and PSNR over the pixels inside (outside) the "
    "occluded box of each predicted frame, SSIM averaged over the SSIM-map positions whose "
    "window centre is inside (outside); frames with an empty region are left out",
}


# --------------------------------------------------------------------------------------------
# Baselines and per-batch scores (pure functions, jitted below)


def copy_last_frame(target: jax.Array, context_frames: int) -> jax.Array:
    """The copy-last-frame prediction: `[B, T, H, W, C]` → `[B, T-1, H, W, C]`."""
    last_input = np.minimum(np.arange(target.shape[1] - 1), context_frames - 1)
    return target[:, last_input]


def shuffle_actions(action: jax.Array, key: jax.Array) -> jax.Array:
    """Each sample's actions `[B, T, A]` permuted along time by its own random permutation."""
    b, t = action.shape[:2]
    order = jax.vmap(lambda k: jax.random.permutation(k, t))(jax.random.split(key, b))
    return jnp.take_along_axis(action, order[:, :, None], axis=1)


def frame_scores(prediction: jax.Array, target: jax.Array) -> dict[str, jax.Array]:
    """MAE, SSIM and PSNR of every frame: `[B, S, H, W, C]` pairs → `{name: [B, S]}`."""
    return {
        "mae": metrics.mae(prediction, target),
        "ssim": metrics.ssim(prediction, target),
        "psnr": metrics.psnr(prediction, target),
    }


def region_scores(prediction, target, mask) -> dict[str, jax.Array]:
    """Scores inside and outside a region, `mask` `[B, S, H, W, 1]` (1 inside).

    Returns `{"mae_inside": [B, S], ..., "mae_inside_n": [B, S]}`; the `_n` entries are 1 where
    the region is non-empty for that frame, so empty regions can be left out of the means.
    """
    pad = metrics.SSIM_WINDOW // 2
    error = jnp.abs(prediction - target)
    ssim_map = metrics.ssim_map(prediction, target)
    channels = prediction.shape[-1]
    out = {}
    for name, region in (("inside", mask), ("outside", 1.0 - mask)):
        pixels = jnp.sum(region, axis=(-3, -2, -1)) * channels
        safe = jnp.maximum(pixels, 1.0)
        sq = jnp.sum(jnp.square(error) * region, axis=(-3, -2, -1)) / safe
        centre = region[..., pad:-pad, pad:-pad, :]
        positions = jnp.sum(centre, axis=(-3, -2, -1)) * channels
        out[f"mae_{name}"] = jnp.sum(error * region, axis=(-3, -2, -1)) / safe
        out[f"psnr_{name}"] = 10.0 * jnp.log10(1.0 / jnp.maximum(sq, metrics.MSE_FLOOR))
        out[f"ssim_{name}"] = jnp.sum(ssim_map * centre, axis=(-3, -2, -1)) / jnp.maximum(
            positions, 1.0
        )
        out[f"mae_{name}_n"] = out[f"psnr_{name}_n"] = (pixels > 0).astype(jnp.float32)
        out[f"ssim_{name}_n"] = (positions > 0).astype(jnp.float32)
    return out


def batch_scores(
    params, batch: dict, key, *, config: Config, context_frames: int, methods: tuple[str, ...]
):
    """Scores of `methods` on one batch: `({method: {score: [B, T-1]}}, model predictions)`.

    With an "occlusion_mask" in the batch (and vision as the target), also inside/outside scores.
    """
    truth = batch[config.model.target][:, 1:]
    seen, _ = rollout.model_inputs(config, batch)  # the target frames as the model sees them
    predictions = model.rollout(params, config, batch, context_frames=context_frames)
    candidates = {"model": lambda: predictions}
    candidates["copy_last_frame"] = lambda: copy_last_frame(seen, context_frames)
    candidates["shuffled_action"] = lambda: model.rollout(
        params,
        config,
        {**batch, "action": shuffle_actions(batch["action"], key)},
        context_frames=context_frames,
    )
    regions = "occlusion_mask" in batch and config.model.target == "vision"
    scores = {}
    for method in methods:
        prediction = candidates[method]()
        scores[method] = frame_scores(prediction, truth)
        if regions:
            scores[method].update(region_scores(prediction, truth, batch["occlusion_mask"][:, 1:]))
    return scores, predictions


@functools.cache
def _jitted_batch_scores(config: Config, context_frames: int, methods: tuple[str, ...]):
    return jax.jit(
        functools.partial(
            batch_scores, config=config, context_frames=context_frames, methods=methods
        )
    )


# --------------------------------------------------------------------------------------------
# Looping over a split


def model_batch(batch: dict) -> dict:
    """The arrays of a data batch that the jitted functions read (drops trial names etc.)."""
    return {key: batch[key] for key in MODEL_KEYS if key in batch}


def pad_batch(batch: dict, size: int) -> tuple[dict, np.ndarray]:
    """Pads a short final batch to `size` windows by repeating its last one, so every batch
    has one shape and compiles once. Returns (batch, weights `[size]` with 0 for the padding)."""
    n = len(batch["action"])
    weights = np.zeros(size, np.float32)
    weights[:n] = 1.0
    if n == size:
        return batch, weights
    index = np.minimum(np.arange(size), n - 1)
    return {key: np.asarray(value)[index] for key, value in batch.items()}, weights


class Accumulator:
    """Weighted per-step sums of scores over windows."""

    def __init__(self):
        self.sums: dict[tuple[str, str], np.ndarray] = {}
        self.counts: dict[tuple[str, str], np.ndarray] = {}

    def add(self, scores: dict[str, dict[str, np.ndarray]], weights: np.ndarray) -> None:
        for method, values in scores.items():
            for name, value in values.items():
                if name.endswith("_n"):
                    continue
                w = np.broadcast_to(weights[:, None] * values.get(name + "_n", 1.0), value.shape)
                key = (method, name)
                self.sums[key] = self.sums.get(key, 0.0) + np.sum(value * w, axis=0)
                self.counts[key] = self.counts.get(key, 0.0) + np.sum(w, axis=0)

    def per_step(self) -> dict[str, dict[str, list[float | None]]]:
        """`{method: {score: [value per step]}}`; None where no frame had that region."""
        out: dict[str, dict[str, list]] = {}
        for (method, name), total in self.sums.items():
            count = self.counts[(method, name)]
            values = [float(s / c) if c > 0 else None for s, c in zip(total, count, strict=True)]
            out.setdefault(method, {})[name] = values
        return out


def _mean(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def summarise(per_step: dict[str, dict[str, list]]) -> dict[str, dict[str, Any]]:
    """Adds `<score>_mean` next to every per-step list."""
    out = {}
    for method, values in per_step.items():
        out[method] = dict(values)
        for name, steps in values.items():
            out[method][f"{name}_mean"] = _mean(steps)
    return out


def choose_samples(windows: np.ndarray, n: int) -> list[int]:
    """Indices of `n` windows to show from `windows` `[N, 2]` (trial index, start): the first
    window of each trial, then, for splits with fewer trials, windows spread evenly over the
    rest."""
    firsts = [int(i) for i in np.flatnonzero(np.diff(windows[:, 0], prepend=-1) != 0)][:n]
    others = [i for i in range(len(windows)) if i not in firsts]
    extra = n - len(firsts)
    if extra > 0 and others:
        count = min(extra, len(others))
        picks = np.linspace(0, len(others) - 1, count + 2)[1:-1].round().astype(int)
        firsts += [others[i] for i in picks]
    return sorted(set(firsts))


def score_split(
    params,
    config: Config,
    batches: Iterable[dict],
    *,
    context_frames: int,
    methods: tuple[str, ...] = METHODS,
    shown: Iterable[int] = (),
    trial_names: list[str] | None = None,
    total: int | None = None,
    label: str = "eval",
) -> tuple[dict, int, list[dict]]:
    """Rolls out every batch and averages the scores per step.

    Returns (`{method: {score: [per step], score_mean: float}}`, number of windows, shown
    samples). `shown` are window indices in iteration order; each shown sample is a dict with
    "trial" (a name from `trial_names`), "start", "truth" `[T, H, W, C]` and "prediction"
    `[T-1, H, W, C]` (numpy).
    """
    fn = _jitted_batch_scores(state_lib.compile_key(config), context_frames, methods)
    key = jax.random.PRNGKey(config.eval.seed)
    accumulator = Accumulator()
    shown = set(shown)
    samples: list[dict] = []
    windows = 0
    progress = Progress(total, label, unit="batches") if total else None
    batch_size = None
    for index, raw in enumerate(batches):
        batch_size = batch_size or len(raw["action"])
        padded, weights = pad_batch(raw, batch_size)
        scores, predictions = fn(params, model_batch(padded), jax.random.fold_in(key, index))
        accumulator.add(jax.device_get(scores), weights)
        n = len(raw["action"])
        for i in range(n):
            if windows + i in shown:
                trial = int(raw["trial"][i])
                samples.append(
                    {
                        "trial": trial_names[trial] if trial_names else str(trial),
                        "start": int(raw["start"][i]),
                        "truth": np.asarray(raw[config.model.target][i]),
                        "prediction": np.asarray(predictions[i]),
                    }
                )
        windows += n
        if progress:
            progress.update(index + 1, force=index + 1 == total, windows=windows)
    if progress:
        progress.close()
    return summarise(accumulator.per_step()), windows, samples


# --------------------------------------------------------------------------------------------
# Restoring a run


def occlusion_setting(config: Config):
    """What `data.WindowIterator` takes as `occlusion`: None, "state" or a box tuple."""
    if not config.data.occlude:
        return None
    return tuple(config.data.occlusion_box) if config.data.occlusion_box else "state"


def dataset_root(config: Config) -> pathlib.Path:
    """The configured data root, or the built-in synthetic dataset (generated on first use)."""
    d = config.data
    if d.root:
        return pathlib.Path(d.root)
    return pathlib.Path(
        data.ensure_synthetic(
            d.synthetic_dir, d.synthetic_objects, d.synthetic_trials, d.image_size, d.synthetic_seed
        )
    )


def load_data(config: Config, root: str | pathlib.Path) -> data.Dataset:
    """Validates and decodes the trials under `root`; a trial needs one window of
    `data.seq_len` frames."""
    d = config.data
    return data.load_dataset(root, d.image_size, d.skip_defective, min_frames=d.seq_len)


def restore_run(workdir: str | pathlib.Path, kind: str | None = None):
    """(params, config, meta, kind) of a run's best checkpoint (the latest if none is best)."""
    if not (pathlib.Path(workdir) / "checkpoints").is_dir():
        raise FileNotFoundError(
            f"{workdir} holds no checkpoint: train first with "
            f"python train.py --config configs/NAME --workdir {workdir}"
        )
    with checkpoint.Checkpoints(workdir) as checkpoints:
        if kind is None:
            kind = "best" if checkpoints.step("best") is not None else "latest"
        if checkpoints.step(kind) is None:
            raise FileNotFoundError(
                f"{workdir} holds no checkpoint: train first with "
                f"python train.py --config configs/NAME --workdir {workdir}"
            )
        meta = checkpoints.meta(kind)
        config = config_lib.from_dict(meta["config"])
        state, meta = checkpoints.restore(kind, state_lib.abstract_state(config))
    return state.params, config, meta, kind


def window_iterator(*args, **kwargs) -> data.WindowIterator:
    """`data.WindowIterator(...)`, its complaints about the settings (a batch larger than the
    split, missing contact boxes for occlusion) raised as `data.DataError` for the CLIs."""
    try:
        return data.WindowIterator(*args, **kwargs)
    except ValueError as err:
        raise data.DataError(str(err)) from None


def split_iterator(config: Config, dataset, names, stats, *, occlusion=None, batch_size=None):
    """One pass over the windows of `names` in a fixed order."""
    return window_iterator(
        dataset,
        names,
        stats,
        seq_len=config.data.seq_len,
        stride=config.data.stride,
        batch_size=batch_size or config.eval.batch_size,
        seed=config.eval.seed,
        shuffle=False,
        drop_remainder=False,
        occlusion=occlusion,
        prefetch=config.data.prefetch,
    )


def output_dir(workdir: pathlib.Path, config: Config, split: str, occlude: bool) -> pathlib.Path:
    """`DIR/eval/` for the run's own protocol; `DIR/eval-<split>[-occluded]/` when the split or
    the occlusion differs from the run's config, so no variant overwrites another."""
    suffix = f"-{split}" if split != config.eval.split else ""
    if occlude and not config.data.occlude:
        suffix += "-occluded"
    return workdir / f"eval{suffix}"


def evaluate(
    workdir: str | pathlib.Path,
    *,
    split: str | None = None,
    occlude: bool | None = None,
    out: str | pathlib.Path | None = None,
) -> dict:
    """Scores the best checkpoint of a run on a split and writes the report. Returns the
    contents of metrics.json."""
    workdir = pathlib.Path(workdir)
    params, trained, meta, kind = restore_run(workdir)
    split = split or trained.eval.split
    occlude = trained.data.occlude if occlude is None else occlude
    destination = pathlib.Path(out) if out else output_dir(workdir, trained, split, occlude)
    config = config_lib.replace(trained, data={"occlude": occlude})
    names = meta["splits"][split]
    if not names:
        raise data.DataError(f"the {split} split of this run is empty")
    dataset = load_data(config, meta["data_root"])
    stats = data.ActionStats.from_dict(meta["action_stats"])
    iterator = split_iterator(config, dataset, names, stats, occlusion=occlusion_setting(config))
    results, windows, samples = score_split(
        params,
        config,
        iter(iterator),
        context_frames=config.eval.context_frames,
        shown=choose_samples(iterator.windows, config.eval.num_samples),
        trial_names=iterator.trial_names,
        total=len(iterator),
        label=f"eval {split}",
    )
    report = {
        **{method: results[method] for method in METHODS},
        "definitions": {**DEFINITIONS, "context_frames": config.eval.context_frames},
        "split": split,
        "trials": list(names),
        "windows": windows,
        "steps": config.data.seq_len - 1,
        "checkpoint": {"kind": kind, "step": meta["step"]},
        "occluded": config.data.occlude,
        "target": config.model.target,
        "config": config.name,
    }
    write_report(destination, report, samples, config)
    print(format_table(report))
    print(f"wrote {destination}/")
    return report


# --------------------------------------------------------------------------------------------
# Reports


def write_report(out: pathlib.Path, report: dict, samples: list[dict], config: Config) -> None:
    """metrics.json, per_step.csv, per_step.png, samples.png and one GIF per sample."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(report, indent=2) + "\n")
    write_csv(out / "per_step.csv", report)
    plot_per_step(out / "per_step.png", report)
    if samples:
        plot_samples(out / "samples.png", samples, config.eval.error_thresholds)
        for index, sample in enumerate(samples):
            name = f"sample{index}_{sample['trial']}_{sample['start']}.gif"
            write_gif(out / name, sample_frames(sample))


def write_csv(path: pathlib.Path, report: dict) -> None:
    columns = [
        (method, name)
        for method in METHODS
        for name in report[method]
        if not name.endswith("_mean")
    ]
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", *(f"{method}_{name}" for method, name in columns)])
        for step in range(report["steps"]):
            row = [report[method][name][step] for method, name in columns]
            writer.writerow([step + 1, *("" if v is None else f"{v:.6g}" for v in row)])


def format_table(report: dict) -> str:
    """The summary printed at the end of `evaluate.py`."""
    lines = [
        f"{report['split']} split: {report['windows']} windows of {report['steps']} predicted "
        f"steps, context {report['definitions']['context_frames']}, checkpoint "
        f"{report['checkpoint']['kind']} (step {report['checkpoint']['step']})"
        + (", occluded" if report["occluded"] else ""),
        f"{'':18}{'MAE':>9}{'SSIM':>9}{'PSNR':>9}",
    ]
    for method in METHODS:
        values = report[method]
        lines.append(
            f"{method:18}{values['mae_mean']:9.4f}{values['ssim_mean']:9.4f}"
            f"{values['psnr_mean']:9.2f}"
        )
    if "mae_inside_mean" in report["model"]:
        lines.append(f"{'occluded box':18}{'MAE in':>9}{'MAE out':>9}{'SSIM in':>9}{'SSIM out':>9}")
        for method in METHODS:
            values = [report[method][f"{n}_mean"] for n in REGION_COLUMNS]
            lines.append(f"{method:18}" + "".join(_cell(v) for v in values))
    model_mae = report["model"]["mae_mean"]
    copy_mae = report["copy_last_frame"]["mae_mean"]
    verdict = "beats" if model_mae < copy_mae else "does NOT beat"
    lines.append(
        f"model {verdict} copy_last_frame on MAE: {model_mae:.4f} vs {copy_mae:.4f} "
        f"({100 * (model_mae - copy_mae) / copy_mae:+.1f}%)"
    )
    return "\n".join(lines)


def _cell(value: float | None) -> str:
    return f"{'n/a':>9}" if value is None else f"{value:9.4f}"


def plot_per_step(path: pathlib.Path, report: dict) -> None:
    """MAE and SSIM against the predicted step, model versus baselines (paper Figures 5, 7, 9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(1, report["steps"] + 1)
    styles = {
        "model": dict(color="tab:red", marker="o"),
        "copy_last_frame": dict(color="tab:gray", linestyle="--"),
        "shuffled_action": dict(color="tab:blue", linestyle=":", marker="x"),
    }
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, name, label in ((axes[0], "mae", "MAE ↓"), (axes[1], "ssim", "SSIM ↑")):
        for method in METHODS:
            values = [np.nan if v is None else v for v in report[method][name]]
            ax.plot(steps, values, label=method, **styles[method])
        ax.set_xlabel("predicted time step")
        ax.set_ylabel(label)
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(
        f"{report['config']}: {report['target']} prediction, {report['split']} split"
        + (" (occluded)" if report["occluded"] else "")
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def error_masked(prediction: np.ndarray, truth: np.ndarray, threshold: int) -> np.ndarray:
    """The prediction with every pixel whose error exceeds `threshold`/255 (largest over the
    channels) painted magenta, as the thresholded error masks of the paper's figures."""
    wrong = np.max(np.abs(prediction - truth), axis=-1) > threshold / 255.0
    out = prediction.copy()
    out[wrong] = (1.0, 0.0, 1.0)
    return out


def plot_samples(path: pathlib.Path, samples: list[dict], thresholds: tuple[int, ...]) -> None:
    """Per sample: ground truth, prediction, error map and thresholded masks over the steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = samples[0]["prediction"].shape[0]
    columns = np.unique(np.linspace(0, steps - 1, min(steps, 7)).round().astype(int))
    row_names = ["ground truth", "prediction", "|error| (0-0.5)"] + [
        f"error > {t}/255" for t in thresholds
    ]
    rows = len(row_names) * len(samples)
    fig, axes = plt.subplots(
        rows, len(columns), figsize=(1.4 * len(columns), 1.4 * rows), squeeze=False
    )
    for s, sample in enumerate(samples):
        for c, k in enumerate(columns):
            truth = np.clip(sample["truth"][k + 1], 0, 1)
            prediction = np.clip(sample["prediction"][k], 0, 1)
            error = np.mean(np.abs(prediction - truth), axis=-1)
            images = [truth, prediction, error] + [
                error_masked(prediction, truth, t) for t in thresholds
            ]
            for r, image in enumerate(images):
                ax = axes[s * len(row_names) + r, c]
                if image.ndim == 2:
                    ax.imshow(image, cmap="inferno", vmin=0.0, vmax=0.5)
                else:
                    ax.imshow(image)
                ax.set_xticks([])
                ax.set_yticks([])
                if s == 0 and r == 0:
                    ax.set_title(f"t+{k + 1}", fontsize=8)
                if c == 0:
                    label = row_names[r]
                    if r == 0:
                        label = f"{sample['trial']}@{sample['start']}\n{label}"
                    ax.set_ylabel(label, fontsize=6)
    fig.tight_layout(pad=0.3)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _to_uint8(image: np.ndarray, min_height: int = 128) -> np.ndarray:
    """[0, 1] float `[H, W, 3]` → uint8, enlarged (nearest) so small frames stay visible."""
    scale = max(1, math.ceil(min_height / image.shape[0]))
    image = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def sample_frames(sample: dict) -> list[np.ndarray]:
    """GIF frames: ground truth | prediction | |error| ×4, side by side, for steps 1..T-1."""
    frames = []
    for k, prediction in enumerate(sample["prediction"]):
        truth = sample["truth"][k + 1]
        error = np.clip(np.abs(prediction - truth) * 4, 0, 1)
        frames.append(_to_uint8(np.concatenate([truth, prediction, error], axis=1)))
    return frames


def write_gif(path: pathlib.Path, frames: list[np.ndarray], fps: float = 4.0) -> None:
    """An endlessly looping animated GIF (Pillow, which matplotlib depends on)."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


# --------------------------------------------------------------------------------------------
# Prediction without future frames


def predict(
    workdir: str | pathlib.Path,
    trial: str | pathlib.Path,
    out: str | pathlib.Path,
    *,
    steps: int | None = None,
) -> np.ndarray:
    """Predicts a recorded trial from its first frame(s) of the target sense, its condition
    frames and its actions; no future target frame is read.

    Writes `OUT/pred_XXX.png` (frame XXX of the trial) and `OUT/prediction.gif`; returns the
    predictions `[S, H, W, 3]` for frames c..c+S-1 (S = trial length - c by default, c =
    `eval.context_frames`).
    """
    params, config, meta, _ = restore_run(workdir)
    stats = data.ActionStats.from_dict(meta["action_stats"])
    recorded = read_trial(pathlib.Path(trial), config.data.image_size)
    context = config.eval.context_frames
    length = recorded.n_frames
    steps = length - context if steps is None else min(steps, length - context)
    if steps < 1:
        raise data.DataError(f"{trial}: {length} frames leave nothing to predict")
    frames = context + steps
    target, condition = config.model.target, config.model.condition
    images = {"vision": recorded.vision, "tactile": recorded.tactile}
    # The target's future frames are zeros: after the context the rollout feeds back its own
    # predictions, and the tests check that those frames never change the output.
    known = images[target][:context].astype(np.float32) / 255.0
    future = np.zeros((frames - context, *known.shape[1:]), np.float32)
    batch = {
        target: np.concatenate([known, future])[None],
        "action": data.normalize_actions(recorded.actions[:frames], stats)[None],
    }
    if condition != "none":
        batch[condition] = (images[condition][:frames].astype(np.float32) / 255.0)[None]
    predictions = model.jit_rollout(params, config, batch, context_frames=context)
    predictions = np.clip(np.asarray(predictions[0, context - 1 :]), 0.0, 1.0)
    write_predictions(pathlib.Path(out), predictions, first=context)
    return predictions


def read_trial(path: pathlib.Path, image_size: int):
    """One recorded trial (a folder or .npz beside its dataset.json), frames resized."""
    meta, problems = data_format.read_dataset_meta(path.parent)
    trial = None
    if meta is not None:
        trial, problems = data_format.read_trial(path, meta, image_size, min_frames=2)
    if trial is None:
        raise data.DataError("\n".join(str(p) for p in problems))
    return trial


def write_predictions(out: pathlib.Path, predictions: np.ndarray, first: int) -> None:
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    frames = [_to_uint8(p, min_height=0) for p in predictions]
    for index, frame in enumerate(frames):
        Image.fromarray(frame).save(out / f"pred_{first + index:03d}.png")
    write_gif(out / "prediction.gif", [_to_uint8(p) for p in predictions])
