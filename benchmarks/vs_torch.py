"""The vtjax training step (JAX, jit) against its PyTorch reference, eager
(`vtjax.model.torch_ref`).

    python benchmarks/vs_torch.py [--cases 64,256,quickstart] [--repeats 3] [--json FILE]
        [--compile-seq-lens 8,30] [--no-bf16] [--profile auto|always|never] [--torch-threads 2,1]

Cases: "64" is the paper model (width 1.0, vision target, tactile condition, action, ConvLSTM +
CBAM fusion) at 64x64 batch 8; "256" the same at 256x256 batch 1; "quickstart" the model of
`configs/quickstart` (its image size, width and batch). 15-frame windows; 4 context frames for
the paper cases, the config's for the quickstart.

A train step is rollout, loss, gradient and Adam update on both sides (JAX:
`vtjax.run.train_step.make_train_step`, the function train.py runs; PyTorch: `zero_grad`, loss,
`backward`, `Adam.step`). Same weights (converted from the torch module), same batch, one process.
PyTorch runs in its default contiguous (NCHW) layout and in channels_last, each with as many
threads as there are cores and with one thread (`--torch-threads`: on a machine that other
processes also load, PyTorch's OpenMP threads spin at every operation's barrier and two threads
can be many times slower than one); `torch_step_s` is the fastest of these variants and the row
says which. The bf16 row sets JAX `model.compute_dtype=bfloat16` against PyTorch under
`torch.autocast("cpu", torch.bfloat16)` (its fastest variant).

Every variant is compiled/warmed once, then the variants run interleaved, one call each per
round, for `--repeats` rounds; times are medians. A PyTorch variant more than 1.5x slower than
the fastest of its precision in the first round is not run again (it cannot be the fastest).
The JAX train step is compiled twice, with an empty persistent compilation cache of the
process's own: `jax_compile_s` is tracing plus the real compilation, `jax_cached_compile_s`
tracing afresh plus the load from the cache, what a later run with the same config pays instead
(`vtjax.compiler.cache_dir`).
GFLOP/s use XLA's cost analysis of one predictor step's forward and backward times the 14 steps
(the loss and Adam are negligible); the float32 matmul peak is measured in the same process
before and after (the larger counts).
The load average and the CPU steal time (the share of the timed rounds that the hypervisor gave
to other virtual machines, from /proc/stat) are printed: the ratios are what to compare on a
shared machine, but under steal PyTorch's one-thread variant can come out fastest while JAX
keeps its pool of one thread per core, which biases the ratio against JAX. When JAX's
float32 step is above 0.67x PyTorch's (`--profile auto`), the benchmark shows where the time
goes: the JAX step's convolutions timed directly (`convolution_profile`: each distinct one
compiled alone and multiplied by its calls, which also gives the ratio if nothing but them took
time), PyTorch's convolutions from its profiler, and one more JAX step traced with
`jax.profiler`, its time per XLA operation kind. The trace ranks the work beside the
convolutions, not against them: XLA:CPU runs a convolution's work on its thread pool, outside
the traced spans.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import pathlib
import re
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch
from jax.extend import core as jax_core

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # also when a test loads this file by path

from matmul_peak import matmul_peak_gflops  # noqa: E402

from vtjax import compiler, convert  # noqa: E402
from vtjax import config as config_lib  # noqa: E402
from vtjax.model import predictor, torch_ref  # noqa: E402
from vtjax.run import state as state_lib  # noqa: E402
from vtjax.run import train_step  # noqa: E402

SEQ_LEN = 15
GOAL = 0.67
LAYOUTS = ("nchw", "channels_last")


def case_config(name: str, seq_len: int = SEQ_LEN) -> config_lib.Config:
    if name == "quickstart":
        base = config_lib.load(ROOT / "configs" / "quickstart")
        return config_lib.replace(base, data={"seq_len": seq_len})
    size, batch = {"64": (64, 8), "256": (256, 1)}[name]
    return config_lib.replace(
        config_lib.Config(),
        data={"image_size": size, "seq_len": seq_len},
        model={"width": 1.0},
        train={"context_frames": 4, "batch_size": batch},
    )


def make_batch(config, seed: int = 0) -> dict[str, np.ndarray]:
    """Random frames `[B, T, H, W, 3]` in [0, 1] and actions `[B, T, 6]`."""
    rng = np.random.default_rng(seed)
    b, t, s = config.train.batch_size, config.data.seq_len, config.data.image_size
    return {
        "vision": rng.random((b, t, s, s, 3), np.float32),
        "tactile": rng.random((b, t, s, s, 3), np.float32),
        "action": rng.standard_normal((b, t, 6)).astype(np.float32),
    }


def cpu_times() -> list[int]:
    """The machine's aggregate CPU time counters (`/proc/stat`: user, nice, system, idle,
    iowait, irq, softirq, steal), or [] where there is no /proc."""
    try:
        with open("/proc/stat") as stat:
            return [int(v) for v in stat.readline().split()[1:9]]
    except OSError:
        return []


def steal_share(before: list[int], after: list[int]) -> float | None:
    """The share of CPU time the hypervisor gave to other machines between two `cpu_times`:
    time this benchmark could not use whatever its thread count."""
    if len(before) < 8 or len(after) < 8:
        return None
    delta = [b - a for a, b in zip(before, after, strict=True)]
    return delta[7] / max(1, sum(delta))


def step_gflop(config, params, batch) -> float:
    """GFLOP of one train step: XLA's count for one predictor step, forward and backward,
    times the number of predicted frames."""
    frames = jnp.asarray(batch["vision"][:, 0])
    action = jnp.asarray(batch["action"][:, 0])
    state = predictor.zero_state(config, frames.shape[0])

    def one(params, state, frame):
        prediction, _, _ = predictor.step(params, config, state, frame, frame, action)
        return jnp.sum(prediction)

    compiled = compiler.jit(jax.grad(one, argnums=(0, 1, 2))).lower(params, state, frames)
    cost = compiled.compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", 0.0)) * (config.data.seq_len - 1) / 1e9


# --------------------------------------------------------------------------------------------
# The steps: each builder returns a blocking `() -> None` (plus compile seconds for JAX).


def initial_state(config, params) -> state_lib.TrainState:
    return state_lib.TrainState(
        step=jnp.zeros((), jnp.int32),
        params=jax.tree.map(jnp.copy, params),  # the step donates (deletes) its input state
        opt_state=state_lib.optimizer(config).init(params),
        rng=jax.random.PRNGKey(0),
    )


def jax_step(config, params, batch):
    step = train_step.make_train_step(config)
    state = initial_state(config, params)
    batch = jax.device_put(train_step.train_batch(config, batch))
    start = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s = time.perf_counter() - start
    # The same program again, traced afresh (jax.clear_caches) and loaded from the persistent
    # compilation cache, as in a later run with the same config (main() gives this process an
    # empty cache of its own).
    jax.clear_caches()
    start = time.perf_counter()
    step.lower(state, batch).compile()
    cached_s = time.perf_counter() - start
    holder = {"state": state}

    def run():
        holder["state"], out = compiled(holder["state"], batch)
        jax.block_until_ready(out)

    return run, {"compile_s": compile_s, "cached_s": cached_s}


def torch_batch(batch: dict, channels_last: bool) -> dict[str, torch.Tensor]:
    if not channels_last:
        return torch_ref.to_torch_batch(batch)
    # NHWC memory seen as NCHW: every frame slice [B, 3, H, W] is channels_last.
    return {
        key: torch.as_tensor(value) if key == "action" else
        torch.as_tensor(value).permute(0, 1, 4, 2, 3)
        for key, value in batch.items()
    }  # fmt: skip


def torch_step(config, net, batch, channels_last: bool, bf16: bool, threads: int):
    net = net.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.train.learning_rate)
    batch = torch_batch(batch, channels_last)
    context = config.train.context_frames

    def run():
        torch.set_num_threads(threads)
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            value = torch_ref.loss(net, batch, config, context_frames=context)
        value.backward()
        optimizer.step()

    return run


# --------------------------------------------------------------------------------------------


def interleaved(fns: dict, repeats: int, families: dict[str, list[str]]) -> dict[str, list]:
    """Seconds of each call of each fn, one call of each per round (after one warm-up).

    After the first round, a fn of a family (names whose fastest is what counts) more than
    `PRUNE` times slower than the family's fastest is dropped: it cannot be the fastest.
    """
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    active = list(fns)
    for round_ in range(repeats):
        for name in active:
            start = time.perf_counter()
            fns[name]()
            times[name].append(time.perf_counter() - start)
        if round_ == 0:
            for members in families.values():
                best = min(times[m][0] for m in members)
                active = [n for n in active if n not in members or times[n][0] <= PRUNE * best]
    return times


PRUNE = 1.5


OP_KINDS = (  # (kind, pattern on the thunk name), first match wins
    ("convolution", r"convolution|conv"),
    ("dot / ynn", r"dot|ynn|gemm|matmul"),
    ("reduce", r"reduce"),
    ("transpose / copy", r"transpose|copy"),
    ("dynamic-update-slice (scan stacking)", r"dynamic.update|dynamic_update"),
    ("slice / concat / pad", r"slice|concat|pad"),
    ("elementwise fusion", r"fusion"),
)


def profile_step(run) -> dict:
    """Traces one call of `run` and sums XLA thunk durations per operation kind and per name.

    Thunks run concurrently on XLA's thread pool, so the shares are of summed thunk time.
    """
    with tempfile.TemporaryDirectory() as folder:
        jax.profiler.start_trace(folder)
        run()
        jax.profiler.stop_trace()
        path = next(pathlib.Path(folder).rglob("*.xplane.pb"))
        data = jax.profiler.ProfileData.from_file(str(path))
    by_name = collections.Counter()
    for plane in data.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLA"):
                continue
            for event in line.events:
                # Skip the executor's own spans: they enclose the thunks counted here.
                if event.name.startswith(("end: ", "Threadpool", "ThunkExecutor")):
                    continue
                by_name[re.sub(r"\.\d+$", "", event.name)] += event.duration_ns / 1e9
    by_kind = collections.Counter()
    for name, seconds in by_name.items():
        kind = next((k for k, p in OP_KINDS if re.search(p, name)), "other")
        by_kind[kind] += seconds
    total = sum(by_name.values()) or 1.0
    return {
        "total_thunk_s": total,
        "by_kind": {k: round(s / total, 4) for k, s in by_kind.most_common()},
        "top_ops": {k: round(s / total, 4) for k, s in by_name.most_common(15)},
    }


def _sub_jaxprs(eqn):
    for value in eqn.params.values():
        for item in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(item, jax_core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax_core.Jaxpr):
                yield item


def convolution_calls(jaxpr, times: int = 1, calls=None) -> dict:
    """The convolutions a program runs: `{signature: [equation, calls]}`, walking every inner
    jaxpr (jit, checkpoint, custom VJP) and counting a `lax.scan` body once per iteration.

    The signature is the operands' shapes and dtypes and the convolution's parameters, so equal
    convolutions at different places of the program are one entry. A convolution inside a
    `while` or `cond` has no static count, and is an error.
    """
    calls = {} if calls is None else calls
    for eqn in jaxpr.eqns:
        if eqn.primitive is jax.lax.conv_general_dilated_p:
            operands = tuple((v.aval.shape, str(v.aval.dtype)) for v in eqn.invars)
            key = (operands, tuple(sorted((k, repr(v)) for k, v in eqn.params.items())))
            calls.setdefault(key, [eqn, 0])[1] += times
            continue
        inner = times * eqn.params["length"] if eqn.primitive.name == "scan" else times
        for sub in _sub_jaxprs(eqn):
            found = convolution_calls(sub, inner, {})
            if found and eqn.primitive.name in ("while", "cond"):
                raise ValueError(f"a convolution inside a {eqn.primitive.name}: no static count")
            for key, (conv, n) in found.items():
                calls.setdefault(key, [conv, 0])[1] += n
    return calls


def convolution_profile(config, params, batch, step_s: float, top: int = 8) -> dict:
    """Seconds the JAX train step spends in convolutions: each distinct convolution of the
    step's program compiled alone (with the project's compiler options), timed (median of 3
    after a warm-up) and multiplied by its number of calls.

    Why not the trace: XLA:CPU runs a convolution's work on its thread pool, outside the traced
    thunk spans, so `profile_step` sees only part of it. Timed alone, a small convolution also
    pays a dispatch (tens of microseconds), so this overstates the share of a small model's
    convolutions; at 64x64 and above the dispatch is well under 1 %. The count is of the traced
    program, before XLA removes dead code: it includes the input gradient of the condition
    encoder's first convolution, whose frames are data (0.03 s of the 64x64 step's 12.8 s).
    """
    state = initial_state(config, params)
    traced = train_step.make_train_step(config).trace(state, train_step.train_batch(config, batch))
    rows, total_s, total_flop = [], 0.0, 0.0
    for eqn, calls in convolution_calls(traced.jaxpr.jaxpr).values():
        lhs, rhs = (jnp.ones(v.aval.shape, v.aval.dtype) for v in eqn.invars)
        conv = compiler.jit(functools.partial(eqn.primitive.bind, **eqn.params))
        compiled = conv.lower(lhs, rhs).compile()
        cost = compiled.cost_analysis()
        flop = float((cost[0] if isinstance(cost, list) else cost).get("flops", 0.0))
        compiled(lhs, rhs).block_until_ready()
        seconds = []
        for _ in range(3):
            start = time.perf_counter()
            compiled(lhs, rhs).block_until_ready()
            seconds.append(time.perf_counter() - start)
        s = statistics.median(seconds)
        total_s, total_flop = total_s + s * calls, total_flop + flop * calls
        rows.append({
            "lhs": list(lhs.shape), "rhs": list(rhs.shape), "calls": calls,
            "seconds": s * calls, "gflops": flop / s / 1e9,
        })  # fmt: skip
    rows.sort(key=lambda r: -r["seconds"])
    return {
        "seconds": total_s,
        "share_of_step": total_s / step_s,
        "gflop": total_flop / 1e9,
        "gflops": total_flop / total_s / 1e9,
        "distinct": len(rows),
        "calls": sum(r["calls"] for r in rows),
        "largest": rows[:top],
    }


def torch_convolution_profile(run) -> dict:
    """Seconds one PyTorch step spends in convolutions, forward and backward (the profiler's
    inclusive CPU time of `aten::convolution` and `aten::convolution_backward`), and their share
    of that profiled step's wall time (the profiler slows the step it records)."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        run()
        step_s = time.perf_counter() - start
    names = ("aten::convolution", "aten::convolution_backward")
    seconds = sum(e.cpu_time_total for e in prof.key_averages() if e.key in names) / 1e6
    return {"seconds": seconds, "profiled_step_s": step_s, "share_of_step": seconds / step_s}


