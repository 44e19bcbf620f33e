"""The synthetic physics does what docs/data-format.md claims each sense carries.

Every check recomputes its quantity from the generated images or actions with its own code, and
compares it with the generator's ground truth (state.csv columns) or a threshold.
"""

import cv2
import numpy as np
import pytest

from vtjax.data import synth

SIZE, FRAMES = 32, 20
CLOSE = {"contact": {"gap_mm": 1.0}, "motion": {"start_delay_frames": 0}}  # contact early


def tactile_score(frames: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-frame 99th percentile of the 3x3-averaged |frame - reference| ([T] float)."""
    diff = frames.astype(np.float32) - ref.astype(np.float32)
    smooth = np.stack([cv2.blur(d, (3, 3)) for d in diff])
    return np.percentile(np.abs(smooth).max(-1).reshape(len(frames), -1), 99, axis=1)


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Probability that a positive outscores a negative (ties count half), by direct comparison."""
    pos, neg = scores[labels], scores[~labels]
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return wins / (len(pos) * len(neg))


def probe_features(frames: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """|frame - ref| averaged over channels, area-downsampled to 8x8, normalised to sum 1."""
    diff = np.abs(frames.astype(np.float32) - ref.astype(np.float32)).mean(-1)
    small = np.stack([cv2.resize(d, (8, 8), interpolation=cv2.INTER_AREA) for d in diff])
    small = small.reshape(len(frames), -1)
    return small / np.maximum(small.sum(1, keepdims=True), 1e-6)


def probe_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, lam: float) -> float:
    """Held-out R^2 of a ridge-regression probe, 4 folds that keep each trial in one fold."""
    pred = np.empty_like(y)
    for fold in range(4):
        test = groups % 4 == fold
        mu, sd = x[~test].mean(0), x[~test].std(0) + 1e-9
        z = np.c_[(x - mu) / sd, np.ones(len(x))]
        a = z[~test]
        w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ y[~test])
        pred[test] = z[test] @ w
    return 1.0 - ((y - pred) ** 2).sum() / ((y - y.mean()) ** 2).sum()


@pytest.fixture(scope="module")
def mixed_trials():
    """Eight default-parameter trials: screws and balls, all four push directions."""
    plan = synth.trial_plan("mixed", 8, seed=3)
    return [
        synth.generate_trial(i, *p, seed=3, size=SIZE, frames=FRAMES) for i, p in enumerate(plan)
    ]


def test_contact_is_detectable_from_the_tactile_difference(mixed_trials):
    scores = np.concatenate([tactile_score(t["tactile"], t["tactile_ref"]) for t in mixed_trials])
    labels = np.concatenate([t["state"]["contact"] > 0 for t in mixed_trials])
    assert 0.2 < labels.mean() < 0.9  # both classes are well represented
    assert auc(scores, labels) > 0.95


def test_lateral_offset_is_in_touch_not_in_vision_on_x_pushes():
    kinds = ("ball_small", "ball_medium", "ball_large")
    trials = [
        synth.generate_trial(i, kinds[i % 3], "x", (-1) ** i, 5, SIZE, 16, overrides=CLOSE)
        for i in range(12)
    ]
    x_t, x_v, y, groups = [], [], [], []
    for i, t in enumerate(trials):
        c = t["state"]["contact"] > 0
        x_t.append(probe_features(t["tactile"][c], t["tactile_ref"]))
        x_v.append(probe_features(t["vision"][c], t["vision"][0]))
        y.append(t["state"]["contact_u_mm"][c])
        groups.append(np.full(c.sum(), i))
    x_t, x_v, y, groups = map(np.concatenate, (x_t, x_v, y, groups))
    assert y.std() > 2.0  # offsets really vary (mm)
    assert probe_r2(x_t, y, groups, lam=0.1) > 0.8
    for lam in (0.1, 1.0, 10.0):  # no regularisation lets vision find it
        assert probe_r2(x_v, y, groups, lam) < 0.3


