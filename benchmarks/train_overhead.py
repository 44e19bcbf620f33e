"""How much the training loop costs beyond the jitted step itself (the goal: <= 5 % at 64x64).

    python benchmarks/train_overhead.py [--config configs/vision_tactile_action] [--steps 30]
        [--set model.width=0.25 ...]

Runs the real loop (`vtjax.training.train`: data iterator, host transfers, per-step loss fetch
and NaN check, JSON logging, progress bar) and times its steady-state steps from the
`time_s` column of metrics.jsonl; then times the same compiled step on one device-resident
batch, with nothing around it (medians of single steps, before and after the loop). Prints
both, their ratio, and the host work of one step done serially. Compilation, validation and
checkpointing are outside both windows (they run every `eval_every`/`checkpoint_every` steps,
500 in the experiment configs).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from vtjax import config as config_lib  # noqa: E402
from vtjax import training  # noqa: E402
from vtjax.run import (
    rundata,
    train_step,  # noqa: E402
)
from vtjax.run import state as state_lib  # noqa: E402


def loop_seconds_per_step(config, workdir: pathlib.Path, skip: int) -> float:
    training.train(config, workdir)
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    times = {r["step"]: r["time_s"] for r in rows if r["split"] == "train"}
    last = config.train.steps - 1  # the last step also validates and saves
    # Medians: other processes on a shared machine slow single steps down in bursts.
    return float(np.median([times[k + 1] - times[k] for k in range(skip, last)]))


def train_iterator(config):
    """The training batches of the run layer, without the prefetch thread."""
    config = config_lib.replace(config, data={"prefetch": 0})
    return rundata.train_iterator(config, rundata.setup_data(config))


def host_seconds_per_step(config, repeats: int = 20) -> float:
    """Host work of one step done serially: assembling a batch (the prefetch thread's job),
    moving it to the device, fetching the step outputs and writing a log row. In the loop it
    overlaps the running step, so this bounds the overhead from above."""
    iterator = train_iterator(config)
    row = {"split": "train", "step": 1, "loss": 0.1, "grad_norm": 0.1, "steps_per_s": 1.0}
    outputs = {"loss": jax.numpy.float32(0), "finite": jax.numpy.bool_(True)}
    start = time.perf_counter()
    for i in range(repeats):
        batch = train_step.train_batch(config, iterator.batch_at(0, i % len(iterator)))
        jax.block_until_ready(jax.device_put(batch))
        jax.device_get(outputs)
        json.dumps(row)
    return (time.perf_counter() - start) / repeats


def bare_seconds_per_step(config, steps: int) -> float:
    iterator = train_iterator(config)
    batch = jax.device_put(train_step.train_batch(config, next(iterator.batches())))
    step = train_step.make_train_step(config)
    state = state_lib.init_state(config)
    state, out = step(state, batch)
    jax.block_until_ready(out)
    durations = []
    for _ in range(steps):
        start = time.perf_counter()
        state, out = step(state, batch)
        jax.block_until_ready(out)
        durations.append(time.perf_counter() - start)
    return float(np.median(durations))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="configs/vision_tactile_action")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--set", action="extend", nargs="+", default=[])
    args = parser.parse_args()
    steps = args.steps
    config = config_lib.load(
        args.config,
        [
            f"train.steps={steps}",
            "train.log_every=1",
            f"train.eval_every={steps}",
            f"train.checkpoint_every={steps}",
            *args.set,
        ],
    )
    skip = 3  # compilation and the first steps' warm-up
    with tempfile.TemporaryDirectory() as tmp:
        bare_before = bare_seconds_per_step(config, steps // 2)
        loop = loop_seconds_per_step(config, pathlib.Path(tmp) / "run", skip)
        bare_after = bare_seconds_per_step(config, steps // 2)
    bare = (bare_before + bare_after) / 2
    host = host_seconds_per_step(config)
    d, m, t = config.data, config.model, config.train
    print(
        f"{config.name}: {d.image_size}x{d.image_size}, width {m.width}, batch {t.batch_size}, "
        f"{d.seq_len}-frame windows, {jax.devices()[0].platform}"
    )
    print(
        f"bare jitted step:      {1000 * bare:8.1f} ms/step (before {1000 * bare_before:.1f}, "
        f"after {1000 * bare_after:.1f})"
    )
    print(f"training loop:         {1000 * loop:8.1f} ms/step")
    print(
        f"overhead around step:  {100 * (loop / bare - 1):+8.2f} % (loop vs bare; the bare "
        "step's spread is the noise)"
    )
    print(
        f"host work per step:    {1000 * host:8.1f} ms = {100 * host / bare:.2f} % of the step "
        "(batch assembly, transfer, output fetch, log row; an upper bound)"
    )


if __name__ == "__main__":
    main()
