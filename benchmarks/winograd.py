"""Direct against Winograd convolutions, forward and both gradients, for the stride-1 "SAME"
convolutions of a model (the ConvLSTM gates), interleaved in one process.

    python benchmarks/winograd.py [--cases quickstart,64] [--repeats 20] [--tiles 2,4]
        [--json FILE]
    python benchmarks/winograd.py --step [--cases quickstart] [--repeats 20]
        [--algorithms direct,auto]

For each case (the configs of `benchmarks/vs_torch.py`), the forward program of one predictor
step is traced and every distinct stride-1 "SAME" convolution with an odd square kernel of 3 or
more is taken with its input and kernel shapes. Each is timed as one jitted function (the
project's compiler options) computing the output and the vector-Jacobian product for both
inputs, the three results a train step needs: the direct form (`layers.conv2d`, its custom VJP)
and `winograd.conv2d_same` for each tile size, autodiff's gradient. After one warm-up call each,
the variants run interleaved, one call each per round, and the medians count, so a shared
machine's load slows all of them alike; the ratio is Winograd's time over the direct one. The
float32 error of each against a float64 direct convolution (relative to the largest reference
value, for the output and both gradients) is printed beside it.

With `--step`, the whole train step (`vtjax.run.train_step.make_train_step`, as in
`benchmarks/vs_torch.py`) under each `model.conv_algorithm`, interleaved the same way, with its
cold compile time (an empty compilation cache of the process's own), its time loaded from
that cache, and the first step's loss and gradient norm against the direct step's.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from vs_torch import (  # noqa: E402
    case_config,
    initial_state,
    interleaved,
    jax_step,
    layer_convolutions,
    make_batch,
    value_and_vjp,
)

from vtjax import config as config_lib  # noqa: E402
from vtjax import model as model_lib  # noqa: E402
from vtjax.model import layers, winograd  # noqa: E402
from vtjax.run import train_step  # noqa: E402


def same_stride1_convolutions(config) -> list[dict]:
    """`[{"lhs": [B, H, W, I], "rhs": [r, r, I, O], "calls": per step}]` of one predictor step's
    forward pass: the stride-1 "SAME" convolutions with an odd square kernel of 3 or more (those
    `model.conv_algorithm=winograd` runs as Winograd), inputs smaller than the kernel included."""
    params = model_lib.init_params(config, jax.random.key(0))
    frames = config.data.seq_len - 1
    return [
        {"lhs": f["same_lhs"], "rhs": f["rhs"], "calls": f["calls"] // frames}
        for f in layer_convolutions(config, params, ("winograd",))
        if f["tile"]["winograd"]
    ]


def direct(x, w):
    r = w.shape[0]
    return layers.conv2d(x, w, 1, ((r // 2, r // 2), (r // 2, r // 2)))


def errors(fn, x, w, g, reference) -> list[float]:
    """Max abs error of fn's (y, dx, dw) against the reference's, relative to its max abs."""
    return [
        float(np.abs(np.asarray(a) - b).max() / np.abs(b).max())
        for a, b in zip(fn(x, w, g), reference, strict=True)
    ]


def float64_reference(x, w, g):
    with jax.enable_x64():
        x, w, g = (np.asarray(a, np.float64) for a in (x, w, g))
        y, pullback = jax.vjp(
            lambda a, b: jax.lax.conv_general_dilated(
                a, b, (1, 1), "SAME", dimension_numbers=layers.DIMENSIONS
            ),
            x,
            w,
        )
        return [np.asarray(v) for v in (y, *pullback(g))]


def time_shape(lhs, rhs, tiles, repeats) -> dict:
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal(lhs), jnp.float32)
    fan_in = rhs[0] * rhs[1] * rhs[2]
    w = jnp.asarray(rng.standard_normal(rhs) / np.sqrt(fan_in), jnp.float32)
    g = jnp.asarray(rng.standard_normal((*lhs[:3], rhs[3])), jnp.float32)
    fns = {"direct": value_and_vjp(direct)}
    for m in tiles:
        fns[f"F({m},{rhs[0]})"] = value_and_vjp(lambda a, b, m=m: winograd.conv2d_same(a, b, m))
    reference = float64_reference(x, w, g)
    out = {"errors": {name: errors(fn, x, w, g, reference) for name, fn in fns.items()}}
    for fn in fns.values():
        jax.block_until_ready(fn(x, w, g))
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(x, w, g))
            times[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(t) for name, t in times.items()}
    out["median_s"] = medians
    out["ratio"] = {name: s / medians["direct"] for name, s in medians.items()}
    return out


def time_steps(case: str, algorithms: list[str], repeats: int) -> dict:
    """The train step under each conv algorithm: compile seconds, median step seconds, ratios to
    the first algorithm's, and the first step's loss and gradient norm."""
    base = case_config(case)
    batch = make_batch(base)
    params = model_lib.init_params(base, jax.random.key(0))
    fns, out = {}, {}
    for algorithm in algorithms:
        config = config_lib.replace(base, model={"conv_algorithm": algorithm})
        run, compile_s = jax_step(config, params, batch)
        first = train_step.make_train_step(config)(
            initial_state(config, params), train_step.train_batch(config, batch)
        )[1]
        fns[algorithm] = run
        out[algorithm] = {**compile_s, **{k: float(v) for k, v in first.items()}}
    times = interleaved(fns, repeats, {})
    for algorithm, ts in times.items():
        out[algorithm]["median_s"] = statistics.median(ts)
        out[algorithm]["ratio"] = out[algorithm]["median_s"] / statistics.median(
            times[algorithms[0]]
        )
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="quickstart,64")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--tiles", default="2,4", help="Winograd output tile sizes m")
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--step", action="store_true", help="time the train step instead")
    parser.add_argument("--algorithms", default="direct,auto", help="with --step")
    args = parser.parse_args(argv)
    tiles = [int(m) for m in args.tiles.split(",")]
    print(f"load average {os.getloadavg()}, {args.repeats} interleaved rounds")
    results = {}
    if args.step:
        with tempfile.TemporaryDirectory(prefix="winograd-xla-cache-") as cache:
            jax.config.update("jax_compilation_cache_dir", cache)  # cold compiles, then loads
            for case in args.cases.split(","):
                results[case] = time_steps(case, args.algorithms.split(","), args.repeats)
                for algorithm, row in results[case].items():
                    print(
                        f"{case} {algorithm}: step {row['median_s']:.4f} s ({row['ratio']:.3f}x "
                        f"the first), compile {row['compile_s']:.1f} s, from the cache "
                        f"{row['cached_s']:.1f} s, loss {row['loss']:.7g}, grad norm "
                        f"{row['grad_norm']:.7g}",
                        flush=True,
                    )
        print(f"load average {os.getloadavg()}")
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
        return 0
    for case in args.cases.split(","):
        config = case_config(case)
        rows = []
        for conv in same_stride1_convolutions(config):
            row = {**conv, **time_shape(conv["lhs"], conv["rhs"], tiles, args.repeats)}
            rows.append(row)
            ratios = ", ".join(f"{k} {v:.2f}" for k, v in row["ratio"].items() if k != "direct")
            errs = ", ".join(
                f"{k} " + "/".join(f"{e:.1e}" for e in v) for k, v in row["errors"].items()
            )
            print(
                f"{case} x{row['lhs']} w{row['rhs']} calls/step {row['calls']}: direct "
                f"{row['median_s']['direct'] * 1e3:.2f} ms; winograd/direct {ratios}; "
                f"error y/dx/dw {errs}",
                flush=True,
            )
        results[case] = rows
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
