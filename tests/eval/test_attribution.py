"""Attribution: a model blind to its condition shows no difference when the condition is removed;
one that sees it does; per-trial aggregation against a direct loop."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtjax import config, model
from vtjax.eval import ablations, attribution, scores

VARIANTS = ("model", "condition_zeroed", "condition_shuffled", "condition_other_trial")


def tiny_config():
    return config.from_dict(
        {
            "data": {"image_size": 16, "seq_len": 5},
            "model": {"width": 0.125, "num_kernels": 2, "target": "vision", "condition": "tactile"},
            "train": {"context_frames": 2},
            "eval": {"context_frames": 1},
        }
    )


def batch(seed=0, b=2, t=5, size=16):
    rng = np.random.default_rng(seed)
    return {
        "vision": jnp.asarray(rng.random((b, t, size, size, 3)), jnp.float32),
        "tactile": jnp.asarray(rng.random((b, t, size, size, 3)), jnp.float32),
        "action": jnp.asarray(rng.standard_normal((b, t, 6)), jnp.float32),
    }


def scores_of(params, cfg, data):
    other = jnp.asarray(np.random.default_rng(9).random(data["tactile"].shape), jnp.float32)
    batch = {**data, ablations.OTHER_CONDITION: other}
    by_ablation, _ = scores.batch_scores(
        params, batch, jax.random.key(1), config=cfg, context_frames=1, ablations=VARIANTS
    )
    return by_ablation


def test_a_model_blind_to_its_condition_shows_no_difference():
    cfg = tiny_config()
    params = model.init_params(cfg, jax.random.key(0))
    assert "condition_encoder" in params
    blind = {
        **params,
        "condition_encoder": jax.tree.map(jnp.zeros_like, params["condition_encoder"]),
    }
    scores = scores_of(blind, cfg, batch())
    for variant in VARIANTS[1:]:
        for name in ("mae", "ssim", "mae_moving"):
            np.testing.assert_array_equal(scores[variant][name], scores["model"][name])


def test_a_model_that_sees_its_condition_shows_a_difference():
    cfg = tiny_config()
    params = model.init_params(cfg, jax.random.key(0))
    scores = scores_of(params, cfg, batch())
    for variant in VARIANTS[1:]:
        gap = np.abs(np.asarray(scores[variant]["mae"]) - np.asarray(scores["model"]["mae"]))
        assert gap.max() > 1e-6, variant


def test_applicable_variants():
    cfg = tiny_config()
    assert ablations.applicable(cfg) == ablations.ABLATIONS
    none = config.replace(cfg, model={"condition": "none", "use_action": False})
    assert ablations.applicable(none) == ("model", "copy_last_frame")


def test_permute_time_permutes_each_sample():
    x = jnp.arange(2 * 6 * 3, dtype=jnp.float32).reshape(2, 6, 3, 1, 1)
    y = np.asarray(ablations.permute_time(x, jax.random.key(0)))
    for b in range(2):
        rows = sorted(tuple(r.ravel()) for r in y[b])
        assert rows == sorted(tuple(r.ravel()) for r in np.asarray(x[b]))


def test_per_trial_sums_equal_a_direct_loop():
    rng = np.random.default_rng(2)
    trial = np.array([0, 0, 1, 2, 2, 2])
    weights = np.array([1, 1, 1, 1, 1, 0], np.float32)  # the last window is padding
    mae = rng.random((6, 3))
    present = (rng.random((6, 3)) > 0.3).astype(np.float32)
    present[2] = 0.0  # trial 1 has no moving pixel at all
    sums = scores.WeightedSums(groups=3)
    sums.add({"model": {"mae": mae, "mae_moving": mae, "mae_moving_n": present}}, weights, trial)
    out = attribution.per_trial(sums)["model"]
    for t in range(3):
        rows = [i for i in range(6) if trial[i] == t and weights[i] > 0]
        per_step = [np.mean([mae[i, k] for i in rows]) for k in range(3)]
        assert out["mae"]["per_trial_step"][t] == pytest.approx(per_step)
        assert out["mae"]["per_trial"][t] == pytest.approx(np.mean(per_step))
        moving = []
        for k in range(3):
            got = [mae[i, k] for i in rows if present[i, k] > 0]
            want = np.mean(got) if got else None
            assert out["mae_moving"]["per_trial_step"][t][k] == pytest.approx(want)
            if got:
                moving.append(want)
        assert out["mae_moving"]["per_trial"][t] == (
            pytest.approx(np.mean(moving)) if moving else None
        )


def test_another_trials_touch_comes_with_its_own_reference_for_the_imprint():
    """With `model.condition_imprint` the imprint is read against the no-contact reference, and
    another trial's tactile frames are read against that trial's reference: handed the window's
    own frames and reference as "another trial's", condition_other_trial equals the model;
    with the frames and a different reference it does not. `other_trial_condition` takes both
    from trial (i + 1) mod N."""
    cfg = config.replace(tiny_config(), model={"condition_imprint": True})
    params = model.init_params(cfg, jax.random.key(0))
    data = batch(3)
    reference = jnp.asarray(np.random.default_rng(4).random((2, 16, 16, 3)), jnp.float32)
    data["tactile_ref"] = reference
    for other_reference, same in ((reference, True), (1.0 - reference, False)):
        window = {
            **data,
            ablations.OTHER_CONDITION: data["tactile"],
            ablations.OTHER_REFERENCE: other_reference,
        }
        by_ablation, _ = scores.batch_scores(
            params,
            window,
            jax.random.key(1),
            config=cfg,
            context_frames=1,
            ablations=("model", "condition_other_trial"),
        )
        gap = np.abs(
            np.asarray(by_ablation["condition_other_trial"]["mae"])
            - np.asarray(by_ablation["model"]["mae"])
        ).max()
        assert (gap == 0) if same else (gap > 1e-6)
    rng = np.random.default_rng(5)
    trials = [
        types.SimpleNamespace(
            tactile=rng.integers(0, 256, (7, 16, 16, 3), np.uint8),
            tactile_ref=rng.integers(0, 256, (16, 16, 3), np.uint8),
        )
        for _ in range(3)
    ]
    picked = {"trial": np.array([0, 2]), "start": np.array([1, 2])}
    other = ablations.other_trial_condition(trials, cfg, picked)
    for row, (i, start) in enumerate(((1, 1), (0, 2))):
        np.testing.assert_array_equal(
            other[ablations.OTHER_CONDITION][row] * 255, trials[i].tactile[start : start + 5]
        )
        np.testing.assert_array_equal(
            other[ablations.OTHER_REFERENCE][row] * 255, trials[i].tactile_ref
        )
    without = ablations.other_trial_condition(trials, tiny_config(), picked)
    assert ablations.OTHER_REFERENCE not in without
