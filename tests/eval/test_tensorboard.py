"""TensorBoard events: the tiny run's event files, read back with a small TFRecord reader here
(length-prefixed records with masked CRC-32C checksums, checked), hold the metrics.jsonl rows
and the evaluation's scores and sample images; the setting's three values."""

import io
import json
import struct

import numpy as np
import pytest
from _run_helpers import rows
from PIL import Image
from tensorboardX.proto import event_pb2

from vtjax import config as config_lib
from vtjax.eval import reports
from vtjax.eval import tensorboard as tb


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), bit by bit."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def masked(crc: int) -> int:
    """TFRecord's masked checksum."""
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def read_events(path) -> list:
    """Every Event of one TFRecord event file: uint64 length, masked CRC of the length, data,
    masked CRC of the data."""
    raw = path.read_bytes()
    events, at = [], 0
    while at < len(raw):
        header = raw[at : at + 8]
        (length,) = struct.unpack("<Q", header)
        (header_crc,) = struct.unpack("<I", raw[at + 8 : at + 12])
        assert header_crc == masked(crc32c(header))
        body = raw[at + 12 : at + 12 + length]
        (body_crc,) = struct.unpack("<I", raw[at + 12 + length : at + 16 + length])
        assert body_crc == masked(crc32c(body))
        event = event_pb2.Event()
        event.ParseFromString(body)
        events.append(event)
        at += 16 + length
    return events


def summaries(folder) -> tuple[dict, dict]:
    """`{(tag, step): float scalar}` and `{(tag, step): PNG bytes}` over every event file; a
    tag written again at the same step in a later file (the shared run evaluated again by
    another test) keeps its last value, as TensorBoard shows it. Within one file a tag is
    written once per step."""
    scalars, images = {}, {}
    files = sorted(folder.glob("events.out.tfevents.*"))
    assert files, f"no event file in {folder}"
    for path in files:
        seen = set()
        for event in read_events(path):
            for value in event.summary.value:
                key = (value.tag, event.step)
                assert key not in seen, key
                seen.add(key)
                if value.HasField("image"):
                    images[key] = value.image.encoded_image_string
                else:
                    scalars[key] = value.simple_value
    return scalars, images


def test_the_crc_matches_the_standard_check_value():
    assert crc32c(b"123456789") == 0xE3069283


def test_training_events_hold_the_metrics_rows(tiny_run):
    scalars, _ = summaries(tiny_run / tb.FOLDER)
    expected = {}
    for split in ("train", "val"):
        logged = rows(tiny_run, split)
        assert logged
        for row in logged:
            for name in tb.SCALARS[split]:
                if row.get(name) is not None:
                    expected[(f"{split}/{name}", row["step"])] = np.float32(row[name])
    assert {("val/mae_moving", 2), ("val/copy_last_frame_mae", 4), ("train/loss", 1)} <= set(
        expected
    )
    training = {k: v for k, v in scalars.items() if k[0].split("/")[0] in ("train", "val")}
    assert training.keys() == expected.keys()
    for key, value in expected.items():
        assert np.float32(training[key]) == value, key


def test_evaluation_events_hold_the_scores_and_the_sample_frames(tiny_run):
    scalars, images = summaries(tiny_run / tb.FOLDER)
    report = json.loads((tiny_run / "eval" / "metrics.json").read_text())
    step = report["checkpoint"]["step"]
    for method in ("model", "copy_last_frame", "shuffled_action"):
        for name in ("mae", "mae_moving", "ssim", "psnr"):
            got = scalars[(f"eval/{method}/{name}", step)]
            assert np.float32(got) == np.float32(report[method][f"{name}_mean"])
    gifs = sorted((tiny_run / "eval").glob("sample*.gif"))
    shown = sorted(tag for tag, _ in images if tag.startswith("eval/"))
    assert shown == [f"eval/sample{i}" for i in range(len(gifs))]
    picture = np.asarray(Image.open(io.BytesIO(images[("eval/sample0", step)])).convert("RGB"))
    frames = []
    with Image.open(gifs[0]) as gif:
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")))
    stacked = np.concatenate(frames, axis=0)
    assert picture.shape == stacked.shape == (5 * (reports.GIF_HEADER + 128), 4 * 128, 3)
    # the GIF's palette costs a few levels; the event image is exact
    assert np.abs(picture.astype(int) - stacked).mean() < 3


def test_the_setting_takes_true_false_and_auto(monkeypatch):
    base = config_lib.Config()
    assert base.train.tensorboard == "auto"
    assert "train.tensorboard" in config_lib.resumable()
    for text, value in (("true", True), ("false", False), ('"auto"', "auto"), ("auto", "auto")):
        section, key, parsed = config_lib.parse_override(f"train.tensorboard={text}")
        config = config_lib.replace(base, **{section: {key: parsed}})
        assert config.train.tensorboard == value
    with pytest.raises(config_lib.ConfigError, match='choose true, false or "auto"'):
        config_lib.replace(base, train={"tensorboard": "yes"})
    with pytest.raises(config_lib.ConfigError, match="expected bool or str"):
        config_lib.replace(base, train={"tensorboard": 1})
    monkeypatch.setattr(tb, "available", lambda: False)
    assert tb.enabled("auto") is False and tb.enabled(False) is False
    with pytest.raises(config_lib.ConfigError, match="pip install"):
        tb.enabled(True)
    monkeypatch.setattr(tb, "available", lambda: True)
    assert tb.enabled("auto") is True and tb.enabled(True) is True


def test_a_resumed_run_purges_the_events_after_its_checkpoint(tmp_path):
    """Resumed from step 4, the new file starts with TensorBoard's purge marker at step 5, so
    the redone steps 5.. of earlier files are hidden, as metrics.jsonl moves those rows aside."""
    config = config_lib.replace(config_lib.Config(), train={"tensorboard": True})
    log = tb.open_training_log(config, tmp_path, resumed_step=4)
    log.write({"split": "train", "step": 5, "loss": 0.5, "grad_norm": None, "time_s": 1.0})
    log.close()
    (path,) = (tmp_path / tb.FOLDER).glob("events.out.tfevents.*")
    events = read_events(path)
    starts = [e.step for e in events if e.session_log.status == event_pb2.SessionLog.START]
    assert starts == [5]
    scalars = [(v.tag, e.step, v.simple_value) for e in events for v in e.summary.value]
    assert scalars == [("train/loss", 5, 0.5)]  # no null grad_norm, no time_s
    off = config_lib.replace(config, train={"tensorboard": False})
    assert tb.open_training_log(off, tmp_path / "off", resumed_step=0) is None
    assert not (tmp_path / "off").exists()
