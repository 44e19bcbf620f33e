"""Diagnostic, not a vtjax option: train a P1 config with the hidden a_roll handed to the model
as a 7th action column whose per-frame change is log(a_roll / 0.126) (0.126 m/s^2 is the
prior's median), the easiest form the roll-out's hidden cause can take. With
AROLL_CONTACT_ONLY=1 the column changes only on frames in contact, when touch feels the
indentation. Run from the repository root with train.py's arguments plus model.action_dim=7
(README.md here)."""

import dataclasses
import math
import os
import sys

import numpy as np

import train
from vtjax import data

load_dataset = data.load_dataset


def with_a_roll(*args, **kwargs):
    ds = load_dataset(*args, **kwargs)
    for name in ds.names:
        trial = ds.trials[name]
        a_roll = float(trial.meta["params"]["object"]["a_roll"])
        step = np.full(trial.n_frames, math.log(a_roll / 0.126), np.float32)
        if os.environ.get("AROLL_CONTACT_ONLY"):
            step = step * (np.asarray(trial.state["contact"]) > 0.5)
        column = np.cumsum(step).astype(np.float32)[:, None]
        actions = np.concatenate([trial.actions, column], axis=1)
        ds.trials[name] = dataclasses.replace(trial, actions=actions)
    ds.action_names = [*ds.action_names, "log_a_roll_ramp"]
    return ds


data.load_dataset = with_a_roll
sys.exit(train.main(sys.argv[1:]))
