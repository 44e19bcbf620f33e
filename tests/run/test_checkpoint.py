"""Checkpoints: checksums, falling back past damaged steps, and save failures that stop at once."""

import errno
import json
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from vtjax.run import checkpoint
from vtjax.run.checkpoint import CheckpointError, Checkpoints


def train_state(step: int) -> dict:
    """A train-state-like pytree: parameters (one leaf large enough that Orbax stores its bytes
    in a data file of its own), an int32 step and a raw PRNG key."""
    rng = np.random.default_rng(step)
    return {
        "params": {
            "kernel": jnp.asarray(rng.normal(size=(64, 64)).astype(np.float32)),
            "bias": jnp.asarray(rng.normal(size=(8,)).astype(np.float32)),
        },
        "step": jnp.asarray(step, jnp.int32),
        "rng": jax.random.PRNGKey(step),
    }


def meta(step: int) -> dict:
    return {"step": step, "note": f"saved at {step}"}


def assert_same(restored, expected) -> None:
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.fixture
def run(tmp_path) -> pathlib.Path:
    """latest/1, latest/2 and best/1."""
    with Checkpoints(tmp_path / "run") as checkpoints:
        checkpoints.save("latest", 1, train_state(1), meta(1))
        checkpoints.save("best", 1, train_state(1), meta(1))
        checkpoints.save("latest", 2, train_state(2), meta(2))
    return tmp_path / "run"


def largest_file(folder: pathlib.Path) -> pathlib.Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def truncate_data(step: pathlib.Path) -> None:
    data = largest_file(step / "state")
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])


