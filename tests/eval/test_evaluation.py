"""Evaluation end to end (train -> checkpoint -> evaluate, with its attribution), baselines,
region and per-trial scores against independent computations, and prediction without future
frames."""

import contextlib
import csv
import errno
import io
import json
import os
import pathlib
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _run_helpers import load_cli
from PIL import Image
from skimage.metrics import structural_similarity

from vtjax import config as config_lib
from vtjax import data, model
from vtjax.eval import ablations, forecast, reports, scores
from vtjax.run import checkpoint, restore

STEPS = 5  # seq_len 6 of the test config
FILES = ("metrics.json", "per_step.csv", "per_step.png", "samples.png")


def skimage_ssim(x, y, full=False):
    return structural_similarity(
        x,
        y,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=-1,
        full=full,
    )


@pytest.fixture(scope="module")
def trained(tiny_run) -> pathlib.Path:
    return tiny_run


@pytest.fixture(scope="module")
def evaluation(trained) -> tuple[pathlib.Path, dict, str]:
    """evaluate.py on the trained run, into its default folder: the folder, its metrics.json
    and what it printed (the files' tests and the printed table's test share one evaluation)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert load_cli("evaluate").main(["--workdir", str(trained)]) == 0
    out = trained / "eval"
    return out, json.loads((out / "metrics.json").read_text()), printed.getvalue()


@pytest.fixture(scope="module")
def evaluated(evaluation) -> tuple[pathlib.Path, dict]:
    return evaluation[:2]


@pytest.fixture(scope="module")
def run_meta(trained) -> dict:
    with checkpoint.Checkpoints(trained) as checkpoints:
        return checkpoints.meta("best")


def test_evaluate_writes_every_file_with_finite_numbers(evaluated):
    out, report = evaluated
    for name in FILES:
        assert (out / name).stat().st_size > 0, name
    for method in ("model", "copy_last_frame", "shuffled_action"):
        for score in ("mae", "ssim", "psnr"):
            values = report[method][score]
            assert len(values) == STEPS and np.all(np.isfinite(values)), (method, score)
            assert report[method][f"{score}_mean"] == pytest.approx(np.mean(values))
    for key in ("scale", "window", "data_range", "mae", "ssim", "psnr", "copy_last_frame"):
        assert key in report["definitions"]
    assert report["definitions"]["data_range"] == 1.0
    gifs = sorted(out.glob("sample*.gif"))
    assert len(gifs) == 2  # eval.num_samples
    with Image.open(gifs[0]) as gif:
        assert gif.n_frames == STEPS
    with Image.open(out / "samples.png") as image:
        assert image.size[0] > 100 and image.size[1] > 100
    with (out / "per_step.csv").open() as file:
        table = list(csv.DictReader(file))
    assert [int(r["step"]) for r in table] == list(range(1, STEPS + 1))
    np.testing.assert_allclose(
        [float(r["model_mae"]) for r in table], report["model"]["mae"], rtol=1e-5
    )


def test_the_printed_table_compares_model_and_copy_last_frame(evaluation):
    _, _, printed = evaluation
    for method in ("model", "copy_last_frame", "shuffled_action"):
        assert method in printed
    header = next(line for line in printed.splitlines() if "PSNR" in line)
    assert header.split() == ["MAE", "moving", "MAE", "SSIM", "PSNR"]
    whole, moving = [line for line in printed.splitlines() if " copy_last_frame on " in line]
    assert " copy_last_frame on whole-frame MAE: " in whole
    assert " copy_last_frame on moving-region MAE: " in moving
    table = printed[printed.index("attribution, test split") :].splitlines()
    assert "| MAE | minus model (95 % CI) | moving MAE | minus model (95 % CI) |" in table[1]
    rows = {line.split(" | ")[0].strip("| "): line for line in table[3:] if line.startswith("|")}
    assert set(rows) == set(ablations.ABLATIONS)
    assert rows["condition_zeroed"].count("[") == 2  # an interval on MAE and on moving MAE


def split_windows(meta: dict, split: str = "test"):
    """Every window of the split as float64 numpy: yields (trial, start, vision [T, H, W, 3])."""
    dataset = data.load_dataset(meta["data_root"], 32)
    config = config_lib.from_dict(meta["config"])
    length, stride = config.data.seq_len, config.data.stride
    for name in meta["splits"][split]:
        trial = dataset.trials[name]
        for start in range(0, trial.n_frames - length + 1, stride):
            window = trial.vision[start : start + length].astype(np.float64) / 255.0
            yield trial, start, window


def test_copy_last_frame_equals_an_independent_computation(evaluated, run_meta):
    _, report = evaluated
    mae, ssim, psnr = [], [], []
    for _, _, window in split_windows(run_meta):
        first = window[0]  # one context frame: the copy is frame 0
        mae.append([np.abs(window[k] - first).mean() for k in range(1, STEPS + 1)])
        ssim.append([skimage_ssim(first, window[k]) for k in range(1, STEPS + 1)])
        mse = [max(np.square(window[k] - first).mean(), 1e-10) for k in range(1, STEPS + 1)]
        psnr.append(10 * np.log10(1.0 / np.array(mse)))
    assert report["windows"] == len(mae)
    copy = report["copy_last_frame"]
    np.testing.assert_allclose(copy["mae"], np.mean(mae, axis=0), rtol=1e-5)
    np.testing.assert_allclose(copy["ssim"], np.mean(ssim, axis=0), atol=1e-4)
    np.testing.assert_allclose(copy["psnr"], np.mean(psnr, axis=0), rtol=1e-4)


def direct_rollout(trained, meta: dict, zero_condition: bool = False, kind: str = "best"):
    """A direct rollout of the `kind` checkpoint over every test window (the tactile condition
    set to 0 if `zero_condition`): predictions `[windows, steps, H, W, 3]`, the vision windows
    `[windows, T, H, W, 3]` (float32, as the model reads them) and each window's trial name."""
    params, config, _, restored = restore.restore_best(trained, kind=kind)
    assert restored == kind
    stats = data.ActionStats.from_dict(meta["action_stats"])
    windows = list(split_windows(meta))
    length = config.data.seq_len
    vision = np.stack([w for _, _, w in windows]).astype(np.float32)
    tactile = np.stack([t.tactile[s : s + length] / 255.0 for t, s, _ in windows])
    if zero_condition:
        tactile = np.zeros_like(tactile)
    actions = np.stack(
        [data.normalize_actions(t.actions, stats)[s : s + length] for t, s, _ in windows]
    )
    batch = {"vision": vision, "tactile": tactile.astype(np.float32), "action": actions}
    prediction = np.asarray(model.jit_rollout(params, config, batch, context_frames=1))
    return prediction, vision, [t.name for t, _, _ in windows]