def object_pixels(params, kin, k) -> int:
    """Pixels that change when the object is removed from frame k (independent of the ID buffer)."""
    camera = synth.vision.make_camera(params["camera"], SIZE)
    rays = camera.rays()
    light = synth.vision.light_direction(params["camera"])
    static = synth.vision.static_scene(camera, rays, params, light)
    images = []
    for with_object in (True, False):
        prims = synth.vision.scene_prims(params, kin, k, with_object)
        color, _ = synth.vision.render_frame(camera, rays, static, prims, params, kin, k, light)
        images.append(color)
    return int(np.count_nonzero(np.abs(images[0] - images[1]).max(-1) > 1e-4))


def test_object_is_hidden_behind_the_finger_on_plus_y_pushes():
    hidden, seen = [], []
    for i in range(6):
        kind = ("screw", "ball_medium")[i % 2]
        for direction, out in ((1, hidden), (-1, seen)):
            params, sim, kin, _ = synth.simulate_trial(
                i, kind, "y", direction, 7, FRAMES, 20.0, CLOSE
            )
            frames = np.flatnonzero(sim["contact"])[::4]
            out.extend(object_pixels(params, kin, k) for k in frames)
            trial = synth.generate_trial(i, kind, "y", direction, 7, SIZE, FRAMES, overrides=CLOSE)
            visible = trial["state"]["visible_frac"][sim["contact"]]
            if direction > 0:
                assert np.mean(visible < 0.2) >= 0.4
            else:
                assert np.mean(visible > 0.8) >= 0.8
    # Seen from the images: removing the object changes far fewer pixels behind the finger.
    assert np.median(hidden) < 0.2 * np.median(seen)


def finger_speed(actions: np.ndarray, fps: float) -> np.ndarray:
    """[T-1] horizontal TCP speed from consecutive positions in the actions."""
    return np.linalg.norm(np.diff(actions[:, :2], axis=0), axis=1) * fps


def test_finger_speed_changes_after_the_context_window():
    changed, with_event = 0, 0
    for i in range(100):
        axis, direction = synth.physics.DIRECTIONS[i % 4]
        params, sim, kin, _ = synth.simulate_trial(i, "screw", axis, direction, 11)
        speed = finger_speed(kin["actions"], 20.0)
        late = speed[synth.physics.FIRST_CHANGE_FRAME :]
        reference = speed[synth.physics.FIRST_CHANGE_FRAME - 1]
        changed += np.abs(late - reference).max() > 0.2 * max(reference, 0.01)
        change = params["motion"]["change"]
        if change is not None:
            with_event += 1
            assert change["frame"] >= synth.physics.FIRST_CHANGE_FRAME
            before = speed[change["frame"] - 2]  # the step that ends a frame before the change
            after = speed[change["frame"] + 1 :]
            if change["kind"] != "speed_up" and before > 0.01:
                assert after.min() < 0.9 * before  # slowed, stopped or paused
    assert changed >= 50
    assert 30 <= with_event <= 70


def test_balls_separate_from_the_finger():
    separated = 0
    example = None
    for i in range(60):
        kind = ("ball_small", "ball_medium", "ball_large")[i % 3]
        axis, direction = synth.physics.DIRECTIONS[i % 4]
        _, sim, _, _ = synth.simulate_trial(i, kind, axis, direction, 13)
        c = sim["contact"]
        lost = np.flatnonzero(c[:-1] & ~c[1:])
        if len(lost):
            separated += 1
            if example is None and lost[0] + 4 < len(c) and not c[lost[0] + 1 : lost[0] + 4].any():
                example = (i, kind, axis, direction, lost[0] + 1)
    assert separated >= 18  # at least 30 % of ball trials
    assert example is not None
    i, kind, axis, direction, free = example
    trial = synth.generate_trial(i, kind, axis, direction, 13, SIZE, 40)
    score = tactile_score(trial["tactile"], trial["tactile_ref"])
    contact = trial["state"]["contact"] > 0
    # After separation the tactile image is back at its no-contact level ...
    assert score[free : free + 3].max() < np.percentile(score[contact], 10)
    # ... while the ball still rolls on (it moved after losing the finger).
    moved = np.hypot(
        *(trial["state"][c][free + 2] - trial["state"][c][free] for c in ("obj_x", "obj_y"))
    )
    assert moved > 1e-3


