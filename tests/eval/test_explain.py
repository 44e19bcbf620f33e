"""Explanation pictures: the masks and kernels drawn are the model's (read back from the PNG),
the masks sum to one per pixel, and `evaluate.py --explain` writes them for a tiny trained run."""

import pathlib
import re
import shutil

import cv2
import jax
import numpy as np
import pytest
from _run_helpers import load_cli

from vtjax import config, data, model
from vtjax.eval import explain
from vtjax.run import restore

SIZE, KERNELS, K = 16, 2, 5
SCALE = 4  # 16 px frames are enlarged to 64 px tiles
TILE = SIZE * SCALE
FIRST_MASK_ROW = 2  # after truth and prediction
FIRST_KERNEL_ROW = FIRST_MASK_ROW + KERNELS + 1


def tiny_config():
    return config.from_dict(
        {
            "data": {"image_size": SIZE, "seq_len": 5},
            "model": {"width": 0.125, "num_kernels": KERNELS, "kernel_size": K},
            "eval": {"context_frames": 1},
        }
    )


def random_batch(seed=0, b=1, t=5):
    rng = np.random.default_rng(seed)
    return {
        "vision": rng.random((b, t, SIZE, SIZE, 3)).astype(np.float32),
        "tactile": rng.random((b, t, SIZE, SIZE, 3)).astype(np.float32),
        "action": rng.standard_normal((b, t, 6)).astype(np.float32),
    }


def rolled_out(params, cfg, batch):
    """One window's sample dict from a direct rollout with aux."""
    predictions, aux = model.jit_rollout(params, cfg, batch, context_frames=1, return_aux=True)
    predictions = np.asarray(predictions[0])
    inputs = np.concatenate([batch["vision"][0, :1], predictions[:-1]])
    return {
        "truth": batch["vision"][0],
        "prediction": predictions,
        "inputs": inputs,
        **{key: np.asarray(aux[key][0]) for key in ("masks", "kernels", *explain.ATTENTION_KEYS)},
    }


def cell(picture, row, column, tile=TILE):
    y, x = explain.cell_origin(row, column, tile)
    return picture[y : y + tile, x : x + tile]


