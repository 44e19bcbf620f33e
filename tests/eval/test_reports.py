"""The evaluation's reports on hand-made inputs: the verdict's wording, the moving-region means
against a direct loop, and the sense rows of samples.png and the sample GIFs."""

import numpy as np
import pytest
from PIL import Image

from vtjax import config as config_lib
from vtjax.eval import reports, scores


@pytest.mark.parametrize(
    ("value", "baseline", "word"),
    [
        (0.0299, 0.0565, "beats"),
        (0.0565, 0.0299, "trails"),
        (0.10, 0.1009, "ties"),  # 0.9 % apart
        (0.1009, 0.10, "ties"),
        (0.10, 0.1011, "beats"),  # 1.1 % apart
        (0.005912, 0.005939, "ties"),  # 0.45 % apart, and both print 0.0059
        (0.00012, 0.000124, "ties"),  # 3 % apart, but both print 0.0001
        (0.00012, 0.00016, "beats"),  # 0.0001 against 0.0002
    ],
)
def test_comparison_words(value, baseline, word):
    assert reports.comparison(value, baseline) == word


def report(model: dict, copy: dict) -> dict:
    return {"model": model, "copy_last_frame": copy}


def test_verdict_ends_on_the_moving_region_after_the_whole_frame():
    lines = reports.verdict(
        report(
            {"mae_mean": 0.005912, "mae_moving_mean": 0.0299},
            {"mae_mean": 0.005939, "mae_moving_mean": 0.0565},
        )
    )
    assert lines.splitlines() == [
        "model ties copy_last_frame on whole-frame MAE: 0.0059 vs 0.0059 (-0.5%)",
        "model beats copy_last_frame on moving-region MAE: 0.0299 vs 0.0565 (-47.1%)",
    ]
    worse = reports.verdict(
        report(
            {"mae_mean": 0.0070, "mae_moving_mean": 0.0600},
            {"mae_mean": 0.0059, "mae_moving_mean": 0.0500},
        )
    )
    assert worse.splitlines()[-1] == (
        "model trails copy_last_frame on moving-region MAE: 0.0600 vs 0.0500 (+20.0%)"
    )
    still = reports.verdict(
        report(
            {"mae_mean": 0.0050, "mae_moving_mean": None},
            {"mae_mean": 0.0059, "mae_moving_mean": None},
        )
    )
    assert still == (
        "model beats copy_last_frame on whole-frame MAE: 0.0050 vs 0.0059 (-15.3%) "
        "(no moving pixel in this split)"
    )


def test_moving_region_means_leave_out_still_windows():
    """Three windows, one of them still: the per-step means equal a direct loop over the two
    that move, with each window's mask from its own frames."""
    rng = np.random.default_rng(0)
    steps, size = 4, 16
    levels = rng.integers(100, 110, (3, 1, size, size, 3)).repeat(steps + 1, axis=1)
    levels[0, 2:, 3:7, 5:9] += 40  # moves from frame 2 on
    levels[1, 1:, 10:12, 0:3, 1] -= 9  # 9 grey levels in one channel: just above 8/255
    levels[2, 1:, 4:6, 4:6] += 8  # window 2: 8 levels is not motion, so it is still
    frames = (levels.astype(np.float32) / np.float32(255)).astype(np.float32)
    prediction = rng.random((3, steps, size, size, 3), dtype=np.float32)
    accumulator = scores.WeightedSums()
    out = scores.moving_scores(prediction, frames)
    accumulator.add({"model": {k: np.asarray(v) for k, v in out.items()}}, np.ones(3, np.float32))
    got = accumulator.per_step()["model"]["mae_moving"]

    expected = np.zeros(steps)
    moving_windows = 0
    for w in range(3):
        mask = np.zeros((size, size), bool)
        for t in range(steps + 1):
            for i in range(size):
                for j in range(size):
                    change = max(
                        abs(int(levels[w, t, i, j, c]) - int(levels[w, 0, i, j, c]))
                        for c in range(3)
                    )
                    mask[i, j] |= change > 8
        if not mask.any():
            continue
        moving_windows += 1
        for k in range(steps):
            error = np.abs(prediction[w, k] - frames[w, k + 1])
            expected[k] += error[mask].mean()
    assert moving_windows == 2
    np.testing.assert_allclose(got, expected / moving_windows, rtol=1e-5)
    summary = scores.summarise(accumulator.per_step())["model"]
    assert summary["mae_moving_mean"] == pytest.approx(np.mean(expected / moving_windows))


def hand_sample(seed: int, steps: int = 4, size: int = 16, condition: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    sample = {
        "trial": f"trial{seed}",
        "start": 0,
        "truth": rng.random((steps + 1, size, size, 3), dtype=np.float32),
        "prediction": rng.random((steps, size, size, 3), dtype=np.float32),
    }
    if condition:
        sample["condition"] = rng.random((steps + 1, size, size, 3), dtype=np.float32)
    return sample


CONFIG = config_lib.Config()  # vision predicted, tactile condition, thresholds 15 and 20
VISION_ONLY = config_lib.replace(CONFIG, model={"condition": "none"})


def test_samples_png_has_a_labelled_row_for_the_condition(tmp_path):
    assert reports.sample_row_names(CONFIG) == [
        "vision: ground truth",
        "vision: prediction",
        "tactile: input\n(fed for this step)",
        "|error| (0-0.5)",
        "error > 15/255",
        "error > 20/255",
    ]
    assert reports.sample_row_names(VISION_ONLY) == [
        "vision: ground truth",
        "vision: prediction",
        "|error| (0-0.5)",
        "error > 15/255",
        "error > 20/255",
    ]
    row = reports.SAMPLE_TILE_INCHES * reports.SAMPLE_DPI
    for config, rows, condition in ((CONFIG, 6, True), (VISION_ONLY, 5, False)):
        path = tmp_path / f"{rows}.png"
        samples = [hand_sample(0, condition=condition), hand_sample(1, condition=condition)]
        reports.plot_samples(path, samples, config)
        with Image.open(path) as image:
            assert image.size[1] == pytest.approx(2 * rows * row, abs=1)


def test_gif_frames_show_the_condition_frame_fed_at_each_step(tmp_path):
    sample = hand_sample(3)
    frames = reports.sample_frames(sample, CONFIG)
    assert reports.gif_panel_names(CONFIG)[-1] == "tactile: input"
    path = tmp_path / "sample.gif"
    reports.write_gif(path, frames)
    scale = 8  # 16-pixel frames enlarged to 128
    tile = 16 * scale
    header = reports.GIF_HEADER
    with Image.open(path) as gif:
        assert gif.n_frames == 4
        for k in range(4):
            gif.seek(k)
            picture = np.asarray(gif.convert("RGB")).astype(np.int16)
            assert picture.shape == (header + tile, 4 * tile, 3)
            crop = picture[header:, 3 * tile :]
            # the condition frame x_k, enlarged by repetition (GIF palettes cost a few levels)
            levels = np.round(255 * sample["condition"][k]).astype(np.int16)
            fed = np.repeat(np.repeat(levels, scale, axis=0), scale, axis=1)
            later = np.round(255 * sample["condition"][k + 1]).astype(np.int16)
            later = np.repeat(np.repeat(later, scale, axis=0), scale, axis=1)
            assert np.abs(crop - fed).mean() < 12
            assert np.abs(crop - later).mean() > 4 * np.abs(crop - fed).mean()
    without = reports.sample_frames(hand_sample(3, condition=False), VISION_ONLY)
    assert without[0].shape == (header + tile, 3 * tile, 3)
