"""The rollout's first step without the zero hidden half of its gate convolutions, against the
plain scan over every step: FLOPs saved, train step time and cold compile time.

    python benchmarks/first_step.py [--cases quickstart,64,256] [--repeats 10]
        [--compile-rounds 2] [--timed-cases quickstart,64] [--json FILE]
    python benchmarks/first_step.py --gates [--cases quickstart,64,256] [--repeats 20]

At t = 0 every ConvLSTM state is zero, so half the input of each gate convolution (the [x, h]
concatenation) is zeros. `model.peel_first_step` runs step 0 outside the `lax.scan` with the
state None (`layers.conv_lstm` then convolves x with the x-part of the kernel only) and scans
steps 1..T-2 (`vtjax.model.multistep.rollout`).

FLOPs (every case): the saved count from the layer shapes, for each ConvLSTM with a `[B, H, W,
C]` state and a k x k kernel: 3 x 2 B H W k^2 C (4C) per train step (the hidden half's forward
convolution, its input gradient and its weight gradient, at t = 0 only), against the train
step's convolution FLOPs counted from its traced program (2 x output elements x kernel
elements per output feature, each convolution times its calls, the scan body once per
iteration; the lhs-dilated input gradients of stride-2 convolutions counted as written). The
difference of the two traced programs' counts checks the formula.

Timing (the `--timed-cases`): the train step (`vtjax.run.train_step.make_train_step`, as in
`benchmarks/vs_torch.py`) of each variant compiled cold (no persistent compilation cache, JAX's
in-memory caches cleared), alternately, `--compile-rounds` times each; then both steps run
interleaved, one call each per round after a warm-up, medians. The ratios (peeled / plain)
are what compares on a shared machine; the load average before and after is printed.

With `--gates`, what the peel saves in seconds, measured where it happens and nowhere else:
each ConvLSTM's t = 0 gate convolution with its input and both gradients (`layers.conv`, the
custom VJP the step runs), on [x, 0] with the whole kernel against x with its x-part, as one
jitted function each, interleaved, medians; the sum of the differences over the ConvLSTMs is
the seconds one train step saves (short calls, so far less noisy than whole steps).
"""

from __future__ import annotations

import os

os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"  # cold compiles; before jax is imported

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from vs_torch import case_config, convolution_calls, initial_state, interleaved, make_batch  # noqa: E402

from vtjax import compiler  # noqa: E402
from vtjax import config as config_lib  # noqa: E402
from vtjax import model as model_lib  # noqa: E402
from vtjax.model import layers, predictor  # noqa: E402
from vtjax.run import train_step  # noqa: E402

VARIANTS = {"plain": False, "peeled": True}


def saved_flop(config, params) -> float:
    """FLOPs one train step saves: 3 x 2 B H W k^2 C (4C) per ConvLSTM (forward, input and
    weight gradient of the hidden half at t = 0), read from the states and gate kernels."""
    total = 0.0
    for _, (b, h, w, channels), (k, *_) in gate_convolutions(config, params):
        total += 3 * 2 * b * h * w * k * k * channels * 4 * channels
    return total


def gate_convolutions(config, params) -> list[tuple[str, tuple, tuple]]:
    """Each ConvLSTM's (path, state shape `[B, H, W, C]`, gate kernel shape `[k, k, I + C, 4C]`),
    read from `predictor.zero_state` and the parameters."""
    state = predictor.zero_state(config, config.train.batch_size)
    rows = []
    for path, (c, _) in jax.tree_util.tree_flatten_with_path(
        state, is_leaf=lambda x: isinstance(x, tuple)
    )[0]:
        keys = tuple(key.key for key in path)
        module = params
        for key in keys:
            module = module[key]
        rows.append(("/".join(keys), c.shape, module["gates"]["kernel"].shape))
    return rows


