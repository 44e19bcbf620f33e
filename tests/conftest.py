import os
import shutil
import sys
import tempfile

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
