"""On-disk format: generator -> validator -> loader round trip, determinism, defect messages."""

import csv
import filecmp
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vtjax import data
from vtjax.data.__main__ import main as cli

SIZE, FRAMES, TRIALS = 32, 16, 4


def synth(out: Path, seed: int = 0, **kw) -> Path:
    return data.synthesize(
        out, trials=TRIALS, size=SIZE, frames=FRAMES, seed=seed, progress=False, **kw
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return synth(tmp_path_factory.mktemp("synth") / "ds")


def read_rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def file_tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_round_trip_generator_validator_loader(dataset):
    report = data.validate(dataset)
    assert report.ok, report.trial_problems
    ds = data.load_dataset(dataset, image_size=SIZE)
    assert sorted(ds.trials) == [f"trial_{i:03d}" for i in range(TRIALS)]
    assert ds.action_names == ["x", "y", "z", "rx", "ry", "rz"]
    for name, trial in ds.trials.items():
        folder = dataset / name
        for k in range(FRAMES):
            np.testing.assert_array_equal(trial.vision[k], read_rgb(folder / f"vision/{k:06d}.png"))
            np.testing.assert_array_equal(
                trial.tactile[k], read_rgb(folder / f"tactile/{k:06d}.png")
            )
        np.testing.assert_array_equal(trial.tactile_ref, read_rgb(folder / "tactile_ref.png"))
        table = np.loadtxt(folder / "actions.csv", delimiter=",", skiprows=1)
        np.testing.assert_array_equal(table[:, 0], np.arange(FRAMES))
        np.testing.assert_allclose(trial.t, table[:, 1])
        np.testing.assert_allclose(trial.actions, table[:, 2:].astype(np.float32))
        with open(folder / "state.csv") as fh:
            rows = list(csv.DictReader(fh))
        box = [[float(r[c]) for c in ("box_y0", "box_x0", "box_y1", "box_x1")] for r in rows]
        np.testing.assert_allclose(trial.contact_box, np.array(box, dtype=np.float32))
        assert trial.meta["split"] in ("train", "val", "test")
        assert trial.meta["params"]["object"]["kind"] == "screw"


def test_loader_resizes_with_area_interpolation(dataset):
    ds = data.load_dataset(dataset, image_size=16)
    frame = read_rgb(dataset / "trial_001/vision/000007.png")
    expected = cv2.resize(frame, (16, 16), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(ds.trials["trial_001"].vision[7], expected)
    assert ds.trials["trial_001"].tactile_ref.shape == (16, 16, 3)


def test_same_seed_gives_identical_files_other_seed_differs(tmp_path, dataset):
    again = synth(tmp_path / "again")
    assert file_tree(again) == file_tree(dataset)
    for rel in file_tree(dataset):
        assert filecmp.cmp(dataset / rel, again / rel, shallow=False), rel
    other = synth(tmp_path / "other", seed=1)
    differing = [r for r in file_tree(dataset) if not filecmp.cmp(dataset / r, other / r, False)]
    assert len(differing) > 0.9 * len(file_tree(dataset))


def test_workers_do_not_change_the_output(tmp_path, dataset):
    parallel = synth(tmp_path / "parallel", workers=2)
    for rel in file_tree(dataset):
        assert filecmp.cmp(dataset / rel, parallel / rel, shallow=False), rel


def test_synthesize_never_overwrites_other_data(tmp_path):
    target = tmp_path / "mine"
    target.mkdir()
    (target / "notes.txt").write_text("my recordings")
    with pytest.raises(data.DataError, match="not empty"):
        synth(target)
    assert (target / "notes.txt").read_text() == "my recordings"
    done = synth(tmp_path / "ok", seed=2)
    synth(done, seed=2)  # identical settings: allowed, same result
    with pytest.raises(data.DataError):
        synth(done, seed=3)


def test_ensure_synthetic_generates_once(tmp_path):
    kw = dict(objects="screw", trials=2, size=16, seed=0, frames=16, progress=False)
    path = data.ensure_synthetic(tmp_path, **kw)
    stamp = (path / "trial_000/actions.csv").stat().st_mtime_ns
    assert data.ensure_synthetic(tmp_path, **kw) == path
    assert (path / "trial_000/actions.csv").stat().st_mtime_ns == stamp
    assert data.validate(path).ok
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary folder left


def test_frames_sort_numerically_not_lexically(tmp_path, dataset):
    root = tmp_path / "renamed"
    shutil.copytree(dataset, root)
    (root / "splits.json").unlink()
    for modality in ("vision", "tactile"):
        for k in range(FRAMES):  # frame_1.png ... frame_15.png: lexical order would be wrong
            src = root / "trial_000" / modality / f"{k:06d}.png"
            src.rename(src.with_name(f"frame_{k}.png"))
    original = data.load_dataset(dataset, image_size=SIZE).trials["trial_000"]
    renamed = data.load_dataset(root, image_size=SIZE).trials["trial_000"]
    np.testing.assert_array_equal(renamed.vision, original.vision)
    np.testing.assert_array_equal(renamed.tactile, original.tactile)


def test_npz_trials_load_like_folders(tmp_path, dataset):
    root = tmp_path / "npz"
    root.mkdir()
    shutil.copy(dataset / "dataset.json", root)
    folder = data.load_dataset(dataset, image_size=SIZE).trials["trial_002"]
    state = {f"state_{k}": v for k, v in folder.state.items() if k not in ("frame", "t")}
    np.savez(
        root / "trial_002.npz",
        vision=folder.vision,
        tactile=folder.tactile[..., ::-1],  # stored BGR, declared below
        tactile_ref=folder.tactile_ref[..., ::-1],
        actions=folder.actions,
        t=folder.t,
        meta=json.dumps({"tactile": {"color_order": "BGR"}}),
        **state,
    )
    assert data.validate(root).ok
    loaded = data.load_dataset(root, image_size=SIZE).trials["trial_002"]
    for key in ("vision", "tactile", "tactile_ref", "actions", "t", "contact_box"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(folder, key))


# ---------------------------------------------------------------- defects, one at a time


def rewrite_csv_line(path: Path, line: int, edit) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = edit(lines[line - 1])
    path.write_text("\n".join(lines) + "\n")


def set_cell(row: str, column: int, value: str) -> str:
    cells = row.split(",")
    cells[column] = value
    return ",".join(cells)


def swap_t(path: Path) -> None:
    lines = path.read_text().splitlines()
    a, b = lines[4].split(","), lines[5].split(",")
    a[1], b[1] = b[1], a[1]
    lines[4], lines[5] = ",".join(a), ",".join(b)
    path.write_text("\n".join(lines) + "\n")


def drop_last_line(path: Path) -> None:
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")


def other_size(path: Path) -> None:
    img = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(img, (SIZE, SIZE - 2)))


def truncate(trial: Path, frames: int) -> None:
    for modality in ("vision", "tactile"):
        for k in range(frames, FRAMES):
            (trial / modality / f"{k:06d}.png").unlink()
    for name in ("actions.csv", "state.csv"):
        lines = (trial / name).read_text().splitlines()[: frames + 1]
        (trial / name).write_text("\n".join(lines) + "\n")


DEFECTS = {  # name -> (damage trial folder, words the message must contain)
    "missing frame": (
        lambda t: (t / "vision/000005.png").unlink(),
        ["vision/000005.png", "missing"],
    ),
    "extra frame": (
        lambda t: shutil.copy(t / "tactile/000003.png", t / f"tactile/{FRAMES:06d}.png"),
        [f"tactile/{FRAMES:06d}.png", "no partner"],
    ),
    "corrupt png": (
        lambda t: (t / "tactile/000003.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken"),
        ["tactile/000003.png", "cannot be decoded"],
    ),
    "nan action": (
        lambda t: rewrite_csv_line(t / "actions.csv", 5, lambda r: set_cell(r, 3, "nan")),
        ["actions.csv line 5", "column 'y'", "nan"],
    ),
    "wrong column count": (
        lambda t: rewrite_csv_line(t / "actions.csv", 7, lambda r: r.rsplit(",", 1)[0]),
        ["actions.csv line 7", "7 values", "8 columns"],
    ),
    "size change mid-trial": (
        lambda t: other_size(t / "vision/000004.png"),
        ["vision/000004.png", f"is {SIZE - 2}x{SIZE}", "vision/000000.png"],
    ),
    "non-monotonic time": (
        lambda t: swap_t(t / "actions.csv"),
        ["actions.csv line 6", "column 't'", "does not increase"],
    ),
    "bad trial json": (
        lambda t: (t / "meta.json").write_text('{"trial_id": "x",, }'),
        ["meta.json line 1 column", "not valid JSON"],
    ),
    "text in actions": (
        lambda t: rewrite_csv_line(t / "actions.csv", 3, lambda r: set_cell(r, 5, "abc")),
        ["actions.csv line 3", "column 'rx'", "'abc' is not a number"],
    ),
    "too short": (lambda t: truncate(t, 10), ["10 frames", "a window needs 15"]),
    "action beyond float32": (
        lambda t: rewrite_csv_line(t / "actions.csv", 5, lambda r: set_cell(r, 3, "1e39")),
        ["actions.csv line 5 (frame 3)", "column 'y'", "1e+39", "float32"],
    ),
    "short actions.csv": (
        lambda t: drop_last_line(t / "actions.csv"),
        ["actions.csv", f"has {FRAMES - 1} rows", f"vision/ and tactile/ have {FRAMES}"],
    ),
    "missing last tactile frame": (
        lambda t: (t / f"tactile/{FRAMES - 1:06d}.png").unlink(),
        ["tactile/", f"{FRAMES - 1} frames", f"vision/ and actions.csv have {FRAMES}"],
    ),
}


@pytest.fixture
def one_trial(tmp_path, dataset) -> Path:
    """A copy of the dataset with a single trial (so each test damages it in one way)."""
    root = tmp_path / "copy"
    root.mkdir()
    shutil.copy(dataset / "dataset.json", root)
    shutil.copytree(dataset / "trial_001", root / "trial_001")
    return root


@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_each_defect_has_its_own_message_naming_the_file(defect, one_trial, capsys):
    damage, words = DEFECTS[defect]
    damage(one_trial / "trial_001")
    problems = [str(p) for p in data.validate(one_trial).trial_problems["trial_001"]]
    matching = [p for p in problems if all(word in p for word in words)]
    assert matching, (words, problems)
    assert matching[0].startswith("trial_001: ") and "Fix:" in matching[0]
    assert cli(["validate", str(one_trial)]) == 1
    out = capsys.readouterr().out
    assert "trial_001" in out and "DEFECT" in out and words[0] in out
    with pytest.raises(data.DataError, match="trial_001"):
        data.load_dataset(one_trial)


def test_a_short_stream_is_blamed_not_the_frames_of_the_others(one_trial):
    drop_last_line(one_trial / "trial_001" / "actions.csv")
    problems = data.validate(one_trial).trial_problems["trial_001"]
    assert [p.where for p in problems] == ["actions.csv"], problems
    assert f"frame {FRAMES - 1}" in problems[0].what and "rows" in problems[0].fix


@pytest.mark.parametrize("value", ["1e39", "-4e38", "inf", "nan"])
def test_actions_beyond_float32_are_defects_like_nan(one_trial, value):
    """A value is sound exactly when it stays finite as the float32 the loader makes of it."""
    rewrite_csv_line(one_trial / "trial_001" / "actions.csv", 4, lambda r: set_cell(r, 4, value))
    problems = data.validate(one_trial).trial_problems["trial_001"]
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.float32(float(value)))
    assert [p.where for p in problems] == ["actions.csv line 4 (frame 2), column 'z'"], problems
    assert "finite number" in problems[0].fix


