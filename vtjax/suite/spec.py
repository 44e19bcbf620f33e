"""Suite files: their schema, `validate` and `load_suite`, and the names of the files a suite
run writes (`DONE`, `CEILINGS_FILE`, `SHARED_LOCK`)."""

from __future__ import annotations

import json
import pathlib

from vtjax import ceilings
from vtjax.errors import VtjaxError
from vtjax.eval import stats

SUITES_DIR = pathlib.Path(__file__).resolve().parents[2] / "configs" / "suites"
SUITE_KEYS = {
    "description",
    "seeds",
    "scales",
    "groups",
    "findings",
    "protocol",
    "controls",
    "ceilings",
}
GROUP_KEYS = {"title", "configs", "eval", "metrics", "figure", "target"}
FINDING_KEYS = {"id", "claim", "comparisons", "summary"}
COMPARISON_KEYS = {"group", "a", "b", "metric", "expect", "eval", "margin"}
PROTOCOL_KEYS = {"group", "config", "metric", "min_gain_over_copy"}
CONTROL_KEYS = {"control", "group", "sense", "with", "without"}
# The input a control measures: the condition sense (the group's target's other sense) or action.
CONTROL_SENSES = ("vision", "tactile", "action")
CEILING_KEYS = {"samples", "keep", "seed", "workers"}
CEILINGS_FILE = "ceilings.json"
# The score the ceilings, the input gains and the controls are compared on.
CEILING_METRIC = "mae_moving"
PROTOCOLS = ("default", "occluded")
DONE = "suite-run.json"
# OUT/suite.json and OUT/report/ are updated under this lock, by one process at a time.
SHARED_LOCK = ".suite.lock"
# How often a process whose remaining runs are all held by other processes looks again.
POLL_SECONDS = 10.0


class SuiteError(VtjaxError, ValueError):
    """A suite file, option or output folder is invalid; the message says which and the fix."""


# --------------------------------------------------------------------------------------------
# Suite files


def _check_keys(where: str, value: dict, allowed: set[str], required: set[str]) -> None:
    if not isinstance(value, dict):
        raise SuiteError(f"{where}: expected a JSON object")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise SuiteError(f"{where}: unknown keys {unknown}; valid: {sorted(allowed)}")
    missing = sorted(required - set(value))
    if missing:
        raise SuiteError(f"{where}: missing keys {missing}")


def suite_path(name: str | pathlib.Path) -> pathlib.Path:
    """A suite file: a path, or a name in configs/suites/ (with or without .json)."""
    path = pathlib.Path(name)
    candidates = [path, path.with_suffix(".json"), SUITES_DIR / path, SUITES_DIR / f"{path}.json"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    raise SuiteError(f"suite {name!r} not found; the suites in {SUITES_DIR}: {list_suites()}")


def list_suites() -> list[str]:
    return sorted(p.stem for p in SUITES_DIR.glob("*.json"))


def _group_with(at: str, groups: dict, entry: dict, sides: tuple[str, ...]) -> dict:
    """The group `entry["group"]` names, checked to hold the configs `entry` names in `sides`."""
    group = groups.get(entry["group"])
    if group is None:
        raise SuiteError(f"{at}: unknown group {entry['group']!r}; valid: {list(groups)}")
    for side in sides:
        if entry[side] not in group["configs"]:
            raise SuiteError(
                f"{at}: {side}={entry[side]!r} is not a config of group "
                f"{entry['group']!r}: {group['configs']}"
            )
    return group


def validate(suite: dict, where: str) -> dict:
    """Checks a suite's structure and cross-references; returns it unchanged."""
    _check_keys(where, suite, SUITE_KEYS, {"scales", "groups", "seeds"})
    for scale, spec in suite["scales"].items():
        _check_keys(f"{where}: scales.{scale}", spec, {"configs", "set", "note"}, {"configs"})
    groups = suite["groups"]
    for name, group in groups.items():
        _check_keys(f"{where}: groups.{name}", group, GROUP_KEYS, {"title", "configs"})
        bad = [v for v in group.get("eval", ["default"]) if v not in PROTOCOLS]
        if bad:
            raise SuiteError(f"{where}: groups.{name}.eval {bad}: choose from {PROTOCOLS}")
    for i, finding in enumerate(suite.get("findings", [])):
        at = f"{where}: findings[{i}]"
        _check_keys(at, finding, FINDING_KEYS, {"id", "claim", "comparisons"})
        for j, comparison in enumerate(finding["comparisons"]):
            cat = f"{at}.comparisons[{j}]"
            _check_keys(cat, comparison, COMPARISON_KEYS, {"group", "a", "b", "metric", "expect"})
            group = _group_with(cat, groups, comparison, ("a", "b"))
            if comparison["expect"] not in stats.EXPECTATIONS:
                raise SuiteError(f"{cat}: expect must be one of {stats.EXPECTATIONS}")
            if comparison.get("eval", "default") not in group.get("eval", ["default"]):
                raise SuiteError(f"{cat}: eval {comparison['eval']!r} is not run by its group")
    if "protocol" in suite:
        _check_keys(f"{where}: protocol", suite["protocol"], PROTOCOL_KEYS, PROTOCOL_KEYS)
    names = [control.get("control") for control in suite.get("controls", [])]
    for i, control in enumerate(suite.get("controls", [])):
        at = f"{where}: controls[{i}]"
        _check_keys(at, control, CONTROL_KEYS, CONTROL_KEYS)
        if names.count(control["control"]) > 1:
            raise SuiteError(f"{at}: control {control['control']!r} is named twice")
        _group_with(at, groups, control, ("with", "without"))
        if control["sense"] not in CONTROL_SENSES:
            raise SuiteError(f"{at}: sense {control['sense']!r}: choose from {CONTROL_SENSES}")
    setting = suite.get("ceilings", {})
    if setting is not False:
        at = f"{where}: ceilings (an object, or false for none)"
        _check_keys(at, setting, CEILING_KEYS, set())
        bad = [k for k, v in setting.items() if not isinstance(v, int) or v < 0]
        if bad:
            raise SuiteError(f"{where}: ceilings.{bad[0]}: give a non-negative integer")
        samples = setting.get("samples", ceilings.DEFAULT_SAMPLES)
        if not 1 <= setting.get("keep", ceilings.DEFAULT_KEEP) <= samples:
            raise SuiteError(f"{where}: ceilings.keep must be in 1..samples ({samples})")
    return suite


def load_suite(name: str | pathlib.Path) -> tuple[dict, pathlib.Path]:
    path = suite_path(name)
    try:
        suite = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SuiteError(f"{path}: invalid JSON at line {err.lineno}: {err.msg}") from None
    return validate(suite, str(path)), path