def gate_seconds(case: str, repeats: int) -> dict:
    """Median seconds of each t = 0 gate convolution (value, input and weight gradient), whole
    kernel on [x, 0] against the x-part on x, and their summed difference."""
    config = case_config(case)
    params = model_lib.init_params(config, jax.random.key(0))
    rng = np.random.default_rng(0)
    fns, rows = {}, {}
    for name, shape, kernel_shape in gate_convolutions(config, params):
        b, h, w, channels = shape
        inputs = kernel_shape[2] - channels
        x = jnp.asarray(rng.standard_normal((b, h, w, inputs)), jnp.float32)
        kernel = jnp.asarray(rng.standard_normal(kernel_shape), jnp.float32) * 0.05
        g = jnp.asarray(rng.standard_normal((b, h, w, 4 * channels)), jnp.float32)
        zeros = jnp.zeros((b, h, w, channels), jnp.float32)

        def value_and_vjp(x, kernel, g):
            y, vjp = jax.vjp(lambda x, k: layers.conv({"kernel": k}, x), x, kernel)
            return y, *vjp(g)

        # The zero h is an argument, so that XLA cannot fold it as a constant.
        whole = compiler.jit(lambda x, h, k, g: value_and_vjp(jnp.concatenate([x, h], -1), k, g))
        part = compiler.jit(lambda x, h, k, g, n=inputs: value_and_vjp(x, k[:, :, :n], g))
        args = (x, zeros, kernel, g)
        for variant, fn in (("whole", whole), ("part", part)):
            compiled = fn.lower(*args).compile()
            fns[f"{name} {variant}"] = lambda c=compiled, a=args: jax.block_until_ready(c(*a))
        rows[name] = {"state": list(shape), "kernel": list(kernel_shape)}
    times = interleaved(fns, repeats, {})
    saved = 0.0
    for name, row in rows.items():
        row["whole_s"] = statistics.median(times[f"{name} whole"])
        row["part_s"] = statistics.median(times[f"{name} part"])
        saved += row["whole_s"] - row["part_s"]
    return {"gates": rows, "saved_s_per_step": saved}


def traced_step(config, params, batch, peel: bool):
    """The train step of `config` with `model.peel_first_step = peel`, built afresh (JAX's and
    `make_train_step`'s caches cleared, so that compiling it is a cold compile)."""
    config = config_lib.replace(config, model={"peel_first_step": peel})
    jax.clear_caches()
    train_step._make_train_step.cache_clear()
    step = train_step.make_train_step(config)
    state = initial_state(config, params)
    return step, state, train_step.train_batch(config, batch)


def convolution_flop(config, params, batch, peel: bool) -> float:
    """Convolution FLOPs of the traced train step: 2 x output elements x kernel elements per
    output feature (HWIO kernels, O last), times calls."""
    step, state, arrays = traced_step(config, params, batch, peel)
    total = 0.0
    for eqn, calls in convolution_calls(step.trace(state, arrays).jaxpr.jaxpr).values():
        out, rhs = eqn.outvars[0].aval.shape, eqn.invars[1].aval.shape
        total += calls * 2 * math.prod(out) * math.prod(rhs[:-1])
    return total


def compile_step(config, params, batch, peel: bool):
    """(a blocking step `() -> {"loss", "grad_norm"}`, cold compile seconds, tracing included)."""
    step, state, arrays = traced_step(config, params, batch, peel)
    arrays = jax.device_put(arrays)
    start = time.perf_counter()
    compiled = step.lower(state, arrays).compile()
    seconds = time.perf_counter() - start
    holder = {"state": state}

    def run():
        holder["state"], out = compiled(holder["state"], arrays)
        return jax.block_until_ready(out)

    return run, seconds


def flop_case(case: str) -> dict:
    config = case_config(case)
    params = model_lib.init_params(config, jax.random.key(0))
    batch = make_batch(config)
    plain, peeled = (convolution_flop(config, params, batch, v) for v in VARIANTS.values())
    saved = saved_flop(config, params)
    return {
        "batch": config.train.batch_size,
        "image_size": config.data.image_size,
        "width": config.model.width,
        "conv_gflop_plain": plain / 1e9,
        "conv_gflop_peeled": peeled / 1e9,
        "saved_gflop_formula": saved / 1e9,
        "saved_gflop_traced": (plain - peeled) / 1e9,
        "saved_share": saved / plain,
    }


