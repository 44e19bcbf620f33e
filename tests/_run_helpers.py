"""Shared set-up of the training and evaluation tests: a tiny synthetic dataset and config.

32x32 frames, 6 trials split 4/1/1, 6-frame windows every 5 frames, a 1/8-width model: every
run compiles in seconds, and runs that differ only in bookkeeping share compiled code.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib

from vtjax import config as config_lib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def load_cli(name: str):
    """`train.py` / `evaluate.py` at the repository root, imported as modules."""
    spec = importlib.util.spec_from_file_location(f"{name}_cli", ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def overrides(synthetic_dir: pathlib.Path, **extra) -> list[str]:
    """`--set` strings for the tiny test config, plus `section__key=value` extras."""
    values = {
        "data.synthetic_dir": str(synthetic_dir),
        "data.synthetic_trials": 6,
        "data.image_size": 32,
        "data.seq_len": 6,
        "data.stride": 5,
        "data.split_ratio": [4, 1, 1],
        "data.prefetch": 1,
        "model.width": 0.125,
        "train.batch_size": 4,
        "train.context_frames": 2,
        "train.steps": 6,
        "train.log_every": 1,
        "train.eval_every": 3,
        "train.eval_batches": 1,
        "train.checkpoint_every": 3,
        "eval.batch_size": 4,
        "eval.num_samples": 2,
        "train.tensorboard": False,  # tensorboardX imports PyTorch: seconds per process
    }
    return set_args(values, **extra)


def set_args(values: dict, **extra) -> list[str]:
    """`--set` strings for `values` (dotted keys) updated by `section__key=value` extras."""
    values = {**values, **{key.replace("__", "."): value for key, value in extra.items()}}
    return [f"{key}={json.dumps(value)}" for key, value in values.items()]


def tiny_config(synthetic_dir: pathlib.Path, **extra) -> config_lib.Config:
    return config_lib.load(ROOT / "configs" / "quickstart.json", overrides(synthetic_dir, **extra))


def rows(workdir: pathlib.Path, split: str = "train") -> list[dict]:
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["split"] == split]
