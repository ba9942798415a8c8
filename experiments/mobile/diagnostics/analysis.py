r"""Reference numbers behind experiments/mobile/README.md and its diagnostics, from the evaluated runs.

* ``do_nothing``: per task and setup, the final reward of a policy whose arms stand still
  (zero velocities, grippers open) through the evaluation's own rollout code, on the same fixed
  episode seeds (100000 ...). A learned policy has to beat it before its score means anything:
  flaps, cloth and box start where the scene puts them, not at zero reward.
* ``episode_difference_vs_original``: per run and setup, the mean |score(setup) − score(original)|
  over episodes with the same seed.
* ``paired_change_vs_original``: per run and setup, the mean of score(setup) − score(original)
  over the same seeds, its standard error and the per-episode values.

    python experiments/mobile/diagnostics/analysis.py --work runs/exp_mobile --out experiments/mobile/diagnostics/analysis_300_steps.json \
        [--dir close=runs/exp_mobile/close_lr1e-3] [--tasks close --episodes 10 --setups original RSP]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from equibot.envs.ood import OOD_SETUPS
from equibot.evaluation.offline import ConstantActionPolicy
from equibot.evaluation.protocol import list_checkpoints
from equibot.evaluation.rollout import evaluate
from equibot.evaluation.stats import paired_difference
from equibot.io import atomic_write_text
from equibot.policies import load_policy
from equibot.tasks import get_task

SETUPS = tuple(OOD_SETUPS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("runs/exp_mobile"), help="holds run_ood.py's --work of each task, <work>/<task>")
    ap.add_argument("--dir", action="append", default=[], metavar="TASK=PATH",
                    help="a task whose run_ood.py --work is elsewhere, e.g. close=runs/exp_mobile/close_lr1e-3")
    ap.add_argument("--out", type=Path, default=Path("experiments/mobile/diagnostics/analysis_300_steps.json"))
    ap.add_argument("--tasks", nargs="+", default=["fold", "cover", "close"])
    ap.add_argument("--episodes", type=int, default=2, help="the evaluation's episodes per setup")
    ap.add_argument("--setups", nargs="+", default=list(SETUPS), choices=SETUPS, help="the evaluation's setups")
    ap.add_argument("--do-nothing", action=argparse.BooleanOptionalAction, default=True,
                    help="roll out the standing-still reference (--no-do-nothing: only the per-episode differences)")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes for the standing-still rollouts")
    args = ap.parse_args()
    out = json.loads(args.out.read_text()) if args.out.exists() else {}  # resumable: finished cells are kept
    seeds = list(range(100_000, 100_000 + args.episodes))
    dirs = {t: args.work / t for t in args.tasks}
    for item in args.dir:
        task_name, sep, path = item.partition("=")
        if not sep or task_name not in dirs:
            raise SystemExit(f"--dir {item!r}: expected TASK=PATH with TASK one of {args.tasks}")
        dirs[task_name] = Path(path)
    for task_name in args.tasks:
        runs = sorted(p for p in dirs[task_name].glob("*_s*") if (p / "eval" / "original.json").exists())
        if not runs:
            print(f"{task_name}: no evaluated runs under {dirs[task_name]}, skipped")
            continue
        task = get_task(task_name)
        config = load_policy(list_checkpoints(runs[0])[-1]).config
        still = ConstantActionPolicy(config, np.zeros(config.action_layout.size, dtype=np.float32))
        ref = out.setdefault("do_nothing", {}).setdefault(task_name, {}) if args.do_nothing else {}
        for setup in args.setups if args.do_nothing else []:
            if setup in ref and ref[setup]["n"] == len(seeds):
                continue
            eps = evaluate(still, task, setup, seeds, num_workers=args.workers, desc=f"{task_name} do-nothing {setup}")
            scores = [e["score"] for e in eps]
            ref[setup] = {"mean": float(np.mean(scores)), "std": float(np.std(scores)), "n": len(scores), "scores": scores}
            atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
        for key in ("episode_difference_vs_original", "paired_change_vs_original"):
            out.setdefault(key, {})[task_name] = {}  # recomputed from these runs
        for run in runs:
            base = {e["seed"]: e["score"] for e in json.loads((run / "eval" / "original.json").read_text())["episodes"]}
            for setup in [st for st in args.setups if st != "original"]:
                path = run / "eval" / f"{setup}.json"
                if path.exists():
                    eps = json.loads(path.read_text())["episodes"]
                    signed = np.array([e["score"] - base[e["seed"]] for e in eps])
                    out.setdefault("episode_difference_vs_original", {}).setdefault(task_name, {}).setdefault(
                        run.name, {})[setup] = float(np.mean(np.abs(signed)))
                    # the paired mean change and its standard error (same seeds, so the scenes' own
                    # difficulty cancels): is a drop from the original score larger than its noise?
                    pair = paired_difference({e["seed"]: e["score"] for e in eps}, base)
                    out.setdefault("paired_change_vs_original", {}).setdefault(task_name, {}).setdefault(
                        run.name, {})[setup] = {"mean": pair["mean"], "stderr": pair["sem"], "n": pair["n"],
                                                "per_episode": pair["per_episode"]}
        atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(json.dumps({k: v for k, v in out.items() if k == "do_nothing"}, indent=1))


if __name__ == "__main__":
    main()
