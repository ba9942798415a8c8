r"""The latency experiment's table: score against injected latency, with and without the latency rule.

Reads ``results.json`` (schema ``{task: {method: {setup: {"latency_<k>": {"rule": {mean, std,
success_rate, n}, "no_rule": {...}}}}}}``, as ``run_latency.py`` and ``equibot report --records``
write it) and writes a markdown table: one row per task, method and setup, one column per latency,
each cell ``rule / no rule`` mean score, and the rule's gain averaged over the latencies ``k > 0``;
with ``--records``, a second table of the gain per latency paired episode by episode (the two
schedules play the same seeds, scenes and diffusion noise), mean ± standard error.

    python experiments/deploy/latency_table.py experiments/deploy/results.json \
        --records experiments/deploy/records.jsonl --out experiments/deploy/results.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from equibot.evaluation.stats import paired_difference

TASK_NAMES = {"pusht": "Push T", "fold": "Cloth Folding"}
METHOD_NAMES = {"equibot": "EquiBot", "dp": "DP"}
SETUP_NAMES = {"original": "Original", "RSP": "R+S+P"}


def _order(keys, names: dict) -> list:
    """``keys`` in the order of ``names`` (the README's), unknown keys after, sorted."""
    known = [k for k in names if k in keys]
    return known + sorted(k for k in keys if k not in names)


def latencies(results: dict) -> list[int]:
    """Every injected latency (control periods) present anywhere in ``results``, sorted."""
    ks = {int(k.removeprefix("latency_")) for t in results.values() for m in t.values() for s in m.values() for k in s}
    return sorted(ks)


def markdown(results: dict) -> str:
    """The table (see the module docstring) as markdown text."""
    ks = latencies(results)
    head = ["task", "method", "setup"] + [f"k = {k}" for k in ks] + ["rule − no rule, mean over k > 0", "n"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in _order(results, TASK_NAMES):
        for method in _order(results[task], METHOD_NAMES):
            for setup in _order(results[task][method], SETUP_NAMES):
                cells = results[task][method][setup]
                row = [TASK_NAMES.get(task, task), METHOD_NAMES.get(method, method), SETUP_NAMES.get(setup, setup)]
                gains, ns = [], set()
                for k in ks:
                    c = cells.get(f"latency_{k}", {})
                    rule, no_rule = c.get("rule"), c.get("no_rule")
                    if rule is None or no_rule is None:
                        row.append("–")
                        continue
                    ns.update((rule["n"], no_rule["n"]))
                    if k == 0:
                        row.append(f"{rule['mean']:.3f}")
                    else:
                        row.append(f"{rule['mean']:.3f} / {no_rule['mean']:.3f}")
                        gains.append(rule["mean"] - no_rule["mean"])
                row.append(f"{sum(gains) / len(gains):+.3f}" if gains else "–")
                row.append("/".join(str(n) for n in sorted(ns)) or "–")
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def paired_gains(records: list[dict]) -> dict:
    """``{(task, method, setup): {k: (mean, standard error, n)}}``: the rule's gain, rule − no rule,
    paired episode by episode (the same seed, scene and diffusion noise under both schedules)."""
    by_cell: dict[tuple, dict[int, float]] = {}
    for r in records:
        task, method, setup, latency, rule = r["cell"]
        by_cell.setdefault((task, method, setup, int(latency.removeprefix("latency_")), rule), {})[r["seed"]] = r["score"]
    out: dict[tuple, dict[int, tuple[float, float, int]]] = {}
    for (task, method, setup, k, rule), scores in sorted(by_cell.items(), key=lambda kv: kv[0][3]):
        other = by_cell.get((task, method, setup, k, "no_rule"))
        if rule != "rule" or k == 0 or other is None:
            continue
        if not set(scores) & set(other):
            continue
        pair = paired_difference(scores, other)
        se = pair["sem"] if pair["sem"] is not None else float("nan")
        out.setdefault((task, method, setup), {})[k] = (pair["mean"], se, pair["n"])
    return out


def paired_markdown(records: list[dict]) -> str:
    """The rule's paired gain per latency (mean ± standard error over episodes) as markdown text."""
    gains = paired_gains(records)
    ks = sorted({k for g in gains.values() for k in g})
    head = ["task", "method", "setup"] + [f"k = {k}" for k in ks]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    tasks = {t for t, _, _ in gains}
    keys = [(t, m, s) for t in _order(tasks, TASK_NAMES) for m in _order({m for tt, m, _ in gains if tt == t}, METHOD_NAMES)
            for s in _order({s for tt, mm, s in gains if (tt, mm) == (t, m)}, SETUP_NAMES)]
    for task, method, setup in keys:
        g = gains[task, method, setup]
        row = [TASK_NAMES.get(task, task), METHOD_NAMES.get(method, method), SETUP_NAMES.get(setup, setup)]
        row += [f"{g[k][0]:+.3f} ± {g[k][1]:.3f}" if k in g else "–" for k in ks]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path)
    ap.add_argument("--records", type=Path, help="the per-episode records (records.jsonl): adds the rule's paired gain per latency")
    ap.add_argument("--out", type=Path, help="markdown file (default: print)")
    a = ap.parse_args()
    text = markdown(json.loads(a.results.read_text()))
    if a.records:
        from equibot.evaluation.records import read_records

        text += "\nThe rule's gain, rule − no rule, paired episode by episode (mean ± standard error):\n\n"
        text += paired_markdown(read_records(a.records))
    if a.out:
        from equibot.io import atomic_write_text

        atomic_write_text(a.out, text)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