def run_case(name: str, args) -> dict:
    config = case_config(name)
    batch = make_batch(config)
    torch.manual_seed(0)
    net = torch_ref.Predictor(config)
    params = convert.params_from_torch(net.state_dict(), config)  # the same weights
    m, b = config.model, config.train.batch_size
    print(f"case {name}: {config.data.image_size}x{config.data.image_size}, batch {b}, "
          f"width {m.width}, {config.data.seq_len} frames", flush=True)  # fmt: skip
    peak_before = matmul_peak_gflops()
    gflop = step_gflop(config, params, batch)

    jax_f32, compile_s = jax_step(config, params, batch)
    fns = {"jax": jax_f32}
    compile_bf16_s = {"compile_s": None}
    if args.bf16:
        mixed = config_lib.replace(config, model={"compute_dtype": "bfloat16"})
        fns["jax_bf16"], compile_bf16_s = jax_step(mixed, params, batch)
    families = {"torch": [], "torch_bf16": []}
    for bf16 in (False, True) if args.bf16 else (False,):
        family = "torch_bf16" if bf16 else "torch"
        for layout in LAYOUTS:
            for threads in args.torch_threads:
                variant = f"{family}/{layout}/{threads}"
                families[family].append(variant)
                fns[variant] = _with_weights(net, config, batch, layout, bf16, threads)
    families = {k: v for k, v in families.items() if v}
    load_before, cpu_before = os.getloadavg()[0], cpu_times()
    times = interleaved(fns, args.repeats, families)
    load_after, cpu_after = os.getloadavg()[0], cpu_times()
    peak = max(peak_before, matmul_peak_gflops())
    median = {name: statistics.median(ts) for name, ts in times.items()}

    def fastest(family):
        variant = min(families[family], key=median.get)
        _, layout, threads = variant.split("/")
        return median[variant], layout, int(threads)

    torch_s, layout, threads = fastest("torch")
    row = {
        "image_size": config.data.image_size,
        "batch": b,
        "width": m.width,
        "jax_step_s": median["jax"],
        "torch_step_s": torch_s,
        "ratio": median["jax"] / torch_s,
        "goal": GOAL,
        "torch_layout": layout,
        "torch_threads": threads,
        "torch_variants_s": {v.removeprefix("torch/"): median[v] for v in families["torch"]},
        "jax_compile_s": compile_s["compile_s"],
        "jax_cached_compile_s": compile_s["cached_s"],
        "gflop_per_step": gflop,
        "jax_gflops": gflop / median["jax"],
        "torch_gflops": gflop / torch_s,
        "matmul_peak_gflops": peak,
        "load_average": [load_before, load_after],
        "cpu_steal": steal_share(cpu_before, cpu_after),
        "repeats": args.repeats,
        "jax_times_s": times["jax"],
    }
    if args.bf16:
        torch16_s, layout16, threads16 = fastest("torch_bf16")
        row["bf16"] = {
            "jax_step_s": median["jax_bf16"],
            "torch_step_s": torch16_s,
            "ratio": median["jax_bf16"] / torch16_s,
            "torch_layout": layout16,
            "torch_threads": threads16,
            "torch_variants_s": {
                v.removeprefix("torch_bf16/"): median[v] for v in families["torch_bf16"]
            },
            "jax_vs_jax_f32": median["jax_bf16"] / median["jax"],
            "torch_vs_torch_f32": torch16_s / torch_s,
            "jax_compile_s": compile_bf16_s["compile_s"],
        }
    if args.compile_seq_lens:
        row["jax_compile_s_by_seq_len"] = {
            str(t): jax_step(case_config(name, t), params, make_batch(case_config(name, t)))[1][
                "compile_s"
            ]
            for t in args.compile_seq_lens
        }
    if args.profile == "always" or (args.profile == "auto" and row["ratio"] > GOAL):
        row["jax_profile"] = profile_step(jax_f32)
        row["jax_convolutions"] = convolution_profile(config, params, batch, median["jax"])
        row["torch_convolutions"] = torch_convolution_profile(fns[f"torch/{layout}/{threads}"])
        # The ratio if everything but JAX's convolutions took no time.
        row["convolution_bound_ratio"] = row["jax_convolutions"]["seconds"] / torch_s
    print_row(name, row)
    return row


