"""Information ceilings (vtjax.ceilings) on hand-made trials whose hidden state is known."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from PIL import Image

from vtjax import ceilings
from vtjax import config as config_lib
from vtjax.data import synth

INDEX, SEED, SIZE, FRAMES, FPS = 3, 0, 32, 12, 20.0
# Every nuisance factor of the push pinned: a yawed screw 1 mm ahead of the gel, pushed from
# frame 0 at constant cruise, no speed change; the truth slides with mu 0.5.
PINS = {
    "motion": {
        "start_delay_frames": 0,
        "accel": 0.8,
        "cruise": 0.06,
        "travel": 0.1,
        "brake": 0.5,
        "change": None,
    },
    "contact": {"gap_mm": 1.0, "offset_mm": 2.0},
    "object": {"yaw0_deg": 15.0, "mu": 0.5, "mode": "slide"},
}
NOISE_OFF = {"camera": {"noise": 0.0}, "tactile": {"noise": 0.0}}
DRAWS = ({"mu": 0.22, "mode": "slide"}, {"mu": 0.75, "mode": "roll"})  # the injected prior
TIMING = ceilings.Timing(FRAMES, FPS, SIZE)


def generate(overrides: dict) -> dict:
    return synth.generate_trial(INDEX, "screw", "x", 1, SEED, SIZE, FRAMES, FPS, overrides)


def merged(*parts: dict) -> dict:
    """Override dicts merged key by key (later parts win)."""
    out: dict = {}
    for part in parts:
        for key, value in part.items():
            both = isinstance(value, dict) and isinstance(out.get(key), dict)
            out[key] = merged(out[key], value) if both else value
    return out


def with_object(extra: dict) -> dict:
    return merged(PINS, {"object": {**PINS["object"], **extra}})


@pytest.fixture(scope="module")
def recorded() -> dict:
    return generate(PINS)


def truth_world(recorded: dict) -> ceilings.World:
    return ceilings.World(recorded["params"], ceilings.trial_stream(SEED, INDEX))


def test_full_state_oracle_is_the_noise_free_truth(recorded):
    # Vision: generate_trial with the camera's noise 0. Touch: the trial's own simulation
    # rendered without its noise stream (render_trial, checked in tests/data/test_data_synth.py),
    # since generate_trial's LED flicker has no off switch in its parameters.
    clean = generate(merged(PINS, NOISE_OFF))
    params, sim, kin, _ = synth.simulate_trial(
        INDEX, "screw", "x", 1, SEED, FRAMES, FPS, PINS, framing="interaction"
    )
    clean_touch = synth.render_trial(params, sim, kin, SIZE)["tactile"]
    truth = truth_world(recorded)
    for sense, expected in (("vision", clean["vision"]), ("tactile", clean_touch)):
        oracle = ceilings.TrialOracle(sense, truth, TIMING, "full", [], keep=1)
        prediction, ess = oracle.predict(0, FRAMES, 1)
        assert ess == 1.0
        np.testing.assert_array_equal(prediction, expected[1:].astype(np.float32) / 255)
    # ... and the recorded frames differ from the noise-free ones by their noise alone.
    noise = np.abs(recorded["vision"].astype(int) - clean["vision"].astype(int))
    assert 0 < noise.mean() / 255 < 0.002
    flicker = np.abs(recorded["tactile"].astype(int) - clean_touch.astype(int))
    assert 0 < flicker.mean() / 255 < 0.02


def hand_features(trial: dict) -> np.ndarray:
    """The vision context features of docs/experiments.md, from generate_trial's own outputs:
    finger and object (x, y) in mm, yaw in degrees, roll in rad."""
    state = trial["state"]
    body = trial["kin"]["body"][:, :2] * 1000.0
    centre = np.stack([state["obj_x"], state["obj_y"]], axis=1) * 1000.0
    raw = np.column_stack([body, centre, np.degrees(state["obj_yaw"]), state["obj_roll"]])
    return raw / np.array([2.0, 2.0, 2.0, 2.0, 2.0, 0.5])


def test_no_touch_oracle_is_the_weighted_mixture_of_the_draws(recorded):
    truth = truth_world(recorded)
    draws = [
        ceilings.World(synth.merge(recorded["params"], {"object": d}), truth.stream) for d in DRAWS
    ]
    oracle = ceilings.TrialOracle("vision", truth, TIMING, "no_condition", draws, keep=2)
    renders = [generate(merged(with_object(d), NOISE_OFF)) for d in DRAWS]
    assert not np.array_equal(renders[0]["vision"], renders[1]["vision"])  # the draws differ
    truth_f = hand_features(recorded)
    uneven = []
    seq_len = 6
    job = ceilings.TrialJob(
        0,
        truth,
        INDEX,
        recorded["vision"],
        "vision",
        TIMING,
        tuple(range(FRAMES - seq_len + 1)),
        seq_len,
        1,
        2,
        2,
        0,
    )
    scored, _ = ceilings.trial_scores(job, draw_source=lambda *args: draws)
    for start in job.starts:
        d2 = [np.sum((hand_features(r)[start] - truth_f[start]) ** 2) for r in renders]
        w = np.exp(-0.5 * (np.array(d2) - min(d2)))
        w /= w.sum()
        frames = [
            r["vision"][start + 1 : start + seq_len].astype(np.float64) / 255 for r in renders
        ]
        mixture = w[0] * frames[0] + w[1] * frames[1]
        prediction, ess = oracle.predict(start, seq_len, 1)
        np.testing.assert_allclose(prediction, mixture, atol=1e-6)
        assert ess == pytest.approx(1.0 / np.sum(w**2), rel=1e-9)
        target = recorded["vision"][start + 1 : start + seq_len].astype(np.float64) / 255
        mae = np.abs(mixture - target).mean(axis=(1, 2, 3))
        np.testing.assert_allclose(scored["no_condition"]["mae"][start], mae, atol=1e-6)
        if start == 0:  # both draws still agree with the truth: an even mixture
            np.testing.assert_allclose(w, 0.5)
        uneven.append(abs(w[0] - 0.5) > 0.05)
    assert any(uneven)  # contact separates the draws: later windows weigh them unevenly
    assert scored["full"]["mae"].mean() < scored["no_condition"]["mae"].mean()


def test_prior_draws_come_from_fresh_seeds(recorded):
    draws = ceilings.prior_worlds(recorded["params"], INDEX, TIMING, 3, SEED)
    sampled, *_ = synth.simulate_trial(INDEX, "screw", "x", 1, SEED, FRAMES, FPS)
    for draw in draws:  # never the trial's own draw (SeedSequence pads entropy with zeros)
        assert json.dumps(draw.params, sort_keys=True) != json.dumps(sampled, sort_keys=True)
    world = ceilings.compose(truth_world(recorded), draws[0], ("object.mu", "motion"))
    assert world.params["object"]["mu"] == draws[0].params["object"]["mu"]
    assert world.params["motion"] == draws[0].params["motion"]
    assert world.params["camera"] == recorded["params"]["camera"]
    assert math.isclose(world.params["object"]["yaw0_deg"], 15.0)


def test_prior_draws_follow_the_trials_scene_variant():
    # A roll_out trial's prior is the roll_out scene's: a ball close to the gel, pushed and
    # stopped hard, with the scene's own log-uniform rolling deceleration.
    truth, *_ = synth.simulate_trial(INDEX, "ball_small", "x", 1, SEED, 40, FPS, variant="roll_out")
    draws = ceilings.prior_worlds(truth, INDEX, ceilings.Timing(40, FPS, SIZE), 16, SEED)
    a_roll = [d.params["object"]["a_roll"] for d in draws]
    assert all(d.params["variant"] == "roll_out" for d in draws)
    assert all(d.params["motion"]["change"]["kind"] == "stop" for d in draws)
    assert all(d.params["contact"]["gap_mm"] <= 3.0 for d in draws)
    assert 0.02 <= min(a_roll) and max(a_roll) <= 0.8 and len(set(a_roll)) == len(a_roll)


@pytest.fixture(scope="module")
def roll_out_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("ceilings") / "roll_out"
    synth.synthesize(root, trials=4, objects="roll_out", size=16, frames=24, progress=False)
    return root


def test_ceilings_score_the_windows_evaluation_selects(roll_out_root):
    # data.windows=before_separation with the control's data.change_within=2 keeps the windows
    # that start in contact and separate by their third frame: their count per trial from
    # state.csv, and copy-last-frame on exactly those.
    seq = 6
    config = config_lib.load(
        "configs/control_touch_vision_tactile_action",
        ["data.image_size=16", f"data.seq_len={seq}", "data.split_ratio=[1,0,3]"],
    )
    report = ceilings.ceilings(config, root=roll_out_root, samples=2, keep=1, progress=False)
    assert (report["selection"], report["change_within"]) == ("before_separation", 2)
    assert sum(report["windows"]) > 0  # the trials have such windows: the checks below bite
    for i, name in enumerate(report["trials"]):
        with open(roll_out_root / name / "state.csv", encoding="utf-8") as f:
            contact = [round(float(row["contact"])) for row in csv.DictReader(f)]
        starts = [
            s
            for s in range(len(contact) - seq + 1)
            if contact[s] == 1 and 0 in contact[s + 1 : s + 3]
        ]
        assert report["windows"][i] == len(starts)
        vision = np.stack(
            [
                np.asarray(Image.open(roll_out_root / name / "vision" / f"{k:06d}.png"))
                for k in range(len(contact))
            ]
        ).astype(np.float64)
        copy_mae = [np.abs(vision[s + 1 : s + seq] - vision[s]).mean() / 255 for s in starts]
        per_trial = report["variants"]["copy_last_frame"]["mae"]["per_trial"][i]
        if starts:
            assert per_trial == pytest.approx(np.mean(copy_mae), rel=1e-5)
        else:
            assert per_trial is None
    assert sum(report["windows"]) > 0


def test_recorded_data_has_no_ceilings(tmp_path):
    (tmp_path / "dataset.json").write_text(json.dumps({"format_version": 1, "name": "lab"}))
    config = config_lib.load("vision_tactile_action", ["data.image_size=32"])
    with pytest.raises(ceilings.CeilingError, match="recorded data has no information ceilings"):
        ceilings.ceilings(config, root=tmp_path, progress=False)


def test_hidden_paths_leave_out_what_present_inputs_reveal():
    # Vision shows the finger's motion: without action a tactile oracle that sees vision
    # still knows it; without vision an imprint in the context frame shows the screw itself.
    assert ceilings.hidden_paths("tactile", "no_action") == ()
    assert ceilings.hidden_paths("tactile", "no_condition") == (
        "object",
        "contact",
        "dynamics_stream",
    )
    assert ceilings.hidden_paths("tactile", "none", imprint=True) == (
        "object.mu",
        "object.mode",
        "object.a_roll",
        "dynamics_stream",
        "motion",
    )
    assert ceilings.hidden_paths("vision", "none", imprint=True) == (
        "object.mu",
        "object.mode",
        "object.a_roll",
        "dynamics_stream",
        "motion",
    )


def test_ceiling_rows_pick_the_experiments_oracle_and_gaps():
    def scored(value):
        return {s: {"mean": value} for s in ceilings.SCORES}

    report = {
        "variants": {
            "full": scored(1.0),
            "no_condition": scored(2.0),
            "no_action": scored(5.0),
            "none": scored(7.0),
            "copy_last_frame": scored(9.0),
        },
        "gaps": {gap: {"mae_moving": {"mean": gap}} for gap in ceilings.GAPS},
    }
    rows = ceilings.ceiling_rows(report, condition_used=False, use_action=True)  # vision_action
    assert rows["oracle"] == "no_condition" and rows["scores"]["mae"] == 2.0
    assert rows["condition_gap"]["mae_moving"]["mean"] == "condition_with_action"
    assert rows["action_gap"]["mae_moving"]["mean"] == "action_without_condition"
    assert ceilings.recovered_share(0.004, 0.030, 0.029) == pytest.approx(0.25)
    assert ceilings.recovered_share(0.0, 0.030, 0.029) is None
