import os
import shutil
import sys
import tempfile

import pytest

sys.path.insert(0, os.path.dirname(__file__))

_CACHE_VARS = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


def pytest_configure(config):
    """One persistent XLA compilation cache for the session, inherited by the subprocesses
    that the resume, kill and multi-process tests start: each of them would otherwise compile
    the same tiny programs again. It only skips XLA compilation; tracing (and any test that
    counts traces) is unchanged."""
    if os.environ.get(_CACHE_VARS[0]):
        return
    config._vtjax_cache = tempfile.mkdtemp(prefix="vtjax-test-xla-cache-")
    os.environ[_CACHE_VARS[0]] = config._vtjax_cache
    os.environ[_CACHE_VARS[1]] = "0.2"


def pytest_unconfigure(config):
    folder = getattr(config, "_vtjax_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
        for name in _CACHE_VARS:
            os.environ.pop(name, None)


def pytest_collection_modifyitems(config, items):
    """Groups for pytest-xdist's `--dist loadgroup` (the default options in pyproject.toml):
    a test file runs in one worker, so its module fixtures are built once, and the files that
    use the session's `tiny_run` run in one worker, so it is trained once. The suite is
    compile-bound and XLA compiles a program on one thread, so two workers on two cores compile
    two at a time (measured on a loaded 2-core machine: 26 minutes against 36 in one process)."""
    shares_tiny_run = {item.module.__name__ for item in items if "tiny_run" in item.fixturenames}
    for item in items:
        name = item.module.__name__
        item.add_marker(pytest.mark.xdist_group("tiny_run" if name in shares_tiny_run else name))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """One tiny run trained by train.py (4 steps, validation and checkpoints every 2, then the
    final test evaluation): the evaluation and explanation tests share it, and its compiled
    programs. Tests that write into a run copy it first."""
    from _run_helpers import ROOT, load_cli, overrides

    synthetic = tmp_path_factory.getbasetemp() / "synthetic"
    run = tmp_path_factory.mktemp("tiny-run") / "run"
    settings = overrides(synthetic, train__steps=4, train__eval_every=2, train__checkpoint_every=2)
    args = ["--config", str(ROOT / "configs" / "quickstart"), "--workdir", str(run)]
    assert load_cli("train").main([*args, "--set", *settings]) == 0
    return run
