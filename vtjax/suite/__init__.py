"""The paper's experiments as data (`python -m vtjax.suite`, `__main__`): `spec` reads suite
files, `plan` lists their runs, `runner` executes them, `report` and `markdown` write the
report.

A suite file (`configs/suites/NAME.json`, docs/experiments.md) holds:

- `scales`: per scale, the folder of the experiment configs (relative to the suite file) and the
  overrides that make the scale (`--scale cpu` is the default);
- `seeds`: the default training seeds (`train.seed`);
- `groups`: per table or figure, the configs it compares, its evaluation protocols ("default" =
  the run's own protocol, "occluded" = the same runs scored with the contact box occluded), the
  metrics of its table and whether it draws a per-step figure;
- `findings`: claims made of paired comparisons (config A better than config B on a metric, in
  an evaluation protocol), judged by `vtjax.eval.stats`;
- `protocol`: the checks that the scale lets the findings show (the proposed model's gain over
  copy-last-frame and over its shuffled-action baseline);
- `controls`: positive controls, each a pair of configs of one group that differ by one input
  (`sense`), reported in `OUT/report/controls.json` against the information ceiling;
- `ceilings`: the settings of the information ceilings (`vtjax.ceilings`), or false for none.

Every (config, seed) is an ordinary run directory `OUT/runs/<config>-seed<k>/` trained with
`vtjax.training.train` (which resumes from the latest checkpoint), evaluated with
`vtjax.eval.evaluation.evaluate` and scored per trial (`vtjax.eval.attribution.Attribution`).
A run is finished when `OUT/runs/<name>/suite-run.json` exists; finished runs are skipped,
unfinished ones resumed, so the suite can be killed at any moment and rerun. `OUT/suite.json`
records the suite, scale, seeds and overrides; a rerun with other settings is refused. The
report (`OUT/report/`) is rebuilt from the finished runs alone and says which are missing.

Several processes may run one suite on one OUT at once (on one machine or several sharing a file
system): each run is executed under its run directory's lock, so each is trained by one
process and the others skip it (`work_through`); suite.json and the report are updated under
OUT's shared lock. docs/experiments.md gives the commands.

Once every run is finished, each group's information ceilings (the oracles of `vtjax.ceilings`)
are computed once, under the lock of `OUT/ceilings/<group>/`, and cached in its
`ceilings.json`; the report reads that cache only. Recorded data has no ceilings: the cache
says so and the report prints it.
"""
