r"""Score every checkpoint of training runs: a learning curve (how many steps a task needs here).

For each run, each of its EMA checkpoints (``run/checkpoints/step_*``) and each setup, the
checkpoint plays ``--episodes`` episodes on the fixed evaluation seeds (100000, 100001, ...; the
same scenes as ``equibot eval``) and the episodes are recorded in ``--out`` (JSON). The file is
rewritten atomically after every (run, checkpoint, setup), and cells already in it are skipped, so an
interrupted or extended run (more checkpoints since) continues where it stopped, and runs trained
later (another seed, another session) can be added to the same file; its ``commands`` list keeps
every invocation that added cells. ``--figure``
draws mean score ± standard error against the training step, one line per run and setup.

``--by-method`` groups the runs by method instead: the mean over training seeds of each seed's
mean score, ± the std over seeds (the paper's training-stability figure).

Example (the Push T learning curve in experiments/pusht/diagnostics/README.md)::

    python experiments/learning_curve.py --runs runs/exp_pusht_v2/dp_s0 runs/exp_pusht_v2/equibot_s0 \\
        --setups original R S RSP --episodes 20 --out experiments/pusht/diagnostics/curve_v2.json \\
        --table experiments/pusht/diagnostics/curve_v2.md --figure experiments/pusht/diagnostics/curve_v2.png
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from datetime import datetime, timezone
from pathlib import Path

FORMAT = "equibot-learning-curve"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="training run directories (made by `equibot train`)")
    ap.add_argument("--setups", nargs="+", default=["original"])
    ap.add_argument("--episodes", type=int, default=20, help="episodes per checkpoint and setup")
    ap.add_argument("--workers", type=int, default=1, help="environment worker processes")
    ap.add_argument("--out", required=True, help="JSON file of per-episode results (read first, to resume)")
    ap.add_argument("--figure", help="also draw the curve into this PNG")
    ap.add_argument("--table", help="also write a markdown table (run x checkpoint, one column per setup) here")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the policy")
    ap.add_argument("--by-method", action="store_true",
                    help="figure and table per method (runs grouped by run.json's method): the mean over training "
                         "seeds of each seed's mean score, ± the std over seeds (the paper's training-stability plot)")
    args = ap.parse_args()

    import torch

    from equibot.evaluation.protocol import list_checkpoints
    from equibot.evaluation.rollout import evaluate
    from equibot.evaluation.stats import summarize
    from equibot.io import atomic_write_text
    from equibot.policies import load_policy
    from equibot.tasks import get_task

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    record = json.loads(out.read_text()) if out.exists() else {"format": FORMAT, "cells": []}
    if record.get("format") != FORMAT:
        raise SystemExit(f"{out} is not a learning-curve file ({FORMAT}); choose another --out")
    done = {(c["run"], c["checkpoint"], c["setup"]) for c in record["cells"] if c["episodes_n"] == args.episodes}
    record["cells"] = [c for c in record["cells"] if c["episodes_n"] == args.episodes]
    seeds = list(range(100_000, 100_000 + args.episodes))

    for run in map(Path, args.runs):
        meta_path = run / "run.json"
        if not meta_path.is_file():
            raise SystemExit(f"{run} is not a training run (no run.json); train one with `equibot train`")
        meta = json.loads(meta_path.read_text())
        task = get_task(meta["task"])
        try:
            task.check_setups(args.setups)
        except ValueError as e:
            raise SystemExit(str(e)) from None
        for ckpt in list_checkpoints(run):
            todo = [s for s in args.setups if (str(run), ckpt.name, s) not in done]
            if not todo:
                continue
            policy = load_policy(ckpt)
            for setup in todo:
                eps = evaluate(policy, task, setup, seeds, num_workers=args.workers, desc=f"{run.name} {ckpt.name} {setup}")
                s = summarize(eps)
                record["cells"].append({
                    "run": str(run), "task": meta["task"], "method": meta["method"], "seed": meta["seed"],
                    "checkpoint": ckpt.name, "step": int(ckpt.name.split("_")[-1]), "setup": setup,
                    "episodes_n": args.episodes, "mean": s["mean"], "std": s["std"],
                    "success_rate": s["success_rate"], "episodes": eps,
                })
                record["date"] = datetime.now(timezone.utc).strftime("%Y-%m-%d")
                command = "python " + " ".join(sys.argv)
                earlier = record.get("commands", [record["command"]] if "command" in record else [])
                record["commands"] = list(dict.fromkeys([*earlier, command]))
                record["command"] = command  # the latest
                atomic_write_text(out, json.dumps(record, indent=1) + "\n")
                print(f"{run.name} {ckpt.name} {setup}: {s['mean']:.3f} ± {s['std']:.3f}, success {s['success_rate']:.2f}")

    if args.figure:
        (draw_by_method if args.by_method else draw)(record, Path(args.figure))
    if args.table:
        atomic_write_text(Path(args.table), (table_by_method if args.by_method else table)(record))


def table(record: dict) -> str:
    """Markdown: one row per (run, checkpoint), one column per setup, cells "mean ± std (success %)"."""
    setups = list(dict.fromkeys(c["setup"] for c in record["cells"]))
    rows: dict[tuple[str, int], dict[str, dict]] = {}
    for c in record["cells"]:
        rows.setdefault((c["run"], c["step"]), {})[c["setup"]] = c
    n = sorted({c["episodes_n"] for c in record["cells"]})
    lines = [f"<!-- generated by experiments/learning_curve.py; {record.get('date', '')}; {', '.join(map(str, n))} episodes per cell -->",
             "", "| run | step | " + " | ".join(setups) + " |", "|---|---:|" + "---|" * len(setups)]
    for (run, step), cells in sorted(rows.items()):
        vals = [f"{cells[s]['mean']:.3f} ± {cells[s]['std']:.3f} ({100 * cells[s]['success_rate']:.0f} %)" if s in cells else ""
                for s in setups]
        lines.append(f"| {Path(run).name} | {step} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def by_method(record: dict) -> dict[tuple[str, str], dict[int, list[dict]]]:
    """``{(method, setup): {step: [the cells of that step, one per run]}}``."""
    out: dict[tuple[str, str], dict[int, list[dict]]] = {}
    for c in record["cells"]:
        out.setdefault((c["method"], c["setup"]), {}).setdefault(c["step"], []).append(c)
    return out


def _seed_stats(cells: list[dict]) -> tuple[float, float]:
    means = [c["mean"] for c in cells]
    mu = sum(means) / len(means)
    return mu, math.sqrt(sum((m - mu) ** 2 for m in means) / len(means))


def table_by_method(record: dict) -> str:
    """Markdown: one row per (method, step), one column per setup, cells "mean ± std over seeds [each seed's mean]"."""
    groups = by_method(record)
    setups = list(dict.fromkeys(c["setup"] for c in record["cells"]))
    n = sorted({c["episodes_n"] for c in record["cells"]})
    lines = [f"<!-- generated by experiments/learning_curve.py --by-method; {record.get('date', '')}; {', '.join(map(str, n))} "
             "episodes per checkpoint -->", "", "| method | step | seeds | " + " | ".join(setups) + " |",
             "|---|---:|---:|" + "---|" * len(setups)]
    methods = list(dict.fromkeys(c["method"] for c in record["cells"]))
    for m in methods:
        steps = sorted({st for (mm, _), by_step in groups.items() if mm == m for st in by_step})
        for st in steps:
            vals, k = [], 0
            for s in setups:
                cells = sorted(groups.get((m, s), {}).get(st, []), key=lambda c: c["seed"])
                if not cells:
                    vals.append("")
                    continue
                mu, sd = _seed_stats(cells)
                k = max(k, len(cells))
                vals.append(f"{mu:.3f} ± {sd:.3f} [" + ", ".join(f"{c['mean']:.2f}" for c in cells) + "]")
            lines.append(f"| {m} | {st} | {k} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def draw_by_method(record: dict, path: Path) -> None:
    """Mean over training seeds of each seed's mean score against the training step, shaded ± the std
    over seeds, one line per (method, setup)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for (method, setup), by_step in by_method(record).items():
        steps = sorted(by_step)
        stats = [_seed_stats(by_step[st]) for st in steps]
        mu = [m for m, _ in stats]
        sd = [s for _, s in stats]
        k = max(len(v) for v in by_step.values())
        line, = ax.plot(steps, mu, marker="o", label=f"{method} · {setup} ({k} seeds)")
        ax.fill_between(steps, [a - b for a, b in zip(mu, sd)], [a + b for a, b in zip(mu, sd)], color=line.get_color(), alpha=0.2)
    _save(fig, ax, "mean score (± std over training seeds)", path)


def draw(record: dict, path: Path) -> None:
    """Mean score ± standard error against the training step, one line per (run, setup)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines: dict[tuple[str, str], list[dict]] = {}
    for c in record["cells"]:
        lines.setdefault((c["run"], c["setup"]), []).append(c)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for (run, setup), cells in sorted(lines.items()):
        cells.sort(key=lambda c: c["step"])
        steps = [c["step"] for c in cells]
        means = [c["mean"] for c in cells]
        sems = [c["std"] / math.sqrt(c["episodes_n"]) for c in cells]
        ax.errorbar(steps, means, yerr=sems, marker="o", capsize=3, label=f"{Path(run).name} · {setup}")
    _save(fig, ax, "mean score (± s.e.)", path)


def _save(fig, ax, ylabel: str, path: Path) -> None:
    """Label a score-against-step figure and write it to ``path`` atomically."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)
    plt.close(fig)


if __name__ == "__main__":
    main()
