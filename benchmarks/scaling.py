"""Step time of data-parallel training through train.py on 1, 2 and 4 virtual CPU devices of one
process and on 2 processes x 2 devices (127.0.0.1), each in its own subprocess.

    python benchmarks/scaling.py [--steps 8] [--size 16] [--width 0.125] [--batch 8]

Every run trains the same config (built-in synthetic data, no validation, no final
evaluation) from a fresh workdir; the step time is the median of 1 / `steps_per_s` over the
logged steps after the first two (compilation). The virtual devices share this machine's
cores, so this measures what the data-parallel program costs over the one-device program on
the same hardware (partitioning, the gradient all-reduce, placing each process's rows), not a
speed-up; on N real GPUs each device computes 1/N of the batch. Ratios are to the 1-device
run. The synthetic dataset is generated once under the temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--size", type=int, default=16, help="frame size in pixels")
    parser.add_argument("--width", type=float, default=0.125, help="model.width")
    parser.add_argument("--batch", type=int, default=8, help="global train.batch_size")
    return parser.parse_args()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def command(args: argparse.Namespace, workdir: pathlib.Path, synthetic: pathlib.Path) -> list:
    values = {
        "data.synthetic_dir": str(synthetic),
        "data.image_size": args.size,
        "model.width": args.width,
        "train.batch_size": args.batch,
        "train.steps": args.steps,
        "train.log_every": 1,
        "train.eval_every": 10**6,
        "train.checkpoint_every": 10**6,
    }
    overrides = [f"{key}={json.dumps(value)}" for key, value in values.items()]
    config = str(ROOT / "configs" / "quickstart")
    return [sys.executable, str(ROOT / "train.py"), "--config", config] + [
        "--workdir",
        str(workdir),
        "--no-eval",
        "--set",
        *overrides,
    ]


def start(cmd: list, devices: int, extra: list | None = None) -> subprocess.Popen:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_NUM_CPU_DEVICES": str(devices)}
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen(
        cmd + (extra or []), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )


def wait(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        output, _ = process.communicate()
        if process.returncode != 0:
            sys.exit(f"a run failed:\n{output.decode()[-3000:]}")


def step_time(workdir: pathlib.Path) -> float:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    rates = [r["steps_per_s"] for r in rows if r["split"] == "train"][2:]
    return statistics.median(1.0 / rate for rate in rates)


def main() -> None:
    args = parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="vtjax-scaling-"))
    synthetic = tmp / "synthetic"
    results = []
    cases = [("1 process x 1 device", 1, 1), ("1 process x 2 devices", 2, 1)]
    cases += [("1 process x 4 devices", 4, 1), ("2 processes x 2 devices", 2, 2)]
    for label, devices, processes in cases:
        workdir = tmp / f"run-{devices}x{processes}"
        cmd = command(args, workdir, synthetic)
        started = time.perf_counter()
        if processes == 1:
            wait([start(cmd, devices)])
        else:
            flags = ["--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", "2"]
            wait([start(cmd, devices, [*flags, "--process-id", str(i)]) for i in range(2)])
        total = time.perf_counter() - started
        results.append((label, devices * processes, step_time(workdir), total))
    base = results[0][2]
    print(
        f"{args.steps} steps, global batch {args.batch}, {args.size}x{args.size} frames, "
        f"width {args.width}, on {os.cpu_count()} CPU cores (virtual devices share them)"
    )
    print(f"{'run':26} {'devices':>7} {'step s':>8} {'vs 1':>6} {'run s':>7}")
    for label, devices, seconds, total in results:
        print(f"{label:26} {devices:7d} {seconds:8.3f} {seconds / base:6.2f} {total:7.1f}")


if __name__ == "__main__":
    main()
