"""Checks behind experiments/pusht/README.md, computed from the evaluated runs.

* ``do_nothing``: the score of a policy that never moves the block (the initial coverage of the goal),
  over the same fixed episode seeds as the evaluation (100000 ...).
* ``episode_difference_vs_original``: per run and setup, the mean |score(setup) - score(original)|
  over episodes with the same seed (same initial state, same noise), and the fraction of episodes
  (among those where either score is non-zero) that agree within 0.01. For EquiBot under P (a pure
  translation, which needs no rotation of the noise) translation equivariance predicts agreement up
  to float32 rounding, which contact dynamics can amplify. Under R the episodes agree as well when
  the evaluation rotates the noise with the scene (``equibot eval``'s default since 2026-12-16); the
  committed ``analysis.json`` is of runs evaluated before that, with independent noise.

    python experiments/pusht/analysis.py --work runs/exp_pusht --out experiments/pusht/analysis.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from equibot.envs.pusht import PushTEnv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/exp_pusht")
    ap.add_argument("--out", default="experiments/pusht/analysis.json")
    ap.add_argument("--episodes", type=int, default=50)
    args = ap.parse_args()
    out: dict = {}
    for setup in ("original", "RSP"):
        env = PushTEnv(scene=setup)
        scores = [env.reset(seed=s)[1]["score"] for s in range(100_000, 100_000 + args.episodes)]
        out.setdefault("do_nothing", {})[setup] = {"mean": float(np.mean(scores)), "std": float(np.std(scores)), "n": len(scores)}
    for run in sorted(Path(args.work).glob("*_s*")):
        if not (run / "eval" / "original.json").exists():
            continue
        ref = {e["seed"]: e["score"] for e in json.loads((run / "eval" / "original.json").read_text())["episodes"]}
        for setup in ("R", "S", "P", "RSP"):
            path = run / "eval" / f"{setup}.json"
            if path.exists():
                eps = json.loads(path.read_text())["episodes"]
                diff = np.array([abs(e["score"] - ref[e["seed"]]) for e in eps])
                moved = np.array([ref[e["seed"]] > 0 or e["score"] > 0 for e in eps])  # skip 0-vs-0 episodes
                out.setdefault("episode_difference_vs_original", {}).setdefault(run.name, {})[setup] = {
                    "mean_abs_diff": float(diff.mean()),
                    "within_0.01_of_nonzero_episodes": float(np.mean(diff[moved] < 0.01)) if moved.any() else None,
                }
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
