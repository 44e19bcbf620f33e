"""The layers of docs/architecture.md: every module of vtjax is placed in one, and no import
points up (read from the source with `ast`, nothing imported)."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent
# Bottom to top, as docs/architecture.md draws them.
LAYERS = (
    "errors config cli metrics compiler progress data data.format data.pipeline data.synth "
    "data.synth.physics data.synth.tactile data.synth.vision",
    "model model.layers model.cdna model.predictor model.multistep model.winograd model.torch_ref",
    "run run.rundir run.rundata run.restore run.checkpoint run.lock run.state run.train_step "
    "run.distributed",
    "eval eval.evaluation eval.ablations eval.scores eval.attribution eval.explain "
    "eval.metric_registry eval.reports eval.stats eval.tensorboard eval.forecast",
    "training convert data.__main__",
    "suite suite.spec suite.plan suite.runner suite.report suite.markdown suite.__main__ ceilings "
    "control control.__main__ control.benchmark control.cem control.costs control.foresight "
    "control.planners control.world",
)
LAYER = {name: level for level, names in enumerate(LAYERS) for name in names.split()}


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT / "vtjax").with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(path: pathlib.Path, name: str) -> set[str]:
    """The vtjax modules `path` (module `name`) imports, relative imports resolved."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
            module = ".".join(p for p in (base, node.module or "") if p)
        elif (node.module or "").startswith("vtjax"):
            module = node.module.removeprefix("vtjax").removeprefix(".")
        else:
            continue
        for alias in node.names:
            child = f"{module}.{alias.name}" if module else alias.name
            out.add(child if child in LAYER else module)
    return {m for m in out if m and m != "__version__"}


def test_every_module_has_a_layer_and_no_import_points_up():
    upward = []
    for path in sorted((ROOT / "vtjax").rglob("*.py")):
        name = module_name(path)
        if not name:  # the package root
            continue
        assert name in LAYER, f"vtjax.{name} is in no layer of docs/architecture.md"
        for dependency in imported(path, name):
            assert dependency in LAYER, f"vtjax.{name} imports vtjax.{dependency}, in no layer"
            if LAYER[dependency] > LAYER[name]:
                upward.append(f"vtjax.{name} -> vtjax.{dependency}")
    assert not upward, upward
