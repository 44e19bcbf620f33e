import os
import shutil
import sys
import tempfile

import pytest

sys.path.insert(0, os.path.dirname(__file__))

_CACHE_VARS = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
# The suite's tiny programs spend their time in XLA's LLVM back end, not in running. These
# flags make LLVM do less (measured on the quickstart train step: 45.7 s of compile CPU time
# against 38.1 s, and the same losses to the last printed digit); they change how machine code
# is optimised, not what it computes. Optimisation level 0 would be faster still, but makes
# this model's Adam update NaN on XLA:CPU.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"


def pytest_configure(config):
    """Cheaper LLVM optimisation (`TEST_XLA_FLAGS`, after any flags the user set) and one
    persistent XLA compilation cache for the session, both inherited by the subprocesses that
    the resume, kill and multi-process tests start: each of them would otherwise compile the
    same tiny programs again. The cache only skips XLA compilation; tracing (and any test
    that counts traces) is unchanged."""
    flags = os.environ.get("XLA_FLAGS")
    if "--xla_backend_optimization_level" not in (flags or ""):
        config._vtjax_xla_flags = (flags,)
        os.environ["XLA_FLAGS"] = f"{flags or ''} {TEST_XLA_FLAGS}".strip()
    if os.environ.get(_CACHE_VARS[0]):
        return
    config._vtjax_cache = tempfile.mkdtemp(prefix="vtjax-test-xla-cache-")
    os.environ[_CACHE_VARS[0]] = config._vtjax_cache
    os.environ[_CACHE_VARS[1]] = "0.2"


def pytest_unconfigure(config):
    for flags in getattr(config, "_vtjax_xla_flags", ()):  # what the user had, if anything
        if flags is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = flags
    folder = getattr(config, "_vtjax_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
        for name in _CACHE_VARS:
            os.environ.pop(name, None)


# The groups that take longest, longest first (seconds of their tests in one 2-worker run on a
# 2-core machine, 2026-12-17): the files sharing `tiny_run` (314), the multi-process runs (285),
# the model (284), PyTorch parity (214) and the suite runner (172). They start first, so the
# short files fill in at the end instead of one long group running alone.
LONGEST_FIRST = ("tiny_run", "test_distributed", "test_model", "test_torch_parity", "test_suite")


def pytest_collection_modifyitems(config, items):
    """Groups for pytest-xdist's `--dist loadgroup` (the default options in pyproject.toml):
    a test file runs in one worker, so its module fixtures are built once, and the files that
    use the session's `tiny_run` run in one worker, so it is trained once. The suite is
    compile-bound and much of a compilation is serial, so two workers on two cores keep both
    busy (measured on a loaded 2-core machine: 26 minutes against 36 in one process).
    Items are ordered `LONGEST_FIRST`, and `--no-loadscope-reorder` makes xdist hand out the
    groups in that order."""
    shares_tiny_run = {item.module.__name__ for item in items if "tiny_run" in item.fixturenames}
    groups = {}
    for item in items:
        name = item.module.__name__
        groups[item] = "tiny_run" if name in shares_tiny_run else name
        item.add_marker(pytest.mark.xdist_group(groups[item]))
    rank = {group: index for index, group in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(groups[item], len(rank)))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """One tiny run trained by train.py (4 steps, validation and checkpoints every 2, then the
    final test evaluation; TensorBoard events on): the evaluation, explanation and TensorBoard
    tests share it, and its compiled programs. Tests that write into a run copy it first."""
    from _run_helpers import ROOT, load_cli, overrides

    synthetic = tmp_path_factory.getbasetemp() / "synthetic"
    run = tmp_path_factory.mktemp("tiny-run") / "run"
    settings = overrides(
        synthetic,
        train__steps=4,
        train__eval_every=2,
        train__checkpoint_every=2,
        train__tensorboard=True,
    )
    args = ["--config", str(ROOT / "configs" / "quickstart"), "--workdir", str(run)]
    assert load_cli("train").main([*args, "--set", *settings]) == 0
    return run
