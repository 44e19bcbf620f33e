"""Run-directory checkpoints with Orbax: the latest steps and the best by validation, each
verified by a checksum when read back.

Layout of a run directory `DIR`:

    DIR/checkpoints/latest/<step>/{state,meta}   the last `train.max_to_keep` saves
    DIR/checkpoints/best/<step>/{state,meta}     the one with the lowest validation MAE so far
    DIR/checkpoints/superseded/<kind>-<step>     step folders set aside by a later save (below)

`state` is the train-state pytree (params, optimiser state, step, PRNG key) written by
`StandardSave`; `meta` is JSON: the resolved config, the action normalisation statistics, the
data-iterator position, the split and the validation metrics, everything needed to resume or to
evaluate without recomputing anything from the data. The JSON also holds, under the reserved key
`"checksum"`, a SHA-256 over every array of `state` (its path, dtype, shape and bytes, in path
order); reading a checkpoint back recomputes it, so a flipped bit that Orbax restores silently
is caught. `meta()` and `restore()` return the JSON without that key.

Saves are synchronous: `save` returns once the step is committed (Orbax writes it to a
temporary folder and renames it), so a killed process loses only the steps since its last
save, and a failed write (full disk, no permission, a workdir that is not a directory) raises
`CheckpointError` from `save` itself, leaving the checkpoints already written as they were.

`restore_intact` is the resume path: it tries every step, newest first (`latest` before `best`
on a tie), skips each one that cannot be read or fails its checksum (naming it on stderr), and
raises `CheckpointError` when step folders exist but none is intact, so a damaged run never
silently starts over. A `best` step newer than every intact `latest` one is a valid resume
point: both are saved with the same metadata at a validation step.

Nothing here deletes what it did not write: saving prunes only older steps of the same kind
(`max_to_keep`), and step folders at or after the step being saved (left by a damaged or
abandoned future of the run, which resume skipped) are moved to `superseded/`, not deleted.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import errno
import hashlib
import logging
import pathlib
import re
import shutil
import sys
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from vtjax.errors import VtjaxError

KINDS = ("latest", "best")
CHECKSUM_KEY = "checksum"
SUPERSEDED = "superseded"


class CheckpointError(VtjaxError, RuntimeError):
    """A checkpoint that cannot be written or read back; the message names the path and the fix."""


class MissingCheckpoint(CheckpointError, FileNotFoundError):
    """A run directory holds no checkpoint (of the kind asked for)."""


@dataclasses.dataclass
class Restored:
    """What `restore_intact` found: the state and JSON metadata of the newest intact step,
    which `kind` and `step` it is, its `path`, and the paths skipped on the way (with reasons)."""

    state: Any
    meta: dict
    kind: str
    step: int
    path: pathlib.Path
    skipped: list[str]


def checksum(state: Any) -> dict:
    """`{"sha256": hex, "arrays": n}` over every array leaf of `state`: its path, dtype, shape
    and bytes, in sorted path order (so a dict and a dataclass with the same fields agree).
    Replicated arrays are read from their local copy, so every process of a run can compute it."""
    digest = hashlib.sha256()
    leaves = sorted(
        ((_path_name(path), leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]),
        key=lambda named: named[0],
    )
    for name, leaf in leaves:
        value = _host_value(leaf)
        digest.update(f"{name}|{value.dtype.name}|{value.shape}|".encode())
        digest.update(np.ascontiguousarray(value).tobytes())
    return {"sha256": digest.hexdigest(), "arrays": len(leaves)}


def _path_name(path) -> str:
    parts = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return "/".join(parts)


def _host_value(leaf) -> np.ndarray:
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
        if not leaf.is_fully_replicated:
            raise ValueError("checksums need every array replicated or on this process")
        return np.asarray(leaf.addressable_shards[0].data)
    return np.asarray(leaf)


# What TensorStore adds to an error that the message already says (the path) or that no user
# needs (its spec).
_TENSORSTORE_LOCATION = re.compile(
    r' in OCDBT database at local file "[^"]*"|\s*\[tensorstore_spec.*', re.DOTALL
)
_TENSORSTORE_OS_ERROR = re.compile(r":\s*(?P<what>[^:\[\]]+?)\s*\[os_error_code='(?P<errno>\d+)'\]")


def _reason(error: BaseException, limit: int = 200) -> str:
    """One line for a message: the innermost cause's type and the start of its text's first
    line, or, for TensorStore's page-long errors, the operating system's words for what failed."""
    while error.__cause__ is not None:
        error = error.__cause__
    text = _TENSORSTORE_LOCATION.sub("", str(error).strip())
    os_error = _TENSORSTORE_OS_ERROR.search(text)
    if os_error:
        return f"{os_error['what']} (errno {os_error['errno']})"
    line = text.splitlines()[0] if text else ""
    line = line if len(line) <= limit else line[:limit] + " ..."
    return f"{type(error).__name__}: {line}" if line else type(error).__name__


def _errno(error: BaseException) -> int | None:
    if isinstance(error, OSError) and error.errno is not None:
        return error.errno
    os_error = _TENSORSTORE_OS_ERROR.search(str(error))
    return int(os_error["errno"]) if os_error else None


def _write_fix(error: BaseException, workdir: pathlib.Path) -> str:
    """What a user can do about a failed checkpoint write."""
    code = _errno(error)
    if code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return "free space on that disk (or use a --workdir on another one)"
    if code in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"make {workdir} writable (or use another --workdir)"
    if code in (errno.ENOTDIR, errno.EEXIST):
        return f"use another --workdir (a part of {workdir} is a file, not a folder)"
    return f"check that {workdir} is on a writable disk with free space (or use another --workdir)"


class _DrainingLoop(asyncio.SelectorEventLoop):
    """An event loop that lets its pending tasks finish before it closes.

    Orbax runs each read or write in a fresh event loop, gathers the per-array operations and
    closes the loop as soon as one of them fails, with the others still in TensorStore. Each
    of those later calls back into the closed loop, and Python prints "RuntimeError: Event
    loop is closed" with a traceback, well after the failure was handled (a damaged step
    skipped for the one before). Waiting here for them (failures included) costs no more than
    what TensorStore does anyway; cancelling them would not help, since TensorStore calls back
    regardless. A task that failed after the first failure has its exception marked as read at
    the close as well: Orbax's gather reads it in a done-callback that a stopping loop may never
    run, and Python then logs "Task exception was never retrieved" with a traceback."""

    def __init__(self) -> None:
        super().__init__()
        self._created: list[asyncio.Task] = []

    def create_task(self, coro, **kwargs) -> asyncio.Task:
        task = super().create_task(coro, **kwargs)
        self._created.append(task)
        return task

    def close(self) -> None:
        pending = [task for task in asyncio.all_tasks(self) if not task.done()]
        if pending and not self.is_running() and not self.is_closed():
            self.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        for task in self._created:
            if task.done() and not task.cancelled():
                task.exception()  # reported by the caller already; marks it as read
        self._created.clear()
        super().close()

    def call_soon_threadsafe(self, callback, *args, context=None):
        """As asyncio's, except that a call after the close is dropped: it can only be the
        result of a read awaited through a bare future (no task to wait for above), which
        nothing reads any more."""
        if self.is_closed():
            return None
        return super().call_soon_threadsafe(callback, *args, context=context)


class _DrainingPolicy(asyncio.DefaultEventLoopPolicy):
    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        return _DrainingLoop()


@contextlib.contextmanager
def _orbax_call():
    """Around every Orbax read or write: Orbax logs every failed one as a page of traceback
    from its worker threads (the one-line reason travels in the CheckpointError instead), and
    the event loops it makes are `_DrainingLoop`s, so a failure leaves nothing running."""
    logger = logging.getLogger("absl")
    level, policy = logger.level, asyncio.get_event_loop_policy()
    logger.setLevel(logging.CRITICAL)
    asyncio.set_event_loop_policy(_DrainingPolicy())
    try:
        yield
    finally:
        asyncio.set_event_loop_policy(policy)
        logger.setLevel(level)


class Checkpoints:
    """The latest and best checkpoints of one run directory. Creating it touches nothing on
    disk; the folders are made by the first `save`."""

    def __init__(self, workdir: str | pathlib.Path, max_to_keep: int = 2):
        self.root = pathlib.Path(workdir).resolve() / "checkpoints"
        self._keep = {"latest": max_to_keep, "best": 1}
        self._checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
        self._last_saved: pathlib.Path | None = None

    def path(self, kind: str, step: int) -> pathlib.Path:
        """The folder of step `step` of `kind`."""
        return self.root / _check_kind(kind) / str(step)

    def steps(self, kind: str = "latest") -> list[int]:
        """The step folders present under `kind`, oldest first, intact or not (Orbax's
        half-written `<step>.orbax-checkpoint-tmp-*` folders are not steps)."""
        directory = self.root / _check_kind(kind)
        if not directory.is_dir():
            return []
        return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit() and p.is_dir())

    def step(self, kind: str = "latest") -> int | None:
        """The newest step folder under `kind`, or None."""
        steps = self.steps(kind)
        return steps[-1] if steps else None

    def save(self, kind: str, step: int, state: Any, meta: dict) -> None:
        """Writes `state` and the JSON `meta` as step `step` of `kind` and returns once it is
        committed; older steps beyond the kind's limit are pruned. Raises CheckpointError,
        naming the folder, when anything cannot be written."""
        if CHECKSUM_KEY in meta:
            raise ValueError(f"meta key {CHECKSUM_KEY!r} is reserved for the checkpoint checksum")
        path = self.path(kind, step)
        try:
            record = {**meta, CHECKSUM_KEY: checksum(state)}
            if jax.process_index() == 0:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._set_aside(kind, step)
            _barrier(f"vtjax-checkpoint-prepare-{kind}-{step}")
            with _orbax_call():
                self._checkpointer.save(
                    path,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(record)
                    ),
                )
            if jax.process_index() == 0:
                self._prune(kind)
        except Exception as error:
            if jax.process_index() == 0:
                self._remove_unfinished(kind)
            last = (
                f"the last checkpoint written, {self._last_saved}, is intact"
                if self._last_saved is not None
                else "the checkpoints written before are untouched"
            )
            raise CheckpointError(
                f"could not write checkpoint {path}: {_reason(error)}. To continue, "
                f"{_write_fix(error, self.root.parent)}; {last}, and rerunning the same command "
                "resumes from the newest intact checkpoint"
            ) from error
        self._last_saved = path

    def _set_aside(self, kind: str, step: int) -> None:
        """Removes Orbax's unfinished saves of `kind` and moves its step folders at or after
        `step` to `superseded/`: saving `step` means the run resumed from an earlier point, so
        they are damaged or abandoned."""
        self._remove_unfinished(kind)
        for later in (s for s in self.steps(kind) if s >= step):
            source = self.path(kind, later)
            target = _free_name(self.root / SUPERSEDED / f"{kind}-{later}")
            target.parent.mkdir(parents=True, exist_ok=True)
            source.rename(target)
            print(f"moved {source} (not resumed from) to {target}", file=sys.stderr)

    def _remove_unfinished(self, kind: str) -> None:
        """Deletes the `<step>.orbax-checkpoint-tmp*` folders of saves that never committed
        (a killed process or a failed write): they can never be restored."""
        directory = self.root / kind
        if directory.is_dir():
            for unfinished in directory.glob("*.orbax-checkpoint-tmp*"):
                shutil.rmtree(unfinished, ignore_errors=True)

    def _prune(self, kind: str) -> None:
        for old in self.steps(kind)[: -self._keep[kind]]:
            shutil.rmtree(self.path(kind, old))

    def meta(self, kind: str = "latest", step: int | None = None) -> dict:
        """The JSON metadata of a checkpoint (the newest step of `kind` by default), without
        reading its arrays. FileNotFoundError when there is none; CheckpointError when it is
        unreadable."""
        path = self._existing(kind, step)
        try:
            with _orbax_call():
                restored = self._checkpointer.restore(
                    path, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
                )
            return _user_meta(restored["meta"])
        except Exception as error:
            raise _unreadable(path, error) from error

    def restore(self, kind: str, like: Any, step: int | None = None) -> tuple[Any, dict]:
        """(state, meta) of a checkpoint (the newest step of `kind` by default), its checksum
        verified; `like` is a state (or its shapes) giving the structure. FileNotFoundError
        when there is none; CheckpointError when it is unreadable or fails its checksum."""
        path = self._existing(kind, step)
        try:
            return self._read(path, like)
        except Exception as error:
            raise _unreadable(path, error) from error

    def restore_intact(self, like: Any, kinds: tuple[str, ...] = KINDS) -> Restored | None:
        """The newest intact checkpoint among `kinds` (every step, newest first; `kinds` order
        on a tie), each unreadable or corrupt step reported on stderr and skipped. None when
        there is no step folder at all (a fresh run); CheckpointError when none is intact."""
        candidates = sorted(
            ((step, kinds.index(kind), kind) for kind in kinds for step in self.steps(kind)),
            key=lambda c: (-c[0], c[1]),
        )
        if not candidates:
            return None
        skipped = []
        for step, _, kind in candidates:
            path = self.path(kind, step)
            try:
                state, meta = self._read(path, like)
            except Exception as error:
                skipped.append(f"{path}: {_reason(error)}")
                print(f"skipping {skipped[-1]}", file=sys.stderr)
                continue
            return Restored(state, meta, kind, step, path, skipped)
        raise CheckpointError(
            f"no intact checkpoint in {self.root}:\n  "
            + "\n  ".join(skipped)
            + f"\nNothing was changed. To start the run afresh, move {self.root} aside (train.py "
            "--overwrite moves the whole run directory to DIR.old-N)"
        )

    def _existing(self, kind: str, step: int | None) -> pathlib.Path:
        step = self.step(kind) if step is None else step
        if step is None or not self.path(kind, step).is_dir():
            raise MissingCheckpoint(f"no '{kind}' checkpoint in {self.root / kind}")
        return self.path(kind, step)

    def _read(self, path: pathlib.Path, like: Any) -> tuple[Any, dict]:
        """(state, meta) of the step folder `path`, or any exception saying why not."""
        if not any(path.iterdir()):
            raise CheckpointError("the step folder is empty")
        abstract = jax.tree.map(_restore_target, like)
        with _orbax_call():
            restored = self._checkpointer.restore(
                path,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
        record = restored["meta"]
        meta = _user_meta(record)
        if CHECKSUM_KEY not in record:
            print(
                f"note: {path} predates checkpoint checksums; its arrays are not verified",
                file=sys.stderr,
            )
        elif checksum(restored["state"]) != record[CHECKSUM_KEY]:
            raise CheckpointError("its arrays do not match the checksum written when it was saved")
        return restored["state"], meta

    def wait(self) -> None:
        """Nothing to wait for: every save is committed before `save` returns."""

    def close(self) -> None:
        """Releases Orbax's resources."""
        self._checkpointer.close()

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind {kind!r} is not one of {KINDS}")
    return kind


