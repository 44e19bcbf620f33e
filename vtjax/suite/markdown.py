"""The suite report's markdown: tables.md and findings.md from the report's JSON."""

from __future__ import annotations

from vtjax.eval import ablations, metric_registry, stats


def interval_cell(value: dict | None, digits: int = 4) -> str:
    if value is None:
        return "—"
    return f"{value['mean']:.{digits}f} [{value['low']:.{digits}f}, {value['high']:.{digits}f}]"


def tables_markdown(report: dict) -> str:
    lines = [
        f"# Tables (scale {report['scale']}, seeds {report['seeds']})",
        "",
        "Each cell: mean over seeds and test trials [95 % interval]. Method: "
        + report["method"]
        + ".",
        "",
    ]
    if report["missing"]:
        lines += [f"Missing runs ({len(report['missing'])}): {', '.join(report['missing'])}", ""]
    for table in report["tables"].values():
        for protocol, body in table["evals"].items():
            title = table["title"] + ("" if protocol == "default" else f" ({protocol})")
            names = [metric_registry.title(m) for m in table["metrics"]]
            lines += [f"## {title}", "", "| config | seeds | " + " | ".join(names) + " |"]
            lines.append("| --- | --- |" + " --- |" * len(names))
            for row in body["rows"]:
                values = [interval_cell(row["values"].get(m)) for m in table["metrics"]]
                lines.append(f"| {row['config']} | {row['seeds']} | " + " | ".join(values) + " |")
            copy = [interval_cell(body["copy_last_frame"].get(m)) for m in table["metrics"]]
            lines += ["| copy last frame | | " + " | ".join(copy) + " |", ""]
            attributed = [r for r in body["rows"] if r["attribution"]]
            if attributed:
                methods = [m for m in ablations.ABLATED if m != "copy_last_frame"]
                lines += [
                    "Attribution: moving-region MAE of the ablated input minus the intact model "
                    "(positive: the model uses that input).",
                    "",
                    "| config | " + " | ".join(methods) + " |",
                    "| --- |" + " --- |" * len(methods),
                ]
                for row in attributed:
                    got = [interval_cell(row["attribution"].get(m), 5) for m in methods]
                    lines.append(f"| {row['config']} | " + " | ".join(got) + " |")
                lines.append("")
        lines += ceilings_markdown(table["ceilings"])
    return "\n".join(lines)


# How tables.md names each oracle of `vtjax.ceilings` and the state of a group's ceilings.
ORACLE_NAMES = {
    "full": "full information",
    "no_condition": "without the condition ({condition})",
    "no_action": "without action",
    "none": "without both",
}
CEILING_STATUS = {
    "off": "Information ceilings: off (the suite's `ceilings` is false).",
    "not computed": "Information ceilings: not computed yet (`python -m vtjax.suite run` "
    "computes them once every run is finished).",
    "recorded": "Information ceilings: recorded data: no ceilings ({reason}).",
    "unavailable": "Information ceilings: none ({reason}).",
}


