"""Experiment configs: every file loads, the paper's experiments are all there, errors are clear."""

import json
import pathlib

import pytest

import train as train_cli
from vtjax import config as config_lib
from vtjax.config import ConfigError
from vtjax.run import rundir

CONFIGS = pathlib.Path(__file__).resolve().parent.parent / "configs"
# Suites (configs/suites/) are suite files, checked by tests/suite/test_suite.py.
FILES = sorted(p for p in CONFIGS.rglob("*.json") if "suites" not in p.relative_to(CONFIGS).parts)


def load(path: pathlib.Path, *overrides: str) -> config_lib.Config:
    return config_lib.load(path, list(overrides))


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_config_file_loads_and_round_trips(path):
    config = load(path)
    assert config_lib.from_dict(config_lib.to_dict(config)) == config
    hash(config)  # usable as a static jit argument


def experiments() -> dict[str, config_lib.Config]:
    return {
        str(p.relative_to(CONFIGS).with_suffix("")): load(p)
        for p in FILES
        if not p.name.startswith("_")
    }


def test_the_paper_experiments_are_all_present():
    found = experiments()
    cpu = {n: c for n, c in found.items() if not n.startswith("paper/")}
    paper = {n: c for n, c in found.items() if n.startswith("paper/")}
    senses = {
        (c.model.target, c.model.condition != "none", c.model.use_action)
        for c in cpu.values()
        if not c.data.occlude
    }
    # vision and tactile prediction, each with and without the other sense and the action
    assert senses == {(t, s, a) for t in ("vision", "tactile") for s in (0, 1) for a in (0, 1)}
    assert {c.model.fusion for c in cpu.values()} == {"concat", "conv", "convlstm_cbam"}
    assert {c.train.context_frames for c in cpu.values()} == {1, 2, 3, 4, 5}
    occluded = [c for c in cpu.values() if c.data.occlude]
    # the paper drops actions there; the variant with actions comes in both conditions too
    for use_action in (False, True):
        conditions = {c.model.condition for c in occluded if c.model.use_action == use_action}
        assert conditions == {"tactile", "none"}
    assert {c.data.image_size for n, c in cpu.items() if n != "quickstart"} == {64}
    assert {c.data.image_size for c in paper.values()} == {256}
    # every CPU experiment has its paper-scale twin with the same model choices
    for name, config in paper.items():
        twin = cpu[name.removeprefix("paper/")]
        assert config.model == twin.model and config.train == twin.train
    assert "quickstart" in found


def test_file_name_with_or_without_extension():
    assert load(CONFIGS / "quickstart") == load(CONFIGS / "quickstart.json")
    assert config_lib.load("quickstart") == load(CONFIGS / "quickstart.json")


def test_overrides_reach_the_named_fields():
    config = load(
        CONFIGS / "quickstart.json",
        "train.steps=7",
        "train.batch_size=4",
        "train.seed=3",
        "train.checkpoint_every=2",
        "train.eval_every=5",
        "data.root=/some/where",
        "data.image_size=48",
    )
    t, d = config.train, config.data
    assert (t.steps, t.batch_size, t.seed, t.checkpoint_every, t.eval_every) == (7, 4, 3, 2, 5)
    assert (d.root, d.image_size) == ("/some/where", 48)


def test_unknown_key_lists_the_valid_ones():
    with pytest.raises(ConfigError) as err:
        load(CONFIGS / "quickstart.json", "train.stepz=5")
    message = str(err.value)
    assert "train.stepz" in message and "steps" in message and "batch_size" in message


def test_unknown_section_and_bad_override_syntax():
    with pytest.raises(ConfigError, match="unknown section 'optim'.*data, model, train, eval"):
        load(CONFIGS / "quickstart.json", "optim.lr=1")
    with pytest.raises(ConfigError, match="section.key=value"):
        load(CONFIGS / "quickstart.json", "steps=5")


def test_unknown_key_in_a_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"base": str(CONFIGS / "quickstart.json"), "model": {"widht": 1}}))
    with pytest.raises(ConfigError, match=r"model\.widht.*valid keys in 'model'.*width"):
        load(path)


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("train.steps=ten", "train.steps: expected an integer"),
        ("train.steps=1.5", "train.steps: expected an integer"),
        ("data.occlude=1", "data.occlude: expected true or false"),
        ("model.width=wide", "model.width: expected a number"),
        ("data.split_ratio=[1,2]", "data.split_ratio: expected 3 values"),
        ("train.learning_rate=Infinity", "train.learning_rate: expected a finite number"),
        ("train.learning_rate=NaN", "train.learning_rate: expected a finite number"),
        ("model.width=1e999", "model.width: expected a finite number"),
        ("data.occlusion_box=[0, 0, NaN, 1]", "data.occlusion_box: expected a finite number"),
    ],
)
def test_wrong_types_say_what_was_expected(override, expected):
    with pytest.raises(ConfigError, match=expected.replace(".", r"\.")):
        load(CONFIGS / "quickstart.json", override)


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["model.target=vision", "model.condition=vision"], "condition must be the other sense"),
        (
            ["model.target=tactile", "model.condition=none", "data.occlude=true"],
            "occludes vision frames, but the model uses no vision",
        ),
        (["train.context_frames=15"], "must be in 1..data.seq_len-1"),
        (["data.image_size=60"], "multiple of 8"),
        (["data.image_size=8"], "at least 16 .SSIM's 11x11 window"),
        (["model.fusion=attention"], "choose one of"),
        (["data.action_form=velocity"], r"data.action_form='velocity': choose one of"),
        (
            ["train.loss_region=edges"],
            r"train.loss_region='edges': choose one of \('moving', 'box'\)",
        ),
        (["train.region_weight=-1"], r"train.region_weight=-1.0: must be >= 0"),
        (["train.loss_region=box"], r"train.loss_region='box' .* set data.occlude=true"),
        (
            [
                "train.loss_region=box",
                "data.occlude=true",
                "model.target=tactile",
                "model.condition=vision",
            ],
            r"model.target='vision'",
        ),
        (["model.cbam_min_hidden=0"], "model.cbam_min_hidden must be >= 1"),
        (["model.condition=none", "model.condition_next=true"], "model.condition_next=true needs"),
        (["model.condition=none", "model.condition_change=true"], "condition_change=true needs"),
        (["model.condition=none", "model.condition_range=true"], "condition_range=true needs"),
        (["model.condition=none", "model.condition_pool=true"], "condition_pool=true needs"),
        (
            ["model.target=tactile", "model.condition=vision", "model.condition_imprint=true"],
            "condition_imprint=true reads",
        ),
        (["model.condition=none", "model.condition_skip=true"], "model.condition_skip=true needs"),
        (["data.change_within=2"], "data.change_within=2 needs data.windows=before_contact"),
        (
            ["data.windows=before_separation", "data.change_within=15"],
            r"data.change_within=15: must be in 0..data.seq_len-1 \(14\)",
        ),
    ],
)
def test_invalid_combinations_are_explained(overrides, expected):
    with pytest.raises(ConfigError, match=expected):
        load(CONFIGS / "quickstart.json", *overrides)


