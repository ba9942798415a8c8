r"""Every run's paired change from its Original episodes, from an experiment's committed records.

For each run in the records (``equibot.evaluation.records``) and each of its setups other than
Original: the mean of score(setup) − score(original) over the episode seeds both have, its
standard error, and in how many seeds it is higher and lower
(:func:`equibot.evaluation.stats.paired_difference`; the last checkpoint of the run when it has
several). The same numbers as ``analysis.py``'s ``paired_change_vs_original``, without the runs.

    python experiments/mobile/diagnostics/paired_changes.py experiments/mobile/close/comparison/records.jsonl \
        --out experiments/mobile/close/comparison/paired_changes.json
    python experiments/mobile/diagnostics/paired_changes.py experiments/mobile/fold/comparison/records_s*.jsonl \
        --out experiments/mobile/fold/comparison/paired_changes.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from equibot.evaluation.records import read_records
from equibot.evaluation.stats import paired_difference
from equibot.io import atomic_write_text


def paired_changes(rows: list[dict]) -> dict[str, dict[str, dict]]:
    """``{run: {setup: {"mean", "sem", "n", "higher", "lower"}}}`` from records ``rows``."""
    by_run: dict[str, dict[str, dict[int, float]]] = {}
    last: dict[str, str] = {}
    for r in rows:
        last[r["run"]] = max(last.get(r["run"], ""), str(r.get("checkpoint", "")))
    for r in rows:
        if str(r.get("checkpoint", "")) == last[r["run"]]:
            by_run.setdefault(r["run"], {}).setdefault(r["cell"][-1], {})[int(r["seed"])] = float(r["score"])
    out = {}
    for run, setups in sorted(by_run.items()):
        if "original" not in setups:
            continue
        out[run] = {}
        for setup, scores in setups.items():
            if setup != "original":
                d = paired_difference(scores, setups["original"])
                out[run][setup] = {k: d[k] for k in ("mean", "sem", "n", "higher", "lower")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", type=Path, nargs="+", help="records files (JSON lines), read together")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    out = paired_changes([row for path in args.records for row in read_records(path)])
    for run, setups in out.items():
        print(run, ", ".join(f"{s} {v['mean']:+.3f} ± {v['sem']:.3f}" for s, v in setups.items()))
    atomic_write_text(args.out, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
