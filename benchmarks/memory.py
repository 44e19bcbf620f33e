"""Memory and FLOPs of the paper-scale train step, planned without a GPU.

    python benchmarks/memory.py [--devices 1 4 8 32] [--remat both] [--dtypes float32 bfloat16]
                                [--config configs/paper/vision_tactile_action] [--batch 32]
                                [--json FILE]

For each device count N it compiles (lowers and compiles, never runs) the data-parallel train
step of the config (default: 256x256 frames, full width, 15-frame windows, global batch 32, so
N devices hold 32/N windows each) on N virtual CPU devices, with and without `model.remat` and
for each `model.compute_dtype`, and prints XLA's memory analysis of one device's program:
arguments (replicated state plus the device's rows of the batch), outputs, the part of them
aliased to donated arguments, temporaries, and their total `args + outputs - aliased + temps`
(the peak the buffer assignment plans for). Inputs are `jax.ShapeDtypeStruct`s, so nothing of
that size is allocated; each device count runs in its own subprocess.

FLOPs per step (the whole global batch) come from XLA's cost analysis of the lowered unrolled
step (the scanned one would count its loop body once); they do not depend on the device count.
The figures are XLA:CPU's plan; a GPU compile fuses differently, so treat them as estimates.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

GIB = 2**30


def abstract_inputs(config, mesh):
    """(state, batch) as ShapeDtypeStructs carrying the step's shardings."""
    import jax
    import jax.numpy as jnp

    from vtjax.run import distributed
    from vtjax.run import state as state_lib

    state = distributed.replicated_shapes(state_lib.abstract_state(config), mesh)
    d, t = config.data, config.train
    frames = (t.batch_size, d.seq_len, d.image_size, d.image_size, 3)
    shapes = {
        config.model.target: frames,
        "action": (t.batch_size, d.seq_len, config.model.action_dim),
    }
    if config.model.condition != "none":
        shapes[config.model.condition] = frames
    rows = distributed.rows(mesh)
    batch = {k: jax.ShapeDtypeStruct(s, jnp.float32, sharding=rows) for k, s in shapes.items()}
    return state, batch


def measure(config_path: str, devices: int, batch: int, remat: bool, dtype: str, flops: bool):
    """One case in this process (which has `devices` CPU devices)."""
    from vtjax import config as config_lib
    from vtjax.run import distributed, train_step

    overrides = [
        f"train.batch_size={batch}",
        f"model.remat={json.dumps(remat)}",
        f"model.compute_dtype={json.dumps(dtype)}",
    ]
    config = config_lib.load(config_path, overrides)
    mesh = distributed.make_mesh(devices)
    distributed.check_batch(batch, mesh)
    state, arrays = abstract_inputs(config, mesh)
    start = time.perf_counter()
    compiled = train_step.make_train_step(config, mesh).lower(state, arrays).compile()
    seconds = time.perf_counter() - start
    stats = compiled.memory_analysis()
    row = {
        "devices": devices,
        "batch_per_device": batch // devices,
        "remat": remat,
        "compute_dtype": dtype,
        "compile_s": round(seconds, 1),
        "arguments_gib": stats.argument_size_in_bytes / GIB,
        "outputs_gib": stats.output_size_in_bytes / GIB,
        "aliased_gib": stats.alias_size_in_bytes / GIB,
        "temporaries_gib": stats.temp_size_in_bytes / GIB,
    }
    row["total_gib"] = (
        row["arguments_gib"] + row["outputs_gib"] - row["aliased_gib"] + row["temporaries_gib"]
    )
    if flops:
        unrolled = config_lib.replace(config, model={"unroll": True})
        cost = train_step.make_train_step(unrolled, mesh).lower(state, arrays).cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        row["tflop_per_step"] = float(cost.get("flops", 0.0)) / 1e12
    return row


def child(args) -> None:
    for dtype in args.dtypes:
        for remat in args.remat_values:
            row = measure(args.config, args.child, args.batch, remat, dtype, args.flops)
            print("ROW " + json.dumps(row), flush=True)


def print_row(row: dict) -> None:
    flops = f"{row['tflop_per_step']:8.1f}" if "tflop_per_step" in row else "       -"
    print(
        f"{row['devices']:>4} {row['batch_per_device']:>6} {str(row['remat']):>6} "
        f"{row['compute_dtype']:>9} {row['arguments_gib']:7.2f} {row['outputs_gib']:7.2f} "
        f"{row['aliased_gib']:7.2f} {row['temporaries_gib']:8.2f} {row['total_gib']:7.2f} "
        f"{flops} {row['compile_s']:7.1f}",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/paper/vision_tactile_action")
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 4, 8, 32])
    parser.add_argument("--batch", type=int, default=32, help="global batch")
    parser.add_argument("--remat", choices=["both", "on", "off"], default="both")
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    parser.add_argument("--no-flops", dest="flops", action="store_false")
    parser.add_argument("--json", help="write the rows to this file")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    args.remat_values = {"both": [False, True], "on": [True], "off": [False]}[args.remat]
    if args.child:
        child(args)
        return
    print(
        "dev  B/dev  remat     dtype    args outputs aliased    temps   total  TFLOP/st"
        " compile   (GiB per device; TFLOP per global step)"
    )
    rows = []
    for devices in args.devices:
        command = [sys.executable, __file__, "--child", str(devices), "--config", args.config]
        command += ["--batch", str(args.batch), "--remat", args.remat, "--dtypes", *args.dtypes]
        if not args.flops or devices != args.devices[0]:
            command.append("--no-flops")
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_NUM_CPU_DEVICES": str(devices)}
        env["JAX_ENABLE_COMPILATION_CACHE"] = "false"  # compile times are real compilations
        with subprocess.Popen(command, env=env, stdout=subprocess.PIPE, text=True) as process:
            for line in process.stdout:
                if line.startswith("ROW "):
                    rows.append(json.loads(line[4:]))
                    print_row(rows[-1])
        if process.returncode:
            sys.exit(f"the case with {devices} devices failed (exit {process.returncode})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
