"""Diagnostic, not a vtjax option: train a P1 config with its tactile frames replaced by images
that show the hidden a_roll as a grey level, 128 + 40 log(a_roll / 0.126) (0.126 m/s^2 is the
prior's median), so that the condition path gets a clean per-trial value, or with
TOUCH_HELD_IMPRINT=1 by the trial's own frame of deepest indentation on every frame (the real
imprint, never released); TOUCH_GAIN=G scales every frame's difference from the trial's
no-contact reference frame by G (the imprint G times deeper in contrast, the gel the same) and
keeps the trial's own frames; TOUCH_MINUS_REF=G shows 128 + G times each frame's difference
from that reference, the imprint alone on a flat grey (the usual DIGIT preprocessing):

- TOUCH_HALF=1: only the left half shows the level, the right half stays 128 (a contrast,
  which the encoders' LayerNorms keep); without it the whole frame is flat (which they remove);
- TOUCH_CONTACT_ONLY=1: the level only on frames in contact, 128 elsewhere, as touch feels it;
- TOUCH_NO_ENC0_NORM=1: the condition encoder's enc0 without its LayerNorm.

Run from the repository root with train.py's arguments (README.md here)."""

import dataclasses
import math
import os
import sys

import numpy as np

import train
from vtjax import data
from vtjax.model import predictor

load_dataset = data.load_dataset


def with_a_roll_image(*args, **kwargs):
    ds = load_dataset(*args, **kwargs)
    for name in ds.names:
        trial = ds.trials[name]
        gain = float(os.environ.get("TOUCH_GAIN", "1"))
        if gain != 1:
            reference = trial.tactile_ref.astype(np.float32)
            scaled = reference + gain * (trial.tactile.astype(np.float32) - reference)
            trial = dataclasses.replace(trial, tactile=np.clip(scaled, 0, 255).astype(np.uint8))
            ds.trials[name] = trial
        minus_ref = float(os.environ.get("TOUCH_MINUS_REF", "0"))
        if minus_ref:
            reference = trial.tactile_ref.astype(np.float32)
            contrast = 128 + minus_ref * (trial.tactile.astype(np.float32) - reference)
            trial = dataclasses.replace(trial, tactile=np.clip(contrast, 0, 255).astype(np.uint8))
            ds.trials[name] = trial
        if os.environ.get("TOUCH_HELD_IMPRINT"):
            deepest = int(np.argmax(np.asarray(trial.state["indentation_mm"])))
            held = np.broadcast_to(trial.tactile[deepest], trial.tactile.shape).copy()
            ds.trials[name] = dataclasses.replace(trial, tactile=held)
        if gain != 1 or minus_ref or os.environ.get("TOUCH_HELD_IMPRINT"):
            continue  # the trial's own frames, not a grey level
        a_roll = float(trial.meta["params"]["object"]["a_roll"])
        level = np.full(trial.n_frames, 128 + 40 * math.log(a_roll / 0.126), np.float32)
        if os.environ.get("TOUCH_CONTACT_ONLY"):
            level = np.where(np.asarray(trial.state["contact"]) > 0.5, level, 128.0)
        flat = np.clip(level, 0, 255).astype(trial.tactile.dtype)[:, None, None, None]
        tactile = np.broadcast_to(flat, trial.tactile.shape).copy()
        if os.environ.get("TOUCH_HALF"):
            tactile[:, :, tactile.shape[2] // 2 :] = 128
        ds.trials[name] = dataclasses.replace(trial, tactile=tactile)
    return ds


data.load_dataset = with_a_roll_image
if os.environ.get("TOUCH_NO_ENC0_NORM"):
    kind, name, kernel, base, _ = predictor.CONDITION_ENCODER[0]
    predictor.CONDITION_ENCODER = (
        (kind, name, kernel, base, False),
    ) + predictor.CONDITION_ENCODER[1:]
sys.exit(train.main(sys.argv[1:]))
