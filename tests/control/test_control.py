"""Visual-foresight control (vtjax.control): the world, the planner, its costs, the CLI."""

from __future__ import annotations

import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtjax import config as config_lib
from vtjax.control import benchmark, cem, costs, foresight
from vtjax.control import planners as planners_lib
from vtjax.control import world as world_lib
from vtjax.control.__main__ import main
from vtjax.data import synth
from vtjax.data.format import read_dataset_meta, read_trial
from vtjax.data.synth import physics
from vtjax.model import multistep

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


# --------------------------------------------------------------------------------------------
# The planner


def test_cem_finds_the_minimum_of_a_quadratic():
    target = np.array([[0.3, -0.7], [0.1, 0.5], [-0.4, 0.0]])
    weights = np.array([1.0, 4.0])

    def score(plans):
        values = (((plans - target) ** 2) * weights).sum(axis=(1, 2))
        return values, int(np.argmin(values)), None

    settings = cem.Settings(horizon=3, candidates=64, iterations=12, elites=8, min_std=0.001)
    result = cem.optimise(score, np.zeros((3, 2)), settings, 1.0, np.random.default_rng(0))
    np.testing.assert_allclose(result.plan, target, atol=0.03)
    again = cem.optimise(score, np.zeros((3, 2)), settings, 1.0, np.random.default_rng(0))
    np.testing.assert_array_equal(again.plan, result.plan)  # seeded: the same search


