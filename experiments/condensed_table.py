r"""Print an experiment's results.json as the READMEs' condensed table (markdown, to stdout).

One row per method (in the file's order, or ``--methods``' order), one column per setup; a cell is
the mean episode score pooled over training seeds, ± the std over the training seeds' means where
there are several seeds, and the success rate in brackets. ``results.md`` beside the JSON (written
by ``equibot report``) has the episode std, the intervals and each seed's mean.

    python experiments/condensed_table.py experiments/pusht/results.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_SETUPS = ["original", "R", "S", "P", "RSP"]


def cell(c: dict) -> str:
    """``mean[ ± std over seeds] (success %)`` for one (method, setup) entry of results.json."""
    seeds = c.get("train_seeds") or {}
    spread = f" ± {c['seed_std']:.3f}" if len(seeds) > 1 else ""
    return f"{c['mean']:.3f}{spread} ({100 * c['success_rate']:.0f} %)"


def condensed(results: dict, methods: list[str] | None = None, setups: list[str] | None = None) -> str:
    """The markdown table of ``results`` (``{method: {setup: {mean, success_rate, train_seeds, seed_std}}}``)."""
    from equibot.evaluation.report import method_display_name, setup_display_name

    methods = methods or list(results)
    missing = [m for m in methods if m not in results]
    if missing:
        raise SystemExit(f"no results for {', '.join(missing)} in the file; it has {', '.join(results)}")
    setups = setups or [s for s in DEFAULT_SETUPS if any(s in results[m] for m in methods)]
    lines = ["| Method | training seeds | " + " | ".join(setup_display_name(s) for s in setups) + " |",
             "|---|---|" + "---|" * len(setups)]
    for m in methods:
        n_seeds = max(len(results[m][s].get("train_seeds") or {}) for s in setups if s in results[m])
        cells = [cell(results[m][s]) if s in results[m] else "" for s in setups]
        lines.append(f"| {method_display_name(m)} | {n_seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", help="an experiment's results.json (written by `equibot report`)")
    ap.add_argument("--methods", nargs="+", help="rows, in this order (default: every method in the file)")
    ap.add_argument("--setups", nargs="+", help="columns (default: Original, R, S, P, R+S+P where present)")
    args = ap.parse_args()
    path = Path(args.results)
    if not path.is_file():
        raise SystemExit(f"{path} does not exist; `equibot report --records ... --out DIR` writes DIR/results.json")
    sys.stdout.write(condensed(json.loads(path.read_text()), args.methods, args.setups))


if __name__ == "__main__":
    main()
