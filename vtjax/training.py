"""Training loop: one jitted, state-donating step; validation; checkpoints; exact resume.

    result = vtjax.training.train(vtjax.config.load("quickstart"), "runs/quickstart")

Run directory `DIR`:

- `DIR/config.json`: the resolved config of the run.
- `DIR/metrics.jsonl`: one JSON object per line; `{"split": "train", "step", "loss", ...}` every
  `train.log_every` steps and `{"split": "val", "step", "mae", "ssim", "psnr", ...}` after each
  validation.
- `DIR/checkpoints/{latest,best}/<step>/` (see `vtjax.checkpoint`).

Resume is automatic: when DIR holds a checkpoint, the latest one is restored (parameters,
optimiser state, step, PRNG key, data-iterator position, normalisation statistics, splits) and
training continues with exactly the losses an uninterrupted run logs (bitwise on CPU). A DIR
whose saved config differs from the requested one is refused, except for the fields in
`RESUMABLE` (e.g. a larger `train.steps` trains longer); `overwrite=True` (`--overwrite`)
instead moves the old DIR aside to `DIR.old-<n>` and starts afresh. Nothing is ever deleted.

A non-finite loss or parameter stops the run with `NonFiniteLoss` naming the step; no
checkpoint is written after it, so the last good one stays as it was. Ctrl-C (SIGINT) finishes
the current step, saves a checkpoint and returns; a second Ctrl-C aborts at once.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import pathlib
import signal
import sys
import threading
import time
from typing import Any

import jax
import numpy as np

from vtjax import checkpoint, data, evaluation, train_step
from vtjax import config as config_lib
from vtjax import state as state_lib
from vtjax.config import Config
from vtjax.progress import Progress

# Fields that may change when resuming: they change what is logged or how long training runs,
# never the numbers of the steps already taken.
RESUMABLE = frozenset(
    {
        "name",
        "train.steps",
        "train.log_every",
        "train.eval_every",
        "train.eval_batches",
        "train.checkpoint_every",
        "train.max_to_keep",
        "data.prefetch",
    }
)


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked; the message says why and what to do."""


class NonFiniteLoss(RuntimeError):
    """Training produced a NaN or infinite loss or parameter at `step`."""

    def __init__(self, step: int, loss: float, last_checkpoint: int | None):
        self.step, self.loss, self.last_checkpoint = step, loss, last_checkpoint
        kept = (
            f"the last good checkpoint (step {last_checkpoint}) is untouched"
            if last_checkpoint is not None
            else "no checkpoint had been written yet"
        )
        super().__init__(
            f"non-finite training loss ({loss}) or parameters at step {step}; stopped, {kept}. "
            "Lower train.learning_rate or check the data for NaN/inf values."
        )


@dataclasses.dataclass
class TrainResult:
    """What `train` ends with. `status` is "done" or "interrupted"."""

    status: str
    step: int
    state: state_lib.TrainState
    workdir: pathlib.Path
    best_val_mae: float | None


# --------------------------------------------------------------------------------------------
# The run directory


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


def prepare_workdir(workdir: pathlib.Path, config: Config, overwrite: bool) -> None:
    """Checks that `workdir` is new, empty, or a run of the same config; writes config.json."""
    requested = config_lib.to_dict(config)
    config_file = workdir / "config.json"
    if workdir.exists() and any(workdir.iterdir()):
        if overwrite:
            print(f"--overwrite: moved the previous run to {_archive(workdir)}", file=sys.stderr)
        elif not config_file.is_file():
            raise RunDirError(
                f"{workdir} is not empty and holds no vtjax run (no config.json): choose another "
                "--workdir, or pass --overwrite to move its contents aside"
            )
        else:
            saved = json.loads(config_file.read_text())
            differences = [
                d for d in config_differences(saved, requested) if d.split(":")[0] not in RESUMABLE
            ]
            if differences:
                raise RunDirError(
                    f"{workdir} holds a run with a different config:\n  "
                    + "\n  ".join(differences)
                    + "\nResume it with the same config (only "
                    + ", ".join(sorted(RESUMABLE))
                    + " may change), use another --workdir, or pass --overwrite to move the old "
                    f"run aside to {workdir.name}.old-N and start afresh"
                )
    workdir.mkdir(parents=True, exist_ok=True)
    config_file.write_text(json.dumps(requested, indent=2) + "\n")