def direct_mae(trained, meta: dict, zero_condition: bool = False, kind: str = "best"):
    """MAE `[windows, steps]` of `direct_rollout`, and each window's trial name."""
    prediction, vision, trials = direct_rollout(trained, meta, zero_condition, kind)
    return np.abs(prediction - vision[:, 1:]).mean(axis=(2, 3, 4)), trials


def moving_mae_loop(prediction: np.ndarray, windows: np.ndarray) -> list[float]:
    """Per-step moving-region MAE by a direct loop (docs/experiments.md): per window, the
    pixels whose ground truth departs from frame 0 by more than 8/255 in some channel at some
    step; windows without one are left out."""
    threshold = np.float32(8 / 255)
    sums, count = np.zeros(prediction.shape[1]), 0
    for predicted, window in zip(prediction, windows, strict=True):
        moving = np.zeros(window.shape[1:3], bool)
        for frame in window:
            moving |= (np.abs(frame - window[0]) > threshold).any(axis=-1)
        if not moving.any():
            continue
        count += 1
        for k in range(prediction.shape[1]):
            sums[k] += np.abs(predicted[k] - window[k + 1])[moving].mean()
    return list(sums / count)


def per_trial(mae: np.ndarray, trials: list[str], names: list[str]) -> np.ndarray:
    """`[trials, steps]`: the mean over each trial's windows, by a direct loop."""
    return np.array([[mae[i] for i, t in enumerate(trials) if t == n] for n in names]).mean(1)


