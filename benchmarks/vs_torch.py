"""The vtjax training step (JAX, jit) against its PyTorch reference, eager
(`vtjax.model.torch_ref`).

    python benchmarks/vs_torch.py [--cases quickstart,64,256] [--warmup N] [--repeats N]
        [--conv-rounds N] [--json FILE]
        [--algorithms direct,auto] [--bf16 auto|on|off] [--torch-layouts nchw,channels_last]
        [--torch-threads 2,1] [--compile-seq-lens 8,30] [--profile never|auto|always]

Cases: "64" is the paper model (width 1.0, vision target, tactile condition, action, ConvLSTM +
CBAM fusion) at 64x64 batch 8; "256" the same at 256x256 batch 1; "quickstart" the model of
`configs/quickstart` (its image size, width and batch). 15-frame windows; 4 context frames for
the paper cases, the config's for the quickstart. Every row names the CPU (/proc/cpuinfo).

A train step is rollout, loss, gradient and Adam update on both sides (JAX:
`vtjax.run.train_step.make_train_step`, the function train.py runs; PyTorch: `zero_grad`, loss,
`backward`, `Adam.step`). Same weights (converted from the torch module), same batch, one
process. JAX runs once per `model.conv_algorithm` of `--algorithms` (default `direct` and
`auto`; where `auto` picks the direct convolution for every layer it is the same program, timed
once). PyTorch runs in each layout of `--torch-layouts` (default NCHW, its contiguous layout,
the fastest in every quiet run on the Xeon of docs/speed.md) with each thread count of
`--torch-threads` (default: as many as cores, and 1) that `torch_thread_probe` (a forward pass
over 5 frames at each) finds within 1.5x the fastest: on a machine that other processes load,
PyTorch's OpenMP threads spin at every operation's barrier and 2 threads can be many times
slower than 1. `torch_step_s` is the fastest of the variants timed and the row says which. The
bf16 row sets JAX `model.compute_dtype=bfloat16` against PyTorch under `torch.autocast("cpu",
torch.bfloat16)`; `--bf16 auto` runs it only on a CPU with bfloat16 instructions (`avx512_bf16`
or `amx_bf16` in /proc/cpuinfo's flags): without them both sides emulate bfloat16 and a 64x64
autocast step takes minutes.

Every variant is compiled and warmed `--warmup` times, then the variants run interleaved, one
call each per round, for `--repeats` rounds; times are medians. The defaults are per case
(`ROUNDS`): a warm-up and 5 rounds for the quickstart, one call for the paper cases. A PyTorch
variant more than 1.5x slower than the fastest of its precision in the first round is not run
again (it cannot be the fastest). Each JAX train step is compiled twice, with an empty
persistent compilation cache of the process's own: `compile_s` is tracing plus the real
compilation, `cached_compile_s` tracing afresh plus the load from the cache, what a later run
with the same config pays instead (`vtjax.compiler.cache_dir`). The JAX losses after the timed
calls (the same number of steps from the same state) are printed per algorithm: they agree to
float32 rounding.

Convolutions alone (`convolutions_alone`): every distinct forward convolution of one predictor
step (`layer_convolutions`), as one jitted function computing its output and both gradients
(what the train step runs for it: `layers.conv2d` for `direct`, `winograd.conv2d_same` where
`auto` picks Winograd), timed alone, interleaved over `--conv-rounds` rounds (medians) and
multiplied by its calls per train step. The FLOPs are those the algorithm executes, counted from
the layer shapes (`convolution_flop`): 2 per multiply-add, the input gradient and the weight
gradient each as many as the forward. Direct: B Ho Wo kh kw I O multiply-adds per forward;
Winograd F(m x m, r x r): its per-point matmuls, (m + r - 1)^2 T I O with T = B ceil(Ho/m)
ceil(Wo/m) tiles; its transforms (additions with constant weights) are not counted. XLA's own
count of the same programs (transforms included) is printed beside it. GFLOP/s are these FLOPs
over the convolutions-alone time and over the whole step's (the convolutions are 99 % of XLA's
count of the 64x64 direct step); the float32 matmul peak is measured in the same process before
and after (the larger counts).

The load average and the CPU steal time (the share of the timed rounds that the hypervisor gave
to other virtual machines, from /proc/stat) are printed: the ratios are what to compare on a
shared machine, but under steal PyTorch's one-thread variant can come out fastest while JAX
keeps its pool of one thread per core, which biases the ratio against JAX.

`--profile always` (or `auto`: when JAX's direct step is above 0.67x PyTorch's) adds the full
per-convolution profile of the direct step, slow on a 2-core machine: every distinct
convolution primitive of the traced train step (forward, input- and weight-gradient forms)
compiled alone and timed (`convolution_profile`), PyTorch's convolutions from its profiler, and
one more JAX step traced with `jax.profiler`, its time per XLA operation kind. The trace ranks
the work beside the convolutions, not against them: XLA:CPU runs a convolution's work on its
thread pool, outside the traced spans.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import pathlib
import platform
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
from vtjax.model import layers, predictor, torch_ref, winograd  # noqa: E402
from vtjax.run import state as state_lib  # noqa: E402
from vtjax.run import train_step  # noqa: E402

SEQ_LEN = 15
GOAL = 0.67
LAYOUTS = ("nchw", "channels_last")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
ROUNDS = {"quickstart": (1, 5), "64": (0, 1), "256": (0, 1)}
"""Per case, the default (untimed warm-up calls, timed rounds) of every step variant: what fits
the whole default run in 20 minutes on a loaded 2-core machine (10-15 minutes measured on the
EPYC of docs/speed.md). A paper-case step takes 20-80 s there, so each variant runs once, its
first call, and a load that changes by the minute moves single calls by up to 2x: compare
algorithms with `--repeats 3` (or `benchmarks/winograd.py --step`). `--warmup` and `--repeats`
set both for every case."""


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


def cpu_description(cpuinfo: str | None = None) -> dict:
    """The CPU model, its widest vector extension and its bfloat16 instructions, from
    /proc/cpuinfo (`cpuinfo`: its text; read from the file where None, "" where there is none):
    `{"model": "AMD EPYC", "cores": 2, "vector": "AVX2", "bf16": []}`."""
    if cpuinfo is None:
        try:
            cpuinfo = pathlib.Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())  # the first processor's
    flags = set(fields.get("flags", "").split())
    vector = next((n for f, n in (("avx512f", "AVX-512"), ("avx2", "AVX2")) if f in flags), "")
    return {
        "model": fields.get("model name") or platform.processor() or "unknown",
        "cores": os.cpu_count(),
        "vector": vector or "no AVX2",
        "bf16": [f for f in BF16_FLAGS if f in flags],
    }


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
        holder["state"], holder["out"] = compiled(holder["state"], batch)
        jax.block_until_ready(holder["out"])

    run.latest = holder  # the state and outputs of the last call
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


def interleaved(
    fns: dict, repeats: int, families: dict[str, list[str]], warmup: int = 1
) -> dict[str, list]:
    """Seconds of each call of each fn, one call of each per round (after `warmup` calls each),
    in reverse order every other round, so that a load that changes over the rounds does not
    favour the fn that runs first.

    After the first round, a fn of a family (names whose fastest is what counts) more than
    `PRUNE` times slower than the family's fastest is dropped: it cannot be the fastest.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: [] for name in fns}
    active = list(fns)
    for round_ in range(repeats):
        for name in active if round_ % 2 == 0 else active[::-1]:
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


