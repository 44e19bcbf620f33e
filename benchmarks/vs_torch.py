"""vtjax (JAX, jit) against its PyTorch reference (`vtjax.torch_ref`) on this machine.

    python benchmarks/vs_torch.py [--json FILE] [--quick] [--repeats 3] [--no-compile]

The same config (the paper model: vision target, tactile condition, action, ConvLSTM + CBAM
fusion, width 1.0, 15-frame windows, 4 context frames), the same weights and the same batch, in
one process, at 64x64 batch 8 and 256x256 batch 1. For each it times:
- a training step: rollout, loss, backward and Adam (JAX: `vtjax.train_step.make_train_step`, the
  step train.py runs; PyTorch: eager, then with `torch.compile` of the per-step call where it
  works on this machine; `--no-compile` skips it, as its first call compiles for minutes);
- the latency of one single-sample rollout (14 predictions from one ground-truth frame, no
  gradient), as a controller would call it.
Each time is the median of `--repeats` runs after one warm-up run (compilation excluded and
printed apart). The ratios are JAX / PyTorch: below 1 means JAX is faster. The frameworks run
one after the other, never interleaved, so their thread pools do not compete. `--quick` is a
smoke run at 32x32, width 1/8, batch 2.
"""

from __future__ import annotations

import argparse
import copy
import json
import pathlib
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from vtjax import config as config_lib  # noqa: E402
from vtjax import convert, model, torch_ref, train_step  # noqa: E402
from vtjax import state as state_lib  # noqa: E402

FULL_CASES = {64: 8, 256: 1}  # image size -> batch
QUICK_CASES = {32: 2}
CONTEXT = 4


def case_config(size: int, batch: int, quick: bool) -> config_lib.Config:
    return config_lib.replace(
        config_lib.Config(),
        data={"image_size": size, "seq_len": 15},
        model={"width": 0.125 if quick else 1.0},
        train={"context_frames": CONTEXT, "batch_size": batch},
    )


