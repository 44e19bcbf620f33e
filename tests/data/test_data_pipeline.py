"""Window pipeline: splits, windows, normalisation, batches, iterator state, occlusion."""

import csv
import json
import pathlib
import shutil

import numpy as np
import pytest

from vtjax import data
from vtjax.run import rundata

SIZE, FRAMES, TRIALS, SEQ = 32, 20, 8, 6


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline") / "ds"
    data.synthesize(
        root, trials=TRIALS, objects="mixed", size=SIZE, frames=FRAMES, seed=4, progress=False
    )
    return data.load_dataset(root, image_size=SIZE, min_frames=SEQ)


@pytest.fixture(scope="module")
def splits(ds):
    return data.split_trials(ds)


@pytest.fixture(scope="module")
def stats(ds, splits):
    return data.action_stats(ds, splits["train"])


def make(ds, names, stats, **kw):
    kw = {"seq_len": SEQ, "batch_size": 4, "seed": 0, **kw}
    return data.WindowIterator(ds, names, stats, **kw)


def test_paper_split_counts_and_seeding():
    names = [f"trial_{i:03d}" for i in range(60)]
    s = data.split_names(names, (40, 15, 5), seed=0)
    assert [len(s[k]) for k in ("train", "val", "test")] == [40, 15, 5]
    assert sorted(sum(s.values(), [])) == names
    assert s == data.split_names(names, (40, 15, 5), seed=0)
    assert s != data.split_names(names, (40, 15, 5), seed=1)
    small = data.split_names(names[:8], (40, 15, 5), seed=0)
    assert [len(small[k]) for k in ("train", "val", "test")] == [5, 2, 1]


def test_splits_json_wins(ds, splits):
    on_disk = json.loads((ds.root / "splits.json").read_text())
    assert splits == on_disk
    assert sorted(sum(splits.values(), [])) == sorted(ds.trials)