def _user_meta(record: Any) -> dict:
    if not isinstance(record, dict):
        raise CheckpointError("its metadata (meta/metadata) is missing or not a JSON object")
    return {k: v for k, v in record.items() if k != CHECKSUM_KEY}


def _restore_target(leaf: Any) -> jax.ShapeDtypeStruct:
    """What Orbax restores `leaf` as: its shape, dtype and sharding; a leaf without a sharding
    (an abstract state, as evaluation without a mesh passes) goes to this process's first
    device, where a fresh state lives. Without a sharding Orbax would read the one each array
    was saved with from the checkpoint's metadata (a tiny state's restore: 0.64 s against
    0.35 s) and put the arrays back on the devices that wrote them."""
    struct = ocp.utils.to_shape_dtype_struct(leaf)
    if getattr(struct, "sharding", None) is not None:
        return struct
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.ShapeDtypeStruct(struct.shape, struct.dtype, sharding=device)


def _unreadable(path: pathlib.Path, error: Exception) -> CheckpointError:
    return CheckpointError(
        f"checkpoint {path} cannot be read: {_reason(error)}. Move that step folder aside to "
        "use an earlier one (resuming a run does so by itself)"
    )


def _free_name(path: pathlib.Path) -> pathlib.Path:
    """`path`, or `path.1`, `path.2`, ... whichever does not exist yet."""
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}.{n}")
    return candidate


def _barrier(name: str) -> None:
    """All processes of a multi-host run wait here (nothing to do for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
