"""Information ceilings (vtjax.ceilings) on hand-made trials whose hidden state is known."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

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
    clean = generate(merged(PINS, NOISE_OFF))
    truth = truth_world(recorded)
    for sense in ("vision", "tactile"):
        oracle = ceilings.TrialOracle(sense, truth, TIMING, "full", [], keep=1)
        prediction, ess = oracle.predict(0, FRAMES, 1)
        expected = clean[sense][1:].astype(np.float32) / 255
        error = np.abs(prediction - expected).mean(axis=(1, 2, 3))
        if sense == "vision":
            assert ess == 1.0
            np.testing.assert_array_equal(error, 0.0)
        else:
            # generate_trial cannot switch the DIGIT's +-1 % LED flicker off; the oracle
            # predicts its expectation (no flicker): the frames differ by the flicker alone.
            assert 0 < error.max() < 0.02
    # ... and the recorded frames differ from the noise-free ones by their noise alone.
    noise = np.abs(recorded["vision"].astype(int) - clean["vision"].astype(int))
    assert 0 < noise.mean() / 255 < 0.002


def hand_features(trial: dict) -> np.ndarray:
    """The vision context features of docs/experiments.md, from generate_trial's own outputs:
    finger and object (x, y) in mm, yaw in degrees, indentation in mm, roll in rad."""
    state = trial["state"]
    body = trial["kin"]["body"][:, :2] * 1000.0
    centre = np.stack([state["obj_x"], state["obj_y"]], axis=1) * 1000.0
    raw = np.column_stack(
        [body, centre, np.degrees(state["obj_yaw"]), state["indentation_mm"], state["obj_roll"]]
    )
    return raw / np.array([2.0, 2.0, 2.0, 2.0, 2.0, 0.1, 0.5])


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
    draws = ceilings.prior_worlds(recorded["params"], INDEX, FRAMES, 3, SEED)
    sampled, *_ = synth.simulate_trial(INDEX, "screw", "x", 1, SEED, FRAMES, FPS)
    for draw in draws:  # never the trial's own draw (SeedSequence pads entropy with zeros)
        assert json.dumps(draw.params, sort_keys=True) != json.dumps(sampled, sort_keys=True)
    world = ceilings.compose(truth_world(recorded), draws[0], ("object.mu", "motion"))
    assert world.params["object"]["mu"] == draws[0].params["object"]["mu"]
    assert world.params["motion"] == draws[0].params["motion"]
    assert world.params["camera"] == recorded["params"]["camera"]
    assert math.isclose(world.params["object"]["yaw0_deg"], 15.0)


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
