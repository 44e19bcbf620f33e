"""Which of model.condition_imprint's two numbers does the P1 touch model read?
Evaluate each seed's trained imprint run with one number replaced by the other:
  held_as_now: the held maximum replaced by the depth now (no memory of the deepest imprint);
  now_as_held: the depth now replaced by the held maximum (no release seen).
python imprint_parts.py DATA_ROOT OUT run_seed0 run_seed1 ..."""

import json
import pathlib
import sys

import jax
import jax.numpy as jnp

from vtjax.eval import attribution, evaluation, stats
from vtjax.model import multistep
from vtjax.suite.report import aligned, cells

data_root, out = sys.argv[1], pathlib.Path(sys.argv[2])
runs = sys.argv[3:]
original = multistep.imprint_steps


def variant(kind):
    def patched(config, condition, reference):
        numbers = original(config, condition, reference)
        if kind == "held_as_now":
            return jnp.stack([numbers[..., 0], numbers[..., 0]], -1)
        if kind == "now_as_held":
            return jnp.stack([numbers[..., 1], numbers[..., 1]], -1)
        return numbers

    return patched


class ModelOnly:
    @staticmethod
    def from_config(config):
        return attribution.Attribution(("model",))


reports = {}
for kind in ("intact", "held_as_now", "now_as_held"):
    multistep.imprint_steps = variant(kind)
    jax.clear_caches()  # the jitted rollouts traced the previous variant
    reports[kind] = []
    for run in runs:
        dest = out / kind / pathlib.Path(run).name
        dest.mkdir(parents=True, exist_ok=True)
        got = evaluation.evaluate(run, (ModelOnly,), out=dest, data_root=data_root)
        reports[kind].append(got["attribution"])
        print(kind, run, flush=True)
summary = {}
for kind in ("held_as_now", "now_as_held"):
    m, a = aligned(
        cells(reports["intact"], "model", "mae_moving"), cells(reports[kind], "model", "mae_moving")
    )
    g = stats.improvement(m, a, same_runs=True).as_dict()
    summary[kind] = {"intact": float(m.mean()), "variant": float(a.mean()), "cost": g}
    print(
        f"{kind:12s} intact {m.mean():.4f} variant {a.mean():.4f} "
        f"cost {g['mean']:+.5f} [{g['low']:+.5f}, {g['high']:+.5f}]"
    )
(out / "summary.json").write_text(json.dumps(summary, indent=1))
