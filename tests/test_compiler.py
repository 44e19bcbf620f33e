"""The project's compiler settings: options reach the compiled program, and the persistent
compilation cache is chosen as documented and really serves a second process."""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp

from vtjax import compiler

ROOT = pathlib.Path(__file__).resolve().parent.parent

# A process that compiles one vtjax function, then reports where the cache was, its size bound
# and how many programs JAX compiled and loaded from it.
_CHILD = """
import json, jax, jax.numpy as jnp
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
from vtjax import compiler
f = compiler.jit(lambda x: jnp.tanh(x @ x.T).sum())
f(jnp.ones((64, 64)))
print(json.dumps({
    "cache": compiler.describe()["compilation_cache"],
    "max_size": jax.config.jax_compilation_cache_max_size,
    "misses": events.count("/jax/compilation_cache/cache_misses"),
    "hits": events.count("/jax/compilation_cache/cache_hits"),
}))
"""


def _child(env_extra: dict[str, str], home: pathlib.Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "VTJAX_", "XDG_"))}
    env.update(HOME=str(home), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **env_extra)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    out = subprocess.run(
        [sys.executable, "-c", _CHILD],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "stderr": out.stderr}


def test_cache_dir_order_of_precedence(monkeypatch, tmp_path):
    home = str(tmp_path / "home")
    monkeypatch.setenv("HOME", home)
    users = jax.config.jax_compilation_cache_dir  # the test session's own cache
    enabled = jax.config.jax_enable_compilation_cache
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert compiler.cache_dir({}) == str(pathlib.Path(home) / ".cache" / "vtjax" / "xla")
        assert compiler.cache_dir({"XDG_CACHE_HOME": "/c"}) == "/c/vtjax/xla"
        chosen = {"VTJAX_COMPILATION_CACHE": "/v", "XDG_CACHE_HOME": "/c"}
        assert compiler.cache_dir(chosen) == "/v"
        assert compiler.cache_dir({"VTJAX_COMPILATION_CACHE": "OFF"}) is None
        # A cache the user gave JAX itself wins over everything vtjax would choose.
        jax.config.update("jax_compilation_cache_dir", "/j")
        assert compiler.cache_dir({"VTJAX_COMPILATION_CACHE": "/v"}) == "/j"
        # JAX's cache switched off wins over any folder.
        jax.config.update("jax_enable_compilation_cache", False)
        assert compiler.cache_dir({"VTJAX_COMPILATION_CACHE": "/v"}) is None
    finally:
        jax.config.update("jax_enable_compilation_cache", enabled)
        jax.config.update("jax_compilation_cache_dir", users)


def test_second_process_loads_the_program_from_the_bounded_default_cache_without_warnings(
    tmp_path,
):
    """The default cache serves a second process, and nothing is compiled anew. It also guards
    the cache on an install without torch: bounding its size (`jax_compilation_cache_max_size`)
    makes JAX take a file lock on every read and write, whatever the program, and without the
    `filelock` package each of them failed with a warning ("Please install the filelock
    package") and the folder stayed empty. That part fails only where filelock is missing
    (torch brings it); tests/test_install.py checks the declaration itself."""
    home = tmp_path / "home"
    first = _child({}, home)
    folder = home / ".cache" / "vtjax" / "xla"
    written = sorted(p.name for p in folder.iterdir())
    assert written, "the compiled program was not written to the cache"
    second = _child({}, home)
    for run in (first, second):
        assert run["cache"] == str(folder)
        assert run["max_size"] == compiler.CACHE_MAX_BYTES
        assert "filelock" not in run["stderr"] and "compilation cache" not in run["stderr"]
    assert first["misses"] >= 1 and first["hits"] == 0
    assert second["hits"] == first["misses"] and second["misses"] == 0
    assert sorted(p.name for p in folder.iterdir()) == written  # read, nothing compiled anew


def test_cache_off_and_user_choice(tmp_path):
    off = _child({"VTJAX_COMPILATION_CACHE": "off"}, tmp_path / "home")
    assert off["cache"] is None and off["hits"] == off["misses"] == 0
    assert not (tmp_path / "home" / ".cache").exists()
    jax_off = _child({"JAX_ENABLE_COMPILATION_CACHE": "false"}, tmp_path / "home")
    assert jax_off["cache"] is None and jax_off["hits"] == jax_off["misses"] == 0
    assert not (tmp_path / "home" / ".cache").exists()
    mine = tmp_path / "mine"
    chosen = _child({"JAX_COMPILATION_CACHE_DIR": str(mine)}, tmp_path / "home")
    assert chosen["cache"] == str(mine) and any(mine.iterdir())


def instructions(hlo: str) -> str:
    """The instruction lines of an HLO module's text without their metadata: the text also
    names the source files, whose paths (a random temporary folder) may contain any word."""
    lines = [line for line in hlo.splitlines() if " = " in line]
    return "\n".join(re.sub(r", metadata=\{[^}]*\}", "", line) for line in lines)


def test_options_reach_the_compiled_program():
    """With vtjax's options, a ConvLSTM-sized convolution compiles as XLA's own (Eigen)
    convolution; with JAX's defaults this jaxlib hands it to a YNNPACK fusion instead."""
    x, w = jnp.ones((8, 32, 32, 32)), jnp.ones((5, 5, 32, 64))

    def conv(x, w):
        dimensions = ("NHWC", "HWIO", "NHWC")
        return jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=dimensions)

    ours = instructions(compiler.jit(conv).lower(x, w).compile().as_text())
    default = instructions(jax.jit(conv).lower(x, w).compile().as_text())
    assert compiler.describe()["compiler_options"] == compiler.OPTIONS
    assert "kind=kCustom" in default and "ynn" in default.lower()
    assert "convolution(" in ours and "kind=kCustom" not in ours and "ynn" not in ours.lower()


def test_a_cache_folder_that_cannot_be_made_is_a_warning_and_no_cache(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    result = _child({"VTJAX_COMPILATION_CACHE": str(blocker / "xla")}, tmp_path / "home")
    assert result["cache"] is None and result["hits"] == result["misses"] == 0
    warning = result["stderr"]
    assert str(blocker / "xla") in warning and "VTJAX_COMPILATION_CACHE" in warning
