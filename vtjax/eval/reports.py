"""Reports of an evaluation: metrics.json, per_step.csv, the per-step plot, sample figures and
GIFs, and the table printed at the end."""

from __future__ import annotations

import csv
import json
import math
import pathlib

import numpy as np

from vtjax.config import Config
from vtjax.eval import metric_registry
from vtjax.eval.ablations import BASELINES


def write_report(out: pathlib.Path, report: dict, samples: list[dict], config: Config) -> None:
    """metrics.json, per_step.csv, per_step.png, samples.png and one GIF per sample."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(report, indent=2) + "\n")
    write_csv(out / "per_step.csv", report)
    plot_per_step(out / "per_step.png", report)
    if samples:
        plot_samples(out / "samples.png", samples, config)
        for index, sample in enumerate(samples):
            name = f"sample{index}_{sample['trial']}_{sample['start']}.gif"
            write_gif(out / name, sample_frames(sample, config))


def write_csv(path: pathlib.Path, report: dict) -> None:
    columns = [
        (method, name)
        for method in BASELINES
        for name in report[method]
        if not name.endswith("_mean")
    ]
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["step", *(f"{method}_{name}" for method, name in columns)])
        for step in range(report["steps"]):
            row = [report[method][name][step] for method, name in columns]
            writer.writerow([step + 1, *("" if v is None else f"{v:.6g}" for v in row)])


# Two means closer than this fraction of the baseline's are a tie: the verdict says "ties".
TIE_FRACTION = 0.01
DIGITS = 4  # decimals of the MAE columns and of the verdict
LABELS = {"mae": "whole-frame MAE", "mae_moving": "moving-region MAE"}


def comparison(value: float, baseline: float, digits: int = DIGITS) -> str:
    """ "beats", "ties" or "trails" for a lower-is-better score against a baseline's: a tie when
    the two print the same at `digits` decimals or differ by at most `TIE_FRACTION` of the
    baseline."""
    if round(value, digits) == round(baseline, digits):
        return "ties"
    if abs(value - baseline) <= TIE_FRACTION * abs(baseline):
        return "ties"
    return "beats" if value < baseline else "trails"


def _relation(report: dict, name: str) -> str:
    """`<verdict> copy_last_frame on <score>: a vs b (+x.x%)` for one MAE score."""
    value = report["model"][f"{name}_mean"]
    baseline = report["copy_last_frame"][f"{name}_mean"]
    change = f" ({100 * (value - baseline) / baseline:+.1f}%)" if baseline else ""
    return (
        f"model {comparison(value, baseline)} copy_last_frame on {LABELS[name]}: "
        f"{value:.{DIGITS}f} vs {baseline:.{DIGITS}f}{change}"
    )


def verdict(report: dict) -> str:
    """The closing lines: the model against copy-last-frame on the whole-frame MAE, then, last,
    on the moving-region MAE, the metric that the inputs under test can move
    (docs/experiments.md). Without a moving pixel in the split, the whole-frame line alone,
    saying so."""
    if report["model"]["mae_moving_mean"] is None:
        return f"{_relation(report, 'mae')} (no moving pixel in this split)"
    return f"{_relation(report, 'mae')}\n{_relation(report, 'mae_moving')}"


def format_table(report: dict) -> str:
    """The summary printed at the end of `evaluate.py` (and `train.py`): per method, the means
    of the whole-frame scores of `vtjax.eval.metric_registry`, and with occlusion those inside and
    outside the box."""
    lines = [
        f"{report['split']} split: {report['windows']} windows of {report['steps']} predicted "
        f"steps, context {report['definitions']['context_frames']}, checkpoint "
        f"{report['checkpoint']['kind']} (step {report['checkpoint']['step']})"
        + (", occluded" if report["occluded"] else ""),
    ]
    tables = [("", metric_registry.WHOLE_FRAME)]
    if "mae_inside_mean" in report["model"]:
        tables.append(("occluded box", metric_registry.REGIONS))
    for title, metrics in tables:
        columns = [metric for metric in metrics if metric.in_table]
        lines.append(f"{title:18}" + "".join(f"{m.label:>{_width(m)}}" for m in columns))
        for method in BASELINES:
            values = report[method]
            lines.append(
                f"{method:18}" + "".join(_cell(values[f"{m.name}_mean"], m) for m in columns)
            )
    lines.append(verdict(report))
    return "\n".join(lines)


def _width(metric: metric_registry.Metric) -> int:
    """A column of at least 9 characters, 2 more than a label longer than 7."""
    return max(9, len(metric.label) + 2)


def _cell(value: float | None, metric: metric_registry.Metric) -> str:
    width = _width(metric)
    return f"{'n/a':>{width}}" if value is None else f"{value:{width}.{metric.digits}f}"


def plot_per_step(path: pathlib.Path, report: dict) -> None:
    """MAE, moving-region MAE and SSIM against the predicted step, model versus baselines
    (paper Figures 5, 7, 9, and the moving region of docs/experiments.md)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.arange(1, report["steps"] + 1)
    styles = {
        "model": dict(color="tab:red", marker="o"),
        "copy_last_frame": dict(color="tab:gray", linestyle="--"),
        "shuffled_action": dict(color="tab:blue", linestyle=":", marker="x"),
    }
    panels = (("mae", "MAE ↓"), ("mae_moving", "moving-region MAE ↓"), ("ssim", "SSIM ↑"))
    fig, axes = plt.subplots(1, len(panels), figsize=(14, 3.6))
    for ax, (name, label) in zip(axes, panels, strict=True):
        for method in BASELINES:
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


