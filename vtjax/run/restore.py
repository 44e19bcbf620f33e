"""Opening a run: `open_run` sets up a run directory for training or conversion (the workdir
policy of `vtjax.run.rundir`, the lock, the data, the checkpoints, the metrics log) and
`restore_best` restores a finished run's best checkpoint for evaluation.

A process holds `DIR`'s lock (`vtjax.run.lock`) while it trains or converts into it;
evaluation only reads the checkpoints and writes its own folder, so it takes no lock and may
run beside training.

A run is data-parallel over a device mesh (`vtjax.run.distributed`, docs/scaling.md). In a run
of several processes, process 0 alone applies the workdir policy, holds the lock and writes
config.json and metrics.jsonl; the others wait for it and stop with its error if it refuses.
All of them read the data and restore and save the checkpoints together.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pathlib
from collections.abc import Iterator
from typing import Any

from jax.sharding import Mesh

from vtjax import config as config_lib
from vtjax import data
from vtjax.config import Config
from vtjax.run import checkpoint, distributed, lock, rundata, rundir
from vtjax.run import state as state_lib


@dataclasses.dataclass
class Run:
    """An open run directory: held locked, its data set up, its checkpoints at hand, on the
    device `mesh`. `restored` is the checkpoint it continues from (None for a fresh start),
    its state already replicated on the mesh."""

    config: Config
    workdir: pathlib.Path
    mesh: Mesh
    data: rundata.RunData
    checkpoints: checkpoint.Checkpoints
    restored: checkpoint.Restored | None
    train: data.WindowIterator
    validation: data.WindowIterator | None
    log: rundir.MetricsLog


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
    workdir = rundir.resolve_workdir(workdir)
    mesh = mesh or distributed.make_mesh(config.train.devices)
    distributed.check_batch(config.train.batch_size, mesh)
    with contextlib.ExitStack() as stack:

        def claim() -> None:
            if overwrite:
                rundir.archive_used(workdir)
            # The lock creates a missing workdir, and removes it again if the run leaves it
            # empty.
            stack.enter_context(lock.WorkdirLock(workdir))
            rundir.check_workdir(workdir, config)
            rundir.writable(workdir, "--workdir")

        distributed.on_main(claim)
        checkpoints = stack.enter_context(checkpoint.Checkpoints(workdir, config.train.max_to_keep))
        like = distributed.replicated_shapes(state_lib.abstract_state(config), mesh)
        restored = checkpoints.restore_intact(like)
        if restored is None:
            run_data = rundata.setup_data(config, stats=stats)
        else:
            meta = restored.meta
            run_data = rundata.setup_data(
                config,
                meta["data_root"],
                meta["splits"],
                data.ActionStats.from_dict(meta["action_stats"]),
            )
        train = stack.enter_context(contextlib.closing(rundata.train_iterator(config, run_data)))
        if restored is not None and restored.meta["iterator"] is not None:
            train.set_state(restored.meta["iterator"])
        validation = None
        if run_data.splits["val"]:
            validation = stack.enter_context(
                contextlib.closing(rundata.split_iterator(config, run_data, "val"))
            )
        metrics, keep = workdir / "metrics.jsonl", restored.step if restored else 0

        def record() -> rundir.MetricsLog:
            try:
                rundir.write_atomically(
                    workdir / "config.json",
                    json.dumps(config_lib.to_dict(config), indent=2) + "\n",
                )
            except OSError as err:
                raise rundir.write_error(
                    workdir / "config.json", err, "Free space or choose another --workdir."
                ) from None
            return rundir.MetricsLog(metrics, keep)

        log = distributed.on_main(record) or rundir.MetricsLog(metrics, keep, enabled=False)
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
    if not rundir.has_checkpoint(workdir) or not config_file.is_file():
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