def test_model_scores_equal_a_direct_rollout_of_the_best_checkpoint(evaluated, trained, run_meta):
    _, report = evaluated
    mae, _ = direct_mae(trained, run_meta)
    np.testing.assert_allclose(report["model"]["mae"], mae.mean(axis=0), rtol=1e-4)


def test_the_latest_checkpoint_is_scored_into_its_own_folder(evaluated, trained, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    best_report = (run / "eval" / "metrics.json").read_bytes()
    args = ["--workdir", str(run), "--checkpoint", "latest", "--no-attribution"]
    assert load_cli("evaluate").main(args) == 0
    report = json.loads((run / "eval-latest" / "metrics.json").read_text())
    with checkpoint.Checkpoints(run) as checkpoints:
        last, meta = checkpoints.steps("latest")[-1], checkpoints.meta("latest")
    assert report["checkpoint"] == {"kind": "latest", "step": last}
    mae, _ = direct_mae(run, meta, kind="latest")
    np.testing.assert_allclose(report["model"]["mae"], mae.mean(axis=0), rtol=1e-4)
    assert (run / "eval" / "metrics.json").read_bytes() == best_report  # the best's is kept


def test_moving_region_mae_equals_a_direct_loop_over_the_same_windows(evaluated, trained, run_meta):
    out, report = evaluated
    prediction, vision, _ = direct_rollout(trained, run_meta)
    model_moving = moving_mae_loop(prediction, vision)
    copy = np.repeat(vision[:, :1], STEPS, axis=1)  # one context frame: the copy is frame 0
    copy_moving = moving_mae_loop(copy, vision)
    np.testing.assert_allclose(report["model"]["mae_moving"], model_moving, rtol=1e-4)
    np.testing.assert_allclose(report["copy_last_frame"]["mae_moving"], copy_moving, rtol=1e-5)
    assert report["model"]["mae_moving_mean"] == pytest.approx(np.mean(model_moving), rel=1e-4)
    assert "moving_mask" in report["definitions"] and "mae_moving" in report["definitions"]
    with (out / "per_step.csv").open() as file:
        table = list(csv.DictReader(file))
    np.testing.assert_allclose(
        [float(r["copy_last_frame_mae_moving"]) for r in table], copy_moving, rtol=1e-5
    )


def test_samples_show_the_tactile_input_beside_the_vision_rows(evaluated, run_meta):
    """samples.png has six labelled rows per sample (vision truth, prediction, tactile input,
    error map, two thresholds), and each GIF frame's last panel is the tactile frame the model
    was fed for that step, enlarged."""
    out, _ = evaluated
    config = config_lib.from_dict(run_meta["config"])
    rows = len(reports.sample_row_names(config))
    assert rows == 6 and "tactile: input" in reports.sample_row_names(config)[2]
    with Image.open(out / "samples.png") as image:
        height = image.size[1]
    assert height == pytest.approx(
        2 * rows * reports.SAMPLE_TILE_INCHES * reports.SAMPLE_DPI, abs=1
    )
    dataset = data.load_dataset(run_meta["data_root"], 32)
    gif = sorted(out.glob("sample0_*.gif"))[0]
    trial, start = gif.stem.split("_", 1)[1].rsplit("_", 1)  # sample0_<trial>_<start>
    tactile = dataset.trials[trial].tactile[int(start) :].astype(np.int16)
    tile = 128  # 32-pixel frames enlarged 4 times
    with Image.open(gif) as frames:
        for k in range(STEPS):
            frames.seek(k)
            picture = np.asarray(frames.convert("RGB")).astype(np.int16)
            crop = picture[reports.GIF_HEADER :, 3 * tile :]
            fed = np.repeat(np.repeat(tactile[k], 4, axis=0), 4, axis=1)
            assert np.abs(crop - fed).mean() < 6, k


def test_attribution_is_written_next_to_metrics_and_scores_each_trial_directly(
    evaluated, trained, run_meta
):
    out, report = evaluated
    scored = json.loads((out / "attribution.json").read_text())
    names = run_meta["splits"]["test"]
    assert scored["trials"] == names and scored["split"] == "test"
    assert set(scored["variants"]) == set(ablations.ABLATIONS)
    mae, trials = direct_mae(trained, run_meta)
    assert scored["windows"] == [trials.count(n) for n in names]
    model_mae = scored["variants"]["model"]["mae"]
    intact = per_trial(mae, trials, names)
    np.testing.assert_allclose(model_mae["per_trial_step"], intact, rtol=1e-4)
    np.testing.assert_allclose(model_mae["per_trial"], intact.mean(1), rtol=1e-4)
    # metrics.json averages over windows: the per-trial values weighted by their window counts
    weights = np.array(scored["windows"])[:, None]
    by_window = (np.array(model_mae["per_trial_step"]) * weights).sum(0) / weights.sum()
    np.testing.assert_allclose(by_window, report["model"]["mae"], rtol=1e-4)
    zeroed_mae, _ = direct_mae(trained, run_meta, zero_condition=True)
    zeroed = per_trial(zeroed_mae, trials, names).mean(1)
    np.testing.assert_allclose(
        scored["variants"]["condition_zeroed"]["mae"]["per_trial"], zeroed, rtol=1e-4
    )
    gap = scored["differences"]["condition_zeroed"]["mae"]
    assert gap["mean"] == pytest.approx(np.mean(zeroed - intact.mean(1)), rel=1e-3, abs=1e-7)
    assert gap["low"] <= gap["mean"] <= gap["high"]


def test_attribution_reads_the_dataset_given_by_data(trained, run_meta, tmp_path):
    """With --data, the attribution scores that folder's frames: here a copy whose test
    trial's vision frames are inverted, checked by its copy-last-frame MAE."""
    source = pathlib.Path(run_meta["data_root"])
    copy = tmp_path / "moved"
    shutil.copytree(source, copy)
    (name,) = run_meta["splits"]["test"]
    for path in (copy / name / "vision").iterdir():
        Image.fromarray(255 - np.asarray(Image.open(path))).save(path)
    out = tmp_path / "eval"
    assert (
        load_cli("evaluate").main(
            ["--workdir", str(trained), "--data", str(copy), "--out", str(out)]
        )
        == 0
    )
    scored = json.loads((out / "attribution.json").read_text())
    meta = {**run_meta, "data_root": str(copy)}
    expected = [
        [np.abs(window[k] - window[0]).mean() for k in range(1, STEPS + 1)]
        for _, _, window in split_windows(meta)
    ]
    np.testing.assert_allclose(
        scored["variants"]["copy_last_frame"]["mae"]["per_trial_step"],
        [np.mean(expected, axis=0)],
        rtol=1e-5,
    )
    assert json.loads((out / "metrics.json").read_text())["copy_last_frame"]["mae"] == (
        pytest.approx(np.mean(expected, axis=0), rel=1e-5)
    )


def test_occluded_evaluation_adds_inside_and_outside_scores(trained, run_meta):
    args = ["--workdir", str(trained), "--occlude", "--no-attribution"]
    assert load_cli("evaluate").main(args) == 0
    assert not (trained / "eval-occluded" / "attribution.json").exists()  # --no-attribution
    report = json.loads((trained / "eval-occluded" / "metrics.json").read_text())
    assert report["occluded"] is True
    for method in ("model", "copy_last_frame", "shuffled_action"):
        for name in ("mae_inside", "mae_outside", "ssim_inside", "psnr_outside"):
            assert len(report[method][name]) == STEPS

    # copy-last-frame MAE inside each frame's contact box, computed here from the boxes; the
    # copied frame 0 is the occluded one the model sees
    def box(trial, frame):
        y0, x0, y1, x1 = trial.contact_box[frame]
        rows = slice(int(np.floor(y0 * 32)), int(np.ceil(y1 * 32)))
        return rows, slice(int(np.floor(x0 * 32)), int(np.ceil(x1 * 32)))

    inside = [[] for _ in range(STEPS)]
    for trial, start, window in split_windows(run_meta):
        seen = window[0].copy()
        seen[box(trial, start)] = 0.0
        for k in range(1, STEPS + 1):
            error = np.abs(window[k] - seen)[box(trial, start + k)]
            if error.size:
                inside[k - 1].append(error.mean())
    expected = [np.mean(v) if v else None for v in inside]
    reported = report["copy_last_frame"]["mae_inside"]
    assert any(v is not None for v in expected)
    for got, want in zip(reported, expected, strict=True):
        assert (got is None) == (want is None)
        if want is not None:
            assert got == pytest.approx(want, rel=1e-5)


def test_region_scores_against_numpy_and_skimage():
    rng = np.random.default_rng(0)
    truth = rng.random((1, 1, 24, 24, 3)).astype(np.float32)
    predicted = np.clip(truth + 0.1 * rng.standard_normal(truth.shape), 0, 1).astype(np.float32)
    mask = np.zeros((1, 1, 24, 24, 1), np.float32)
    mask[..., 4:16, 6:20, :] = 1
    region = jax.device_get(scores.region_scores(predicted, truth, mask))
    error = np.abs(predicted - truth)[0, 0]
    inside = mask[0, 0, ..., 0] > 0
    assert region["mae_inside"][0, 0] == pytest.approx(error[inside].mean(), rel=1e-5)
    assert region["mae_outside"][0, 0] == pytest.approx(error[~inside].mean(), rel=1e-5)
    mse = np.square(predicted - truth)[0, 0][inside].mean()
    assert region["psnr_inside"][0, 0] == pytest.approx(10 * np.log10(1 / mse), rel=1e-5)
    _, ssim_full = skimage_ssim(predicted[0, 0].astype(np.float64), truth[0, 0], full=True)
    valid = ssim_full[5:-5, 5:-5]  # positions whose whole window fits
    centre = inside[5:-5, 5:-5]
    assert region["ssim_inside"][0, 0] == pytest.approx(valid[centre].mean(), abs=1e-4)
    assert region["ssim_outside"][0, 0] == pytest.approx(valid[~centre].mean(), abs=1e-4)


def test_shuffled_actions_permute_each_sequence_in_time():
    actions = jnp.arange(2 * 9 * 3, dtype=jnp.float32).reshape(2, 9, 3)
    shuffled = np.asarray(ablations.permute_time(actions, jax.random.PRNGKey(0)))
    for original, permuted in zip(np.asarray(actions), shuffled, strict=True):
        assert sorted(map(tuple, permuted)) == sorted(map(tuple, original))  # whole rows move
        assert not np.array_equal(permuted, original)


def test_copy_last_frame_repeats_the_last_context_frame():
    frames = jnp.arange(6, dtype=jnp.float32).reshape(1, 6, 1, 1, 1)
    copied = np.asarray(ablations.copy_last_frame(frames, context_frames=3)).ravel()
    np.testing.assert_array_equal(copied, [0, 1, 2, 2, 2])  # predicts frames 1..5


def test_predict_reads_no_future_frame(trained, run_meta, tmp_path):
    name = run_meta["splits"]["test"][0]
    source = pathlib.Path(run_meta["data_root"])
    copy = tmp_path / "dataset"
    copy.mkdir()
    shutil.copy(source / "dataset.json", copy / "dataset.json")
    shutil.copytree(source / name, copy / name)
    frames = sorted((copy / name / "vision").iterdir())
    rng = np.random.default_rng(0)
    for path in frames[1:]:  # every vision frame after the first becomes noise
        shape = np.asarray(Image.open(path)).shape
        Image.fromarray(rng.integers(0, 256, shape, dtype=np.uint8)).save(path)
    args = ["predict", "--workdir", str(trained), "--trial", str(source / name)]
    assert load_cli("evaluate").main([*args, "--out", str(tmp_path / "clean")]) == 0
    clean = np.stack(
        [np.asarray(Image.open(p)) for p in sorted((tmp_path / "clean").glob("pred_*.png"))]
    )
    noisy = forecast.predict(trained, copy / name, tmp_path / "noisy")
    np.testing.assert_array_equal(clean, (noisy * 255 + 0.5).astype(np.uint8))
    assert noisy.shape == (len(frames) - 1, 32, 32, 3)
    pngs = sorted((tmp_path / "clean").glob("pred_*.png"))
    assert len(pngs) == len(frames) - 1 and pngs[0].name == "pred_001.png"
    with Image.open(tmp_path / "clean" / "prediction.gif") as gif:
        assert gif.n_frames == len(frames) - 1
    assert np.all(np.isfinite(noisy)) and noisy.min() >= 0 and noisy.max() <= 1


@pytest.fixture
def small_disk(tmp_path, monkeypatch):
    """A folder whose file system fills up: an 8 KiB tmpfs mounted on it (as root), or, where
    mounting is refused, `Path.write_text` into it made to write half its text and then fail
    with ENOSPC, which is what a full disk did to metrics.json."""
    folder = tmp_path / "small"
    folder.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=8k", "tmpfs", str(folder)]
    mounted = shutil.which("mount") and subprocess.run(mount, capture_output=True).returncode == 0
    if not mounted:
        write_text = pathlib.Path.write_text

        def full(self, text, *args, **kwargs):
            if folder not in self.parents:
                return write_text(self, text, *args, **kwargs)
            write_text(self, text[: len(text) // 2], *args, **kwargs)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))

        monkeypatch.setattr(pathlib.Path, "write_text", full)
    yield folder
    if mounted:
        subprocess.run(["umount", str(folder)], check=True)


def test_a_full_disk_leaves_the_previous_report_whole(trained, small_disk, capsys):
    """Guards the evaluation's files on a full disk: it exited 2 with a clear message but left
    what it had written in place of the previous files, the last of them truncated (on the
    8 KiB tmpfs: a new metrics.json, per_step.csv and a cut per_step.png; with the patched
    write: half a metrics.json). Now every file of the report is written aside and moved into
    place whole once all are written, so the previous files stay."""
    previous = json.dumps({"written": "by an earlier evaluation"})
    (small_disk / "metrics.json").write_text(previous)
    before = sorted(p.name for p in small_disk.iterdir())
    args = ["--workdir", str(trained), "--out", str(small_disk), "--no-attribution"]
    assert load_cli("evaluate").main(args) == 2
    err = capsys.readouterr().err
    assert f"cannot write {small_disk}" in err and "No space left" in err
    assert "Traceback" not in err
    assert sorted(p.name for p in small_disk.iterdir()) == before  # nothing half-written left
    assert (small_disk / "metrics.json").read_text() == previous


def test_predict_feeds_an_imprint_model_the_trials_tactile_reference(run_meta, tmp_path):
    """`evaluate.py predict` with a `model.condition_imprint` run: the prediction equals the
    rollout of the trial's window built by hand with its tactile_ref.png, and another
    reference changes it."""
    from vtjax.control import foresight

    config = config_lib.load(
        pathlib.Path(__file__).resolve().parents[2] / "configs" / "quickstart.json",
        [  # the smallest model with a touch input: quick to compile
            "model.width=0.125",
            "model.condition=tactile",
            "model.condition_imprint=true",
            "model.fusion=concat",
            "model.num_kernels=2",
        ],
    )
    run = foresight.write_untrained_run(tmp_path / "run", config)
    name = run_meta["splits"]["test"][0]
    source = pathlib.Path(run_meta["data_root"])
    got = forecast.predict(run, source / name, tmp_path / "out", steps=3)
    trial = data.load_dataset(source, config.data.image_size).trials[name]
    # write_untrained_run's neutral statistics: mean 0, scale 1 mm of displacement
    stats = data.ActionStats(
        np.zeros(6, np.float32), np.full(6, 1e-3, np.float32), (), "displacement"
    )
    c = config.eval.context_frames
    batch = {
        "vision": np.concatenate(
            [trial.vision[:c] / 255.0, np.zeros((3, *trial.vision.shape[1:]))]
        )[None].astype(np.float32),
        "tactile": (trial.tactile[: c + 3] / 255.0)[None].astype(np.float32),
        "action": data.normalize_actions(trial.actions[: c + 3], stats)[None],
        "tactile_ref": (trial.tactile_ref / 255.0)[None].astype(np.float32),
    }
    params = restore.restore_best(run)[0]
    with jax.disable_jit():
        want = model.rollout(params, config, batch, context_frames=c)
        other = model.rollout(
            params, config, {**batch, "tactile_ref": 1.0 - batch["tactile_ref"]}, context_frames=c
        )
    np.testing.assert_allclose(got, np.clip(np.asarray(want[0, c - 1 :]), 0, 1), atol=1e-5)
    assert float(np.abs(np.asarray(other - want)).max()) > 1e-6
