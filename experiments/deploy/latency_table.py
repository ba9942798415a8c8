r"""The latency experiment's table: score against injected latency, with and without the latency rule.

Reads ``results.json`` (schema ``{task: {method: {setup: {"latency_<k>": {"rule": {mean, std,
success_rate, n}, "no_rule": {...}}}}}}``, as ``run_latency.py`` and ``equibot report --records``
write it) and writes a markdown table: one row per task, method and setup, one column per latency,
each cell ``rule / no rule`` mean score, and the rule's gain summed over the latencies ``k > 0``.

    python experiments/deploy/latency_table.py experiments/deploy/results.json --out experiments/deploy/results.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TASK_NAMES = {"pusht": "Push T", "fold": "Cloth Folding"}
METHOD_NAMES = {"equibot": "EquiBot", "dp": "DP"}
SETUP_NAMES = {"original": "Original", "RSP": "R+S+P"}


def latencies(results: dict) -> list[int]:
    """Every injected latency (control periods) present anywhere in ``results``, sorted."""
    ks = {int(k.removeprefix("latency_")) for t in results.values() for m in t.values() for s in m.values() for k in s}
    return sorted(ks)


def markdown(results: dict) -> str:
    """The table (see the module docstring) as markdown text."""
    ks = latencies(results)
    head = ["task", "method", "setup"] + [f"k = {k}" for k in ks] + ["rule − no rule, mean over k > 0", "n"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, by_method in results.items():
        for method, by_setup in by_method.items():
            for setup, cells in by_setup.items():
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path)
    ap.add_argument("--out", type=Path, help="markdown file (default: print)")
    a = ap.parse_args()
    text = markdown(json.loads(a.results.read_text()))
    if a.out:
        from equibot.io import atomic_write_text

        atomic_write_text(a.out, text)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
