"""Run directories that survive: a workdir lock, kills and failed first runs that leave nothing
blocking, damaged checkpoints resumed through train.py, write failures that stop at once, and
one clear message (exit code 2) for each user error."""

import errno
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
from _run_helpers import ROOT, load_cli, overrides, rows, tiny_config

from vtjax import data
from vtjax.run import lock, rundata, rundir

CONFIG = str(ROOT / "configs" / "quickstart")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.getbasetemp() / "synthetic"


def train_args(workdir, synthetic, **extra) -> list[str]:
    return ["--config", CONFIG, "--workdir", str(workdir), "--set", *overrides(synthetic, **extra)]


def train(workdir, synthetic, *flags, **extra) -> int:
    return load_cli("train").main([*train_args(workdir, synthetic, **extra), *flags])


def steps_of(workdir: pathlib.Path) -> list[int]:
    return [r["step"] for r in rows(workdir)]


def error_of(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def unwritable(folder: pathlib.Path, monkeypatch) -> None:
    """Makes `folder` read-only. chmod does that for a normal user; as root (which ignores the
    mode) writing a file there is made to fail with EACCES instead."""
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o555)
    original = tempfile.TemporaryFile

    def refused(*args, dir=None, **kwargs):
        if dir is not None and pathlib.Path(dir).resolve() == folder.resolve():
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))
        return original(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "TemporaryFile", refused)


# --------------------------------------------------------------------------------------------
# Concurrency and kills


