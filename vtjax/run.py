"""A run directory and everything that opens one: training, evaluation and conversion all go
through here.

Layout of a run directory `DIR`:

- `DIR/config.json`: the resolved config, written once the data are set up (a run that fails
  earlier leaves nothing that blocks its rerun);
- `DIR/metrics.jsonl`: one JSON row per line (see `vtjax.training`); `metrics.orphaned.jsonl`
  receives the rows of steps that a restart redoes;
- `DIR/checkpoints/{latest,best}/<step>/` (see `vtjax.checkpoint`).

The workdir policy (`check_workdir`, `archive_used`): a new or empty folder starts a run; a
folder holding a run of the same config (up to the fields `vtjax.config.resumable` lists)
resumes it; a run of another config is refused with the list of differences, unless it holds
no checkpoint yet (then nothing trained is lost and it starts afresh); anything else is
refused. `overwrite` moves the folder aside to `DIR.old-<n>`. Nothing is ever deleted. A
process holds `DIR`'s lock (`vtjax.lock`) while it trains or converts into it; evaluation only
reads the checkpoints and writes its own folder, so it takes no lock and may run beside
training.

A run is data-parallel over a device mesh (`vtjax.distributed`, docs/scaling.md). In a run of
several processes, process 0 alone applies the workdir policy, holds the lock and writes
config.json and metrics.jsonl; the others wait for it and stop with its error if it refuses.
All of them read the data and restore and save the checkpoints together.

Data set-up (`setup_data`) is root -> dataset -> splits -> action statistics -> iterators; a
resumed run or an evaluation takes the splits and statistics from the checkpoint instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import pathlib
import shutil
import sys
import tempfile
from collections.abc import Iterator
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from vtjax import checkpoint, compiler, data, distributed, lock, predictor
from vtjax import config as config_lib
from vtjax import state as state_lib
from vtjax.config import Config
from vtjax.errors import VtjaxError


class RunDirError(VtjaxError, RuntimeError):
    """A run directory or output folder cannot be used as asked; the message says why and what
    to do."""


# --------------------------------------------------------------------------------------------
# Folders


def writable(folder: str | pathlib.Path, flag: str) -> pathlib.Path:
    """Creates `folder` if needed and checks that a file can be written in it; otherwise a
    RunDirError naming the command-line flag `flag` that chose it."""
    folder = pathlib.Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except FileExistsError:
        raise RunDirError(f"{flag} {folder}: is a file, not a folder; choose another") from None
    except NotADirectoryError:
        raise RunDirError(
            f"{flag} {folder}: a part of this path is a file, not a folder; choose another"
        ) from None
    except OSError as err:
        raise RunDirError(
            f"{flag} {folder}: cannot write there ({err.strerror}); choose a writable folder"
        ) from None
    return folder


def write_error(path: pathlib.Path, err: OSError, restart: str) -> RunDirError:
    """The message for a failed write of `path` (disk full, read-only, ...)."""
    return RunDirError(f"cannot write {path} ({err.strerror}); stopped. {restart}")


@contextlib.contextmanager
def replacing(folder: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """A hidden folder inside `folder` for the block to write its files in (any writer:
    JSON, CSV, matplotlib, Pillow, OpenCV; subfolders too). When the block ends, each file is
    flushed to disk and moved over its namesake in `folder` (`os.replace`, a rename on the same
    file system), so a reader or a kill finds every file whole, old or new. When the block
    raises (a full disk), the hidden folder goes with what it holds and `folder` is left as it
    was: the previous files or none, never a truncated one."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=".writing-", dir=folder))
    try:
        yield staging
        written = sorted(p for p in staging.rglob("*") if p.is_file())
        for path in written:
            _sync(path)
        for path in written:
            target = folder / path.relative_to(staging)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
        for changed in {(folder / p.relative_to(staging)).parent for p in written}:
            _sync(changed)  # the renames themselves
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _sync(path: pathlib.Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def write_atomically(path: pathlib.Path, text: str) -> None:
    """Replaces `path` by `text` in one step (`replacing`)."""
    with replacing(path.parent) as staging:
        (staging / path.name).write_text(text)


def _holds_files(folder: pathlib.Path) -> bool:
    """Whether `folder` holds any file other than its lock (empty folders left by a run that
    failed early do not count)."""
    return any(p.is_file() and p.name != lock.LOCK_FILE for p in folder.rglob("*"))


def _has_checkpoint(workdir: pathlib.Path) -> bool:
    """Whether `workdir` holds a checkpoint step folder, intact or not (a save killed before
    its commit leaves only a temporary folder, which is none)."""
    with checkpoint.Checkpoints(workdir) as checkpoints:
        return any(checkpoints.steps(kind) for kind in checkpoint.KINDS)


def config_differences(saved: dict, requested: dict, prefix: str = "") -> list[str]:
    """`["train.learning_rate: 0.001 -> 0.01", ...]` for every field that differs."""
    out = []
    for key in sorted(set(saved) | set(requested)):
        name = f"{prefix}{key}"
        old, new = saved.get(key), requested.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            out += config_differences(old, new, name + ".")
        elif old != new:
            out.append(f"{name}: {json.dumps(old)} -> {json.dumps(new)}")
    return out


def _archive(workdir: pathlib.Path) -> pathlib.Path:
    for n in itertools.count(1):
        target = workdir.with_name(f"{workdir.name}.old-{n}")
        if not target.exists():
            workdir.rename(target)
            return target
    raise AssertionError("unreachable")


def resolve_workdir(workdir: str | pathlib.Path) -> pathlib.Path:
    """The absolute run directory; refuses the current directory (or one above it) and files."""
    path = pathlib.Path(workdir).resolve()
    here = pathlib.Path.cwd().resolve()
    if path == here or path in here.parents:
        raise RunDirError(
            f"--workdir {workdir} is the current directory or contains it: give the run a "
            "folder of its own, e.g. --workdir runs/NAME"
        )
    if path.exists() and not path.is_dir():
        raise RunDirError(f"--workdir {workdir}: is a file, not a folder; choose another")
    return path


def archive_used(workdir: pathlib.Path) -> None:
    """`--overwrite`: moves a used `workdir` aside to `DIR.old-<n>` (never one in use)."""
    if workdir.is_dir() and _holds_files(workdir):
        with lock.WorkdirLock(workdir):  # refuses while another process holds it
            pass
        print(f"--overwrite: moved the previous run to {_archive(workdir)}", file=sys.stderr)


def check_workdir(workdir: pathlib.Path, config: Config) -> None:
    """Applies the workdir policy (module doc) to `workdir`; raises RunDirError."""
    if not workdir.is_dir() or not _holds_files(workdir):
        return
    config_file = workdir / "config.json"
    if not config_file.is_file():
        raise RunDirError(
            f"{workdir} is not empty and holds no vtjax run (no config.json): choose another "
            "--workdir, or pass --overwrite to move its contents aside"
        )
    resumable = config_lib.resumable()
    differences = [
        d
        for d in config_differences(
            config_lib.to_dict(config_lib.from_saved(json.loads(config_file.read_text()))),
            config_lib.to_dict(config),
        )
        if d.split(":")[0] not in resumable
    ]
    if not differences:
        return
    if not _has_checkpoint(workdir):
        print(
            f"{workdir} holds an earlier attempt with another config and no checkpoint: "
            "starting afresh with the new one",
            file=sys.stderr,
        )
        return
    raise RunDirError(
        f"{workdir} holds a run with a different config:\n  "
        + "\n  ".join(differences)
        + "\nResume it with the same config (only "
        + ", ".join(sorted(resumable))
        + " may change), use another --workdir, or pass --overwrite to move the old run aside "
        f"to {workdir.name}.old-N and start afresh"
    )


# --------------------------------------------------------------------------------------------
# Data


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
        data.select_starts(run_data.dataset.trials[n], d.seq_len, d.stride, d.windows)
        for n in names
    ]
    windows = sum(map(len, starts))
    key = "train.batch_size" if split_name == "train" and kwargs["shuffle"] else "eval.batch_size"
    if kwargs["drop_remainder"] and kwargs["batch_size"] > windows:
        raise data.DataError(
            f"{key}={kwargs['batch_size']}: the {split_name} split has only {windows} windows "
            f"({len(names)} trials, data.seq_len={d.seq_len}, data.stride={d.stride}, "
            f"data.windows={d.windows}); lower "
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
    )


