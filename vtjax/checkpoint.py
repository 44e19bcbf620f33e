"""Run-directory checkpoints with Orbax: the latest steps and the best by validation.

Layout of a run directory `DIR`:

    DIR/checkpoints/latest/<step>/{state,meta}   the last `train.max_to_keep` saves
    DIR/checkpoints/best/<step>/{state,meta}     the one with the lowest validation MAE so far

`state` is the train-state pytree (params, optimiser state, step, PRNG key) written by
`StandardSave`; `meta` is JSON: the resolved config, the action normalisation statistics, the
data-iterator position, the split and the validation metrics, everything needed to resume or to
evaluate without recomputing anything from the data. Orbax prunes only older steps of the same
run inside these folders; nothing here deletes a directory it did not create.

Saves are asynchronous (Orbax's default on CPU): call `wait()` before reading a checkpoint back
in the same process and `close()` before exiting.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import orbax.checkpoint as ocp

KINDS = ("latest", "best")


class Checkpoints:
    """The latest and best checkpoints of one run directory."""

    def __init__(self, workdir: str | pathlib.Path, max_to_keep: int = 2, asynchronous=True):
        root = pathlib.Path(workdir).resolve() / "checkpoints"
        keep = {"latest": max_to_keep, "best": 1}
        self._managers = {
            kind: ocp.CheckpointManager(
                root / kind,
                options=ocp.CheckpointManagerOptions(
                    max_to_keep=keep[kind],
                    create=True,
                    enable_async_checkpointing=asynchronous,
                ),
            )
            for kind in KINDS
        }

    def step(self, kind: str = "latest") -> int | None:
        """The newest step saved under `kind`, or None."""
        return self._managers[kind].latest_step()

    def save(self, kind: str, step: int, state: Any, meta: dict) -> None:
        """Starts writing `state` and the JSON `meta` as step `step` of `kind` (asynchronous)."""
        self._managers[kind].save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
        )

    def meta(self, kind: str = "latest", step: int | None = None) -> dict:
        """The JSON metadata of a checkpoint, without reading its arrays."""
        manager = self._managers[kind]
        step = manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no '{kind}' checkpoint in {manager.directory}")
        return manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore(self, kind: str, like: Any, step: int | None = None) -> tuple[Any, dict]:
        """(state, meta) of a checkpoint; `like` is a state (or its shapes) giving the structure."""
        manager = self._managers[kind]
        step = manager.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no '{kind}' checkpoint in {manager.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        restored = manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return restored["state"], restored["meta"]

    def wait(self) -> None:
        """Blocks until every pending save is on disk."""
        for manager in self._managers.values():
            manager.wait_until_finished()

    def close(self) -> None:
        """Finishes pending saves and releases Orbax's threads."""
        for manager in self._managers.values():
            manager.close()

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