def timed_case(case: str, repeats: int, compile_rounds: int) -> dict:
    config = case_config(case)
    params = model_lib.init_params(config, jax.random.key(0))
    batch = make_batch(config)
    compile_s = {name: [] for name in VARIANTS}
    fns = {}
    for _ in range(compile_rounds):
        for name, peel in VARIANTS.items():
            run, seconds = compile_step(config, params, batch, peel)
            compile_s[name].append(seconds)
            print(f"{case} {name}: cold compile {seconds:.1f} s", flush=True)
            fns[name] = run
    first = {name: {k: float(v) for k, v in fn().items()} for name, fn in fns.items()}
    times = interleaved(fns, repeats, {})
    rounds = [p / q for p, q in zip(times["peeled"], times["plain"], strict=True)]
    step = {name: statistics.median(ts) for name, ts in times.items()}
    compile_med = {name: statistics.median(s) for name, s in compile_s.items()}
    saved_s = step["plain"] - step["peeled"]
    extra_compile = compile_med["peeled"] - compile_med["plain"]
    return {
        "compile_s": compile_s,
        "step_s": times,
        "median_step_s": step,
        "step_ratio": step["peeled"] / step["plain"],
        "round_ratios": [min(rounds), statistics.median(rounds), max(rounds)],
        "compile_ratio": compile_med["peeled"] / compile_med["plain"],
        "extra_compile_s": extra_compile,
        "saved_s_per_step": saved_s,
        "break_even_steps": extra_compile / saved_s if saved_s > 0 else None,
        "first_step": first,
        "train_steps_of_config": config.train.steps,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="quickstart,64,256", help="FLOP counts")
    parser.add_argument("--timed-cases", default="quickstart,64")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--compile-rounds", type=int, default=2)
    parser.add_argument("--gates", action="store_true", help="time the gate convolutions only")
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    results = {"load_average_before": os.getloadavg(), "flop": {}, "timed": {}, "gates": {}}
    if args.gates:
        for case in filter(None, args.cases.split(",")):
            row = results["gates"][case] = gate_seconds(case, args.repeats)
            for name, gate in row["gates"].items():
                print(
                    f"{case} {name} {gate['state']}: whole {gate['whole_s'] * 1e3:.2f} ms, "
                    f"x-part {gate['part_s'] * 1e3:.2f} ms",
                    flush=True,
                )
            print(f"{case}: saved {row['saved_s_per_step'] * 1e3:.1f} ms/step", flush=True)
        results["load_average_after"] = os.getloadavg()
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
        return 0
    for case in filter(None, args.cases.split(",")):
        row = results["flop"][case] = flop_case(case)
        print(
            f"{case}: convolutions {row['conv_gflop_plain']:.3f} GFLOP/step, saved "
            f"{row['saved_gflop_formula']:.4f} (formula) / {row['saved_gflop_traced']:.4f} "
            f"(traced difference) = {100 * row['saved_share']:.2f} %",
            flush=True,
        )
    for case in filter(None, args.timed_cases.split(",")):
        row = results["timed"][case] = timed_case(case, args.repeats, args.compile_rounds)
        print(
            f"{case}: step peeled/plain {row['step_ratio']:.3f} (rounds {row['round_ratios']}), "
            f"median plain {row['median_step_s']['plain']:.4f} s, saved "
            f"{row['saved_s_per_step'] * 1e3:.1f} ms/step; compile {row['compile_s']} -> ratio "
            f"{row['compile_ratio']:.3f}, extra {row['extra_compile_s']:.1f} s; break-even "
            f"{row['break_even_steps']} steps (config: {row['train_steps_of_config']}); first "
            f"step {row['first_step']}; load {os.getloadavg()}",
            flush=True,
        )
    results["load_average_after"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
