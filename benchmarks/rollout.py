"""Speed of the paper model's training rollout (forward + backward) on this machine.

    python benchmarks/rollout.py [--json FILE] [--sizes 64 256] [--width 1.0] [--repeats 3]

For each case (64x64 batch 8, 256x256 batch 1; 15-frame windows, 4 context frames) it prints the
compile time and the forward+backward time of the scanned rollout and of the unrolled one, the
achieved GFLOP/s against a float32 matmul peak measured in the same process (before and after
the case; the larger counts), the compile time of the scanned rollout at several sequence
lengths (it should stay flat), and the peak resident memory. Each case runs in its own
subprocess so its peak memory is its own.
FLOPs are XLA's cost analysis of the unrolled program (the scanned one counts its body once).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

from matmul_peak import matmul_peak_gflops  # benchmarks/, this script's folder

CASES = {64: 8, 256: 1}


def make_case(size: int, batch: int, width: float, seq_len: int, unroll: bool):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from vtjax import config as C
    from vtjax import model

    config = C.replace(
        C.Config(),
        data={"image_size": size, "seq_len": max(seq_len, 2)},
        model={"width": width, "unroll": unroll},
    )
    rng = np.random.default_rng(0)
    frames = (batch, seq_len, size, size, 3)
    batch_arrays = {
        "vision": jnp.asarray(rng.random(frames, np.float32)),
        "tactile": jnp.asarray(rng.random(frames, np.float32)),
        "action": jnp.asarray(rng.standard_normal((batch, seq_len, 6), np.float32)),
    }
    params = model.init_params(config, jax.random.key(0))
    return config, params, batch_arrays


def compile_step(size, batch, width, seq_len, unroll):
    """Returns (compiled fn, its args, compile seconds, XLA flops)."""
    from vtjax import model

    config, params, arrays = make_case(size, batch, width, seq_len, unroll)
    start = time.perf_counter()
    compiled = model.loss_and_grad.lower(params, config, arrays, context_frames=4).compile()
    seconds = time.perf_counter() - start
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return compiled, (params, arrays), seconds, float(cost.get("flops", 0.0))


def time_step(compiled, args, repeats: int) -> float:
    import jax

    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - start)
    return best


def run_case(size: int, width: float, repeats: int) -> dict:
    batch = CASES[size]
    peak_before = matmul_peak_gflops()
    scan_fn, scan_args, compile_s, _ = compile_step(size, batch, width, 15, False)
    scan_step_s = time_step(scan_fn, scan_args, repeats)
    del scan_fn
    unroll_fn, unroll_args, unroll_compile_s, flops = compile_step(size, batch, width, 15, True)
    unroll_step_s = time_step(unroll_fn, unroll_args, repeats)
    del unroll_fn
    compile_by_length = {
        str(t): round(compile_step(size, batch, width, t, False)[2], 2) for t in (8, 30)
    }
    compile_by_length["15"] = round(compile_s, 2)
    # The peak is measured before and after: on a shared machine the larger one is the truer.
    peak = max(peak_before, matmul_peak_gflops())
    gflops = flops / scan_step_s / 1e9
    return {
        "size": size,
        "batch": batch,
        "width": width,
        "compile_s": round(compile_s, 3),
        "compile_s_by_seq_len": dict(sorted(compile_by_length.items(), key=lambda kv: int(kv[0]))),
        "unroll_compile_s": round(unroll_compile_s, 3),
        "scan_step_s": round(scan_step_s, 4),
        "unroll_step_s": round(unroll_step_s, 4),
        "scan_over_unroll": round(scan_step_s / unroll_step_s, 3),
        "gflop_per_step": round(flops / 1e9, 1),
        "gflops": round(gflops, 1),
        "peak_gflops": round(peak, 1),
        "fraction_of_peak": round(gflops / peak, 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--sizes", type=int, nargs="+", default=sorted(CASES), choices=CASES)
    parser.add_argument("--width", type=float, default=1.0, help="channel multiplier (1 = paper)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--case", type=int, help=argparse.SUPPRESS)  # child process
    args = parser.parse_args()

    if args.case:
        print(json.dumps(run_case(args.case, args.width, args.repeats)))
        return

    results = {}
    for size in args.sizes:
        command = [sys.executable, __file__, "--case", str(size), "--width", str(args.width)]
        command += ["--repeats", str(args.repeats)]
        # No persistent compilation cache: the compile times are real compilations.
        env = {**os.environ, "JAX_ENABLE_COMPILATION_CACHE": "false"}
        out = subprocess.run(command, check=True, capture_output=True, text=True, env=env)
        results[str(size)] = json.loads(out.stdout.strip().splitlines()[-1])
        r = results[str(size)]
        print(
            f"{size}x{size} batch {r['batch']}: compile {r['compile_s']:.2f} s "
            f"(by seq len {r['compile_s_by_seq_len']}), scanned step {r['scan_step_s']:.3f} s, "
            f"unrolled step {r['unroll_step_s']:.3f} s (compile {r['unroll_compile_s']:.1f} s), "
            f"scan/unroll {r['scan_over_unroll']:.2f}, {r['gflop_per_step']} GFLOP/step, "
            f"{r['gflops']:.0f} GFLOP/s = {100 * r['fraction_of_peak']:.0f}% of the "
            f"{r['peak_gflops']:.0f} GFLOP/s matmul peak, peak RSS {r['peak_rss_mb']:.0f} MB",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