def test_a_second_train_is_refused_and_a_kill_9_before_the_first_save_leaves_no_duplicates(
    tmp_path, synthetic, capsys
):
    run = tmp_path / "run"
    first = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "train.py"),
            *train_args(
                run, synthetic, train__steps=500, train__eval_every=500, train__checkpoint_every=500
            ),
            "--no-eval",
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 300
        while not ((run / "metrics.jsonl").is_file() and len(steps_of(run)) >= 2):
            assert first.poll() is None, first.stderr.read().decode()
            assert time.monotonic() < deadline, "the first run logged nothing"
            time.sleep(0.5)
        assert train(run, synthetic, "--no-eval", train__steps=3) == 2
        message = error_of(capsys)
        assert str(first.pid) in message
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
        first.stderr.close()
    killed_rows = steps_of(run)
    assert not (run / "checkpoints" / "latest").is_dir() or not any(
        (run / "checkpoints" / "latest").iterdir()
    )
    assert train(run, synthetic, "--no-eval", train__steps=3) == 0  # its stale lock is taken over
    assert steps_of(run) == [1, 2, 3]
    orphaned = (run / "metrics.orphaned.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in orphaned] == killed_rows


def test_sigterm_saves_the_step_and_the_rerun_continues_like_an_uninterrupted_run(
    tmp_path, synthetic, capsys
):
    """Guards preemption: SLURM and Kubernetes send SIGTERM before they kill a job, and it
    used to kill the run without a save, losing every step since the last checkpoint. Now
    train.py finishes the step, saves it, logs its row, releases the lock and exits 143; the
    rerun then logs the losses of a run never stopped, bit for bit."""
    run = tmp_path / "run"
    once = dict(train__eval_every=500, train__checkpoint_every=500)  # nothing saved on the way
    process = subprocess.Popen(
        [
            sys.executable,
            str(ROOT / "train.py"),
            *train_args(run, synthetic, train__steps=500, **once),
            "--no-eval",
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 300
        while not ((run / "metrics.jsonl").is_file() and len(steps_of(run)) >= 2):
            assert process.poll() is None, process.stderr.read()
            assert time.monotonic() < deadline, "the run logged nothing"
            time.sleep(0.2)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=300)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err and "SIGTERM" in err
    stopped = steps_of(run)[-1]
    assert 2 <= stopped < 500 and steps_of(run) == list(range(1, stopped + 1))
    assert sorted(p.name for p in (run / "checkpoints" / "latest").iterdir()) == [str(stopped)]
    assert not (run / lock.LOCK_FILE).exists()
    end = stopped + 2
    assert train(run, synthetic, "--no-eval", train__steps=end, **once) == 0
    assert f"from step {stopped}" in error_of(capsys)
    reference = tmp_path / "reference"
    assert train(reference, synthetic, "--no-eval", train__steps=end, **once) == 0
    losses = [[(r["step"], r["loss"]) for r in rows(folder)] for folder in (run, reference)]
    assert losses[0] == losses[1]  # exact float equality


def test_a_failed_first_attempt_without_a_checkpoint_does_not_block_a_changed_rerun(
    tmp_path, synthetic, monkeypatch, capsys
):
    run = tmp_path / "run"
    original = data.WindowIterator.batches

    def nan_at_step_2(self):
        for index, batch in enumerate(original(self)):
            if index == 1:
                batch = {**batch, "vision": np.full_like(batch["vision"], np.nan)}
            yield batch

    monkeypatch.setattr(data.WindowIterator, "batches", nan_at_step_2)
    assert train(run, synthetic, "--no-eval", train__steps=3) == 1
    assert "No checkpoint had been written yet" in error_of(capsys)
    monkeypatch.undo()
    # A changed seed: the rerun compiles nothing new (no compiled function reads it).
    assert train(run, synthetic, "--no-eval", train__steps=3, train__seed=1) == 0
    assert steps_of(run) == [1, 2, 3]
    assert json.loads((run / "config.json").read_text())["train"]["seed"] == 1


def test_metrics_rows_after_the_restart_point_move_aside_with_a_half_written_one(tmp_path):
    path = tmp_path / "metrics.jsonl"
    written = [{"split": "train", "step": s} for s in (1, 2, 3)] + [{"split": "val", "step": 3}]
    path.write_text("".join(json.dumps(r) + "\n" for r in written) + '{"split": "tra')
    rundir.MetricsLog(path, keep=2).close()
    assert [json.loads(line) for line in path.read_text().splitlines()] == written[:2]
    orphaned = [json.loads(line) for line in (tmp_path / "metrics.orphaned.jsonl").open()]
    assert orphaned == [*written[2:], {"unreadable_row": '{"split": "tra'}]


# --------------------------------------------------------------------------------------------
# Damage and failed writes


def test_a_damaged_latest_checkpoint_resumes_from_the_step_before(tmp_path, synthetic, capsys):
    run = tmp_path / "run"
    assert train(run, synthetic, "--no-eval") == 0  # checkpoints at steps 3 and 6
    for kind in ("latest", "best"):
        step_dir = run / "checkpoints" / kind / "6"
        if step_dir.is_dir():
            largest = max((p for p in step_dir.rglob("*") if p.is_file()), key=os.path.getsize)
            largest.write_bytes(largest.read_bytes()[: largest.stat().st_size // 2])
    capsys.readouterr()
    assert train(run, synthetic, "--no-eval", train__steps=9) == 0
    err = error_of(capsys)
    assert "checkpoints/latest/6" in err and "from step 3" in err
    assert steps_of(run) == list(range(1, 10))


def test_a_full_disk_stops_the_run_at_the_first_failed_write(
    tmp_path, synthetic, monkeypatch, capsys
):
    """The metrics log is opened on /dev/full, where every write fails with ENOSPC."""
    run = tmp_path / "run"
    original = pathlib.Path.open

    def full(self, mode="r", *args, **kwargs):
        if self.name == "metrics.jsonl" and mode == "a":
            return original(pathlib.Path("/dev/full"), mode, *args, **kwargs)
        return original(self, mode, *args, **kwargs)

    monkeypatch.setattr(pathlib.Path, "open", full)
    assert train(run, synthetic, "--no-eval") == 2
    err = error_of(capsys)
    assert "metrics.jsonl" in err and os.strerror(errno.ENOSPC) in err
    assert not (run / "checkpoints" / "latest").exists()  # it stopped at step 1


def test_a_failed_checkpoint_write_stops_the_run_and_the_rerun_resumes(
    tmp_path, synthetic, monkeypatch, capsys
):
    run = tmp_path / "run"
    latest = run / "checkpoints" / "latest"
    original = data.WindowIterator.batches

    def unwritable_after_step_4(self):
        for index, batch in enumerate(original(self)):
            if index == 4:  # latest/ becomes a file: the save at step 6 cannot write
                latest.rename(run / "latest.aside")
                latest.write_text("")
            yield batch

    monkeypatch.setattr(data.WindowIterator, "batches", unwritable_after_step_4)
    assert train(run, synthetic, "--no-eval", train__steps=9) == 2
    assert "could not write checkpoint" in error_of(capsys)
    assert max(steps_of(run)) <= 6
    monkeypatch.undo()
    latest.unlink()
    (run / "latest.aside").rename(latest)
    assert train(run, synthetic, "--no-eval", train__steps=9) == 0
    assert steps_of(run) == list(range(1, 10))


# --------------------------------------------------------------------------------------------
# One clear message for each user error


def test_workdir_errors(tmp_path, synthetic, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert train(pathlib.Path("."), synthetic) == 2
    assert "current directory" in error_of(capsys)
    (tmp_path / "file").write_text("mine")
    assert train(tmp_path / "file", synthetic) == 2
    assert "is a file, not a folder" in error_of(capsys)
    assert train(tmp_path / "file" / "run", synthetic) == 2
    assert "is a file" in (err := error_of(capsys)) and "--workdir" in err
    unwritable(tmp_path / "readonly", monkeypatch)
    assert train(tmp_path / "readonly", synthetic) == 2
    assert "cannot write there (Permission denied)" in error_of(capsys)
    assert (tmp_path / "file").read_text() == "mine"


def test_a_batch_larger_than_the_split_names_the_setting_to_change(tmp_path, synthetic, capsys):
    assert train(tmp_path / "run", synthetic, train__batch_size=1000) == 2
    err = error_of(capsys)
    assert "train.batch_size=1000" in err and "windows" in err and "drop_remainder" not in err
    assert not (tmp_path / "run" / "config.json").exists()


@pytest.fixture(scope="module")
def moved_run(tmp_path_factory, synthetic) -> tuple[pathlib.Path, pathlib.Path]:
    """A run trained on its own copy of the data, after a first attempt on a broken dataset."""
    base = tmp_path_factory.mktemp("own-data")
    run, copy = base / "run", base / "data"
    shutil.copytree(rundata.dataset_root(tiny_config(synthetic)), copy)
    broken = base / "broken"
    shutil.copytree(copy, broken)
    (broken / "dataset.json").write_text("{")
    assert train(run, synthetic, data__root=str(broken)) == 2  # the first attempt fails
    assert train(run, synthetic, train__steps=2, data__root=str(copy)) == 0  # accepted, evaluated
    assert (run / "eval" / "metrics.json").is_file()
    return run, copy


def test_a_corrected_rerun_after_bad_data_is_accepted_and_evaluated(moved_run):
    run, _ = moved_run
    assert steps_of(run) == [1, 2]


def test_evaluate_after_the_data_moved_says_how_to_point_at_it(moved_run, tmp_path, capsys):
    run, copy = moved_run
    moved = tmp_path / "moved"
    shutil.move(copy, moved)
    try:
        evaluate = load_cli("evaluate")
        assert evaluate.main(["--workdir", str(run)]) == 2
        assert "--data PATH" in error_of(capsys)
        assert (
            evaluate.main(
                ["--workdir", str(run), "--data", str(moved), "--out", str(tmp_path / "e")]
            )
            == 0
        )
    finally:
        shutil.move(moved, copy)


def test_evaluate_and_predict_messages(moved_run, tmp_path, monkeypatch, capsys):
    run, copy = moved_run
    evaluate = load_cli("evaluate")
    unwritable(tmp_path / "readonly", monkeypatch)
    assert evaluate.main(["--workdir", str(run), "--out", str(tmp_path / "readonly")]) == 2
    assert "--out" in (err := error_of(capsys)) and "cannot write there" in err
    predict = ["predict", "--workdir", str(run), "--out", str(tmp_path / "p")]
    assert evaluate.main([*predict, "--trial", str(tmp_path / "nowhere")]) == 2
    assert "--trial" in (err := error_of(capsys)) and "no such trial" in err
    trial = next(p for p in copy.iterdir() if p.is_dir())
    assert evaluate.main([*predict, "--trial", str(trial), "--steps", "0"]) == 2
    assert "--steps 0" in error_of(capsys)