def _with_weights(net, config, batch, layout: str, bf16: bool, threads: int):
    """A torch step on a fresh copy of `net` (its own parameters and Adam state)."""
    copy = torch_ref.Predictor(config)
    copy.load_state_dict(net.state_dict())
    return torch_step(config, copy, batch, layout == "channels_last", bf16, threads)


def _variants(times: dict) -> str:
    return ", ".join(f"{v.replace('/', ' ')} threads {s:.3f}" for v, s in times.items())


def print_row(name: str, row: dict) -> None:
    print(
        f"  float32 train step: JAX {row['jax_step_s']:.3f} s, PyTorch {row['torch_step_s']:.3f} s "
        f"({row['torch_layout']}, {row['torch_threads']} threads), JAX/PyTorch "
        f"{row['ratio']:.2f} (goal {GOAL})\n"
        f"  PyTorch variants: {_variants(row['torch_variants_s'])}\n"
        f"  {row['gflop_per_step']:.1f} GFLOP/step: JAX {row['jax_gflops']:.1f}, PyTorch "
        f"{row['torch_gflops']:.1f} GFLOP/s; matmul peak {row['matmul_peak_gflops']:.0f} GFLOP/s\n"
        f"  JAX compile {row['jax_compile_s']:.1f} s (from the compilation cache "
        f"{row['jax_cached_compile_s']:.1f} s); load average "
        f"{row['load_average'][0]:.1f} -> {row['load_average'][1]:.1f}"
        + ("" if row["cpu_steal"] is None else f"; CPU steal {100 * row['cpu_steal']:.0f} %")
    )
    if "bf16" in row:
        r = row["bf16"]
        print(
            f"  bfloat16: JAX {r['jax_step_s']:.3f} s ({r['jax_vs_jax_f32']:.2f}x its f32), "
            f"PyTorch autocast {r['torch_step_s']:.3f} s ({r['torch_vs_torch_f32']:.2f}x its f32, "
            f"{r['torch_layout']}, {r['torch_threads']} threads), JAX/PyTorch {r['ratio']:.2f}\n"
            f"  PyTorch autocast variants: {_variants(r['torch_variants_s'])}"
        )
    if "jax_compile_s_by_seq_len" in row:
        by_t = ", ".join(f"T={t}: {s:.1f} s" for t, s in row["jax_compile_s_by_seq_len"].items())
        print(f"  JAX train-step compile by sequence length: {by_t}")
    if "jax_convolutions" in row:
        c, t = row["jax_convolutions"], row["torch_convolutions"]
        print(
            f"  JAX convolutions, each timed alone x its calls ({c['calls']} calls, "
            f"{c['distinct']} distinct): {c['seconds']:.3f} s = {100 * c['share_of_step']:.0f} % "
            f"of the JAX step, {c['gflop']:.1f} GFLOP at {c['gflops']:.0f} GFLOP/s\n"
            f"  PyTorch convolutions (its profiler): {t['seconds']:.3f} s = "
            f"{100 * t['share_of_step']:.0f} % of a profiled step of {t['profiled_step_s']:.3f} s\n"
            f"  JAX convolutions alone / PyTorch step: {row['convolution_bound_ratio']:.2f} "
            f"(the ratio if nothing else took time)"
        )
        for r in c["largest"]:
            print(
                f"    {str(r['lhs']):22} * {str(r['rhs']):22} x{r['calls']:<4} "
                f"{r['seconds']:7.3f} s {r['gflops']:5.0f} GFLOP/s"
            )
    if "jax_profile" in row:
        print("  JAX step, share of traced XLA thunk time by kind (convolutions under-counted):")
        for kind, share in row["jax_profile"]["by_kind"].items():
            print(f"    {kind:40} {100 * share:5.1f} %")
        print("  top operations:")
        for op, share in row["jax_profile"]["top_ops"].items():
            print(f"    {op:40} {100 * share:5.1f} %")


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="64,256,quickstart", help="comma-separated")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved timed rounds")
    parser.add_argument(
        "--json",
        help='write {"64": {...}, "256": {...}, "quickstart": {...}}; cases of an existing FILE '
        "that are not run now are kept",
    )
    parser.add_argument("--no-bf16", dest="bf16", action="store_false", help="skip the bf16 row")
    parser.add_argument(
        "--compile-seq-lens",
        type=lambda s: [int(t) for t in s.split(",")] if s else [],
        default=[],
        help="also compile the JAX train step at these sequence lengths, e.g. 8,30",
    )
    parser.add_argument("--profile", choices=("auto", "always", "never"), default="auto")
    parser.add_argument(
        "--torch-threads",
        type=lambda s: [int(t) for t in s.split(",")],
        default=sorted({os.cpu_count(), 1}, reverse=True),
        help="PyTorch thread counts to try (default: the cores and 1), e.g. 1",
    )
    args = parser.parse_args(argv)
    args.cases = args.cases.split(",")
    unknown = set(args.cases) - {"64", "256", "quickstart"}
    if unknown:
        parser.error(f"--cases: unknown {sorted(unknown)}; choose from 64, 256, quickstart")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    print(
        f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} "
        f"(threads: {args.torch_threads}), compiler options {compiler.describe()}"
    )
    with tempfile.TemporaryDirectory(prefix="vs-torch-xla-cache-") as cache:
        # An empty cache of this process's own: the first compile of each program is a real
        # compilation, the second a load (what a later run with the same config does).
        jax.config.update("jax_compilation_cache_dir", cache)
        results = {name: run_case(name, args) for name in args.cases}
    if args.json:
        path = pathlib.Path(args.json)
        # Cases measured by earlier runs stay; the cases run now replace theirs.
        merged = json.loads(path.read_text()) if path.exists() else {}
        merged.update(results)
        path.write_text(json.dumps(merged, indent=2) + "\n")
        print(f"wrote {', '.join(results)} to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