def test_train_cli_reports_config_errors_without_a_traceback(tmp_path, capsys):
    code = train_cli.main(
        ["--config", "configs/quickstart", "--workdir", str(tmp_path / "run"), "--set", "x.y=1"]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "unknown section 'x'" in err
    assert not (tmp_path / "run").exists()  # nothing is created for a bad config


def test_the_smallest_image_size_trains_and_is_scored(tmp_path):
    """16 pixels: the smallest multiple of 8 that holds SSIM's 11x11 window runs through the
    encoder, the CDNA head and SSIM."""
    import jax
    import numpy as np

    from vtjax import metrics, model

    assert config_lib.min_image_size() == 16
    config = load(CONFIGS / "quickstart.json", "data.image_size=16", "model.width=0.125")
    params = model.init_params(config, jax.random.key(0))
    frames = np.random.default_rng(0).random((1, 3, 16, 16, 3), np.float32)
    batch = {"vision": frames, "tactile": frames, "action": np.zeros((1, 3, 6), np.float32)}
    predictions = model.rollout(params, config, batch, context_frames=1)
    assert predictions.shape == (1, 2, 16, 16, 3)
    assert np.all(np.isfinite(metrics.ssim(predictions, frames[:, 1:])))
    with pytest.raises(ValueError, match="at least 11x11"):
        metrics.ssim(frames[..., :8, :8, :], frames[..., :8, :8, :])


def test_marked_fields_decide_what_resume_may_change_and_what_compiles_alike():
    from vtjax.run import state

    resumable = config_lib.resumable()
    assert {"train.steps", "train.log_every", "train.devices", "name"} <= resumable
    assert not {"train.learning_rate", "train.seed", "model.width"} & resumable
    new_fields = {"train.region_weight", "train.loss_region", "model.condition_next"}
    new_fields |= {"model.condition_skip", "model.cbam_min_hidden", "model.generated_image"}
    new_fields |= {"model.contact_head", "train.contact_weight", "model.condition_change"}
    new_fields |= {"model.condition_range", "model.condition_pool", "model.condition_imprint"}
    assert not new_fields & resumable
    base = load(CONFIGS / "quickstart.json")
    # bookkeeping and host-only fields share the compiled code; the others do not
    for override in ("train.steps=7", "train.seed=3", "eval.num_samples=1", "data.prefetch=0"):
        assert state.compile_key(load(CONFIGS / "quickstart.json", override)) == state.compile_key(
            base
        ), override
    for override in (
        "train.learning_rate=0.01",
        "model.width=0.5",
        "train.devices=2",
        "train.region_weight=1.0",
        "model.condition_next=true",
        "model.condition_skip=true",
        "model.condition_change=true",
        "model.condition_range=true",
        "model.condition_pool=true",
        "model.condition_imprint=true",
        "model.cbam_min_hidden=4",
        "model.generated_image=true",
        "model.contact_head=true",
        "train.contact_weight=0.5",
    ):
        assert state.compile_key(load(CONFIGS / "quickstart.json", override)) != state.compile_key(
            base
        ), override


def test_a_saved_config_without_a_later_field_keeps_what_the_run_did(tmp_path, monkeypatch):
    """Runs saved before `data.synthetic_framing` existed were generated with the wide framing:
    reading their config.json must give "wide" (a new config file gets "interaction"), and
    resuming such a run with the wide framing must not be refused as a changed config."""

    saved = config_lib.to_dict(config_lib.load("configs/quickstart"))
    del saved["data"]["synthetic_framing"]
    assert config_lib.from_dict(saved).data.synthetic_framing == "interaction"
    assert config_lib.from_saved(saved).data.synthetic_framing == "wide"
    kept = dict(saved, data={**saved["data"], "synthetic_framing": "interaction"})
    assert config_lib.from_saved(kept).data.synthetic_framing == "interaction"

    workdir = tmp_path / "old-run"
    workdir.mkdir()
    (workdir / "config.json").write_text(json.dumps(saved))
    monkeypatch.setattr(rundir, "has_checkpoint", lambda _: True)
    wide = config_lib.load("configs/quickstart", ["data.synthetic_framing=wide"])
    rundir.check_workdir(workdir, wide)
    with pytest.raises(rundir.RunDirError, match="synthetic_framing"):
        rundir.check_workdir(workdir, config_lib.load("configs/quickstart"))