def pixel_values(tile, scale=SCALE):
    """The frame-resolution grey values of an enlarged grey tile: the centre of each block."""
    return tile[scale // 2 :: scale, scale // 2 :: scale, 0].astype(np.float64) / 255


def kernel_values(tile, vmax):
    factor = TILE // K
    offset = (TILE - K * factor) // 2
    centres = offset + factor * np.arange(K) + factor // 2
    return tile[np.ix_(centres, centres)][..., 0].astype(np.float64) / 255 * vmax


@pytest.fixture(scope="module")
def sample():
    cfg = tiny_config()
    return rolled_out(model.init_params(cfg, jax.random.key(0)), cfg, random_batch())


def test_masks_in_the_picture_are_the_models_and_sum_to_one(sample):
    picture = explain.sample_picture(sample)
    steps = len(sample["prediction"])
    for t in range(steps):
        drawn = np.stack(
            [pixel_values(cell(picture, FIRST_MASK_ROW + n, t)) for n in range(KERNELS + 1)],
            axis=-1,
        )
        np.testing.assert_allclose(drawn, sample["masks"][t], atol=0.5 / 255 + 1e-6)
        # each drawn mask is rounded to 1/255, so their sum is one within N + 1 half-steps
        np.testing.assert_allclose(drawn.sum(-1), 1.0, atol=(KERNELS + 1) * 0.5 / 255 + 1e-6)
        np.testing.assert_allclose(sample["masks"][t].sum(-1), 1.0, atol=1e-5)


def test_a_kernel_picture_reproduces_the_kernel_values(sample):
    picture = explain.sample_picture(sample)
    vmax = sample["kernels"].max()
    for t in range(len(sample["prediction"])):
        for n in range(KERNELS):
            drawn = kernel_values(cell(picture, FIRST_KERNEL_ROW + n, t), vmax)
            np.testing.assert_allclose(drawn, sample["kernels"][t, ..., n], atol=vmax / 510 + 1e-7)
    # the grey level of a kernel tap is its share of the largest tap: a one-hot kernel is white
    one_hot = np.zeros((K, K))
    one_hot[1, 3] = 0.25
    tile = explain.kernel_tile(one_hot, 0.25, TILE)
    assert kernel_values(tile, 1.0)[1, 3] == 1.0 and kernel_values(tile, 1.0).sum() == 1.0


def test_truth_and_prediction_rows_show_the_frames(sample):
    picture = explain.sample_picture(sample)
    t = 2
    expected = np.round(255 * np.clip(sample["prediction"][t], 0, 1))
    drawn = cell(picture, 1, t)[SCALE // 2 :: SCALE, SCALE // 2 :: SCALE]
    np.testing.assert_array_equal(drawn, expected)
    drawn = cell(picture, 0, t)[SCALE // 2 :: SCALE, SCALE // 2 :: SCALE]
    np.testing.assert_array_equal(drawn, np.round(255 * sample["truth"][t + 1]))


def test_attention_rows_overlay_the_gate_and_stack_the_channels(sample):
    steps = len(sample["prediction"])
    spatial = np.zeros((steps, 2, 2, 1))
    spatial[:, 0, 1] = 1.0  # the top-right quarter attended
    channels = np.tile(np.linspace(0, 1, 4), (steps, 1))
    rows = explain.sample_rows(
        {**sample, "spatial_attention": spatial, "channel_attention": channels}
    )
    names = [name for name, _ in rows]
    assert names[-2:] == ["CBAM spatial on x_t", "CBAM channels"]
    assert len(rows) == FIRST_KERNEL_ROW + KERNELS + 2
    dark, bright = (
        cv2.applyColorMap(np.array([[v]], np.uint8), cv2.COLORMAP_INFERNO)[0, 0, ::-1]
        for v in (0, 255)
    )
    overlay = rows[-2][1][0].astype(np.float64)
    frame = np.repeat(np.repeat(np.round(255 * sample["inputs"][0]), SCALE, 0), SCALE, 1)
    np.testing.assert_allclose(overlay[:32, 32:], (frame[:32, 32:] + bright) / 2, atol=1)
    np.testing.assert_allclose(overlay[32:, :32], (frame[32:, :32] + dark) / 2, atol=1)
    strip = rows[-1][1][0]
    np.testing.assert_array_equal(strip[0, 0], dark)  # channel 0 at the top
    np.testing.assert_array_equal(strip[-1, -1], bright)


def test_input_frames_are_the_rollouts_inputs():
    rng = np.random.default_rng(1)
    seen = rng.random((2, 6, 3, 3, 3))
    predictions = rng.random((2, 5, 3, 3, 3))
    fed = explain.input_frames(seen, predictions, context_frames=2)
    for t in range(5):
        np.testing.assert_array_equal(fed[:, t], seen[:, t] if t < 2 else predictions[:, t - 1])


def test_pictures_are_written_and_read_back(sample, tmp_path):
    samples = [{**sample, "trial": "trial_003", "start": 5}]
    (path,) = explain.write_pictures(tmp_path / "explain", samples)
    assert path.name == "sample0_trial_003_5.png"
    read = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(read, explain.sample_picture(sample))
    rows = FIRST_KERNEL_ROW + KERNELS + 2  # and the two CBAM rows
    assert read.shape == (
        explain.HEADER + rows * (TILE + explain.GAP),
        explain.LABEL_WIDTH + 4 * (TILE + explain.GAP),
        3,
    )


@pytest.fixture(scope="module")
def trained(tiny_run, tmp_path_factory) -> pathlib.Path:
    """A copy of the shared tiny run (32 px, 10 kernels) without its evaluation folder."""
    run = tmp_path_factory.mktemp("explain") / "run"
    shutil.copytree(
        tiny_run, run, ignore=lambda folder, names: ["eval"] if folder == str(tiny_run) else []
    )
    return run


def test_evaluate_explain_writes_the_models_masks_for_the_shown_windows(trained):
    args = ["--workdir", str(trained), "--explain", "--no-attribution"]
    assert load_cli("evaluate").main(args) == 0
    out = trained / "eval"
    assert (out / "metrics.json").is_file() and not (out / "attribution.json").exists()
    pictures = sorted((out / "explain").glob("*.png"))
    gifs = sorted(p.name for p in out.glob("sample*.gif"))
    assert [p.stem for p in pictures] == [g.removesuffix(".gif") for g in gifs]  # the same windows
    params, cfg, meta, _ = restore.restore_best(trained)
    size, kernels = cfg.data.image_size, cfg.model.num_kernels
    scale = explain.tile_scale(size)
    tile = size * scale
    first_attention_row = FIRST_MASK_ROW + 2 * kernels + 1  # after the masks and kernels
    dataset = data.load_dataset(meta["data_root"], size)
    stats = data.ActionStats.from_dict(meta["action_stats"])
    length = cfg.data.seq_len
    for path in pictures:
        trial, start = re.fullmatch(r"sample\d+_(.+)_(\d+)", path.stem).groups()
        recorded, start = dataset.trials[trial], int(start)
        window = slice(start, start + length)
        batch = {
            "vision": (recorded.vision[window] / 255.0).astype(np.float32)[None],
            "tactile": (recorded.tactile[window] / 255.0).astype(np.float32)[None],
            "action": data.normalize_actions(recorded.actions, stats)[window][None],
        }
        expected = rolled_out(params, cfg, batch)
        read = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        for t in range(length - 1):
            for n in range(kernels + 1):
                drawn = pixel_values(cell(read, FIRST_MASK_ROW + n, t, tile), scale)
                np.testing.assert_allclose(
                    drawn, expected["masks"][t, ..., n], atol=0.5 / 255 + 1e-5
                )
            # The CBAM fusion's spatial gate, overlaid on the frame the model was fed.
            overlay = explain.attention_overlay(
                expected["inputs"][t], expected["spatial_attention"][t, ..., 0], scale
            )
            drawn = cell(read, first_attention_row, t, tile).astype(np.float64)
            np.testing.assert_allclose(drawn, overlay, atol=2)
        assert read.shape[0] == explain.HEADER + (first_attention_row + 2) * (tile + explain.GAP)