def test_the_largest_float32_action_is_sound(one_trial):
    largest = repr(float(np.finfo(np.float32).max))
    rewrite_csv_line(one_trial / "trial_001" / "actions.csv", 4, lambda r: set_cell(r, 4, largest))
    assert data.validate(one_trial).ok


def test_defect_messages_differ(tmp_path, dataset):
    messages = set()
    for i, (damage, _) in enumerate(DEFECTS.values()):
        root = tmp_path / f"d{i}"
        root.mkdir()
        shutil.copy(dataset / "dataset.json", root)
        shutil.copytree(dataset / "trial_000", root / "trial_000")
        damage(root / "trial_000")
        messages.add(str(data.validate(root).trial_problems["trial_000"][0]))
    assert len(messages) == len(DEFECTS)


def test_cli_exit_codes_in_a_subprocess(tmp_path, dataset):
    ok = subprocess.run(
        [sys.executable, "-m", "vtjax.data", "validate", str(dataset)],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stdout
    assert f"{TRIALS} of {TRIALS} trials sound" in ok.stdout
    root = tmp_path / "bad"
    shutil.copytree(dataset, root)
    (root / "trial_002/vision/000009.png").write_bytes(b"not a png")
    bad = subprocess.run(
        [sys.executable, "-m", "vtjax.data", "validate", str(root)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 1
    assert "Traceback" not in bad.stdout + bad.stderr
    assert "trial_002" in bad.stdout and "vision/000009.png" in bad.stdout
    assert f"{TRIALS - 1} of {TRIALS} trials sound, 1 defective" in bad.stdout


def test_dataset_level_defects(tmp_path, dataset):
    root = tmp_path / "broken"
    shutil.copytree(dataset, root)
    (root / "dataset.json").write_text('{"fps": 20, "action_names": ["x"')
    report = data.validate(root)
    assert not report.ok
    assert "dataset.json line 1 column" in str(report.dataset_problems[0])
    with pytest.raises(data.DataError, match="dataset.json"):
        data.load_dataset(root)
    (root / "dataset.json").unlink()
    assert "dataset.json: is missing" in str(data.validate(root).dataset_problems[0])
    shutil.copy(dataset / "dataset.json", root)
    splits = json.loads((root / "splits.json").read_text())
    splits["val"].append(splits["train"][0])
    (root / "splits.json").write_text(json.dumps(splits))
    assert "already in 'train'" in str(data.validate(root).dataset_problems[0])
    assert cli(["validate", str(root)]) == 1


def test_skip_defective_lists_the_skipped_trials(tmp_path, dataset, capsys):
    root = tmp_path / "partly"
    shutil.copytree(dataset, root)
    (root / "trial_003/actions.csv").unlink()
    ds = data.load_dataset(root, image_size=SIZE, skip_defective=True)
    assert sorted(ds.trials) == ["trial_000", "trial_001", "trial_002"]
    assert "actions.csv" in ds.skipped["trial_003"]
    assert "trial_003" in capsys.readouterr().err
    splits = data.split_trials(ds)  # splits.json still names trial_003: dropped
    assert "trial_003" not in sum(splits.values(), [])


def test_preview_writes_a_contact_sheet(tmp_path, dataset):
    out = tmp_path / "sheet.png"
    args = ["preview", str(dataset), "trial_000", "--out", str(out), "--size", "16"]
    assert cli([*args, "--columns", "4"]) == 0
    assert cv2.imread(str(out)).shape == (32, 64, 3)
    assert cli(["preview", str(dataset), "trial_999"]) == 2
