"""How much of the condition input reaches the prediction? (README.md here)

One predictor step from the zero state at step 3 of 16 test windows: the relative change
mean |a - b| / mean |a| of the fused latent f_c, the CDNA kernels, the masks and the predicted
frame when the condition frames are another window's (the batch reversed) or zeros.

    python fused_probe.py RUN [RUN ...]
"""

import sys

import jax.numpy as jnp

from vtjax import data, model
from vtjax.model import predictor
from vtjax.run import restore, rundata

STEP = 3


def relative(x, y) -> float:
    return float(jnp.abs(x - y).mean() / jnp.abs(x).mean())


def main(workdirs: list[str]) -> None:
    print("| run | condition | latent | kernels | masks | prediction |")
    print("| --- | --- | --- | --- | --- | --- |")
    for workdir in workdirs:
        params, config, meta, _ = restore.restore_best(workdir)
        stats = data.ActionStats.from_dict(meta["action_stats"])
        run_data = rundata.setup_data(config, meta["data_root"], meta["splits"], stats)
        batch = next(iter(rundata.split_iterator(config, run_data, "test", batch_size=16)))
        m = config.model
        condition = model.multistep.condition_steps(config, jnp.asarray(batch[m.condition]))
        frame = jnp.asarray(batch[m.target])[:, STEP]
        action = jnp.asarray(batch["action"])[:, STEP + m.action_offset] if m.use_action else None

        base, _, base_aux = predictor.step(params, config, None, frame, condition[:, STEP], action)
        others = (("other window", condition[::-1, STEP]), ("zeros", 0 * condition[:, STEP]))
        for label, fed in others:
            prediction, _, aux = predictor.step(params, config, None, frame, fed, action)
            changes = [relative(base_aux[k], aux[k]) for k in ("latent", "kernels", "masks")]
            changes.append(relative(base, prediction))
            print(f"| {workdir} | {label} | " + " | ".join(f"{v:.2g}" for v in changes) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
