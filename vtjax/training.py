"""Training loop: one jitted, state-donating step; validation; checkpoints; exact resume.

    result = vtjax.training.train(vtjax.config.load("quickstart"), "runs/quickstart")

The run directory and its policy (new, resumed, refused, `--overwrite`), the data set-up and
the lock belong to `vtjax.run`. Metrics rows in `DIR/metrics.jsonl`: `{"split": "train",
"step", "loss", "grad_norm", "steps_per_s", "examples_per_s", "devices", "processes",
"time_s"}` every `train.log_every` steps (`examples_per_s` counts windows of the global batch;
`devices` and `processes` are the mesh's) and `{"split": "val", "step", "mae", "mae_moving",
"ssim", "psnr", "copy_last_frame_mae", "copy_last_frame_mae_moving", "windows", "best"}` after
each validation (`mae_moving` null when no validation window moves).

The run is data-parallel over the mesh of `vtjax.run.restore.open_run` (docs/scaling.md): the
state is replicated on it, each step places this process's rows of the global batch, and validation
scores its windows through the same mesh. On one device this is the single-device loop. In a
run of several processes every process runs this loop in lockstep (steps, validation, the
collective checkpoint saves); process 0 alone logs, shows progress and prints.

Resume is automatic: when DIR holds an intact checkpoint, the newest one is restored
(parameters, optimiser state, step, PRNG key, data-iterator position, normalisation statistics,
splits) and training continues with exactly the losses an uninterrupted run logs (bitwise on
CPU). A damaged checkpoint is skipped for the one before it (`vtjax.run.checkpoint`).

A non-finite loss or parameter stops the run with `NonFiniteLoss` naming the step and the
checkpoint a rerun resumes from; no checkpoint is written after it. A checkpoint or metrics
write that fails (full disk, permissions) stops the run at once. Ctrl-C (SIGINT) or SIGTERM
(what SLURM and Kubernetes send a preempted job before killing it) finishes the current step,
saves a checkpoint, writes the step's metrics and returns "interrupted" with the signal, for
train.py's exit status 128 + signal (130, 143); a second signal aborts at once. The processes
of a multi-host run agree on the stop at the next logged step (`train.log_every`), so all of
them save the same step even when only one was signalled.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import pathlib
import signal
import sys
import threading
import time

import jax
from jax.sharding import Mesh

from vtjax.config import Config
from vtjax.errors import VtjaxError
from vtjax.eval import metric_registry, scores, tensorboard
from vtjax.progress import Progress
from vtjax.run import distributed, restore, rundir, train_step
from vtjax.run import state as state_lib


class NonFiniteLoss(VtjaxError, RuntimeError):
    """Training produced a NaN or infinite loss or parameter at `step`; `restore_point` says
    which checkpoint a rerun resumes from."""

    exit_code = 1

    def __init__(self, step: int, loss: float, restore_point: str):
        self.step, self.loss, self.restore_point = step, loss, restore_point
        super().__init__(
            f"non-finite training loss ({loss}) or parameters at step {step}; stopped without "
            f"saving. {restore_point} Lower train.learning_rate or check the data for NaN/inf "
            "values."
        )


def restore_point(saved: tuple[int, str] | None, restored) -> str:
    """Where a rerun resumes, truthfully: the last checkpoint this process committed, else the
    one it was restored from (its checksum verified on reading), else none."""
    if saved is not None:
        step, path = saved
        return (
            f"A rerun resumes from the checkpoint of step {step} ({path}), committed by this run."
        )
    if restored is not None:
        return (
            f"A rerun resumes from the checkpoint of step {restored.step} ({restored.path}) "
            "that this run started from; it was read back intact (checksum verified)."
        )
    return "No checkpoint had been written yet: a rerun starts afresh."


@dataclasses.dataclass
class TrainResult:
    """What `train` ends with. `status` is "done" or "interrupted"; `signal` is the signal
    that interrupted it (SIGINT or SIGTERM), None when done."""

    status: str
    step: int
    state: state_lib.TrainState
    workdir: pathlib.Path
    best_val_mae: float | None
    signal: signal.Signals | None = None


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopFlag:
    """Turns the first of the `STOP_SIGNALS` into a request to stop after the current step
    (main thread only); `signal` is the one received. A second one of either raises
    KeyboardInterrupt, which aborts at once."""

    def __init__(self):
        self.signal: signal.Signals | None = None
        self._previous: dict[signal.Signals, object] = {}

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for signum in STOP_SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum)
        name = signal_name(self.signal)
        print(
            f"\n{name}: stopping after this step and saving ({name} again to abort)",
            file=sys.stderr,
        )

    def __exit__(self, *exc) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)


def signal_name(signum: signal.Signals) -> str:
    return "Ctrl-C" if signum == signal.SIGINT else signum.name


def _every(step: int, interval: int, last: int) -> bool:
    return step % interval == 0 or step == last


def train(
    config: Config,
    workdir: str | pathlib.Path,
    *,
    overwrite: bool = False,
    mesh: Mesh | None = None,
) -> TrainResult:
    """Trains `config` in `workdir` (resuming when it holds a checkpoint) on `mesh` (default:
    `distributed.make_mesh(train.devices)`); see the module doc."""
    with restore.open_run(config, workdir, overwrite=overwrite, mesh=mesh) as run:
        return _loop(run)


def _loop(run: restore.Run) -> TrainResult:
    config, checkpoints, log, iterator = run.config, run.checkpoints, run.log, run.train
    t, mesh = config.train, run.mesh
    counts = distributed.describe(mesh)
    main = distributed.is_main_process()
    restored = run.restored
    if restored is None:
        fresh = distributed.from_main(
            lambda: state_lib.init_state(config), lambda: state_lib.abstract_state(config)
        )
        state, best = distributed.replicate(fresh, mesh), None
    else:
        state, best = restored.state, restored.meta["best_val_mae"]
        if main:
            print(
                f"resuming {run.workdir} from step {restored.step} ({restored.kind})",
                file=sys.stderr,
            )

    def save(kinds: tuple[str, ...], step: int, position, val: dict | None) -> None:
        nonlocal saved
        meta = rundir.run_meta(config, run.data, step, position, state.rng, best, val, mesh)
        for kind in kinds:
            checkpoints.save(kind, step, state, meta)
        saved = (step, checkpoints.path("latest", step))

    def stop_signal(stop: StopFlag, step: int) -> int:
        """The signal that stops the run before the next step, 0 for none. The processes of a
        multi-host run must stop at the same step, so they agree on a stop at logged steps
        only (agreeing is a collective, which waits for the step in flight instead of queueing
        the next one), with the same signal everywhere."""
        if counts["processes"] == 1:
            return stop.signal or 0
        if not _every(step, t.log_every, t.steps):
            return 0
        return distributed.largest(stop.signal or 0)

    step_fn = train_step.make_train_step(config, mesh)
    step = int(state.step)
    saved = None
    progress = Progress(t.steps, "train") if main else None
    pending: list[tuple[int, dict]] = []
    last_log = (time.perf_counter(), step)
    started = time.perf_counter()

    def drain() -> None:
        """Fetches the pending step outputs, checks them, logs."""
        nonlocal last_log
        for done, out in jax.device_get(pending):
            loss = float(out["loss"])
            if not out["finite"]:
                raise NonFiniteLoss(done, loss, restore_point(saved, restored))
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
                        "examples_per_s": rate * t.batch_size,
                        "devices": counts["devices"],
                        "processes": counts["processes"],
                        "time_s": now - started,
                    }
                )
            if progress:
                progress.update(done, loss=loss)
        pending.clear()

    events = tensorboard.open_training_log(config, run.workdir, restored.step if restored else 0)
    log = tensorboard.Mirrored(log, events)  # the metrics rows, also as TensorBoard events
    stopped_by = 0
    with StopFlag() as stop:
        try:
            position = iterator.get_state()
            batches = iterator.batches()
            while step < t.steps and not (stopped_by := stop_signal(stop, step)):
                batch = train_step.place_batch(train_step.train_batch(config, next(batches)), mesh)
                state, out = step_fn(state, batch)
                step += 1
                position = iterator.get_state()
                # Outputs are read one step late so the host never waits for the step it just
                # dispatched: the device always has the next step queued.
                if pending:
                    drain()
                pending.append((step, out))
                validate = _every(step, t.eval_every, t.steps)
                if not (validate or _every(step, t.checkpoint_every, t.steps)):
                    continue
                drain()
                val, kinds = None, ("latest",)
                if validate and run.validation is not None:
                    val = _validate(state.params, config, run.validation, mesh)
                    if not math.isfinite(val["mae"]):
                        raise NonFiniteLoss(step, val["mae"], restore_point(saved, restored))
                    improved = best is None or val["mae"] < best
                    if improved:
                        best, kinds = val["mae"], ("best", "latest")
                    log.write({"split": "val", "step": step, **val, "best": improved})
                save(kinds, step, position, val)
            drain()
            status = "interrupted" if step < t.steps else "done"
            last = saved[0] if saved else restored.step if restored else None
            if last != step:
                save(("latest",), step, position, None)
        finally:
            if progress:
                progress.close()
            if events:
                events.close()
    if status == "done":
        return TrainResult(status, step, state, run.workdir, best)
    stopped_by = signal.Signals(stopped_by)
    if main:
        print(
            f"{signal_name(stopped_by)}: interrupted at step {step}; checkpoint saved. Run the "
            "same command again to resume.",
            file=sys.stderr,
        )
    return TrainResult(status, step, state, run.workdir, best, stopped_by)


def _validate(params, config: Config, iterator, mesh: Mesh) -> dict:
    """Model and copy-last-frame scores on the first `train.eval_batches` validation batches
    (always the same windows: the iterator is rewound first), computed through `mesh` on every
    process."""
    iterator.set_state({"epoch": 0, "position": 0})
    scored = scores.score_split(
        params,
        config,
        itertools.islice(iter(iterator), config.train.eval_batches),
        context_frames=config.eval.context_frames,
        ablations=("model", "copy_last_frame"),
        mesh=mesh,
    )
    results = scored.means(("model", "copy_last_frame"))
    row = {m.name: results["model"][f"{m.name}_mean"] for m in metric_registry.WHOLE_FRAME}
    row["copy_last_frame_mae"] = results["copy_last_frame"]["mae_mean"]
    row["copy_last_frame_mae_moving"] = results["copy_last_frame"]["mae_moving_mean"]
    row["windows"] = scored.windows
    return row