def split_iterator(
    config: Config, run_data: RunData, split_name: str, batch_size: int | None = None
) -> data.WindowIterator:
    """One pass over the windows of a split in a fixed order (the last batch may be short).
    Every process reads whole batches: `vtjax.scores` pads them and places each process's rows."""
    return _iterator(
        config,
        run_data,
        split_name,
        batch_size=batch_size or config.eval.batch_size,
        seed=config.eval.seed,
        shuffle=False,
        drop_remainder=False,
    )


# --------------------------------------------------------------------------------------------
# Metadata, metrics


def run_meta(
    config: Config,
    run_data: RunData,
    step: int,
    iterator_position: Any,
    rng,
    best_val_mae: float | None,
    val: dict | None,
    mesh: Mesh | None = None,
) -> dict:
    """The JSON metadata stored beside every checkpoint of a run (what resume and evaluation
    read back), with the compiler settings and the device and process counts of the `mesh`
    it ran on (without one: of the whole machine)."""
    from vtjax import __version__

    devices, processes = jax.device_count(), jax.process_count()
    if mesh is not None:
        counts = distributed.describe(mesh)
        devices, processes = counts["devices"], counts["processes"]
    return {
        "step": step,
        "config": config_lib.to_dict(config),
        "data_root": str(run_data.root),
        "splits": run_data.splits,
        "action_stats": run_data.stats.to_dict(),
        "iterator": iterator_position,
        "rng": np.asarray(rng).tolist(),
        "best_val_mae": best_val_mae,
        "val": val,
        "vtjax_version": __version__,
        "compiler": compiler.describe(),
        "conv_algorithms": predictor.conv_algorithms(config),
        "device_count": devices,
        "process_count": processes,
    }