def layer_convolutions(config, params, algorithms=config_lib.CONV_ALGORITHMS) -> list[dict]:
    """The forward convolutions of one predictor step (`predictor.step` traced under `direct`),
    one entry per distinct form: `{"lhs": [B, H, W, I], "rhs": [kh, kw, I, O], "out": [B, Ho,
    Wo, O], "stride": s, "padding": ((top, bottom), (left, right)), "calls": per train step,
    "same_lhs": the input of a stride-1 "SAME" convolution with an odd square kernel or None,
    "tile": {algorithm: Winograd's output tile m, or None for direct}}` for each of `algorithms`
    (values of `model.conv_algorithm`), as `vtjax.model.winograd.tile_size` decides for
    `layers.conv`.
    An input smaller than the kernel, which `layers.conv2d` pads explicitly, appears as a VALID
    convolution of the padded input; its "SAME" input is `[B, Ho, Wo, I]`."""
    direct = config_lib.replace(config, model={"conv_algorithm": "direct"})
    b, size = config.train.batch_size, config.data.image_size
    frame = jnp.zeros((b, size, size, 3))
    action = jnp.zeros((b, config.model.action_dim))
    state = predictor.zero_state(direct, b)
    jaxpr = jax.make_jaxpr(predictor.step, static_argnums=1)(
        params, direct, state, frame, frame, action
    )
    dtype = jnp.dtype(config.model.compute_dtype)
    found = []
    for eqn, calls in convolution_calls(jaxpr.jaxpr).values():
        lhs, rhs = (list(v.aval.shape) for v in eqn.invars)
        stride = eqn.params["window_strides"][0]
        padding = tuple(map(tuple, eqn.params["padding"]))
        out = list(eqn.outvars[0].aval.shape)
        kh, kw = rhs[:2]
        same_lhs = None
        if kh == kw and kh % 2 and stride == 1:
            if padding == ((kh // 2, kh // 2),) * 2:
                same_lhs = lhs
            elif padding == ((0, 0), (0, 0)) and lhs[1:3] == [n + kh - 1 for n in out[1:3]]:
                same_lhs = [*out[:3], lhs[3]]  # padded explicitly by layers.conv2d
        found.append({
            "lhs": lhs, "rhs": rhs, "out": out, "stride": stride, "padding": padding,
            "calls": calls * (config.data.seq_len - 1), "same_lhs": same_lhs,
            "tile": {
                algorithm: winograd.tile_size(algorithm, kh, stride, *same_lhs[1:], dtype)
                if same_lhs else None
                for algorithm in algorithms
            },
        })  # fmt: skip
    return found


def convolution_flop(layer: dict, m: int | None) -> float:
    """FLOPs of one call's forward, input gradient and weight gradient (each the same count),
    2 per multiply-add, as the algorithm executes them: direct, B Ho Wo kh kw I O multiply-adds
    per pass; Winograd F(m x m, r x r) (`m`), its per-point matmuls `[P, T, I] x [P, I, O]`, P =
    (m + r - 1)^2 points and T = B ceil(Ho/m) ceil(Wo/m) tiles (transforms not counted)."""
    b, ho, wo, o = layer["out"]
    kh, kw, i, _ = layer["rhs"]
    if m is None:
        return 3 * 2 * b * ho * wo * kh * kw * i * o
    tiles = b * -(-ho // m) * -(-wo // m)
    return 3 * 2 * (m + kh - 1) ** 2 * tiles * i * o


def value_and_vjp(conv):
    """(y, dx, dw) of `conv(x, w)` for the cotangent g, one jitted function."""

    def run(x, w, g):
        y, pullback = jax.vjp(conv, x, w)
        return (y, *pullback(g))

    return compiler.jit(run)


def layer_function(layer: dict, m: int | None):
    """The layer's convolution as the train step runs it: `layers.conv2d` (its custom VJP) for
    the direct form, `winograd.conv2d_same` (autodiff's gradient) for F(m x m)."""
    if m is None:
        return value_and_vjp(lambda x, w: layers.conv2d(x, w, layer["stride"], layer["padding"]))
    return value_and_vjp(lambda x, w: winograd.conv2d_same(x, w, m))


def convolutions_alone(found: list[dict], rounds: int) -> dict:
    """Seconds per train step of the convolutions of `layer_convolutions`, per algorithm: each
    distinct layer's output and both gradients (`layer_function`) timed alone, its forms
    interleaved over `rounds` rounds after a warm-up (medians), times its calls; with the FLOPs
    of `convolution_flop` and XLA's count of the same programs."""
    rng = np.random.default_rng(0)
    fns, operands, xla_flop = {}, {}, {}
    for n, layer in enumerate(found):
        for m in set(layer["tile"].values()):
            lhs = layer["lhs"] if m is None else layer["same_lhs"]  # Winograd pads itself
            operands[n, m] = tuple(
                jnp.asarray(rng.standard_normal(shape), jnp.float32)
                for shape in (lhs, layer["rhs"], layer["out"])
            )
            compiled = layer_function(layer, m).lower(*operands[n, m]).compile()
            cost = compiled.cost_analysis()
            xla_flop[n, m] = float((cost[0] if isinstance(cost, list) else cost).get("flops", 0))
            fns[n, m] = compiled
            jax.block_until_ready(compiled(*operands[n, m]))
    times = collections.defaultdict(list)
    for _ in range(rounds):
        for key, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*operands[key]))
            times[key].append(time.perf_counter() - start)
    out = {}
    for algorithm in found[0]["tile"]:
        seconds = flop = xla = 0.0
        for n, layer in enumerate(found):
            m = layer["tile"][algorithm]
            seconds += statistics.median(times[n, m]) * layer["calls"]
            flop += convolution_flop(layer, m) * layer["calls"]
            xla += xla_flop[n, m] * layer["calls"]
        out[algorithm] = {
            "seconds": seconds,
            "gflop": flop / 1e9,
            "xla_gflop": xla / 1e9,
            "gflops": flop / seconds / 1e9,
        }
    out["distinct"], out["rounds"] = len(found), rounds
    return out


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


def algorithm_choice(config, found: list[dict], algorithm: str) -> str:
    """What `algorithm` picks, as a run's metadata records it (`predictor.conv_algorithms`),
    checked against the layers `convolutions_alone` times as Winograd (an error if they
    disagree)."""
    configured = config_lib.replace(config, model={"conv_algorithm": algorithm})
    choices = list(predictor.conv_algorithms(configured).values())
    picked = [c for c in choices if c != "direct"]
    frames = config.data.seq_len - 1
    per_frame = sum(f["calls"] for f in found if f["tile"][algorithm]) // frames
    if per_frame != len(picked):
        raise RuntimeError(
            f"{algorithm}: predictor.conv_algorithms picks Winograd for {len(picked)} "
            f"convolutions, layer_convolutions for {per_frame} per step"
        )
    kinds = ", ".join(sorted(set(picked)))
    return f"{kinds or 'direct'} for {len(picked)} of {len(choices)} gate convolutions"


def run_case(name: str, args, cpu: dict) -> dict:
    config = case_config(name)
    batch = make_batch(config)
    torch.manual_seed(0)
    net = torch_ref.Predictor(config)
    params = convert.params_from_torch(net.state_dict(), config)  # the same weights
    m, b = config.model, config.train.batch_size
    found = layer_convolutions(config, params, args.algorithms)
    picks = {a: algorithm_choice(config, found, a) for a in args.algorithms if a != "direct"}
    print(f"case {name}: {config.data.image_size}x{config.data.image_size}, batch {b}, "
          f"width {m.width}, {config.data.seq_len} frames, on {cpu['model']}"
          + "".join(f"; {a}: {p}" for a, p in picks.items()), flush=True)  # fmt: skip
    peak_before = matmul_peak_gflops()

    fns, compile_s = {}, {}
    for algorithm in args.algorithms:
        same = algorithm != "direct" and not any(f["tile"][algorithm] for f in found)
        if same and "direct" in args.algorithms:
            continue  # the same program as direct
        configured = config_lib.replace(config, model={"conv_algorithm": algorithm})
        fns[f"jax/{algorithm}"], compile_s[algorithm] = jax_step(configured, params, batch)
        _progress(f"compiled the JAX step, {algorithm}")
    if args.bf16:
        mixed = config_lib.replace(config, model={"compute_dtype": "bfloat16"})
        fns["jax_bf16"], compile_s["bf16"] = jax_step(mixed, params, batch)
    families = {"torch": [], "torch_bf16": []}
    probe = torch_thread_probe(config, net, batch, args.torch_threads)
    kept = [n for n in args.torch_threads if probe[n] <= PRUNE * min(probe.values())]
    if len(probe) > 1:
        print(
            "  PyTorch thread probe (a forward pass over "
            f"{config.train.context_frames + 1} frames): "
            + ", ".join(f"{_threads(n)} {s:.2f} s" for n, s in probe.items())
            + f"; timing {kept} (over {PRUNE}x the fastest cannot be the fastest)",
            flush=True,
        )
    for bf16 in (False, True) if args.bf16 else (False,):
        family = "torch_bf16" if bf16 else "torch"
        for layout in args.torch_layouts:
            for threads in kept:
                variant = f"{family}/{layout}/{threads}"
                families[family].append(variant)
                fns[variant] = _with_weights(net, config, batch, layout, bf16, threads)
    families = {k: v for k, v in families.items() if v}
    load_before, cpu_before = os.getloadavg()[0], cpu_times()
    warmup, repeats = args.rounds[name]
    times = interleaved(fns, repeats, families, warmup)
    load_after, cpu_after = os.getloadavg()[0], cpu_times()
    _progress("timed the train steps")
    alone = convolutions_alone(found, args.conv_rounds)
    _progress("timed the convolutions alone")
    peak = max(peak_before, matmul_peak_gflops())
    median = {name: statistics.median(ts) for name, ts in times.items()}

    def fastest(family):
        variant = min(families[family], key=median.get)
        _, layout, threads = variant.split("/")
        return median[variant], layout, int(threads)

    torch_s, layout, threads = fastest("torch")
    steps = {}
    for algorithm in args.algorithms:
        timed = algorithm if f"jax/{algorithm}" in fns else "direct"
        step_s = median[f"jax/{timed}"]
        conv = alone[algorithm]
        steps[algorithm] = {
            "same_program_as": None if timed == algorithm else timed,
            "jax_step_s": step_s,
            "ratio": step_s / torch_s,
            "jax_times_s": times[f"jax/{timed}"],
            "loss_after_timed_calls": float(fns[f"jax/{timed}"].latest["out"]["loss"]),
            "compile_s": compile_s[timed]["compile_s"],
            "cached_compile_s": compile_s[timed]["cached_s"],
            "convolutions_alone_s": conv["seconds"],
            "convolutions_share_of_step": conv["seconds"] / step_s,
            "convolution_gflop": conv["gflop"],
            "convolution_xla_gflop": conv["xla_gflop"],
            "convolutions_alone_gflops": conv["gflops"],
            "step_gflops": conv["gflop"] / step_s,
        }
    row = {
        "cpu": cpu,
        "image_size": config.data.image_size,
        "batch": b,
        "width": m.width,
        "choices": picks,
        "algorithms": steps,
        "torch_step_s": torch_s,
        "goal": GOAL,
        "torch_layout": layout,
        "torch_threads": threads,
        "torch_variants_s": {v.removeprefix("torch/"): median[v] for v in families["torch"]},
        "matmul_peak_gflops": peak,
        "load_average": [load_before, load_after],
        "cpu_steal": steal_share(cpu_before, cpu_after),
        "repeats": repeats,
        "warmup": warmup,
        "torch_thread_probe_s": probe,
        "conv_rounds": args.conv_rounds,
        "distinct_convolutions": alone["distinct"],
    }
    if args.bf16:
        torch16_s, layout16, threads16 = fastest("torch_bf16")
        first = args.algorithms[0]
        row["bf16"] = {
            "jax_step_s": median["jax_bf16"],
            "torch_step_s": torch16_s,
            "ratio": median["jax_bf16"] / torch16_s,
            "torch_layout": layout16,
            "torch_threads": threads16,
            "torch_variants_s": {
                v.removeprefix("torch_bf16/"): median[v] for v in families["torch_bf16"]
            },
            "jax_vs_jax_f32": median["jax_bf16"] / steps[first]["jax_step_s"],
            "torch_vs_torch_f32": torch16_s / torch_s,
            "jax_compile_s": compile_s["bf16"]["compile_s"],
        }
    if args.compile_seq_lens:
        row["jax_compile_s_by_seq_len"] = {
            str(t): jax_step(case_config(name, t), params, make_batch(case_config(name, t)))[1][
                "compile_s"
            ]
            for t in args.compile_seq_lens
        }
    direct_ratio = steps.get("direct", {}).get("ratio", 0.0)
    if args.profile == "always" or (args.profile == "auto" and direct_ratio > GOAL):
        direct_step = fns["jax/direct"]
        row["jax_profile"] = profile_step(direct_step)
        row["jax_convolutions"] = convolution_profile(
            config, params, batch, steps["direct"]["jax_step_s"]
        )
        row["torch_convolutions"] = torch_convolution_profile(fns[f"torch/{layout}/{threads}"])
        # The ratio if everything but JAX's convolutions took no time.
        row["convolution_bound_ratio"] = row["jax_convolutions"]["seconds"] / torch_s
        _progress("profiled")
    print_row(name, row)
    return row


START = time.perf_counter()


def _progress(what: str) -> None:
    print(f"  [{time.perf_counter() - START:6.0f} s] {what}", flush=True)


def torch_thread_probe(config, net, batch, threads: list[int]) -> dict[int, float]:
    """Seconds of one PyTorch forward pass without gradients (NCHW) over the first context + 1
    frames, at each thread count: a test, at a tenth of a step's cost, of whether PyTorch's
    threads pay on this machine now. On a loaded one its OpenMP threads spin at every
    operation's barrier: with two niced jobs on the 2-core EPYC, 2 threads took 7-10x the
    time of 1 for the quickstart's train step."""
    short = config_lib.replace(config, data={"seq_len": config.train.context_frames + 1})
    frames = {k: v[:, : short.data.seq_len] for k, v in batch.items()}
    copy = torch_ref.Predictor(config)
    copy.load_state_dict(net.state_dict())
    seconds = {}
    for n in threads:
        torch.set_num_threads(n)
        start = time.perf_counter()
        with torch.no_grad():
            torch_ref.loss(
                copy, torch_batch(frames, False), short, context_frames=short.data.seq_len - 1
            )
        seconds[n] = time.perf_counter() - start
    return seconds


def _with_weights(net, config, batch, layout: str, bf16: bool, threads: int):
    """A torch step on a fresh copy of `net` (its own parameters and Adam state)."""
    copy = torch_ref.Predictor(config)
    copy.load_state_dict(net.state_dict())
    return torch_step(config, copy, batch, layout == "channels_last", bf16, threads)


def _variants(times: dict) -> str:
    return ", ".join(
        f"{v.split('/')[0]} {_threads(int(v.split('/')[1]))} {s:.3f} s" for v, s in times.items()
    )


def _threads(n: int) -> str:
    return f"{n} thread{'s' * (n != 1)}"


def print_row(name: str, row: dict) -> None:
    print(
        f"  {name} on {row['cpu']['model']} ({row['cpu']['cores']} cores, {row['cpu']['vector']}): "
        f"PyTorch {row['torch_step_s']:.3f} s ({row['torch_layout']}, "
        f"{_threads(row['torch_threads'])}; variants: {_variants(row['torch_variants_s'])}); "
        f"matmul peak "
        f"{row['matmul_peak_gflops']:.0f} GFLOP/s; load average {row['load_average'][0]:.1f} -> "
        f"{row['load_average'][1]:.1f}"
        + ("" if row["cpu_steal"] is None else f"; CPU steal {100 * row['cpu_steal']:.0f} %")
    )
    for algorithm, r in row["algorithms"].items():
        same = f" (the same program as {r['same_program_as']})" if r["same_program_as"] else ""
        print(
            f"  {algorithm}{same}: float32 train step JAX {r['jax_step_s']:.3f} s, JAX/PyTorch "
            f"{r['ratio']:.2f} (goal {GOAL}); loss after the timed calls "
            f"{r['loss_after_timed_calls']:.7g}\n"
            f"    convolutions alone {r['convolutions_alone_s']:.3f} s "
            f"({100 * r['convolutions_share_of_step']:.0f} % of the step), "
            f"{r['convolution_gflop']:.1f} GFLOP executed (XLA counts "
            f"{r['convolution_xla_gflop']:.1f}): {r['convolutions_alone_gflops']:.0f} GFLOP/s "
            f"alone, {r['step_gflops']:.0f} GFLOP/s over the step\n"
            f"    compile {r['compile_s']:.1f} s cold, {r['cached_compile_s']:.1f} s from the "
            f"compilation cache"
        )
    if "bf16" in row:
        r = row["bf16"]
        print(
            f"  bfloat16: JAX {r['jax_step_s']:.3f} s ({r['jax_vs_jax_f32']:.2f}x its f32), "
            f"PyTorch autocast {r['torch_step_s']:.3f} s ({r['torch_vs_torch_f32']:.2f}x its f32, "
            f"{r['torch_layout']}, {_threads(r['torch_threads'])}), JAX/PyTorch {r['ratio']:.2f}\n"
            f"  PyTorch autocast variants: {_variants(r['torch_variants_s'])}"
        )
    if "jax_compile_s_by_seq_len" in row:
        by_t = ", ".join(f"T={t}: {s:.1f} s" for t, s in row["jax_compile_s_by_seq_len"].items())
        print(f"  JAX train-step compile by sequence length: {by_t}")
    if "jax_convolutions" in row:
        c, t = row["jax_convolutions"], row["torch_convolutions"]
        print(
            f"  direct step's convolution primitives, each timed alone x its calls ({c['calls']} "
            f"calls, {c['distinct']} distinct): {c['seconds']:.3f} s = "
            f"{100 * c['share_of_step']:.0f} % of the JAX step, {c['gflop']:.1f} GFLOP at "
            f"{c['gflops']:.0f} GFLOP/s\n"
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


def _list(kind):
    return lambda text: [kind(v) for v in text.split(",") if v]


def parse(argv: list[str], cpu: dict) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=_list(str), default=["quickstart", "64", "256"])
    parser.add_argument(
        "--repeats", type=int, help="interleaved timed rounds (default per case: ROUNDS)"
    )
    parser.add_argument(
        "--warmup", type=int, help="untimed calls of each step first (default per case: ROUNDS)"
    )
    parser.add_argument(
        "--conv-rounds", type=int, default=3, help="interleaved rounds of the convolutions alone"
    )
    parser.add_argument(
        "--algorithms",
        type=_list(str),
        default=["direct", "auto"],
        help=f"model.conv_algorithm values to time, of {config_lib.CONV_ALGORITHMS}",
    )
    parser.add_argument(
        "--json",
        help='write {"64": {...}, "256": {...}, "quickstart": {...}}; cases of an existing FILE '
        "that are not run now are kept",
    )
    parser.add_argument(
        "--bf16",
        choices=("auto", "on", "off"),
        default="auto",
        help="the bfloat16 row; auto: only on a CPU with bfloat16 instructions",
    )
    parser.add_argument("--no-bf16", dest="bf16", action="store_const", const="off")
    parser.add_argument(
        "--compile-seq-lens",
        type=_list(int),
        default=[],
        help="also compile the JAX train step at these sequence lengths, e.g. 8,30",
    )
    parser.add_argument(
        "--profile",
        choices=("never", "auto", "always"),
        default="never",
        help="the full per-convolution profile of the direct step (auto: above the goal)",
    )
    parser.add_argument("--torch-layouts", type=_list(str), default=["nchw"], help=f"of {LAYOUTS}")
    parser.add_argument(
        "--torch-threads",
        type=_list(int),
        default=sorted({os.cpu_count(), 1}, reverse=True),
        help="PyTorch thread counts to try (default: the cores and 1; `torch_thread_probe` "
        "drops the hopeless ones), e.g. 1",
    )
    args = parser.parse_args(argv)
    for option, given, known in (
        ("--cases", args.cases, ("64", "256", "quickstart")),
        ("--algorithms", args.algorithms, config_lib.CONV_ALGORITHMS),
        ("--torch-layouts", args.torch_layouts, LAYOUTS),
    ):
        unknown = set(given) - set(known)
        if unknown or not given:
            parser.error(f"{option}: unknown {sorted(unknown)}; choose from {', '.join(known)}")
    if args.bf16 == "auto":
        args.bf16 = "on" if cpu["bf16"] else "off"
        if not cpu["bf16"]:
            print(
                f"bfloat16 row skipped: {cpu['model']} has no bfloat16 instructions (none of "
                f"{', '.join(BF16_FLAGS)} in /proc/cpuinfo), where both sides emulate it and "
                "PyTorch's autocast step takes minutes; --bf16 on runs it"
            )
    args.bf16 = args.bf16 == "on"
    args.rounds = {
        case: (
            ROUNDS[case][0] if args.warmup is None else args.warmup,
            ROUNDS[case][1] if args.repeats is None else args.repeats,
        )
        for case in args.cases
    }
    return args


def main(argv: list[str] | None = None) -> int:
    cpu = cpu_description()
    args = parse(sys.argv[1:] if argv is None else argv, cpu)
    print(
        f"{cpu['model']}, {cpu['cores']} cores, {cpu['vector']}, bfloat16 instructions: "
        f"{', '.join(cpu['bf16']) or 'none'}; jax {jax.__version__} "
        f"({jax.devices()[0].platform}), torch {torch.__version__}, compiler options "
        f"{compiler.describe()}\n"
        f"cases {','.join(args.cases)}; JAX conv algorithms {','.join(args.algorithms)}; PyTorch "
        f"layouts {','.join(args.torch_layouts)}, threads {args.torch_threads}; (warm-ups, "
        f"interleaved timed rounds) per case: "
        + ", ".join(f"{c} {rounds}" for c, rounds in args.rounds.items())
        + " (shortened to fit 20 minutes; --warmup, --repeats); convolutions alone "
        f"{args.conv_rounds} rounds; "
        f"full per-convolution profile: {args.profile}"
        + (" (--profile always adds it)" if args.profile == "never" else ""),
        flush=True,
    )
    with tempfile.TemporaryDirectory(prefix="vs-torch-xla-cache-") as cache:
        # An empty cache of this process's own: the first compile of each program is a real
        # compilation, the second a load (what a later run with the same config does).
        jax.config.update("jax_compilation_cache_dir", cache)
        results = {name: run_case(name, args, cpu) for name in args.cases}
    _progress("done")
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