def test_window_counts_per_trial_and_stride(ds, stats):
    assert len(data.window_starts(40, 15, 1)) == 26  # the paper's 26 windows per trial
    names = ds.names
    for stride in (1, 2, 5, 15):
        expected = 0
        for name in names:
            count, start = 0, 0
            while start + SEQ <= ds.trials[name].n_frames:
                count, start = count + 1, start + stride
            assert len(data.window_starts(ds.trials[name].n_frames, SEQ, stride)) == count
            expected += count
        it = make(ds, names, stats, stride=stride, shuffle=False, drop_remainder=False)
        assert it.num_windows == expected
        assert it.steps_per_epoch == -(-expected // 4)


def collect(it) -> list[tuple[str, int]]:
    return [
        (it.trial_names[i], int(s))
        for batch in it
        for i, s in zip(batch["trial"], batch["start"], strict=True)
    ]


def test_every_window_once_in_order_and_no_window_shared_between_splits(ds, splits, stats):
    seen = {}
    for key, names in splits.items():
        if not names:
            continue
        it = make(ds, names, stats, shuffle=False, drop_remainder=False)
        windows = collect(it)
        expected = [(n, s) for n in names for s in range(0, ds.trials[n].n_frames - SEQ + 1)]
        assert windows == expected
        seen[key] = windows
    trials = {k: {n for n, _ in w} for k, w in seen.items()}
    for a in trials:
        for b in trials:
            if a < b:
                assert not trials[a] & trials[b]
                assert not set(seen[a]) & set(seen[b])


def test_batches_hold_the_window_frames_and_normalised_actions(ds, splits, stats):
    it = make(ds, splits["train"], stats, shuffle=True, prefetch=0)
    batch = next(iter(it))
    assert batch["vision"].dtype == np.float32
    for b in range(len(batch["trial"])):
        trial = ds.trials[it.trial_names[batch["trial"][b]]]
        s = batch["start"][b]
        for t in range(SEQ):
            np.testing.assert_allclose(batch["vision"][b, t], trial.vision[s + t] / 255.0, 1e-6)
            np.testing.assert_allclose(batch["tactile"][b, t], trial.tactile[s + t] / 255.0, 1e-6)
            for a in range(6):
                raw = float(trial.actions[s + t, a])
                want = (raw - float(stats.mean[a])) / float(stats.std[a])
                assert batch["action"][b, t, a] == pytest.approx(want, rel=1e-4, abs=1e-4)


def test_normalisation_uses_train_trials_only(ds, splits, stats):
    rows = [ds.trials[n].actions[k] for n in splits["train"] for k in range(FRAMES)]
    table = np.array(rows, dtype=np.float64)
    for a in range(6):
        column = table[:, a]
        mean = sum(column) / len(column)
        std = (sum((v - mean) ** 2 for v in column) / len(column)) ** 0.5
        assert stats.mean[a] == pytest.approx(mean, rel=1e-5, abs=1e-7)
        assert stats.std[a] == pytest.approx(max(std, 1e-3), rel=1e-4)
    assert stats.std[5] == pytest.approx(1e-3)  # rz is constant up to encoder noise: guarded
    other = data.action_stats(ds, splits["train"] + splits["val"])
    assert not np.allclose(other.mean, stats.mean)
    restored = data.ActionStats.from_dict(json.loads(json.dumps(stats.to_dict())))
    np.testing.assert_array_equal(restored.mean, stats.mean)
    np.testing.assert_array_equal(restored.std, stats.std)
    assert restored.names == ("x", "y", "z", "rx", "ry", "rz")


def test_displacement_actions_are_the_change_since_the_previous_frame_of_the_trial(ds, splits):
    train = splits["train"]
    stats = data.action_stats(ds, train, form="displacement")
    # Train statistics of the per-frame changes, frame 0 counting as no change, by direct loops.
    changes = []
    for name in train:
        actions = ds.trials[name].actions.astype(np.float64)
        changes.append([0.0] * 6)
        changes += [[actions[k, a] - actions[k - 1, a] for a in range(6)] for k in range(1, FRAMES)]
    table = np.array(changes)
    np.testing.assert_allclose(stats.mean, table.mean(axis=0), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(stats.std, np.maximum(table.std(axis=0), 1e-3), rtol=1e-4)
    assert stats.std[0] > 1e-3  # the push moves x or y by more than a millimetre per frame
    restored = data.ActionStats.from_dict(json.loads(json.dumps(stats.to_dict())))
    assert restored.form == "displacement"
    assert data.ActionStats.from_dict({"mean": [0.0], "std": [1.0]}).form == "pose"
    # A window that starts mid-trial carries the change from the frame before it, not zero.
    batch = next(iter(make(ds, train, stats, shuffle=True, prefetch=0)))
    it = make(ds, train, stats, prefetch=0)
    for b in range(len(batch["trial"])):
        actions = ds.trials[it.trial_names[batch["trial"][b]]].actions.astype(np.float64)
        s = int(batch["start"][b])
        for t in range(SEQ):
            k = s + t
            change = actions[k] - actions[k - 1] if k else np.zeros(6)
            want = (change - stats.mean) / stats.std
            np.testing.assert_allclose(batch["action"][b, t], want, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="choose one of"):
        data.action_stats(ds, train, form="velocity")


def test_fixed_batch_shapes_and_a_smaller_last_batch_only_on_request(ds, splits, stats):
    it = make(ds, splits["train"], stats, batch_size=7)
    shapes = {tuple(b["vision"].shape) for b in it}
    assert shapes == {(7, SEQ, SIZE, SIZE, 3)}
    assert it.steps_per_epoch == it.num_windows // 7
    tail = make(ds, splits["train"], stats, batch_size=7, shuffle=False, drop_remainder=False)
    sizes = [len(b["trial"]) for b in tail]
    assert sum(sizes) == tail.num_windows
    assert sizes[:-1] == [7] * (len(sizes) - 1) and sizes[-1] == (tail.num_windows % 7 or 7)
    with pytest.raises(ValueError, match="lower batch_size"):
        make(ds, splits["train"], stats, batch_size=10_000)


def test_epochs_are_seeded_permutations(ds, splits, stats):
    it = make(ds, splits["train"], stats, seed=5)
    orders = [it.epoch_order(e) for e in range(3)]
    for order in orders:
        assert sorted(order.tolist()) == list(range(it.num_windows))
    assert not np.array_equal(orders[0], orders[1])
    same = make(ds, splits["train"], stats, seed=5)
    np.testing.assert_array_equal(same.epoch_order(1), orders[1])
    other = make(ds, splits["train"], stats, seed=6)
    assert not np.array_equal(other.epoch_order(0), orders[0])


def keys(batches) -> list[list[tuple[int, int]]]:
    return [list(zip(b["trial"].tolist(), b["start"].tolist(), strict=True)) for b in batches]


def test_state_restore_continues_exactly(ds, splits, stats):
    steps = make(ds, splits["train"], stats).steps_per_epoch
    reference = make(ds, splits["train"], stats, prefetch=0)
    stream = reference.batches()
    expected = [next(stream) for _ in range(2 * steps + 3)]
    first = make(ds, splits["train"], stats, prefetch=2)
    stream = first.batches()
    for _ in range(steps + 1):  # stop inside the second epoch
        next(stream)
    state = json.loads(json.dumps(first.get_state()))
    assert state == {"epoch": 1, "position": 1}
    first.close()
    resumed = make(ds, splits["train"], stats, prefetch=2)
    resumed.set_state(state)
    stream = resumed.batches()
    got = [next(stream) for _ in range(steps + 2)]
    assert keys(got) == keys(expected[steps + 1 :])
    np.testing.assert_array_equal(got[-1]["vision"], expected[-1]["vision"])
    np.testing.assert_array_equal(got[-1]["action"], expected[-1]["action"])
    resumed.close()


def test_iter_gives_the_rest_of_the_epoch(ds, splits, stats):
    it = make(ds, splits["train"], stats)
    epoch0 = keys(it)
    assert len(epoch0) == it.steps_per_epoch and it.get_state() == {"epoch": 1, "position": 0}
    partial = make(ds, splits["train"], stats)
    stream = iter(partial)
    next(stream)
    stream.close()
    rest = keys(partial)
    assert rest == epoch0[1:]
    assert keys(it) == keys(it.batch_at(1, s) for s in range(it.steps_per_epoch))


def test_occlusion_masks_a_fixed_box_and_keeps_the_targets_clean(ds, splits, stats):
    box = (0.25, 0.5, 0.6, 0.9)
    it = make(ds, splits["train"], stats, occlusion=box, prefetch=0)
    batch = next(iter(it))
    mask = batch["occlusion_mask"]
    assert mask.shape == (4, SEQ, SIZE, SIZE, 1)
    for r in range(SIZE):
        for c in range(SIZE):
            # A pixel is masked when it overlaps the box.
            inside = r + 1 > box[0] * SIZE and r < box[2] * SIZE
            inside &= c + 1 > box[1] * SIZE and c < box[3] * SIZE
            assert mask[0, 0, r, c, 0] == float(inside)
    clean = make(ds, splits["train"], stats, prefetch=0)
    np.testing.assert_array_equal(batch["vision"], next(iter(clean))["vision"])
    np.testing.assert_array_equal(batch["vision_input"], batch["vision"] * (1 - mask))
    assert batch["vision_input"][mask[..., 0] > 0].max() == 0


def test_occlusion_from_state_follows_the_contact_box(ds, splits, stats):
    it = make(ds, splits["train"], stats, occlusion="state", prefetch=0)
    batch = next(iter(it))
    for b in range(4):
        trial = ds.trials[it.trial_names[batch["trial"][b]]]
        for t in range(SEQ):
            y0, x0, y1, x1 = trial.contact_box[batch["start"][b] + t]
            rows = [r for r in range(SIZE) if r + 1 > y0 * SIZE and r < y1 * SIZE]
            cols = [c for c in range(SIZE) if c + 1 > x0 * SIZE and c < x1 * SIZE]
            expected = np.zeros((SIZE, SIZE), dtype=np.float32)
            expected[np.ix_(rows, cols)] = 1
            np.testing.assert_array_equal(batch["occlusion_mask"][b, t, ..., 0], expected)
    assert batch["occlusion_mask"].mean() > 0.01


def test_a_run_fed_poses_refuses_to_resume_on_displacements(ds, splits, stats):
    from vtjax import config as config_lib

    quickstart = pathlib.Path(__file__).resolve().parents[2] / "configs" / "quickstart.json"
    settings = [f"data.root={json.dumps(str(ds.root))}", f"data.image_size={SIZE}"]
    settings.append(f"data.seq_len={SEQ}")
    config = config_lib.load(quickstart, [*settings, "data.action_form=displacement"])
    with pytest.raises(config_lib.ConfigError, match="trained on 'pose' actions"):
        rundata.setup_data(config, ds.root, splits, stats)
    fitted = rundata.setup_data(config, ds.root)
    assert fitted.stats.form == "displacement"


def contact_columns(root: pathlib.Path) -> dict[str, list[int]]:
    """Per trial, state.csv's contact column as read with the csv module."""
    out = {}
    for path in sorted(root.glob("trial_*/state.csv")):
        with path.open(newline="") as f:
            out[path.parent.name] = [round(float(row["contact"])) for row in csv.DictReader(f)]
    return out


@pytest.mark.parametrize("objects", ["approach", "roll_out"])
def test_window_selection_keeps_windows_where_contact_changes(tmp_path, objects):
    root = tmp_path / objects
    data.synthesize(root, trials=4, objects=objects, size=16, frames=30, seed=2, progress=False)
    ds = data.load_dataset(root, image_size=16, min_frames=SEQ)
    stats = data.action_stats(ds, ds.names)
    windows = "before_contact" if objects == "approach" else "before_separation"
    kept, total, early = 0, 0, 0
    for name, contact in contact_columns(root).items():
        expected, expected_early = [], []
        for start in range(len(contact) - SEQ + 1):
            window = contact[start : start + SEQ]
            changes = [(window[k - 1], window[k]) for k in range(1, SEQ)]
            change = (0, 1) if windows == "before_contact" else (1, 0)
            if window[0] == change[0] and change in changes:
                expected.append(start)
                # change_within=2: the change reaches frame 1 or 2 of the window
                if change in changes[:2]:
                    expected_early.append(start)
        assert data.select_starts(ds.trials[name], SEQ, 1, windows) == expected
        assert data.select_starts(ds.trials[name], SEQ, 1, windows, 2) == expected_early
        kept, total = kept + len(expected), total + len(contact) - SEQ + 1
        early += len(expected_early)
    assert 0 < early < kept < total  # the scenes make such windows, and not only those
    it = make(ds, ds.names, stats, windows=windows, shuffle=False, drop_remainder=False)
    assert it.num_windows == kept
    for batch in it:
        for trial, start in zip(batch["trial"], batch["start"], strict=True):
            assert start in data.select_starts(ds.trials[it.trial_names[trial]], SEQ, 1, windows)
    it = make(ds, ds.names, stats, windows=windows, change_within=2, shuffle=False)
    assert it.num_windows == early


def without_column(ds, root: pathlib.Path, column: str) -> data.Dataset:
    """A copy of `ds` at `root` whose state.csv files lack `column`, loaded."""
    shutil.copytree(ds.root, root)
    for path in root.glob("trial_*/state.csv"):
        lines = path.read_text().splitlines()
        index = lines[0].split(",").index(column)
        kept = [",".join(v for j, v in enumerate(ln.split(",")) if j != index) for ln in lines]
        path.write_text("\n".join(kept) + "\n")
    return data.load_dataset(root, image_size=SIZE, min_frames=SEQ)


def test_window_selection_without_a_contact_column_names_the_field_and_the_fix(tmp_path, ds):
    recorded = without_column(ds, tmp_path / "recorded", "contact")
    name = recorded.names[0]
    assert data.select_starts(recorded.trials[name], SEQ) == data.window_starts(FRAMES, SEQ)
    with pytest.raises(data.DataError, match=r"no 'contact' column.*data\.windows.*Fix:"):
        data.select_starts(recorded.trials[name], SEQ, 1, "before_contact")


def state_columns(path: pathlib.Path, names) -> np.ndarray:
    """state.csv's columns `names` of one trial as read with the csv module, `[T, len(names)]`."""
    with path.open(newline="") as f:
        return np.array([[float(row[n]) for n in names] for row in csv.DictReader(f)])


def test_contact_state_holds_each_window_frames_contact_and_indentation(ds, splits, stats):
    it = make(ds, splits["train"], stats, contact_state=True, prefetch=0)
    batch = next(iter(it))
    assert batch["contact_state"].shape == (4, SEQ, 2)
    for b in range(4):
        name = it.trial_names[batch["trial"][b]]
        table = state_columns(ds.root / name / "state.csv", ("contact", "indentation_mm"))
        start = batch["start"][b]
        np.testing.assert_allclose(batch["contact_state"][b], table[start : start + SEQ], 1e-6)
    assert "contact_state" not in next(iter(make(ds, splits["train"], stats, prefetch=0)))


def test_tactile_ref_holds_each_windows_trial_reference_png(ds, splits, stats):
    """`tactile_ref=True` (`model.condition_imprint`) adds each window's trial's no-contact
    tactile frame, as decoded from its tactile_ref.png, in [0, 1]."""
    import cv2

    it = make(ds, splits["train"], stats, tactile_ref=True, prefetch=0)
    batch = next(iter(it))
    assert batch["tactile_ref"].shape == (4, SIZE, SIZE, 3)
    for b in range(4):
        name = it.trial_names[batch["trial"][b]]
        png = cv2.imread(str(ds.root / name / "tactile_ref.png"))[..., ::-1]
        np.testing.assert_allclose(batch["tactile_ref"][b], png / 255.0, atol=1e-6)
    assert "tactile_ref" not in next(iter(make(ds, splits["train"], stats, prefetch=0)))


def test_contact_state_without_the_columns_names_the_file_and_the_fix(tmp_path, ds):
    root = tmp_path / "recorded"
    recorded = without_column(ds, root, "indentation_mm")
    pattern = r"state\.csv has no \['indentation_mm'\] column.*model\.contact_head=false"
    with pytest.raises(data.DataError, match=pattern) as caught:
        make(
            recorded,
            recorded.names,
            data.action_stats(recorded, recorded.names),
            contact_state=True,
        )
    assert str(root) in str(caught.value)