def ceilings_markdown(table: dict) -> list[str]:
    """A group's ceiling reference rows and input gains (`ceiling_table`), or its status line."""
    if table["status"] != "computed":
        return [CEILING_STATUS[table["status"]].format(reason=table.get("reason", "")), ""]
    lines = [
        "Information ceilings: what a perfect model reaches with and without each input, "
        f"moving-region MAE on the {table['split']} split, mean [95 % interval] over trials "
        f"({table['samples']} prior draws, {table['keep']} kept per window).",
        "",
        "| oracle | moving-region MAE |",
        "| --- | --- |",
    ]
    for oracle, value in table["oracles"].items():
        name = ORACLE_NAMES[oracle].format(condition=table["condition"])
        lines.append(f"| {name} | {interval_cell(value, 5)} |")
    lines.append("")
    if table["pairs"]:
        lines += [
            "Gain from one input (error without it minus with it, moving-region MAE): the "
            "oracle's, the trained models' (paired over test trials, seeds crossed) and the "
            "share of the oracle's gain the trained models recover.",
            "",
            "| input | with | without | oracle gain | trained gain | recovered |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for pair in table["pairs"]:
            recovered = "—" if pair["recovered"] is None else f"{pair['recovered']:.0%}"
            input_ = table["condition"] if pair["input"] == "condition" else "action"
            lines.append(
                f"| {input_} | {pair['with']} | {pair['without']} | "
                f"{interval_cell(pair['oracle_gap'], 5)} | {interval_cell(pair['model_gap'], 5)}"
                f" | {recovered} |"
            )
        lines.append("")
    return lines


# How findings.md words each expectation of a comparison (config A ... config B).
RELATION = {
    "better": "better than",
    "at_least_as_good": "at least as good as",
    "no_better": "no better than",
}


def findings_markdown(report: dict) -> str:
    lines = [f"# Findings (scale {report['scale']}, seeds {report['seeds']})", ""]
    lines += [
        "Each comparison is the improvement of A over B on the same test trials (positive: A "
        "better), mean [95 % interval]. Method: " + report["method"] + ". Verdicts: `better` is "
        "reproduced when the interval lies above 0 and contradicted when it lies below "
        "+margin (below 0, or a gain surely smaller than the margin); "
        "`at_least_as_good` is reproduced when the interval lies above -margin and contradicted "
        "when below it; `no_better` is reproduced when it lies below +margin and contradicted "
        "when above it; margin = 5 % of B's mean; a comparison with fewer than "
        f"{stats.MIN_SEEDS} seeds per config is inconclusive whatever its interval. A finding "
        "is reproduced when all its comparisons are, contradicted when any is.",
        "",
    ]
    protocol = report.get("protocol")
    if protocol:
        lines += [f"## Protocol check: {protocol['config']} on {protocol['metric']}", ""]
        if protocol["status"] == "missing":
            lines += ["Missing: no finished run of the proposed model.", ""]
        else:
            for baseline in ("copy_last_frame", "shuffled_action"):
                got = protocol.get(baseline)
                if got:
                    lines.append(
                        f"- over {baseline}: relative gain {interval_cell(got['relative'], 3)}, "
                        f"absolute {interval_cell(got['absolute'], 5)}"
                    )
            lines += [
                f"- requirement: gain over copy-last-frame >= {protocol['min_gain_over_copy']:.0%}"
                f" and gain over shuffled-action above 0: **{protocol['status']}**",
                "",
            ]
    for finding in report["findings"]:
        lines += [f"## ({finding['id']}) {finding['claim']}: **{finding['verdict']}**", ""]
        for c in finding["comparisons"]:
            where = "" if c["eval"] == "default" else f", {c['eval']}"
            head = f"- {c['a']} {RELATION[c['expect']]} {c['b']} on {c['metric']}{where}"
            if c["improvement"] is None:
                lines.append(f"{head}: missing runs")
                continue
            lines.append(
                f"{head}: {interval_cell(c['improvement'], 5)} ({c['relative']:+.1%} of B), "
                f"margin {c['margin']:.5f}, seeds {c['improvement']['seeds']}, trials "
                f"{c['improvement']['trials']}: {c['verdict']}"
            )
        lines += ["", sentence(finding), ""]
    if report["missing"]:
        lines += [f"Missing runs: {', '.join(report['missing'])}", ""]
    return "\n".join(lines)


def sentence(finding: dict) -> str:
    """One sentence of reasoning for a finding's verdict."""
    verdict = finding["verdict"]
    parts = [c for c in finding["comparisons"] if c["improvement"] is not None]
    if verdict == "missing" or not parts:
        return "Not judged: some of its runs are not finished."
    if verdict == "reproduced":
        return "Every comparison's interval lies on the side the paper's claim predicts."
    if verdict == "contradicted":
        bad = [c for c in parts if c["verdict"] == "contradicted"]
        small = [c for c in bad if c["expect"] == "better" and c["improvement"]["high"] >= 0]
        opposite = [c for c in bad if c not in small]
        said = []
        if opposite:
            pairs = ", ".join(f"{c['a']} vs {c['b']}" for c in opposite)
            said.append(f"The interval of {pairs} lies on the opposite side of the claim.")
        if small:
            pairs = ", ".join(f"{c['a']} vs {c['b']} (margin {c['margin']:.5f})" for c in small)
            said.append(
                f"The interval of {pairs} lies below the margin: the data rule out a gain as "
                "large as the margin."
            )
        return " ".join(said)
    unsure = [c for c in parts if c["verdict"] == "inconclusive"]
    few = [c for c in unsure if c["improvement"]["seeds"] < stats.MIN_SEEDS]
    if few:
        return (
            f"Fewer than {stats.MIN_SEEDS} seeds per config for "
            + ", ".join(f"{c['a']} vs {c['b']}" for c in few)
            + ": an interval from one training per config leaves out the variation between"
            " trainings, so it cannot be judged yet."
        )
    said = (
        "The interval of "
        + ", ".join(f"{c['a']} vs {c['b']}" for c in unsure)
        + " straddles the decision bound: these seeds and trials cannot tell."
    )
    projected = [projection_phrase(c) for c in unsure if c.get("seeds_to_decide")]
    if projected:
        said += (
            " Projected from the spreads of these seeds, if the means stayed (a rough guide: "
            'docs/experiments.md, "Statistics"): ' + "; ".join(projected) + "."
        )
    return said


def projection_phrase(comparison: dict) -> str:
    """What `stats.seeds_to_decide` says of one inconclusive comparison, in words."""
    p, name = comparison["seeds_to_decide"], f"{comparison['a']} vs {comparison['b']}"
    trials = comparison["improvement"]["trials"]
    if p["seeds"] is None:  # the between-trial spread alone keeps the interval across
        return (
            f"{name} would stay undecided with any number of seeds on these {trials} test "
            f"trials (their spread alone leaves ±{p['trial_half_width']:.5f}; deciding needs "
            f"±{p['needed_half_width']:.5f})"
        )
    count = f"more than {p['seeds']}" if p["more_than"] else f"about {p['seeds']}"
    return f"{name} would need {count} seeds per config"
