"""Reports of an evaluation: metrics.json, per_step.csv, the per-step plot, sample figures and
GIFs, and the table printed at the end."""

from __future__ import annotations

import csv
import json
import math
import pathlib

import numpy as np

from vtjax.config import Config
from vtjax.scores import METHODS, REGION_COLUMNS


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


def to_uint8(image: np.ndarray, min_height: int = 128) -> np.ndarray:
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
        frames.append(to_uint8(np.concatenate([truth, prediction, error], axis=1)))
    return frames


def write_gif(path: pathlib.Path, frames: list[np.ndarray], fps: float = 4.0) -> None:
    """An endlessly looping animated GIF (Pillow, which matplotlib depends on)."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
