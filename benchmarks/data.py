"""Data pipeline figures on this machine: generation time and loader throughput per image size.

    python benchmarks/data.py [--sizes 64 256] [--trials 60] [--workers 1] [--batches 50]

For each size: synthesize the dataset into a temporary folder (timed), load it (timed), then time
``--batches`` training batches (batch 8, 15-frame windows, prefetch 2) and report batches/s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from vtjax import config as config_lib
from vtjax import data
from vtjax.run import rundata


def measure(size: int, trials: int, workers: int, batches: int, root: Path) -> dict:
    out = root / f"synth{size}"
    start = time.perf_counter()
    data.synthesize(out, trials=trials, size=size, workers=workers, progress=False)
    generate = time.perf_counter() - start
    config = config_lib.from_dict(
        {"data": {"root": str(out), "image_size": size, "prefetch": 2}, "train": {"batch_size": 8}}
    )
    start = time.perf_counter()
    run_data = rundata.setup_data(config)  # load, split, action statistics
    load = time.perf_counter() - start
    it = rundata.train_iterator(config, run_data)
    stream = it.batches()
    next(stream)  # the thread's start-up is not throughput
    start = time.perf_counter()
    for _ in range(batches):
        next(stream)
    rate = batches / (time.perf_counter() - start)
    it.close()
    return {"size": size, "generate_s": generate, "load_s": load, "batches_per_s": rate}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 256])
    p.add_argument("--trials", type=int, default=60)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--batches", type=int, default=50)
    args = p.parse_args()
    print(f"{args.trials} screw trials x 40 frames, workers={args.workers}, batch 8 x 15 frames")
    print(f"{'size':>6} {'generate s':>11} {'load s':>8} {'batches/s':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            r = measure(size, args.trials, args.workers, args.batches, Path(tmp))
            print(
                f"{r['size']:>6} {r['generate_s']:>11.1f} {r['load_s']:>8.1f} "
                f"{r['batches_per_s']:>10.1f}"
            )


if __name__ == "__main__":
    main()