def one_hot_kernel(k: int, dy: int, dx: int) -> np.ndarray:
    kernel = np.zeros((1, k, k, 1), np.float32)
    kernel[0, k // 2 + dy, k // 2 + dx, 0] = 1.0
    return kernel


def test_the_designated_pixel_follows_a_one_hot_kernel_by_exactly_one_step():
    prob = np.zeros((1, 8, 8), np.float32)
    prob[0, 4, 3] = 1.0
    # A cross-correlation tap at (+1 row, +2 cols) pulls each pixel's value from below right:
    # the content, and so the designated pixel, moves one row up and two columns left.
    masks = np.zeros((1, 8, 8, 2), np.float32)
    masks[..., 1] = 1.0  # everything from the transformed frame
    moved = np.asarray(costs.propagate_pixel(prob, one_hot_kernel(5, 1, 2), masks))
    expected = np.zeros((1, 8, 8), np.float32)
    expected[0, 3, 1] = 1.0
    np.testing.assert_array_equal(moved, expected)


def test_a_half_mask_splits_the_designated_pixel_in_two():
    prob = np.zeros((1, 8, 8), np.float32)
    prob[0, 4, 4] = 1.0
    masks = np.full((1, 8, 8, 2), 0.5, np.float32)  # half background (stays), half kernel
    moved = np.asarray(costs.propagate_pixel(prob, one_hot_kernel(3, 0, -1), masks))
    assert moved[0, 4, 4] == 0.5 and moved[0, 4, 5] == 0.5
    assert moved.sum() == 1.0
    # Its expected distance to a goal two columns right of the start: 0.5 * 2 + 0.5 * 1.
    assert float(costs.expected_distance(jnp.asarray(moved[0]), jnp.array([4.0, 6.0]))) == 1.5


def test_the_path_cost_weights_the_last_step_and_charges_its_motion():
    # Built by hand: the designated pixel starts at (4, 2), moves one column right, then half
    # of it one column further (a half mask). Goal (4, 6): distances 3, then 0.5 * 3 + 0.5 * 2;
    # expected columns 2, 3, 3.5, so the last step moves it 0.5 pixels.
    start = np.zeros((8, 8), np.float32)
    start[4, 2] = 1.0
    kernel = one_hot_kernel(3, 0, -1)
    whole = np.zeros((1, 8, 8, 2), np.float32)
    whole[..., 1] = 1.0
    half = np.full((1, 8, 8, 2), 0.5, np.float32)
    first = costs.propagate_pixel(jnp.asarray(start)[None], kernel, whole)
    second = costs.propagate_pixel(first, kernel, half)
    probs = jnp.concatenate([first, second])  # [H = 2, 8, 8]
    goal = jnp.array([4.0, 6.0])
    distance = costs.expected_distance(probs, goal)
    position = costs.expected_position(jnp.concatenate([jnp.asarray(start)[None], probs]))
    np.testing.assert_allclose(distance, [3.0, 2.5], atol=1e-6)
    np.testing.assert_allclose(position, [[4.0, 2.0], [4.0, 3.0], [4.0, 3.5]], atol=1e-6)
    # final_weight 3: (3 + 3 * 2.5) / 4; stop_weight 2: plus 2 * 0.5. The defaults: the mean.
    assert float(costs.path_cost(distance, position, 3.0, 2.0)) == pytest.approx(3.625)
    assert float(costs.path_cost(distance, position, 1.0, 0.0)) == pytest.approx(2.75)
    # The true-world planner's numpy path, [K = 2] candidates: the second one stands still.
    still = np.array([[4.0, 2.0]] * 3)
    numpy_cost = costs.path_cost(
        np.array([[3.0, 2.5], [4.0, 4.0]]),
        np.stack([np.asarray(position, np.float64), still]),
        3.0,
        2.0,
    )
    np.testing.assert_allclose(numpy_cost, [3.625, 4.0])


def test_the_pixel_distribution_is_bilinear_around_its_position():
    prob = costs.pixel_distribution([2.25, 5.5], 8)
    assert prob[2, 5] == pytest.approx(0.75 * 0.5) and prob[3, 6] == pytest.approx(0.25 * 0.5)
    assert prob.sum() == pytest.approx(1.0)


def test_the_prior_penalises_large_and_jerky_plans_by_its_formula():
    plans = np.array([[[1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0]]])
    prior = costs.prior_cost(plans, np.zeros(2), 2.0, magnitude=1.0, smoothness=1.0)
    # steps of 0.5 max_step: magnitude 0.25; changes (0.5, 0) then (0, 0) or (-1, 0).
    np.testing.assert_allclose(prior, [0.25 + 0.125, 0.25 + (0.25 + 1.0) / 2])


def untrained_run(folder: pathlib.Path, **model) -> pathlib.Path:
    """A run directory holding a fresh, untrained 1/8-width 32-px checkpoint (quickstart's
    data settings: screws, displacement actions)."""
    values = {"data.image_size": 32, "model.width": 0.125, "train.context_frames": 2}
    values.update({f"model.{k}": v for k, v in model.items()})
    config = config_lib.load(
        pathlib.Path(__file__).resolve().parents[2] / "configs" / "quickstart.json",
        [f"{k}={json.dumps(v)}" for k, v in values.items()],
    )
    return foresight.write_untrained_run(folder, config)


@pytest.fixture(scope="module")
def model_run(tmp_path_factory):
    # Concatenation fusion and two kernels: the smallest model that still has every part the
    # planner reads (touch encoder, action input, CDNA kernels and masks), quick to compile.
    folder = tmp_path_factory.mktemp("control-run") / "run"
    return untrained_run(folder, condition="tactile", fusion="concat", num_kernels=2)


# The shapes of every jitted scoring in this file (one compilation): K candidates, H steps.
K, H = 6, 3


def test_the_vmapped_score_equals_a_loop_over_candidates(model_run):
    model = foresight.open_model(model_run)
    world = world_lib.PushWorld("screw", size=SIZE, frames=40, noise=False)
    first = world.reset(0, 0)
    second, _, _ = world.step(world_lib.push_displacement(world, 3.0))
    context = foresight.as_context([first, second])
    plans = np.random.default_rng(0).uniform(-0.007, 0.007, size=(K, H, 2)).astype(np.float32)
    start = costs.pixel_distribution([15.3, 12.8], SIZE)
    goal = np.array([15.0, 20.0], np.float32)
    target = {"prob": start, "goal": goal, "goal_image": np.zeros((SIZE, SIZE, 3), np.float32)}
    weights = {
        "final": np.float32(3.0),
        "stop": np.float32(2.0),
        "previous": np.zeros(2, np.float32),
        "max_step": np.float32(0.0075),
        "magnitude": np.float32(0.0),
        "smoothness": np.float32(0.0),
    }
    stats = model.stats
    values, best, predictions, probs = foresight.jit_score(
        model.params,
        model.config,
        stats.form,
        "pixel",
        stats.mean,
        stats.std,
        context,
        plans,
        target,
        weights,
    )
    assert int(best) == int(np.argmin(values))
    # Direct: the best candidate's window built by hand (displacements / the stats' std of 1e-3, the
    # last tactile frame held) and rolled out alone, op by op; the pixel carried by an explicit
    # loop over the kernel taps.
    c = model.context_frames
    for i in (int(best),):
        steps = np.concatenate([plans[i], np.zeros((H, 4), np.float32)], axis=1)
        poses = np.concatenate([context["pose"], context["pose"][-1] + np.cumsum(steps, 0)])
        features = np.concatenate([np.zeros((1, 6)), np.diff(poses, axis=0)]) / 1e-3
        held = np.repeat(context["tactile"][-1:], H, axis=0)
        batch = {
            "vision": np.concatenate([context["vision"], np.zeros((H, SIZE, SIZE, 3))])[None],
            "tactile": np.concatenate([context["tactile"], held])[None],
            "action": features[None].astype(np.float32),
        }
        with jax.disable_jit():
            frames, aux = multistep.rollout(
                model.params, model.config, batch, context_frames=c, return_aux=True
            )
        prob, distances = start.astype(np.float64), []
        rows, cols = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
        positions = [np.array([15.3, 12.8])]
        for t in range(c - 1, c - 1 + H):
            kernels, masks = np.asarray(aux["kernels"][0, t]), np.asarray(aux["masks"][0, t])
            k = kernels.shape[0]
            padded = np.pad(prob, k // 2)
            moved = masks[..., 0] * prob
            for n in range(kernels.shape[-1]):
                taps = [
                    kernels[dy, dx, n] * padded[dy : dy + SIZE, dx : dx + SIZE]
                    for dy in range(k)
                    for dx in range(k)
                ]
                moved = moved + masks[..., n + 1] * sum(taps)
            prob = moved
            distances.append((prob * np.hypot(rows - goal[0], cols - goal[1])).sum() / prob.sum())
            positions.append(np.array([(prob * rows).sum(), (prob * cols).sum()]) / prob.sum())
        # The path cost: the last distance weighted 3, plus 2 x the last step's motion.
        weighted = (sum(distances[:-1]) + 3.0 * distances[-1]) / (H - 1 + 3.0)
        stop = 2.0 * np.hypot(*(positions[-1] - positions[-2]))
        assert float(values[i]) == pytest.approx(weighted + stop, rel=1e-4)
        np.testing.assert_allclose(predictions, frames[0, c - 1 :], atol=1e-5)
        np.testing.assert_allclose(probs[-1], prob, atol=1e-5)


def test_a_model_reading_the_imprint_plans_against_the_worlds_reference(tmp_path):
    """With `model.condition_imprint` the planner's window carries the world's no-contact
    tactile frame: `plan_rollout` equals the rollout of that window built by hand, and
    another reference changes the prediction."""
    run = untrained_run(
        tmp_path / "run",
        condition="tactile",
        condition_imprint=True,
        fusion="concat",
        num_kernels=2,
    )
    model = foresight.open_model(run)
    world = world_lib.PushWorld("ball", size=SIZE, frames=40, noise=False)
    first = world.reset(0, 0)
    second, _, _ = world.step(world_lib.push_displacement(world, 3.0))
    context = foresight.as_context([first, second], world.tactile_ref)
    np.testing.assert_allclose(context["tactile_ref"] * 255, world.tactile_ref, atol=1e-4)
    plan = np.full((H, 2), 0.002, np.float32)
    stats, c = model.stats, model.context_frames
    with jax.disable_jit():
        got = [
            foresight.plan_rollout(
                model.params,
                model.config,
                stats.form,
                stats.mean,
                stats.std,
                {**context, "tactile_ref": reference},
                plan,
            )[0]
            for reference in (context["tactile_ref"], 1.0 - context["tactile_ref"])
        ]
        steps = np.concatenate([plan, np.zeros((H, 4), np.float32)], axis=1)
        poses = np.concatenate([context["pose"], context["pose"][-1] + np.cumsum(steps, 0)])
        features = (np.concatenate([np.zeros((1, 6)), np.diff(poses, axis=0)]) - stats.mean) / (
            stats.std
        )
        batch = {
            "vision": np.concatenate([context["vision"], np.zeros((H, SIZE, SIZE, 3))])[None],
            "tactile": np.concatenate(
                [context["tactile"], np.repeat(context["tactile"][-1:], H, axis=0)]
            )[None],
            "action": features[None].astype(np.float32),
            "tactile_ref": context["tactile_ref"][None],
        }
        want = multistep.rollout(model.params, model.config, batch, context_frames=c)
    np.testing.assert_allclose(got[0], want[0, c - 1 :], atol=1e-5)
    assert float(np.abs(got[0] - got[1]).max()) > 1e-6


def test_cem_with_the_true_world_beats_random_actions():
    # Screws stop within millimetres once released, so a 15 mm goal is reachable in 6 frames.
    task = benchmark.Task("screw", SIZE, steps=6, goal_mm=15.0, seed=0)
    settings = cem.Settings(horizon=5, candidates=16, iterations=2, elites=4)
    planners = {
        "random": planners_lib.Random(0),
        "cem_true_world": planners_lib.TrueWorldCEM(settings, 0),
    }
    results, _ = benchmark.benchmark(planners, task, episodes=2, gifs=0, progress=False)
    final = {name: np.mean([e["distance_mm"][-1] for e in eps]) for name, eps in results.items()}
    starts = [e["distance_mm"][0] for e in results["random"]]
    np.testing.assert_allclose(starts, 15.0, atol=0.5)
    assert final["cem_true_world"] < 0.3 * final["random"], final


# --------------------------------------------------------------------------------------------
# The command line


def test_the_benchmark_cli_writes_its_report_and_compiles_once(model_run, tmp_path):
    before = foresight.jit_score._cache_size()
    out = tmp_path / "bench"
    argv = [
        "eval",
        "--workdir",
        str(model_run),
        "--episodes",
        "2",
        "--steps",
        "2",
        "--planners",
        "random,scripted,cem",
        "--candidates",
        "6",
        "--horizon",
        "3",
        "--iterations",
        "2",
        "--elites",
        "2",
        "--final-weight",
        "2",
        "--stop-weight",
        "0.5",
        "--gifs",
        "1",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    # Two episodes of two planning steps: one compilation at most (none when an earlier test
    # of this file compiled the same shapes).
    assert foresight.jit_score._cache_size() - before <= 1
    summary = json.loads((out / "summary.json").read_text())
    name = "cem_quickstart"
    assert set(summary) == {"random", "scripted", name}
    row = summary[name]
    assert row["episodes"] == 2
    assert row["goal_distance_mm"]["low"] <= row["goal_distance_mm"]["mean"]
    assert set(row["success_rate"]) == {"mean", "low", "high"}
    settings = json.loads((out / "run.json").read_text())["settings"]
    assert (settings["final_weight"], settings["stop_weight"]) == (2.0, 0.5)
    episodes = json.loads((out / "episodes.json").read_text())
    final = [e["distance_mm"][-1] for e in episodes[name]]
    assert row["goal_distance_mm"]["mean"] == pytest.approx(np.mean(final))
    for file in (
        "table.md",
        "distance.png",
        "comparisons.json",
        "run.json",
        f"{name}_episode0.gif",
    ):
        assert (out / file).is_file(), file


def test_bad_input_is_one_error_line_and_exit_2(model_run, tmp_path, capsys):
    # The run's config.json is read before its checkpoint: a copy whose config says it has no
    # action input is refused before anything is restored.
    no_action = tmp_path / "no-action"
    shutil.copytree(model_run, no_action)
    saved = json.loads((no_action / "config.json").read_text())
    saved["model"]["use_action"] = False
    (no_action / "config.json").write_text(json.dumps(saved))
    cases = {
        "no such folder": ["--workdir", str(tmp_path / "missing")],
        "model.use_action is false": ["--workdir", str(no_action)],
        "outside the workspace": ["--planners", "random", "--goal-mm", "500"],
        "must not be negative": ["--planners", "random", "--stop-weight", "-1"],
    }
    for expected, args in cases.items():
        code = main(["eval", "--episodes", "1", "--out", str(tmp_path / "out"), *args])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, expected
        assert len(err) == 1 and err[0].startswith("error: ") and expected in err[0], err
    assert not (tmp_path / "out").exists()
    inside = main(["eval", "--workdir", str(no_action), "--out", str(no_action / "bench")])
    assert inside == 2 and "inside the run" in capsys.readouterr().err
