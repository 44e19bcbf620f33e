"""A run's data: the dataset root, the split, the action statistics and the window iterators.

Data set-up (`setup_data`) is root -> dataset -> splits -> action statistics -> iterators; a
resumed run or an evaluation takes the splits and statistics from the checkpoint instead.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax

from vtjax import config as config_lib
from vtjax import data
from vtjax.config import Config


@dataclasses.dataclass(frozen=True)
class RunData:
    """The trials a run reads and how it reads them."""

    root: pathlib.Path
    dataset: data.Dataset
    splits: dict[str, list[str]]
    stats: data.ActionStats


def dataset_root(config: Config) -> pathlib.Path:
    """The configured data root, or the built-in synthetic dataset (generated on first use)."""
    d = config.data
    if d.root:
        return pathlib.Path(d.root)
    return pathlib.Path(
        data.ensure_synthetic(
            d.synthetic_dir,
            d.synthetic_objects,
            d.synthetic_trials,
            d.image_size,
            d.synthetic_seed,
            framing=d.synthetic_framing,
        )
    )


def split(config: Config, dataset: data.Dataset) -> dict[str, list[str]]:
    """Train/val/test trial names. A recorded dataset's splits.json wins; the built-in synthetic
    data (which ships one for the paper's 40/15/5) is split by `data.split_ratio` and
    `data.split_seed`, so the 18/8/4 subset experiments get their split."""
    d = config.data
    if d.root:
        return data.split_trials(dataset, d.split_ratio, d.split_seed)
    return data.split_names(dataset.names, d.split_ratio, d.split_seed)


def setup_data(
    config: Config,
    root: str | pathlib.Path | None = None,
    splits: dict | None = None,
    stats: data.ActionStats | None = None,
    moved_hint: str = "",
) -> RunData:
    """Validates and decodes the trials (a trial needs one window of `data.seq_len` frames),
    splits them and fits the action statistics on the train split, unless `splits` and `stats`
    come from a checkpoint. `moved_hint` is what the message for a missing folder suggests."""
    d = config.data
    root = pathlib.Path(root) if root else dataset_root(config)
    if moved_hint and not (root / "dataset.json").is_file():
        raise data.DataError(
            f"{root}: the run's dataset is not there (no dataset.json). {moved_hint}"
        )
    dataset = data.load_dataset(root, d.image_size, d.skip_defective, min_frames=d.seq_len)
    splits = splits or split(config, dataset)
    for name, names in splits.items():
        absent = [n for n in names if n not in dataset.trials]
        if absent:
            raise data.DataError(
                f"{root}: the {name} split of this run names trials the dataset does not hold: "
                f"{', '.join(absent)}. {moved_hint or 'Pass the dataset the run was trained on.'}"
            )
    if not splits["train"]:
        raise data.DataError(f"{root}: the train split is empty; check data.split_ratio")
    if stats is not None and stats.form != d.action_form:
        raise config_lib.ConfigError(
            f"data.action_form={d.action_form!r}, but this run was trained on "
            f"{stats.form!r} actions; leave data.action_form at {stats.form!r}"
        )
    stats = stats or data.action_stats(dataset, splits["train"], form=d.action_form)
    return RunData(root.resolve(), dataset, {k: list(v) for k, v in splits.items()}, stats)


def occlusion_setting(config: Config):
    """What `data.WindowIterator` takes as `occlusion`: None, "state" or a box tuple."""
    if not config.data.occlude:
        return None
    return tuple(config.data.occlusion_box) if config.data.occlusion_box else "state"


def _iterator(config: Config, run_data: RunData, split_name: str, **kwargs) -> data.WindowIterator:
    """`data.WindowIterator` over one split; its complaints about the settings (a split too
    small for one batch, missing contact boxes) raised as `data.DataError` naming the fields."""
    names = run_data.splits[split_name]
    d = config.data
    starts = [
        data.select_starts(
            run_data.dataset.trials[n], d.seq_len, d.stride, d.windows, d.change_within
        )
        for n in names
    ]
    windows = sum(map(len, starts))
    key = "train.batch_size" if split_name == "train" and kwargs["shuffle"] else "eval.batch_size"
    if kwargs["drop_remainder"] and kwargs["batch_size"] > windows:
        raise data.DataError(
            f"{key}={kwargs['batch_size']}: the {split_name} split has only {windows} windows "
            f"({len(names)} trials, data.seq_len={d.seq_len}, data.stride={d.stride}, "
            f"data.windows={d.windows}, data.change_within={d.change_within}); lower "
            f"{key} to at most {windows}, or lower data.stride or data.seq_len for more windows"
        )
    try:
        return data.WindowIterator(
            run_data.dataset,
            names,
            run_data.stats,
            seq_len=d.seq_len,
            stride=d.stride,
            occlusion=occlusion_setting(config),
            prefetch=d.prefetch,
            windows=d.windows,
            change_within=d.change_within,
            tactile_ref=config.model.condition_imprint,
            **kwargs,
        )
    except ValueError as err:
        raise data.DataError(f"{run_data.root}, {split_name} split: {err}") from None


def train_iterator(config: Config, run_data: RunData) -> data.WindowIterator:
    """The shuffled, endless training batches of `train.batch_size` windows; this process
    reads its rows (`distributed.process_rows`) of each."""
    t = config.train
    return _iterator(
        config,
        run_data,
        "train",
        batch_size=t.batch_size,
        seed=t.seed,
        shuffle=True,
        drop_remainder=True,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        contact_state=config.model.contact_head,
    )


def split_iterator(
    config: Config, run_data: RunData, split_name: str, batch_size: int | None = None
) -> data.WindowIterator:
    """One pass over the windows of a split in a fixed order (the last batch may be short).
    Every process reads whole batches: `vtjax.eval.scores` pads them and places each process's
    rows."""
    return _iterator(
        config,
        run_data,
        split_name,
        batch_size=batch_size or config.eval.batch_size,
        seed=config.eval.seed,
        shuffle=False,
        drop_remainder=False,
    )