# The object's share of the frame that docs/data-format.md section 5.1 states, per scene and kind
# (fraction of the frame's area the object covers in frame 0, the finger aside).
STATED_SHARE = {
    ("push", "screw"): (0.007, 0.05),
    ("push", "ball"): (0.03, 0.18),
    ("roll_out", "ball"): (0.015, 0.09),
    ("approach", "screw"): (0.005, 0.04),
    ("approach", "ball"): (0.025, 0.14),
}


def object_share(params, kin, size) -> float:
    """Share of the frame's area covered by the object at frame 0, from the renderer's ID buffer
    of the object alone at its internal size, area-downsampled to `size`."""
    camera = synth.vision.make_camera(params["camera"], size)
    rays = camera.rays()
    static = synth.vision.static_scene(
        camera, rays, params, synth.vision.light_direction(params["camera"])
    )
    prims = [
        p for p in synth.vision.scene_prims(params, kin, 0) if p.name in ("ball", "shaft", "head")
    ]
    covered = (synth.vision.id_buffer(camera, rays, static, prims)[1] >= 0).astype(np.float32)
    return float(cv2.resize(covered, (size, size), interpolation=cv2.INTER_AREA).mean())


@pytest.mark.parametrize("size", [32, 64, 256])
def test_the_camera_framing_puts_the_object_at_the_stated_share_of_the_frame(size):
    for objects in ("mixed", "roll_out", "approach"):
        variant = synth.VARIANT_OF.get(objects, "push")
        for i, plan in enumerate(synth.trial_plan(objects, 4, seed=21)):
            params, _, kin, _ = synth.simulate_trial(i, *plan, seed=21, variant=variant)
            kind = "screw" if plan[0] == "screw" else "ball"
            lo, hi = STATED_SHARE[variant, kind]
            assert lo <= object_share(params, kin, size) <= hi, (objects, i, plan)


def test_the_interaction_framing_zooms_in_on_the_wide_view():
    for i, plan in enumerate(synth.trial_plan("mixed", 8, seed=22)):
        shares = {}
        for framing in ("interaction", "wide"):
            params, _, kin, _ = synth.simulate_trial(i, *plan, 22, framing=framing)
            shares[framing] = object_share(params, kin, SIZE)
        assert shares["interaction"] > 3 * shares["wide"], plan  # ~x2.5 linear, ~x6 in area