def make_batch(size: int, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random frames `[B, 15, size, size, 3]` in [0, 1] and actions `[B, 15, 6]`."""
    rng = np.random.default_rng(seed)
    frames = (batch, 15, size, size, 3)
    return {
        "vision": rng.random(frames, np.float32),
        "tactile": rng.random(frames, np.float32),
        "action": rng.standard_normal((batch, 15, 6)).astype(np.float32),
    }


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first call's seconds, median seconds of `repeats` more calls); fn blocks until done."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return first, statistics.median(times)


# --------------------------------------------------------------------------------------------
# JAX


def jax_train_step(config, params, batch):
    """A blocking `() -> None` running one vtjax training step, and its compile seconds."""
    step = train_step.make_train_step(config)
    _, rng = jax.random.split(jax.random.PRNGKey(0))
    state = state_lib.TrainState(
        step=jnp.zeros((), jnp.int32),
        params=jax.tree.map(jnp.copy, params),  # the step donates (deletes) its input state
        opt_state=state_lib.optimizer(config).init(params),
        rng=rng,
    )
    batch = jax.device_put(batch)
    start = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - start
    holder = {"state": state}

    def run():
        holder["state"], out = compiled(holder["state"], batch)
        jax.block_until_ready(out)

    return run, compile_s


def jax_rollout(config, params, sample):
    """A blocking single-sample rollout (1 ground-truth frame), and its compile seconds."""
    sample = jax.device_put(sample)
    start = time.perf_counter()
    compiled = model.jit_rollout.lower(params, config, sample, context_frames=1).compile()
    compile_s = time.perf_counter() - start
    return lambda: compiled(params, sample).block_until_ready(), compile_s


# --------------------------------------------------------------------------------------------
# PyTorch


def torch_train_step(config, net, batch):
    """A `() -> None` running one eager (or compiled, if `net` is) PyTorch training step."""
    optimizer = torch.optim.Adam(net.parameters(), lr=config.train.learning_rate)
    batch = torch_ref.to_torch_batch(batch)

    def run():
        optimizer.zero_grad(set_to_none=True)
        torch_ref.loss(net, batch, config, context_frames=CONTEXT).backward()
        optimizer.step()

    return run


def torch_rollout(config, net, sample):
    sample = torch_ref.to_torch_batch(sample)

    def run():
        with torch.inference_mode():
            torch_ref.rollout(net, sample, config, context_frames=1)

    return run


def try_torch_compile(config, net, batch, sample, repeats):
    """((first, median) train-step seconds, median rollout seconds) with `torch.compile`, or
    None and a printed reason.

    It compiles the per-step module call, not the rollout: the Python loop over 14 steps would
    unroll into one graph that takes inductor many minutes to compile on 2 cores.
    """
    compiled = copy.deepcopy(net)
    compiled.step = torch.compile(compiled.step, dynamic=False)
    try:
        step = timed(torch_train_step(config, compiled, batch), repeats)
        _, latency = timed(torch_rollout(config, compiled, sample), repeats)
    except Exception as err:  # an inductor or compiler failure must not lose the other numbers
        print(f"  torch.compile skipped: {type(err).__name__}: {str(err).splitlines()[0]}")
        return None
    return step, latency


# --------------------------------------------------------------------------------------------


def run_case(size: int, batch_size: int, args) -> dict:
    config = case_config(size, batch_size, args.quick)
    batch = make_batch(size, batch_size)
    sample = {key: value[:1] for key, value in batch.items()}
    torch.manual_seed(0)
    net = torch_ref.Predictor(config)
    params = convert.params_from_torch(net.state_dict(), config)  # the same weights
    print(f"{size}x{size}, batch {batch_size}, width {config.model.width}:")

    train, jax_compile_s = jax_train_step(config, params, batch)
    _, jax_step = timed(train, args.repeats)
    rollout, jax_rollout_compile_s = jax_rollout(config, params, sample)
    _, jax_latency = timed(rollout, args.repeats)
    del train, rollout  # frees the JAX buffers before PyTorch allocates its own
    _, torch_step = timed(torch_train_step(config, net, batch), args.repeats)
    _, torch_latency = timed(torch_rollout(config, net, sample), args.repeats)
    row = {
        "batch": batch_size,
        "jax_step_s": jax_step,
        "torch_step_s": torch_step,
        "ratio": jax_step / torch_step,
        "jax_rollout_latency_s": jax_latency,
        "torch_rollout_latency_s": torch_latency,
        "latency_ratio": jax_latency / torch_latency,
        "jax_compile_s": jax_compile_s,
        "jax_rollout_compile_s": jax_rollout_compile_s,
    }
    if args.compile:
        print("  torch.compile (the first call compiles for minutes) ...", flush=True)
        compiled = try_torch_compile(config, net, batch, sample, args.repeats)
        if compiled is not None:
            step, latency = compiled
            row.update(
                torch_compile_first_step_s=step[0],
                torch_compile_step_s=step[1],
                compile_ratio=jax_step / step[1],
                torch_compile_rollout_latency_s=latency,
            )
    print_row(row)
    return row


def print_row(row: dict) -> None:
    """Seconds per call; "compiled" is torch.compile, "-" where it was skipped."""
    lines = (
        ("train step", "jax_step_s", "torch_step_s", "torch_compile_step_s"),
        ("rollout, B=1", "jax_rollout_latency_s", "torch_rollout_latency_s",
         "torch_compile_rollout_latency_s"),
    )  # fmt: skip
    print(f"  {'':14}{'JAX':>10}{'PyTorch':>10}{'compiled':>10}{'JAX/PyTorch':>13}")
    for name, jax_key, torch_key, compiled_key in lines:
        compiled = f"{row[compiled_key]:10.3f}" if compiled_key in row else f"{'-':>10}"
        ratio = row[jax_key] / row[torch_key]
        print(f"  {name:14}{row[jax_key]:10.3f}{row[torch_key]:10.3f}{compiled}{ratio:13.2f}")
    print(
        f"  JAX compile {row['jax_compile_s']:.1f} s (train step), "
        f"{row['jax_rollout_compile_s']:.1f} s (rollout)"
        + (
            f"; torch.compile first step {row['torch_compile_first_step_s']:.1f} s"
            if "torch_compile_first_step_s" in row
            else ""
        )
    )


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write {size: {jax_step_s, torch_step_s, ratio, ...}}")
    parser.add_argument("--quick", action="store_true", help="smoke run: 32x32, width 1/8")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs after the warm-up")
    parser.add_argument(
        "--no-compile", dest="compile", action="store_false", help="skip torch.compile"
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    print(
        f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} "
        f"({torch.get_num_threads()} threads)"
    )
    results = {
        str(size): run_case(size, batch, args)
        for size, batch in (QUICK_CASES if args.quick else FULL_CASES).items()
    }
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
