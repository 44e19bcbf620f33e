"""Score a run on the windows of another data.change_within, with attribution:

    python score_on_windows.py RUN OUT N

(here: a run trained on every before_separation window, scored on those that separate within
their first N predicted frames)."""

import sys

from vtjax.eval import attribution, evaluation

workdir, out, change_within = sys.argv[1], sys.argv[2], int(sys.argv[3])
replace = evaluation.config_lib.replace


def replace_and_select(config, **changes):
    return replace(replace(config, **changes), data={"change_within": change_within})


evaluation.config_lib.replace = replace_and_select
evaluation.evaluate(workdir, (evaluation.Scores, attribution.Attribution), out=out)