def numeric_leaves(tree, prefix="") -> dict:
    """Every number of a nested params dict, by its dotted path (lists indexed)."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree)
    out = {}
    for key, value in items:
        path = f"{prefix}{key}"
        if isinstance(value, dict | list):
            out.update(numeric_leaves(value, path + "."))
        elif isinstance(value, int | float) and not isinstance(value, bool):
            out[path] = float(value)
    return out


def test_roll_out_hides_a_roll_from_everything_vision_and_action_show():
    draws = []
    for i in range(400):
        rng = np.random.default_rng([31, i])
        kind = ("ball_small", "ball_medium", "ball_large")[i % 3]
        draws.append(
            numeric_leaves(synth.physics.sample_params(rng, kind, "x", 1, 40, variant="roll_out"))
        )
    names = sorted(set.intersection(*(set(d) for d in draws)))
    table = np.array([[d[n] for n in names] for d in draws])
    a_roll = table[:, names.index("object.a_roll")]
    lo, hi = synth.physics.ROLL_OUT_A_ROLL
    assert a_roll.min() >= lo and a_roll.max() <= hi and a_roll.max() / a_roll.min() > 10
    for j, name in enumerate(names):
        if name == "object.a_roll" or table[:, j].std() == 0:
            continue
        r = np.corrcoef(a_roll, table[:, j])[0, 1]
        assert abs(r) < 0.2, (name, r)  # 400 draws: |r| of independent values < 0.13 at 99 %


def test_roll_out_balls_separate_after_the_push_and_roll_by_their_a_roll():
    lo, hi = synth.physics.ROLL_OUT_A_ROLL
    for i in range(6):
        kind = ("ball_small", "ball_medium", "ball_large")[i % 3]
        rolled = []
        for a_roll in (lo, hi):
            params, sim, kin, _ = synth.simulate_trial(
                i, kind, "x", 1, 33, variant="roll_out", overrides={"object": {"a_roll": a_roll}}
            )
            c = sim["contact"]
            lost = np.flatnonzero(c[:-1] & ~c[1:])
            assert len(lost) == 1 and c[: lost[0] + 1].sum() >= 2  # pushed, then free for good
            assert lost[0] + 1 >= params["motion"]["change"]["frame"]  # when the finger stops
            rolled.append(kin["centre"][-1, 0] - kin["centre"][lost[0] + 1, 0])
        assert rolled[0] > rolled[1] + 0.01  # the hidden deceleration sets the roll-out (m)


def test_a_pushed_balls_depth_follows_its_scenes_law_of_a_roll():
    # At constant speed the finger holds the ball at its rest indentation: the median over the
    # frames in contact (the acceleration frame and the release aside).
    laws = {
        "roll_out": lambda a: 0.25 + 0.3 * np.log(a / 0.02),  # version 4: log, as a_roll's prior
        "push": lambda a: 0.25 + 1.2 * a,  # the push scenes keep version 3's linear law
    }
    for variant, law in laws.items():
        for a_roll in (0.02, 0.126, 0.5):
            override = {"object": {"a_roll": a_roll}}
            _, sim, _, _ = synth.simulate_trial(
                1, "ball_medium", "x", 1, 40, variant=variant, overrides=override
            )
            depth_mm = np.median(sim["pen"][sim["contact"]])
            assert abs(depth_mm - law(a_roll)) < 1e-3, (variant, a_roll, depth_mm)


def test_render_trial_reproduces_generate_trial_and_renders_noise_free_without_streams():
    # With the trial's own streams render_trial is generate_trial's renderer; without them no
    # pixel noise (vision = generate_trial with the camera's noise 0) and no LED flicker (the
    # reference frame = the bare background, blurred and rounded as synth.tactile.finish does).
    trial = synth.generate_trial(1, "ball_small", "x", 1, 4, SIZE, 8, variant="roll_out")
    params, sim, kin, rngs = synth.simulate_trial(1, "ball_small", "x", 1, 4, 8, variant="roll_out")
    again = synth.render_trial(params, sim, kin, SIZE, rngs)
    for key in ("vision", "tactile", "tactile_ref"):
        np.testing.assert_array_equal(again[key], trial[key])
    np.testing.assert_array_equal(again["visible"], trial["state"]["visible_frac"])
    clean = synth.render_trial(params, sim, kin, SIZE)
    quiet = synth.generate_trial(
        1,
        "ball_small",
        "x",
        1,
        4,
        SIZE,
        8,
        overrides={"camera": {"noise": 0.0}},
        variant="roll_out",
    )
    np.testing.assert_array_equal(clean["vision"], quiet["vision"])
    assert not np.array_equal(clean["vision"], trial["vision"])
    bg = synth.tactile.background(SIZE, params["tactile"])
    sigma = synth.tactile.SENSOR_BLUR_PX_256 * SIZE / 256
    blurred = cv2.GaussianBlur(bg, (0, 0), sigma) if sigma >= 0.3 else bg
    np.testing.assert_array_equal(
        clean["tactile_ref"], np.clip(blurred + 0.5, 0, 255).astype(np.uint8)
    )


def test_merge_replaces_a_none_base_with_the_override_dict():
    change = {"frame": 9, "kind": "stop", "factor": 0.0, "rate": 3.0, "pause_frames": 0}
    assert synth.merge({"a": None, "b": 1}, {"a": {"c": 2}}) == {"a": {"c": 2}, "b": 1}
    params, *_ = synth.simulate_trial(
        0, "screw", "x", 1, 4, 20, overrides={"motion": {"change": change}}, variant="approach"
    )
    assert params["motion"]["change"] == change  # the approach scene has no speed change
