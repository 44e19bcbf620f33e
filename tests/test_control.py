"""Visual-foresight control (vtjax.control): the world, the planner, its costs, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vtjax.control import world as world_lib
from vtjax.data import synth
from vtjax.data import synth_physics as physics
from vtjax.data.format import read_dataset_meta, read_trial

SIZE = 32


@pytest.fixture(scope="module")
def written_dataset(tmp_path_factory):
    """Three trials written by the generator (one screw, two balls), 12 frames at 32 px."""
    out = tmp_path_factory.mktemp("synth")
    synth.synthesize(out, trials=3, objects="mixed", size=SIZE, frames=12, progress=False)
    return out


def test_the_world_replays_a_written_trial_frame_for_frame(written_dataset):
    meta, problems = read_dataset_meta(written_dataset)
    assert not problems
    for name in ("trial_000", "trial_001", "trial_002"):
        trial_meta = json.loads((written_dataset / name / "meta.json").read_text())
        recorded, problems = read_trial(written_dataset / name, meta, SIZE, min_frames=2)
        assert not problems
        params = trial_meta["params"]
        world = world_lib.PushWorld("mixed", size=SIZE, frames=12)
        kind = params["object"]["kind"] + _size_suffix(params)
        trial = (kind, params["axis"], params["direction"])
        first = world.reset(0, trial_meta["index"], trial)
        assert world.params == params
        np.testing.assert_array_equal(first.vision, recorded.vision[0])
        np.testing.assert_array_equal(first.tactile, recorded.tactile[0])
        state = np.loadtxt(written_dataset / name / "state.csv", delimiter=",", skiprows=1)
        path = physics.finger_path(params["motion"], 12, 20.0)
        for k in range(1, 12):
            observation, true_state = world.follow(path[k])
            np.testing.assert_array_equal(observation.vision, recorded.vision[k])
            np.testing.assert_array_equal(observation.tactile, recorded.tactile[k])
            np.testing.assert_allclose(observation.pose, recorded.actions[k], atol=1e-7)
            # state.csv columns: frame, t, finger_speed, obj_x, obj_y, obj_z, obj_yaw, obj_roll,
            # contact, indentation_mm (6 significant digits).
            np.testing.assert_allclose(true_state.object_centre, state[k, 3:6], rtol=1e-5)
            assert true_state.contact == bool(state[k, 8])
            np.testing.assert_allclose(true_state.indentation_mm, state[k, 9], rtol=1e-5, atol=1e-9)


def _size_suffix(params: dict) -> str:
    obj = params["object"]
    return f"_{obj['size']}" if obj["kind"] == "ball" else ""


def test_the_world_clips_commands_to_the_speed_limit_and_the_workspace():
    world = world_lib.PushWorld("ball", size=SIZE, frames=40, noise=False)
    world.reset(1, 0)
    limit = world_lib.MAX_SPEED / world.fps
    _, _, clip = world.step([3 * limit, 0.0])
    assert clip.clipped == ("speed",)
    np.testing.assert_allclose(clip.executed, [limit, 0.0])
    x_hi = world_lib.WORKSPACE[0][1]
    for _ in range(38):
        _, state, clip = world.step([limit, 0.0])
        assert state.finger[0] <= x_hi + 1e-12
    assert "workspace" in clip.clipped
    assert clip.executed[0] < limit


def test_a_straight_push_moves_the_object_and_a_sideways_finger_leaves_it():
    world = world_lib.PushWorld("screw", size=SIZE, frames=30, noise=False)
    pinned = {"object": {"yaw0_deg": 0.0}, "contact": {"gap_mm": 2.0}}
    world.reset(2, 0, ("screw", "x", 1), overrides=pinned)
    start = world.object_centre().copy()
    for _ in range(8):
        _, state, _ = world.step(world_lib.push_displacement(world, 4.0))
    moved = (state.object_centre - start)[0] * 1000.0
    # 32 mm of finger travel minus the 2 mm gap, less the indentation (0.3-1.3 mm).
    assert 28.6 < moved < 29.8
    assert state.contact
    # Back off, step 60 mm sideways (past the screw's end) and push again: nothing moves.
    world.step(world_lib.push_displacement(world, -5.0))
    for _ in range(9):
        world.step(world_lib.push_displacement(world, 0.0, 7.0))
    before = world.object_centre().copy()
    for _ in range(4):
        _, state, _ = world.step(world_lib.push_displacement(world, 6.0))
    assert not state.contact
    np.testing.assert_allclose(state.object_centre[:2], before[:2], atol=1e-3)