class MetricsLog:
    """Appends JSON rows to `DIR/metrics.jsonl`; on resume, rows logged after the restored
    checkpoint (the steps about to be redone) move to `metrics.orphaned.jsonl`."""

    def __init__(self, path: pathlib.Path, resume_step: int | None):
        self.path = path
        if resume_step is not None and path.exists():
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            keep = [r for r in rows if r.get("step", 0) <= resume_step]
            orphaned = [r for r in rows if r.get("step", 0) > resume_step]
            if orphaned:
                with path.with_name("metrics.orphaned.jsonl").open("a") as file:
                    file.writelines(json.dumps(r) + "\n" for r in orphaned)
                path.write_text("".join(json.dumps(r) + "\n" for r in keep))
        self.file = path.open("a")

    def write(self, row: dict) -> None:
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class StopFlag:
    """Turns the first SIGINT into a request to stop after the current step (main thread only);
    a second SIGINT raises KeyboardInterrupt as usual."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\nCtrl-C: stopping after this step and saving (Ctrl-C again to abort)",
            file=sys.stderr,
        )

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _every(step: int, interval: int, last: int) -> bool:
    return step % interval == 0 or step == last


# --------------------------------------------------------------------------------------------
# The loop


def run_meta(
    config: Config,
    root,
    splits: dict,
    stats: data.ActionStats,
    step: int,
    iterator_position: Any,
    rng,
    best_val_mae: float | None,
    val: dict | None,
) -> dict:
    """The JSON metadata stored beside every checkpoint of a run (what resume and evaluation
    read back)."""
    return {
        "step": step,
        "config": config_lib.to_dict(config),
        "data_root": str(pathlib.Path(root).resolve()),
        "splits": {k: list(v) for k, v in splits.items()},
        "action_stats": stats.to_dict(),
        "iterator": iterator_position,
        "rng": np.asarray(rng).tolist(),
        "best_val_mae": best_val_mae,
        "val": val,
        "vtjax_version": _version(),
    }


def train(config: Config, workdir: str | pathlib.Path, *, overwrite: bool = False) -> TrainResult:
    """Trains `config` in `workdir` (resuming when it holds a checkpoint); see the module doc."""
    workdir = pathlib.Path(workdir)
    prepare_workdir(workdir, config, overwrite)
    root = evaluation.dataset_root(config)
    dataset = evaluation.load_data(config, root)
    checkpoints = checkpoint.Checkpoints(workdir, config.train.max_to_keep)
    try:
        return _run(config, workdir, root, dataset, checkpoints)
    finally:
        checkpoints.close()


def _run(config, workdir, root, dataset, checkpoints) -> TrainResult:
    t = config.train
    resumed = checkpoints.step("latest")
    if resumed is None:
        splits = split(config, dataset)
        stats = data.action_stats(dataset, splits["train"])
        state = state_lib.init_state(config)
        iterator_state, best = None, None
    else:
        state, meta = checkpoints.restore("latest", state_lib.abstract_state(config))
        splits, iterator_state = meta["splits"], meta["iterator"]
        stats = data.ActionStats.from_dict(meta["action_stats"])
        best = meta["best_val_mae"]
        print(f"resuming {workdir} from step {resumed}", file=sys.stderr)
    occlusion = evaluation.occlusion_setting(config)
    iterator = evaluation.window_iterator(
        dataset,
        splits["train"],
        stats,
        seq_len=config.data.seq_len,
        stride=config.data.stride,
        batch_size=t.batch_size,
        seed=t.seed,
        shuffle=True,
        drop_remainder=True,
        occlusion=occlusion,
        prefetch=config.data.prefetch,
    )
    if iterator_state is not None:
        iterator.set_state(iterator_state)
    validation = (
        evaluation.split_iterator(config, dataset, splits["val"], stats, occlusion=occlusion)
        if splits["val"]
        else None
    )

    def meta(step: int, position: Any, val: dict | None) -> dict:
        return run_meta(config, root, splits, stats, step, position, state.rng, best, val)

    step_fn = train_step.make_train_step(config)
    log = MetricsLog(workdir / "metrics.jsonl", resumed)
    step = int(state.step)
    saved_step = resumed
    progress = Progress(t.steps, "train")
    pending: list[tuple[int, dict]] = []
    last_log = (time.perf_counter(), step)
    started = time.perf_counter()

    def drain() -> float | None:
        """Fetches the pending step outputs, checks them, logs; returns the last loss."""
        nonlocal last_log
        loss = None
        for done, out in jax.device_get(pending):
            loss = float(out["loss"])
            if not out["finite"]:
                raise NonFiniteLoss(done, loss, saved_step)
            if _every(done, t.log_every, t.steps):
                now = time.perf_counter()
                rate = (done - last_log[1]) / max(now - last_log[0], 1e-9)
                last_log = (now, done)
                log.write(
                    {
                        "split": "train",
                        "step": done,
                        "loss": loss,
                        "grad_norm": float(out["grad_norm"]),
                        "steps_per_s": rate,
                        "time_s": now - started,
                    }
                )
            progress.update(done, loss=loss)
        pending.clear()
        return loss

    with StopFlag() as stop:
        try:
            position = iterator.get_state()
            batches = iterator.batches()
            while step < t.steps and not stop.requested:
                batch = train_step.place_batch(train_step.train_batch(config, next(batches)))
                state, out = step_fn(state, batch)
                step += 1
                position = iterator.get_state()
                # Outputs are read one step late so the host never waits for the step it just
                # dispatched: the device always has the next step queued.
                if len(pending) >= 1:
                    drain()
                pending.append((step, out))
                validate = _every(step, t.eval_every, t.steps)
                save = validate or _every(step, t.checkpoint_every, t.steps)
                if not save:
                    continue
                drain()
                val = None
                if validate and validation is not None:
                    val = _validate(state.params, config, validation)
                    if not math.isfinite(val["mae"]):
                        raise NonFiniteLoss(step, val["mae"], saved_step)
                    improved = best is None or val["mae"] < best
                    if improved:
                        best = val["mae"]
                    log.write({"split": "val", "step": step, **val, "best": improved})
                    if improved:
                        checkpoints.save("best", step, state, meta(step, position, val))
                checkpoints.save("latest", step, state, meta(step, position, val))
                saved_step = step
            drain()
            status = "interrupted" if stop.requested and step < t.steps else "done"
            if saved_step != step:
                checkpoints.save("latest", step, state, meta(step, position, None))
                saved_step = step
            checkpoints.wait()
        finally:
            progress.close()
            log.close()
    if status == "interrupted":
        print(
            f"interrupted at step {step}; checkpoint saved. Run the same command again to resume.",
            file=sys.stderr,
        )
    return TrainResult(status, step, state, workdir, best)


def split(config: Config, dataset) -> dict[str, list[str]]:
    """Train/val/test trial names. A recorded dataset's splits.json wins; the built-in synthetic
    data (which ships one for the paper's 40/15/5) is split by `data.split_ratio` and
    `data.split_seed`, so the 18/8/4 subset experiments get their split."""
    d = config.data
    if d.root:
        return data.split_trials(dataset, d.split_ratio, d.split_seed)
    return data.split_names(dataset.names, d.split_ratio, d.split_seed)


def _validate(params, config: Config, iterator) -> dict:
    """Model and copy-last-frame scores on the first `train.eval_batches` validation batches
    (always the same windows: the iterator is rewound first)."""
    iterator.set_state({"epoch": 0, "position": 0})
    results, windows, _ = evaluation.score_split(
        params,
        config,
        itertools.islice(iter(iterator), config.train.eval_batches),
        context_frames=config.eval.context_frames,
        methods=("model", "copy_last_frame"),
    )
    row = {name: results["model"][f"{name}_mean"] for name in evaluation.SCORES}
    row["copy_last_frame_mae"] = results["copy_last_frame"]["mae_mean"]
    row["windows"] = windows
    return row


def _version() -> str:
    from vtjax import __version__

    return __version__