def flip_byte(step: pathlib.Path) -> None:
    data = largest_file(step / "state")
    content = bytearray(data.read_bytes())
    content[len(content) // 2] ^= 0x01
    data.write_bytes(bytes(content))


def empty_folder(step: pathlib.Path) -> None:
    shutil.rmtree(step)
    step.mkdir()


DAMAGE = {
    "truncated data file": truncate_data,
    "flipped byte in the array data": flip_byte,
    "deleted meta/metadata": lambda step: (step / "meta" / "metadata").unlink(),
    "broken meta/metadata": lambda step: (step / "meta" / "metadata").write_text('{"step": 2,'),
    "deleted state manifest": lambda step: (step / "state" / "manifest.ocdbt").unlink(),
    "empty step folder": empty_folder,
}


def test_a_flipped_byte_is_restored_silently_by_orbax_itself(run):
    """Why the checksum exists: Orbax reads the damaged array back without complaint."""
    flip_byte(run / "checkpoints/latest/2")
    like = jax.tree.map(ocp.utils.to_shape_dtype_struct, train_state(0))
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as plain:
        restored = plain.restore(
            run / "checkpoints/latest/2",
            args=ocp.args.Composite(state=ocp.args.StandardRestore(like)),
        )
    kernel = np.asarray(restored["state"]["params"]["kernel"])
    assert not np.array_equal(kernel, np.asarray(train_state(2)["params"]["kernel"]))


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_latest_step_falls_back_to_the_previous_one(run, damage, capsys):
    DAMAGE[damage](run / "checkpoints/latest/2")
    with Checkpoints(run) as checkpoints:
        restored = checkpoints.restore_intact(train_state(0))
    assert (restored.kind, restored.step) == ("latest", 1)
    assert restored.path == run / "checkpoints/latest/1"
    assert restored.meta == meta(1)
    assert_same(restored.state, train_state(1))
    named = str(run / "checkpoints/latest/2")
    assert len(restored.skipped) == 1 and restored.skipped[0].startswith(named + ": ")
    assert f"skipping {named}: " in capsys.readouterr().err


def test_the_flipped_byte_is_caught_by_the_checksum(run):
    flip_byte(run / "checkpoints/latest/2")
    with Checkpoints(run) as checkpoints:
        restored = checkpoints.restore_intact(train_state(0))
        assert "checksum" in restored.skipped[0]
        with pytest.raises(CheckpointError, match="latest/2 cannot be read.*checksum"):
            checkpoints.restore("latest", train_state(0))


def test_every_latest_step_damaged_falls_back_to_best(run, capsys):
    flip_byte(run / "checkpoints/latest/2")
    truncate_data(run / "checkpoints/latest/1")
    with Checkpoints(run) as checkpoints:
        restored = checkpoints.restore_intact(train_state(0))
    assert (restored.kind, restored.step) == ("best", 1)
    assert_same(restored.state, train_state(1))
    err = capsys.readouterr().err
    assert "latest/2" in err and "latest/1" in err


def test_latest_deleted_resumes_from_best_not_from_scratch(run):
    shutil.rmtree(run / "checkpoints/latest")
    with Checkpoints(run) as checkpoints:
        restored = checkpoints.restore_intact(train_state(0))
    assert (restored.kind, restored.step, restored.skipped) == ("best", 1, [])
    assert_same(restored.state, train_state(1))


def test_a_best_step_newer_than_every_intact_latest_one_wins(run):
    """A kill between the best and the latest save of one validation step leaves best newer."""
    with Checkpoints(run) as checkpoints:
        checkpoints.save("best", 3, train_state(3), meta(3))
        restored = checkpoints.restore_intact(train_state(0))
    assert (restored.kind, restored.step) == ("best", 3)


def test_nothing_intact_is_an_error_naming_every_step_and_changes_nothing(run):
    for kind, step in (("latest", 1), ("latest", 2), ("best", 1)):
        flip_byte(run / "checkpoints" / kind / str(step))
    before = sorted(str(p.relative_to(run)) for p in run.rglob("*"))
    with Checkpoints(run) as checkpoints:
        with pytest.raises(CheckpointError) as raised:
            checkpoints.restore_intact(train_state(0))
    message = str(raised.value)
    for kind, step in (("latest", 1), ("latest", 2), ("best", 1)):
        assert str(run / "checkpoints" / kind / str(step)) in message
    assert "--overwrite" in message
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == before


def test_a_fresh_run_has_nothing_to_restore(tmp_path):
    with Checkpoints(tmp_path / "fresh") as checkpoints:
        assert checkpoints.restore_intact(train_state(0)) is None
    assert not (tmp_path / "fresh").exists()  # reading creates nothing


def test_an_unfinished_first_save_counts_as_a_fresh_run(tmp_path):
    unfinished = tmp_path / "run/checkpoints/latest/1.orbax-checkpoint-tmp-123"
    (unfinished / "state").mkdir(parents=True)
    with Checkpoints(tmp_path / "run") as checkpoints:
        assert checkpoints.restore_intact(train_state(0)) is None
        checkpoints.save("latest", 1, train_state(1), meta(1))
        assert checkpoints.steps("latest") == [1]
    assert not unfinished.exists()


def test_meta_and_restore_return_what_was_saved_without_the_checksum(run):
    with Checkpoints(run) as checkpoints:
        assert checkpoints.meta("latest") == meta(2)
        state, saved = checkpoints.restore("best", train_state(0))
    assert saved == meta(1)
    assert_same(state, train_state(1))
    stored = json.loads((run / "checkpoints/latest/2/meta/metadata").read_text())
    assert set(stored) == {*meta(2), checkpoint.CHECKSUM_KEY}


# In a process of 2 CPU devices: a state saved from device 1, restored from shapes alone (what
# evaluation without a mesh passes), prints the devices its arrays landed on.
def run_child(script: str, folder: pathlib.Path, env: dict | None = None):
    """`script` in a fresh Python process with `folder` as its argument (stdout, stderr kept)."""
    return subprocess.run(
        [sys.executable, "-c", script, str(folder)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


RESTORE_ABSTRACT = """
import sys, jax, jax.numpy as jnp
from vtjax.run.checkpoint import Checkpoints
state = {"w": jnp.arange(12.0).reshape(3, 4), "step": jnp.asarray(7, jnp.int32)}
on_second = jax.device_put(state, jax.devices()[1])
with Checkpoints(sys.argv[1]) as checkpoints:
    checkpoints.save("latest", 1, on_second, {"step": 1})
    shapes = jax.eval_shape(lambda: state)
    assert all(getattr(s, "sharding", None) is None for s in jax.tree.leaves(shapes))
    restored, _ = checkpoints.restore("latest", shapes)
print(sorted({d.id for leaf in jax.tree.leaves(restored) for d in leaf.devices()}))
print(restored["w"].tolist(), int(restored["step"]))
"""


def test_an_abstract_target_restores_onto_the_first_local_device(tmp_path):
    """Shapes without shardings come back on this process's first device, whatever device
    wrote them, with the saved values."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_NUM_CPU_DEVICES": "2"}
    result = run_child(RESTORE_ABSTRACT, tmp_path / "run", env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    devices, values = result.stdout.strip().splitlines()[-2:]
    assert devices == "[0]"
    assert values == f"{np.arange(12.0).reshape(3, 4).tolist()} 7"


def test_the_checksum_covers_every_byte_shape_and_dtype():
    state = train_state(1)
    reference = checkpoint.checksum(state)
    assert checkpoint.checksum(train_state(1)) == reference
    changed = jax.tree.map(lambda x: x, state)
    changed["params"]["bias"] = state["params"]["bias"].at[3].add(1e-6)
    assert checkpoint.checksum(changed) != reference
    changed["params"]["bias"] = state["params"]["bias"].reshape(2, 4)
    assert checkpoint.checksum(changed) != reference
    changed["params"]["bias"] = state["params"]["bias"].astype(jnp.bfloat16)
    assert checkpoint.checksum(changed) != reference


def test_a_checkpoint_from_before_checksums_restores_with_a_note(tmp_path, capsys):
    manager = ocp.CheckpointManager(tmp_path / "old/checkpoints/latest")
    manager.save(
        4,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(train_state(4)), meta=ocp.args.JsonSave(meta(4))
        ),
    )
    manager.wait_until_finished()
    manager.close()
    with Checkpoints(tmp_path / "old") as checkpoints:
        restored = checkpoints.restore_intact(train_state(0))
    assert (restored.step, restored.meta) == (4, meta(4))
    assert_same(restored.state, train_state(4))
    assert "not verified" in capsys.readouterr().err


def test_saving_after_a_fallback_sets_the_damaged_step_aside(run, capsys):
    flip_byte(run / "checkpoints/latest/2")
    with Checkpoints(run) as checkpoints:
        assert checkpoints.restore_intact(train_state(0)).step == 1
        checkpoints.save("latest", 2, train_state(2), meta(2))
        state, _ = checkpoints.restore("latest", train_state(0))
    assert_same(state, train_state(2))
    aside = run / "checkpoints/superseded/latest-2"
    assert (aside / "state").is_dir()
    assert str(aside) in capsys.readouterr().err


def test_latest_keeps_max_to_keep_steps_and_best_one(tmp_path):
    with Checkpoints(tmp_path / "run", max_to_keep=2) as checkpoints:
        for step in range(1, 5):
            checkpoints.save("latest", step, train_state(step), meta(step))
            checkpoints.save("best", step, train_state(step), meta(step))
        assert checkpoints.steps("latest") == [3, 4]
        assert checkpoints.steps("best") == [4]


def test_a_save_into_a_file_fails_at_once_naming_the_folder(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    checkpoints = Checkpoints(tmp_path / "file" / "run")
    with pytest.raises(CheckpointError, match="could not write checkpoint .*file/run") as raised:
        checkpoints.save("latest", 1, train_state(1), meta(1))
    assert "another --workdir" in str(raised.value)


def test_disk_full_is_a_checkpoint_error_from_save(run, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with Checkpoints(run) as checkpoints:
        monkeypatch.setattr(ocp.Checkpointer, "save", full)
        with pytest.raises(CheckpointError, match="latest/3: .*No space left.*free space"):
            checkpoints.save("latest", 3, train_state(3), meta(3))
        assert checkpoints.steps("latest") == [1, 2]


WRITE_LIMITED = """
import resource, signal, sys
import jax.numpy as jnp
import numpy as np
from vtjax.run.checkpoint import CheckpointError, Checkpoints

checkpoints = Checkpoints(sys.argv[1])
checkpoints.save("latest", 1, {"w": jnp.zeros(4)}, {"step": 1})
# Files may now grow to 16 KiB only: the kernel refuses the write (EFBIG), as on a full disk.
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (16384, resource.RLIM_INFINITY))
big = jnp.asarray(np.random.default_rng(0).normal(size=(256, 256)).astype(np.float32))
try:
    checkpoints.save("latest", 2, {"w": big}, {"step": 2})
except CheckpointError as error:
    print(error)
    sys.exit(3)
"""


def test_a_refused_write_stops_the_save_and_leaves_the_last_checkpoint(tmp_path):
    result = run_child(WRITE_LIMITED, tmp_path / "run")
    assert result.returncode == 3, result.stderr[-2000:]
    assert "could not write checkpoint" in result.stdout and "latest/2" in result.stdout
    assert "errno 27" in result.stdout and "latest/1, is intact" in result.stdout
    assert "Traceback" not in result.stderr
    latest = tmp_path / "run/checkpoints/latest"
    assert sorted(p.name for p in latest.iterdir()) == ["1"]  # no half-written folder left
    with Checkpoints(tmp_path / "run") as checkpoints:
        restored = checkpoints.restore_intact({"w": jnp.zeros(4)})
    assert restored.step == 1


FALLBACK = """
import sys, time
import jax.numpy as jnp
from vtjax.run.checkpoint import Checkpoints

state = {f"w{i}": jnp.full((64, 64), float(i)) for i in range(48)}
with Checkpoints(sys.argv[1]) as checkpoints:
    checkpoints.save("latest", 1, state, {"step": 1})
    checkpoints.save("latest", 2, state, {"step": 2})
(checkpoints.path("latest", 2) / "state" / "manifest.ocdbt").unlink()
for attempt in range(8):
    with Checkpoints(sys.argv[1]) as checkpoints:
        print(checkpoints.restore_intact(state).step)
time.sleep(1)  # what TensorStore still had running calls back by then
"""


def test_a_handled_fallback_prints_no_traceback(tmp_path):
    """Guards the message of a fallback: with a step's manifest gone, every array read of it
    fails and Orbax closed its event loop at the first failure; the other reads then called
    back into the closed loop, and Python printed "RuntimeError: Event loop is closed"
    tracebacks after the step had been skipped correctly (on most runs of this child; the
    reads race). `vtjax.run.checkpoint` now lets them finish before the loop closes."""
    result = run_child(FALLBACK, tmp_path / "run")
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["1"] * 8
    assert result.stderr.count("skipping") == 8
    assert "Traceback" not in result.stderr and "Event loop is closed" not in result.stderr
