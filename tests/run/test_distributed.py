"""Data-parallel and multi-host training through train.py: the same losses and validation
scores on 1 and 4 virtual CPU devices and on 2 processes x 2 devices, one metrics.jsonl and
one evaluation report for a multi-host run, checkpoints that resume on another device count,
per-process data shards, and the errors for impossible device and batch settings.

The runs happen in subprocesses (tests/run/distributed_worker.py), since this process already has
its one CPU device and a process joins at most one multi-host run. They share a persistent
compilation cache, so a program that two of them compile is compiled once.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from _run_helpers import rows, set_args

from vtjax import data
from vtjax.config import ConfigError
from vtjax.run import checkpoint, distributed

ROOT = pathlib.Path(__file__).resolve().parents[2]
WORKER = pathlib.Path(__file__).with_name("distributed_worker.py")
# A data-parallel step differs from one device's only in the order of the float32 additions of
# its reductions (measured: losses within 3e-7 relative, validation MAE within 1e-6); a run
# resumed on another device count carries that difference on.
RTOL = 1e-5
STEPS, RESUME_AT = 4, 2


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def overrides(dataset: pathlib.Path, **extra) -> list[str]:
    """`--set` values: 16 px, width 1/8, 4-frame windows, global batch 4, Finn's scheduled
    sampling; validation every 2 steps on one batch of 3 windows (padded to 4 on 2 or 4
    devices), a checkpoint every 2 steps."""
    values = {
        "data.root": str(dataset),
        "data.image_size": 16,
        "data.seq_len": 4,
        "data.stride": 2,
        "data.prefetch": 0,
        "model.width": 0.125,
        "train.batch_size": 4,
        "train.context_frames": 2,
        "train.schedule": "finn",
        "train.schedule_k": 2.0,
        "train.steps": STEPS,
        "train.log_every": 1,
        "train.eval_every": 2,
        "train.eval_batches": 1,
        "train.checkpoint_every": 2,
        "eval.batch_size": 3,
        "eval.num_samples": 1,
        "train.tensorboard": False,
    }
    return set_args(values, **extra)


def argv(workdir: pathlib.Path, dataset: pathlib.Path, *flags: str, **extra) -> list[str]:
    config = str(ROOT / "configs" / "quickstart")
    return ["--config", config, "--workdir", str(workdir), *flags, "--set"] + overrides(
        dataset, **extra
    )


def launch(calls: list, tmp: pathlib.Path, name: str, devices: int, env: dict | None = None):
    (tmp / f"{name}.json").write_text(json.dumps({"calls": calls, "out": str(tmp / f"{name}.out")}))
    environ = {
        **os.environ,
        **(env or {}),
        "JAX_PLATFORMS": "cpu",
        "JAX_NUM_CPU_DEVICES": str(devices),
        "JAX_COMPILATION_CACHE_DIR": str(tmp / "cache"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }
    command = [sys.executable, str(WORKER), str(tmp / f"{name}.json")]
    return subprocess.Popen(command, env=environ, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def finish(processes: dict, tmp: pathlib.Path) -> dict:
    results = {}
    try:
        for name, process in processes.items():
            output, _ = process.communicate(timeout=1800)
            assert process.returncode == 0, f"{name} failed:\n{output.decode()[-4000:]}"
            results[name] = json.loads((tmp / f"{name}.out").read_text())
    finally:
        for process in processes.values():
            if process.poll() is None:  # a partner of a failed process waits for it forever
                process.kill()
                process.wait()
    return results


def losses(workdir: pathlib.Path) -> list[float]:
    return [r["loss"] for r in rows(workdir)]


def val_mae(workdir: pathlib.Path) -> list[float]:
    return [r["mae"] for r in rows(workdir, "val")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("distributed") / "ds"
    data.synthesize(
        root, trials=6, objects="screw", size=16, frames=10, seed=0, split=(4, 1, 1), progress=False
    )
    return root


@pytest.fixture(scope="module")
def runs(dataset, tmp_path_factory) -> dict:
    """At the same time: one process of 4 devices training on 4 and 1 of them and refusing a
    batch of 6; 2 processes x 2 devices training (flags) and evaluating (the two devices per
    process cover the 2-device mesh); 2 processes x 2 devices refusing a batch of 6 (VTJAX_*
    variables). Then, in the first process once the 2-process run has ended, a copy of the
    4-device run and of the 2-process run resume from step 2 on 1 device: there they reuse the
    1-device programs of the run on 1 device."""
    tmp = tmp_path_factory.mktemp("runs")
    dirs = {name: tmp / name for name in ("d4", "d1", "m", "refused", "refused_m")}
    dirs.update(r4=tmp / "r4", rm=tmp / "rm")
    ended = [str(tmp / f"m{index}.out") for index in range(2)]
    resumed = [
        {
            "argv": argv(dirs[copy], dataset, "--no-eval", train__devices=1),
            "copies": [[str(dirs[source]), str(dirs[copy]), RESUME_AT, ended]],
        }
        for source, copy in (("d4", "r4"), ("m", "rm"))
    ]
    single = [argv(dirs[f"d{n}"], dataset, "--no-eval", train__devices=n) for n in (4, 1)] + [
        argv(dirs["refused"], dataset, "--no-eval", train__batch_size=6)
    ]
    processes = {}
    flags = ["--coordinator", f"127.0.0.1:{free_port()}", "--num-processes", "2"]
    refused_env = {
        distributed.ENV_COORDINATOR: f"127.0.0.1:{free_port()}",
        distributed.ENV_NUM_PROCESSES: "2",
    }
    for index in range(2):
        call = argv(dirs["m"], dataset, *flags, "--process-id", str(index))
        processes[f"m{index}"] = launch([call], tmp, f"m{index}", 2)
        env = {**refused_env, distributed.ENV_PROCESS_ID: str(index)}
        refused = argv(dirs["refused_m"], dataset, "--no-eval", train__batch_size=6)
        processes[f"refused{index}"] = launch([refused], tmp, f"refused{index}", 2, env)
    # Last, since it waits for the others: a failed one stops the test before it.
    processes["devices"] = launch([*single, *resumed], tmp, "devices", 4)
    results = finish(processes, tmp)
    results["resume"] = results["devices"][3:]
    return {"results": results, "dirs": dirs}


def test_same_losses_and_validation_on_1_and_4_devices(runs):
    dirs, results = runs["dirs"], runs["results"]
    assert [call["code"] for call in results["devices"][:2]] == [0, 0]
    assert [r["step"] for r in rows(dirs["d1"])] == list(range(1, STEPS + 1))
    one = losses(dirs["d1"])
    assert len(set(one)) == STEPS
    assert len(val_mae(dirs["d1"])) == 2
    four = dirs["d4"]
    np.testing.assert_allclose(losses(four), one, rtol=RTOL)
    np.testing.assert_allclose(val_mae(four), val_mae(dirs["d1"]), rtol=RTOL)
    assert {(r["devices"], r["processes"]) for r in rows(four)} == {(4, 1)}
    assert all(r["examples_per_s"] == pytest.approx(4 * r["steps_per_s"]) for r in rows(four))
    assert {r["windows"] for r in rows(four, "val")} == {3}  # the padding row weighs 0
    with checkpoint.Checkpoints(four) as checkpoints:
        meta = checkpoints.meta("latest")
    assert (meta["device_count"], meta["process_count"]) == (4, 1)


def test_a_4_device_checkpoint_resumes_on_1_device(runs):
    dirs, results = runs["dirs"], runs["results"]
    assert results["resume"][0]["code"] == 0
    assert f"from step {RESUME_AT}" in results["resume"][0]["stderr"]
    resumed = rows(dirs["r4"])
    assert [r["step"] for r in resumed] == list(range(1, STEPS + 1))
    assert [r["devices"] for r in resumed] == [4, 4, 1, 1]
    np.testing.assert_allclose(losses(dirs["r4"]), losses(dirs["d1"]), rtol=RTOL)
    np.testing.assert_allclose(val_mae(dirs["r4"]), val_mae(dirs["d1"]), rtol=RTOL)


def test_2_processes_x_2_devices_train_like_1_process_and_write_once(runs):
    dirs, results = runs["dirs"], runs["results"]
    first, second = results["m0"][0], results["m1"][0]
    assert (first["code"], second["code"]) == (0, 0)
    train = rows(dirs["m"])
    assert [r["step"] for r in train] == list(range(1, STEPS + 1))  # one log, each step once
    assert {(r["devices"], r["processes"]) for r in train} == {(4, 2)}
    np.testing.assert_allclose(losses(dirs["m"]), losses(dirs["d1"]), rtol=RTOL)
    np.testing.assert_allclose(val_mae(dirs["m"]), val_mae(dirs["d1"]), rtol=RTOL)
    # Process 0 alone shows progress (its first update always prints) and says that the
    # attribution is left to a single-process evaluate.py.
    assert "train 1/4" in first["stderr"] and "train " not in second["stderr"]
    assert "attribution skipped" in first["stderr"]
    assert "attribution" not in second["stderr"]
    with checkpoint.Checkpoints(dirs["m"]) as checkpoints:
        meta = checkpoints.meta("latest")
    assert (meta["device_count"], meta["process_count"]) == (4, 2)
    # The final evaluation ran on both processes (through the mesh) and wrote one report.
    report = json.loads((dirs["m"] / "eval" / "metrics.json").read_text())
    assert report["windows"] == 4 and report["split"] == "test"
    assert sorted(p.name for p in dirs["m"].iterdir()) == [
        "checkpoints",
        "config.json",
        "eval",
        "metrics.jsonl",
    ]


def test_a_collective_checkpoint_resumes_in_1_process(runs):
    dirs, results = runs["dirs"], runs["results"]
    assert results["resume"][1]["code"] == 0
    assert [r["devices"] for r in rows(dirs["rm"])] == [4, 4, 1, 1]
    np.testing.assert_allclose(losses(dirs["rm"]), losses(dirs["d1"]), rtol=RTOL)


def test_a_batch_that_does_not_divide_over_the_devices_is_a_clear_error(runs):
    results, dirs = runs["results"], runs["dirs"]
    single = results["devices"][2]
    assert single["code"] == 2 and "Traceback" not in single["stderr"]
    assert "train.batch_size=6" in single["stderr"] and "4 devices" in single["stderr"]
    for index in range(2):
        multi = results[f"refused{index}"][0]
        assert multi["code"] == 2 and "2 processes x 2" in multi["stderr"]
    assert not dirs["refused"].exists() and not dirs["refused_m"].exists()


def test_mesh_and_batch_checks_in_this_process():
    mesh = distributed.make_mesh(0)
    assert mesh.axis_names == ("data",) and mesh.size == jax.device_count()
    distributed.check_batch(3, mesh)
    with pytest.raises(ConfigError, match="train.devices=2"):
        distributed.make_mesh(2)
    assert distributed.process_rows(8) == slice(0, 8)
    placed = distributed.place_batch({"x": np.arange(6.0).reshape(3, 2)}, mesh)
    np.testing.assert_array_equal(placed["x"], np.arange(6.0).reshape(3, 2))


def test_replicate_copies_so_donation_leaves_the_source_alive():
    mesh = distributed.make_mesh(0)
    source = jax.device_put(np.arange(4.0), jax.devices()[0])
    replica = distributed.replicate({"w": source}, mesh)
    jax.jit(lambda tree: jax.tree.map(lambda x: x + 1, tree), donate_argnums=0)(replica)
    assert not source.is_deleted()
    np.testing.assert_array_equal(source, np.arange(4.0))


def test_settings_from_arguments_and_environment():
    env = {
        distributed.ENV_COORDINATOR: "10.0.0.1:1234",
        distributed.ENV_NUM_PROCESSES: "2",
        distributed.ENV_PROCESS_ID: "1",
    }
    assert distributed.settings(environ=env) == {
        "coordinator": "10.0.0.1:1234",
        "num_processes": 2,
        "process_id": 1,
    }
    assert distributed.settings("h:1", 4, 3, environ=env)["process_id"] == 3
    assert distributed.settings(environ={}) is None
    assert distributed.settings("h:1", 1, 0, environ={}) is None
    with pytest.raises(ConfigError, match="--process-id I"):
        distributed.settings("h:1", 2, environ={})
    with pytest.raises(ConfigError, match="0..1"):
        distributed.settings("h:1", 2, 2, environ={})
    with pytest.raises(ConfigError, match="HOST:PORT"):
        distributed.settings("h", 2, 0, environ={})
    assert not distributed.initialize(environ={})


@pytest.mark.parametrize("count", [2, 4])
def test_each_process_reads_its_rows_of_the_same_global_batches(dataset, count):
    ds = data.load_dataset(dataset, image_size=16, min_frames=4)
    names = data.split_trials(ds)["train"]
    stats = data.action_stats(ds, names)

    def iterator(index: int, processes: int, **kw) -> data.WindowIterator:
        kw = {"seq_len": 4, "stride": 2, "batch_size": 4, "seed": 3, "prefetch": 0, **kw}
        return data.WindowIterator(
            ds, names, stats, process_index=index, process_count=processes, **kw
        )

    def keys(batch: dict) -> list[tuple[int, int]]:
        return list(zip(batch["trial"].tolist(), batch["start"].tolist(), strict=True))

    whole = iterator(0, 1)
    shards = [iterator(i, count) for i in range(count)]
    # Resume the shards half-way through from the one-process position: the position is a
    # place in the global order, whatever the number of processes.
    streams = [shard.batches() for shard in shards]
    for step, batch in zip(range(7), whole.batches(), strict=False):
        if step == 3:
            streams = []
            for shard in shards:
                shard.set_state({"epoch": 0, "position": 3})
                streams.append(shard.batches())
        parts = [next(stream) for stream in streams]
        assert all(len(p["action"]) == 4 // count for p in parts)
        assert sum((keys(p) for p in parts), []) == keys(batch)
        np.testing.assert_array_equal(np.concatenate([p["vision"] for p in parts]), batch["vision"])
    # A smaller last batch (drop_remainder=False): the shards still concatenate to it.
    wide = {"batch_size": 12, "shuffle": False, "drop_remainder": False}
    last = list(iterator(0, 1, **wide))[-1]
    tails = [list(iterator(i, count, **wide))[-1] for i in range(count)]
    assert sum((keys(t) for t in tails), []) == keys(last)
    with pytest.raises(ValueError, match="does not divide over 3 processes"):
        iterator(0, 3)


def test_cli_flags_and_the_outcome_of_process_0_in_one_process():
    parser = argparse.ArgumentParser()
    distributed.add_arguments(parser)
    args = parser.parse_args(["--coordinator", "h:1", "--num-processes", "2", "--process-id", "1"])
    assert (args.coordinator, args.num_processes, args.process_id) == ("h:1", 2, 1)
    assert not distributed.initialize_from(parser.parse_args([]), environ={})
    with pytest.raises(ConfigError, match="--process-id I"):
        distributed.initialize_from(parser.parse_args(["--coordinator", "h:1"]), environ={})
    assert distributed.on_main(lambda: 7) == 7
    assert distributed.largest(15) == 15 and distributed.largest(0) == 0


def test_padded_rows_of_an_evaluation_batch():
    mesh = distributed.make_mesh(0)
    assert [distributed.padded_size(n, mesh) for n in (1, 3)] == [1, 3]  # one device here
    batch = {"x": np.arange(6.0).reshape(3, 2)}
    np.testing.assert_array_equal(distributed.local_rows(batch, 3)["x"], batch["x"])
    np.testing.assert_array_equal(distributed.gather(jax.numpy.arange(3.0)), [0.0, 1.0, 2.0])
