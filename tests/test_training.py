"""Training: exact resume, Ctrl-C, non-finite losses, and the run-directory policy."""

import hashlib
import json
import pathlib
import signal

import jax
import numpy as np
import pytest
from _run_helpers import ROOT, load_cli, overrides, rows, tiny_config

from vtjax import config as config_lib
from vtjax import data, training
from vtjax.run import checkpoint, distributed, rundir, train_step

# 4 windows per trial, 16 in the train split: 4 steps per epoch, so 6-step runs cross an epoch
# (the Ctrl-C test stops exactly on the boundary).
EPOCH = {"data__stride": 10}


def config(synthetic, **extra):
    return tiny_config(synthetic, **EPOCH, **extra)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> pathlib.Path:
    return tmp_path_factory.getbasetemp() / "synthetic"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, synthetic):
    workdir = tmp_path_factory.mktemp("full") / "run"
    return workdir, training.train(config(synthetic), workdir)


def losses(workdir: pathlib.Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in rows(workdir)]


def assert_same_params(a, b) -> None:
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b)
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def digest(folder: pathlib.Path) -> str:
    """A hash of every file name and content under `folder`."""
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(folder)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_a_run_logs_validates_and_keeps_latest_and_best(uninterrupted, synthetic):
    workdir, result = uninterrupted
    run_config = config(synthetic)
    assert (result.status, result.step) == ("done", 6)
    assert [step for step, _ in losses(workdir)] == [1, 2, 3, 4, 5, 6]
    assert all(np.isfinite(loss) for _, loss in losses(workdir))
    val = rows(workdir, "val")
    assert [r["step"] for r in val] == [3, 6]
    for row in val:
        assert all(np.isfinite(row[k]) for k in ("mae", "ssim", "psnr", "copy_last_frame_mae"))
    assert json.loads((workdir / "config.json").read_text()) == config_lib.to_dict(run_config)
    with checkpoint.Checkpoints(workdir) as checkpoints:
        assert checkpoints.step("latest") == 6
        best = checkpoints.step("best")
        assert best == min(val, key=lambda r: r["mae"])["step"]
        meta = checkpoints.meta("latest")
    assert meta["config"] == config_lib.to_dict(run_config)
    assert set(meta["splits"]) == {"train", "val", "test"}
    assert len(meta["splits"]["train"]) == 4
    assert data.ActionStats.from_dict(meta["action_stats"]).mean.shape == (6,)
    assert meta["iterator"] == {"epoch": 1, "position": 2}
    # one compiled step served every update
    assert train_step.make_train_step(run_config, distributed.make_mesh(0))._cache_size() == 1


def test_resuming_a_shorter_run_reproduces_the_uninterrupted_one(
    uninterrupted, tmp_path, synthetic
):
    workdir, full = uninterrupted
    run = tmp_path / "run"
    first = training.train(config(synthetic, train__steps=3), run)
    assert first.step == 3
    second = training.train(config(synthetic), run)
    assert second.step == 6
    assert losses(run) == losses(workdir)  # exact float equality
    assert rows(run, "val") == rows(workdir, "val")
    assert_same_params(second.state.params, full.state.params)
    assert_same_params(second.state.opt_state, full.state.opt_state)
    # the restored state hit the step compiled for the fresh one
    assert (
        train_step.make_train_step(config(synthetic), distributed.make_mesh(0))._cache_size() == 1
    )


def test_ctrl_c_saves_and_the_rerun_continues_identically(
    uninterrupted, tmp_path, synthetic, monkeypatch
):
    workdir, full = uninterrupted
    original = data.WindowIterator.batches

    def interrupted_during_step_4(self):
        for index, batch in enumerate(original(self)):
            if index == 3:
                signal.raise_signal(signal.SIGINT)
            yield batch

    monkeypatch.setattr(data.WindowIterator, "batches", interrupted_during_step_4)
    run = tmp_path / "run"
    # The caller's handler, restored afterwards (SIG_IGN, not Python's default, in a shell's
    # background job).
    before = signal.getsignal(signal.SIGINT)
    stopped = training.train(config(synthetic), run)
    assert (stopped.status, stopped.step) == ("interrupted", 4)
    assert signal.getsignal(signal.SIGINT) is before
    with checkpoint.Checkpoints(run) as checkpoints:
        assert checkpoints.step("latest") == 4
    monkeypatch.undo()
    resumed = training.train(config(synthetic), run)
    assert losses(run) == losses(workdir)
    assert_same_params(resumed.state.params, full.state.params)


def test_a_non_finite_loss_stops_and_leaves_the_last_checkpoint_untouched(
    tmp_path, synthetic, monkeypatch, capsys
):
    run = tmp_path / "run"
    training.train(config(synthetic, train__steps=3), run)
    before = digest(run / "checkpoints")
    original = data.WindowIterator.batches

    def nan_at_step_5(self):
        for index, batch in enumerate(original(self)):
            if index == 1:  # the resumed run's second batch: step 5
                batch = {**batch, "vision": np.full_like(batch["vision"], np.nan)}
            yield batch

    monkeypatch.setattr(data.WindowIterator, "batches", nan_at_step_5)
    train_cli = load_cli("train")
    args = ["--config", str(ROOT / "configs" / "quickstart"), "--workdir", str(run)]
    code = train_cli.main([*args, "--set", *overrides(synthetic, **EPOCH)])
    assert code == 1
    message = capsys.readouterr().err
    assert "at step 5" in message and "checkpoint of step 3" in message
    assert "checksum verified" in message  # the run started from step 3 and read it back intact
    assert digest(run / "checkpoints") == before
    assert [r["step"] for r in rows(run)] == [1, 2, 3, 4]


def test_a_workdir_with_another_config_is_refused_and_nothing_is_deleted(tmp_path, synthetic):
    run = tmp_path / "run"
    (run / "checkpoints" / "latest" / "3").mkdir(parents=True)  # stands for a trained step
    (run / "config.json").write_text(json.dumps(config_lib.to_dict(config(synthetic))))
    (run / "metrics.jsonl").write_text('{"step": 1}\n')  # stands for an earlier run's outputs
    # training longer, logging differently or on other devices resumes the same run
    longer = config(synthetic, train__steps=60, train__log_every=2, train__devices=1)
    rundir.check_workdir(run, longer)
    changed = config(synthetic, train__learning_rate=0.01, model__fusion="conv")
    with pytest.raises(rundir.RunDirError) as err:
        rundir.check_workdir(run, changed)
    message = str(err.value)
    assert "train.learning_rate: 0.002 -> 0.01" in message
    assert 'model.fusion: "convlstm_cbam" -> "conv"' in message and "--overwrite" in message
    assert (run / "metrics.jsonl").exists()
    rundir.archive_used(run)
    assert (tmp_path / "run.old-1" / "metrics.jsonl").read_text() == '{"step": 1}\n'
    assert (tmp_path / "run.old-1" / "checkpoints" / "latest" / "3").is_dir()
    assert not run.exists()


def test_a_folder_that_is_not_a_run_is_not_used(tmp_path, synthetic, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    train_cli = load_cli("train")
    args = ["--config", str(ROOT / "configs" / "quickstart"), "--workdir", str(tmp_path)]
    assert train_cli.main([*args, "--set", *overrides(synthetic, **EPOCH)]) == 2
    assert "holds no vtjax run" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"
