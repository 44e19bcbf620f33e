"""Prediction of a recorded trial without its future frames: from the first frame(s) of the
target sense, the condition frames and the actions."""

from __future__ import annotations

import pathlib

import numpy as np

from vtjax import data, model
from vtjax.data import format as data_format
from vtjax.eval import reports
from vtjax.run import restore, rundir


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
    if steps is not None and steps < 1:
        raise data.DataError(f"--steps {steps}: give the number of frames to predict, >= 1")
    trial = pathlib.Path(trial)
    if not trial.exists():
        raise data.DataError(
            f"--trial {trial}: no such trial folder or .npz file; pass one trial of a dataset "
            "(a folder or .npz beside the dataset's dataset.json)"
        )
    params, config, meta, _ = restore.restore_best(workdir)
    stats = data.ActionStats.from_dict(meta["action_stats"])
    recorded = read_trial(trial, config.data.image_size)
    context = config.eval.context_frames
    length = recorded.n_frames
    steps = length - context if steps is None else min(steps, length - context)
    if steps < 1:
        raise data.DataError(
            f"--trial {trial}: its {length} frames leave nothing to predict after the "
            f"{context} context frame(s)"
        )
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
    if config.model.condition_imprint:
        batch["tactile_ref"] = (recorded.tactile_ref.astype(np.float32) / 255.0)[None]
    predictions = model.jit_rollout(params, config, batch, context_frames=context)
    predictions = np.clip(np.asarray(predictions[0, context - 1 :]), 0.0, 1.0)
    out = rundir.writable(out, "--out")
    try:
        with rundir.replacing(out) as staging:
            write_predictions(staging, predictions, first=context)
    except OSError as err:
        raise rundir.write_error(out, err, "Free space or pass another --out.") from None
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
    frames = [reports.to_uint8(p, min_height=0) for p in predictions]
    for index, frame in enumerate(frames):
        Image.fromarray(frame).save(out / f"pred_{first + index:03d}.png")
    reports.write_gif(out / "prediction.gif", [reports.to_uint8(p) for p in predictions])
