"""What `pip install -e .` brings: every package the code imports is a declared dependency, so
an install without the PyTorch extra (which happens to bring some of them) lacks none."""

from __future__ import annotations

import ast
import importlib.metadata
import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent

# Imported by JAX, not by vtjax: without it `jax_compilation_cache_max_size`, which
# `vtjax.compiler.use_cache` sets, fails on every cache read and write.
NEEDED_BY_JAX = {"filelock"}
# Packages the code imports only when present, each declared in its own extra.
OPTIONAL = {"torch": "torch", "tensorboardX": "tensorboard"}


def _declared() -> tuple[set[str], dict[str, set[str]]]:
    """(normalised names of the dependencies, of each optional extra's)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(requirements: list[str]) -> set[str]:
        return {_normalise(re.match(r"[A-Za-z0-9._-]+", r)[0]) for r in requirements}

    extras = {name: names(reqs) for name, reqs in project["optional-dependencies"].items()}
    return names(project["dependencies"]), extras


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_modules() -> set[str]:
    """Top-level names of every module imported in vtjax/, train.py and evaluate.py."""
    files = [*(ROOT / "vtjax").rglob("*.py"), ROOT / "train.py", ROOT / "evaluate.py"]
    found = set()
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                found.add(node.module.split(".")[0])
    return found - set(sys.stdlib_module_names) - {"vtjax", "__future__"}


def test_every_imported_package_is_a_declared_dependency():
    """Guards the install: Pillow (imported for GIFs and PNGs) and filelock (JAX's cache cap)
    came only with matplotlib's and torch's own dependencies until they were declared; torch
    itself belongs to the `torch` extra, which pins the version the README installs."""
    dependencies, extras = _declared()
    distributions = importlib.metadata.packages_distributions()
    missing = []
    for module in sorted(_imported_modules() | NEEDED_BY_JAX):
        provided_by = {_normalise(d) for d in distributions.get(module, [module])}
        allowed = extras[OPTIONAL[module]] if module in OPTIONAL else dependencies
        if not provided_by & allowed:
            missing.append(f"{module} (from {', '.join(sorted(provided_by))})")
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
    assert extras["torch"] == {"torch"}


def test_the_torch_pin_is_the_readmes():
    """The README's CPU-build install command names the version the `torch` extra pins."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    (pin,) = project["optional-dependencies"]["torch"]
    assert re.fullmatch(r"torch==[0-9.]+", pin), pin
    readme_pins = set(re.findall(r"torch==[0-9.]+", (ROOT / "README.md").read_text()))
    assert readme_pins == {pin}
    assert "torch==" not in (ROOT / ".ci" / "run").read_text()  # stated once: the extra
