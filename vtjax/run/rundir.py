"""A run directory: its layout, the workdir policy, atomic writes, and the records a run keeps.

Layout of a run directory `DIR`:

- `DIR/config.json`: the resolved config, written once the data are set up (a run that fails
  earlier leaves nothing that blocks its rerun);
- `DIR/metrics.jsonl`: one JSON row per line (`MetricsLog`, rows from `vtjax.training`);
  `metrics.orphaned.jsonl` receives the rows of steps that a restart redoes;
- `DIR/checkpoints/{latest,best}/<step>/` (`vtjax.run.checkpoint`), each with the metadata of
  `run_meta`.

The workdir policy (`check_workdir`, `archive_used`): a new or empty folder starts a run; a
folder holding a run of the same config (up to the fields `vtjax.config.resumable` lists)
resumes it; a run of another config is refused with the list of differences, unless it holds
no checkpoint yet (then nothing trained is lost and it starts afresh); anything else is
refused. `overwrite` moves the folder aside to `DIR.old-<n>`. Nothing is ever deleted.
"""

from __future__ import annotations

import contextlib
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

from vtjax import compiler
from vtjax import config as config_lib
from vtjax.config import Config
from vtjax.errors import VtjaxError
from vtjax.model import predictor
from vtjax.run import checkpoint, distributed, lock, rundata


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


def has_checkpoint(workdir: pathlib.Path) -> bool:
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
    if not has_checkpoint(workdir):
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


def run_meta(
    config: Config,
    run_data: rundata.RunData,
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