class MetricsLog:
    """Appends JSON rows to `DIR/metrics.jsonl`. Opening it for a run that continues after
    step `keep` (0: a fresh start) moves the rows of later steps, which are about to be redone,
    to `metrics.orphaned.jsonl`, so the log never holds a step twice or out of order. A log
    that is not `enabled` (on the processes other than 0) touches no file and drops its rows."""

    def __init__(self, path: pathlib.Path, keep: int, enabled: bool = True):
        self.path, self.file = path, None
        if not enabled:
            return
        try:
            self._truncate(keep)
            self.file = path.open("a")
        except OSError as err:
            raise write_error(path, err, "Free space or make the folder writable.") from None

    def _truncate(self, keep: int) -> None:
        if not self.path.exists():
            return
        kept, orphaned = [], []
        for line in self.path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # the half-written last row of a killed process
                orphaned.append(json.dumps({"unreadable_row": line}) + "\n")
                continue
            (kept if row.get("step", 0) <= keep else orphaned).append(json.dumps(row) + "\n")
        if orphaned:
            with self.path.with_name("metrics.orphaned.jsonl").open("a") as file:
                file.writelines(orphaned)
                file.flush()
                os.fsync(file.fileno())
            write_atomically(self.path, "".join(kept))

    def write(self, row: dict) -> None:
        if self.file is None:
            return
        try:
            self.file.write(json.dumps(row) + "\n")
            self.file.flush()
        except OSError as err:
            raise write_error(
                self.path, err, "Free space and run the same command again to resume."
            ) from None

    def close(self) -> None:
        if self.file is None:
            return
        with contextlib.suppress(OSError):  # a failed write was reported already
            self.file.close()


# --------------------------------------------------------------------------------------------
# Opening a run


@dataclasses.dataclass
class Run:
    """An open run directory: held locked, its data set up, its checkpoints at hand, on the
    device `mesh`. `restored` is the checkpoint it continues from (None for a fresh start),
    its state already replicated on the mesh."""

    config: Config
    workdir: pathlib.Path
    mesh: Mesh
    data: RunData
    checkpoints: checkpoint.Checkpoints
    restored: checkpoint.Restored | None
    train: data.WindowIterator
    validation: data.WindowIterator | None
    log: MetricsLog


