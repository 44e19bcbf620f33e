"""TensorBoard event files of a run, under `WORKDIR/tensorboard/`, for watching training live
(`tensorboard --logdir WORKDIR`). `metrics.jsonl` stays the record; the events repeat its rows.

`train.tensorboard` says whether to write them: true, false, or "auto" (the default: when
tensorboardX, the `tensorboard` extra, is installed). tensorboardX writes the event files
without TensorFlow or the TensorBoard server; it imports PyTorch when PyTorch is installed,
which costs a few seconds at the start of a run.

- Training (`open_training_log`): the scalars `SCALARS` of every train and validation row,
  tagged `train/<name>` and `val/<name>` at the row's step. A resumed run purges the events
  after the step it resumed from, as metrics.jsonl moves its rows of those steps aside.
- Evaluation (`write_evaluation`, for evaluation folders inside the run directory such as
  `eval/` and `eval-val/`; an `--out` elsewhere writes no events): at the checkpoint's step,
  the mean scores of the model and the baselines (`<eval folder>/<method>/<score>`) and one
  image per shown sample: its GIF frames (`vtjax.eval.reports.sample_frames`) stacked top to
  bottom (`<eval folder>/sample<i>`).

Only process 0 writes.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np

from vtjax.config import Config, ConfigError
from vtjax.eval import ablations, metric_registry, reports
from vtjax.run import distributed, rundir

FOLDER = "tensorboard"
INSTALL = "pip install 'vtjax[tensorboard]' (or pip install tensorboardX)"
SCALARS = {
    "train": ("loss", "grad_norm", "steps_per_s", "examples_per_s"),
    "val": (
        "mae",
        "mae_moving",
        "ssim",
        "psnr",
        "copy_last_frame_mae",
        "copy_last_frame_mae_moving",
    ),
}
FLUSH_SECONDS = 10  # how stale the live view may get; metrics.jsonl is written at once


def available() -> bool:
    """Whether tensorboardX can be imported."""
    return importlib.util.find_spec("tensorboardX") is not None


def enabled(setting: bool | str) -> bool:
    """Whether `train.tensorboard` = `setting` writes events here; true without tensorboardX
    is a ConfigError saying how to install it."""
    if setting == "auto":
        return available()
    if setting and not available():
        raise ConfigError(
            f"train.tensorboard=true, but tensorboardX is not installed: {INSTALL}, or set "
            "train.tensorboard=false"
        )
    return bool(setting)


class EventLog:
    """An open event file in `WORKDIR/tensorboard/` (`purge_step`: hide the earlier files'
    events from that step on)."""

    def __init__(self, workdir: pathlib.Path, purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        self.folder = pathlib.Path(workdir) / FOLDER
        try:
            self.writer = SummaryWriter(
                logdir=str(self.folder), purge_step=purge_step, flush_secs=FLUSH_SECONDS
            )
        except OSError as err:
            raise rundir.write_error(
                self.folder, err, "Free space, or set train.tensorboard=false."
            ) from None

    def write(self, row: dict) -> None:
        """The `SCALARS` of a metrics.jsonl row (those present and not null)."""
        for name in SCALARS.get(row["split"], ()):
            if row.get(name) is not None:
                self.writer.add_scalar(f"{row['split']}/{name}", row[name], row["step"])

    def image(self, tag: str, image: np.ndarray, step: int) -> None:
        """An RGB uint8 image `[H, W, 3]`."""
        self.writer.add_image(tag, image, step, dataformats="HWC")

    def close(self) -> None:
        self.writer.close()


class Mirrored:
    """A metrics log whose rows also go to an event log, when there is one."""

    def __init__(self, log: rundir.MetricsLog, events: EventLog | None):
        self.log, self.events = log, events

    def write(self, row: dict) -> None:
        self.log.write(row)
        if self.events is not None:
            self.events.write(row)


def open_training_log(config: Config, workdir: pathlib.Path, resumed_step: int) -> EventLog | None:
    """The training run's event log on process 0 when `train.tensorboard` asks for it (None
    elsewhere); events after `resumed_step` (0: a fresh start) are purged. Every process
    stops with the same error when it cannot be opened."""

    def open_log() -> EventLog | None:
        if not enabled(config.train.tensorboard):
            return None
        return EventLog(workdir, purge_step=resumed_step + 1)

    return distributed.on_main(open_log)


def write_evaluation(
    workdir: pathlib.Path, config: Config, report: dict, samples: list[dict], folder: str
) -> None:
    """The evaluation's scores and sample images (module doc), tagged under `folder` (the
    evaluation folder's name), when `train.tensorboard` asks for them. An evaluation is not
    stopped for want of tensorboardX or of a writable `WORKDIR/tensorboard/` (an evaluation
    `--out` elsewhere may read a run it cannot write): it says so and writes no events."""
    try:
        if not enabled(config.train.tensorboard):
            return
        log = EventLog(workdir)
    except (ConfigError, rundir.RunDirError) as err:
        print(f"no TensorBoard events: {err}", file=sys.stderr)
        return
    step = report["checkpoint"]["step"]
    try:
        for method in ablations.BASELINES:
            for metric in metric_registry.WHOLE_FRAME:
                value = report[method][f"{metric.name}_mean"]
                if value is not None:
                    log.writer.add_scalar(f"{folder}/{method}/{metric.name}", value, step)
        for index, sample in enumerate(samples):
            frames = reports.sample_frames(sample, config)
            log.image(f"{folder}/sample{index}", np.concatenate(frames, axis=0), step)
    finally:
        log.close()