def sample_row_names(config: Config) -> list[str]:
    """The row labels of each sample in samples.png, top to bottom."""
    target, condition = config.model.target, config.model.condition
    names = [f"{target}: ground truth", f"{target}: prediction"]
    if condition != "none":
        names.append(f"{condition}: input\n(fed for this step)")
    return names + ["|error| (0-0.5)"] + [f"error > {t}/255" for t in config.eval.error_thresholds]


def sample_images(sample: dict, k: int, thresholds: tuple[int, ...]) -> list[np.ndarray]:
    """The images of predicted step k+1 of one sample, in `sample_row_names` order. The
    condition frame is x_k, the one the model was fed when it predicted frame k+1."""
    truth = np.clip(sample["truth"][k + 1], 0, 1)
    prediction = np.clip(sample["prediction"][k], 0, 1)
    error = np.mean(np.abs(prediction - truth), axis=-1)
    condition = [np.clip(sample["condition"][k], 0, 1)] if "condition" in sample else []
    masks = [error_masked(prediction, truth, t) for t in thresholds]
    return [truth, prediction, *condition, error, *masks]


SAMPLE_TILE_INCHES = 1.4
SAMPLE_DPI = 100


def plot_samples(path: pathlib.Path, samples: list[dict], config: Config) -> None:
    """Per sample, over the steps: the target's ground truth and prediction, the condition
    sense's input frame (models with a condition), the error map and thresholded masks; every
    row labelled (`sample_row_names`). Each row is `SAMPLE_TILE_INCHES * SAMPLE_DPI` pixels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = samples[0]["prediction"].shape[0]
    columns = np.unique(np.linspace(0, steps - 1, min(steps, 7)).round().astype(int))
    row_names = sample_row_names(config)
    rows = len(row_names) * len(samples)
    size = SAMPLE_TILE_INCHES
    fig, axes = plt.subplots(
        rows, len(columns), figsize=(size * len(columns), size * rows), squeeze=False
    )
    for s, sample in enumerate(samples):
        for c, k in enumerate(columns):
            images = sample_images(sample, k, config.eval.error_thresholds)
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
    fig.savefig(path, dpi=SAMPLE_DPI)
    plt.close(fig)


def to_uint8(image: np.ndarray, min_height: int = 128) -> np.ndarray:
    """[0, 1] float `[H, W, 3]` → uint8, enlarged (nearest) so small frames stay visible."""
    scale = max(1, math.ceil(min_height / image.shape[0]))
    image = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


GIF_HEADER = 14  # pixels of the label strip above the panels of a GIF frame


def gif_panel_names(config: Config) -> list[str]:
    """The labels of the panels of a sample GIF, left to right."""
    target, condition = config.model.target, config.model.condition
    names = [f"{target}: truth", f"{target}: prediction", "|error| x4"]
    return names + ([] if condition == "none" else [f"{condition}: input"])


def labelled_row(tiles: list[np.ndarray], labels: list[str]) -> np.ndarray:
    """Equal uint8 tiles `[h, w, 3]` side by side under a `GIF_HEADER`-pixel strip with one
    label per tile: `[GIF_HEADER + h, n w, 3]`, one frame of a GIF."""
    import cv2

    width = tiles[0].shape[1]
    header = np.zeros((GIF_HEADER, width * len(tiles), 3), np.uint8)
    for i, label in enumerate(labels):
        position = (i * width + 2, GIF_HEADER - 4)
        font, white = cv2.FONT_HERSHEY_SIMPLEX, (255, 255, 255)
        cv2.putText(header, label, position, font, 0.3, white, 1, cv2.LINE_AA)
    return np.concatenate([header, np.concatenate(tiles, axis=1)], axis=0)


def sample_frames(sample: dict, config: Config) -> list[np.ndarray]:
    """GIF frames for steps 1..T-1: ground truth | prediction | |error| ×4 | the condition frame
    fed for that step (models with a condition), enlarged by `to_uint8`, side by side under a
    `GIF_HEADER`-pixel strip of labels (`gif_panel_names`) and the step."""

    names = gif_panel_names(config)
    frames = []
    for k, prediction in enumerate(sample["prediction"]):
        truth = sample["truth"][k + 1]
        error = np.clip(np.abs(prediction - truth) * 4, 0, 1)
        panels = [truth, prediction, error]
        if "condition" in sample:
            panels.append(sample["condition"][k])
        tiles = [to_uint8(panel) for panel in panels]
        labels = [f"{names[0]} t+{k + 1}", *names[1:]]
        frames.append(labelled_row(tiles, labels))
    return frames


def write_gif(path: pathlib.Path, frames: list[np.ndarray], fps: float = 4.0) -> None:
    """An endlessly looping animated GIF (Pillow, which matplotlib depends on)."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