@contextlib.contextmanager
def open_run(
    config: Config,
    workdir: str | pathlib.Path,
    *,
    overwrite: bool = False,
    stats: data.ActionStats | None = None,
    mesh: Mesh | None = None,
) -> Iterator[Run]:
    """Opens `workdir` for training `config` (see the module doc): locked for the duration,
    resumed from its newest intact checkpoint if it has one, restored straight onto `mesh`
    (default: `distributed.make_mesh(train.devices)`, whatever mesh wrote the checkpoint).
    A `train.batch_size` that does not split over the mesh is a ConfigError before anything is
    touched. `stats` fixes the action statistics of a fresh run (a converted model's).
    config.json is written only after the data and iterators are set up."""
    workdir = resolve_workdir(workdir)
    mesh = mesh or distributed.make_mesh(config.train.devices)
    distributed.check_batch(config.train.batch_size, mesh)
    with contextlib.ExitStack() as stack:

        def claim() -> None:
            if overwrite:
                archive_used(workdir)
            # The lock creates a missing workdir, and removes it again if the run leaves it
            # empty.
            stack.enter_context(lock.WorkdirLock(workdir))
            check_workdir(workdir, config)
            writable(workdir, "--workdir")

        distributed.on_main(claim)
        checkpoints = stack.enter_context(checkpoint.Checkpoints(workdir, config.train.max_to_keep))
        like = distributed.replicated_shapes(state_lib.abstract_state(config), mesh)
        restored = checkpoints.restore_intact(like)
        if restored is None:
            run_data = setup_data(config, stats=stats)
        else:
            meta = restored.meta
            run_data = setup_data(
                config,
                meta["data_root"],
                meta["splits"],
                data.ActionStats.from_dict(meta["action_stats"]),
            )
        train = stack.enter_context(contextlib.closing(train_iterator(config, run_data)))
        if restored is not None and restored.meta["iterator"] is not None:
            train.set_state(restored.meta["iterator"])
        validation = None
        if run_data.splits["val"]:
            validation = stack.enter_context(
                contextlib.closing(split_iterator(config, run_data, "val"))
            )
        metrics, keep = workdir / "metrics.jsonl", restored.step if restored else 0

        def record() -> MetricsLog:
            try:
                write_atomically(
                    workdir / "config.json",
                    json.dumps(config_lib.to_dict(config), indent=2) + "\n",
                )
            except OSError as err:
                raise write_error(
                    workdir / "config.json", err, "Free space or choose another --workdir."
                ) from None
            return MetricsLog(metrics, keep)

        log = distributed.on_main(record) or MetricsLog(metrics, keep, enabled=False)
        stack.callback(log.close)
        yield Run(config, workdir, mesh, run_data, checkpoints, restored, train, validation, log)


def restore_best(
    workdir: str | pathlib.Path, kind: str | None = None, mesh: Mesh | None = None
) -> tuple[Any, Config, dict, str]:
    """(params, config, meta, kind) of a run's newest intact best checkpoint, else of its newest
    intact latest one (or only of `kind`); damaged steps are reported and skipped. The params
    are replicated on `mesh` when one is given (every process of the run must call this)."""
    workdir = pathlib.Path(workdir)
    config_file = workdir / "config.json"
    if not _has_checkpoint(workdir) or not config_file.is_file():
        raise checkpoint.MissingCheckpoint(
            f"{workdir} holds no trained run (no checkpoint or no config.json): train first "
            f"with python train.py --config configs/NAME --workdir {workdir}"
        )
    like = state_lib.abstract_state(config_lib.from_saved(json.loads(config_file.read_text())))
    if mesh is not None:
        like = distributed.replicated_shapes(like, mesh)
    kinds = ("best", "latest") if kind is None else (kind,)
    errors = []
    with checkpoint.Checkpoints(workdir) as checkpoints:
        for candidate in kinds:
            try:
                restored = checkpoints.restore_intact(like, kinds=(candidate,))
            except checkpoint.CheckpointError as err:
                errors.append(str(err))
                continue
            if restored is not None:
                config = config_lib.from_saved(restored.meta["config"])
                return restored.state.params, config, restored.meta, restored.kind
    if errors:
        raise checkpoint.CheckpointError("\n".join(errors))
    raise checkpoint.MissingCheckpoint(f"{workdir} holds no {' or '.join(kinds)} checkpoint")
