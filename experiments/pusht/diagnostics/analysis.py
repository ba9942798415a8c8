"""Checks behind experiments/pusht/README.md and diagnostics/README.md, computed from the evaluated runs.

* ``do_nothing``: the score of a policy that never moves the block (the initial coverage of the goal),
  over the same fixed episode seeds as the evaluation (100000 ...).
* ``episode_difference_vs_original``: per run and setup, the mean |score(setup) - score(original)|
  over episodes with the same seed (same initial state, same noise), and the fraction of episodes
  (among those where either score is non-zero) that agree within 0.01. For EquiBot under P (a pure
  translation, which needs no rotation of the noise) translation equivariance predicts agreement up
  to float32 rounding, which contact dynamics can amplify. Under R the episodes agree as well when
  the evaluation rotates the noise with the scene (``equibot eval``'s default since 2026-12-16).
  Setups evaluated beyond the five (``S_uniform``, ``RSP_uniform``) are included when present.
* ``scale_anisotropy``: per run, how the loss under the non-uniform ``S`` depends on how far the
  episode's scale is from uniform. Each episode's scene is redrawn from its seed (the setups are
  deterministic in the seed) and its xy aspect ratio max(sx, sy) / min(sx, sy) read off; reported:
  the mean score(S) - score(original) for the episodes below and above the median aspect ratio, and
  the correlation of that difference with the aspect ratio. A uniform scale is a similarity, so an
  equivariant policy loses nothing from it; a stretched T is a block it has never seen.

    python experiments/pusht/diagnostics/analysis.py --work runs/exp_pusht_v2 --out experiments/pusht/diagnostics/analysis.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from equibot.envs.ood import OOD_SETUPS
from equibot.envs.pusht import PushTEnv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/exp_pusht")
    ap.add_argument("--out", default="experiments/pusht/diagnostics/analysis.json")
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
        for setup in [name for name in OOD_SETUPS if name != "original"]:
            path = run / "eval" / f"{setup}.json"
            if path.exists():
                eps = json.loads(path.read_text())["episodes"]
                diff = np.array([abs(e["score"] - ref[e["seed"]]) for e in eps])
                moved = np.array([ref[e["seed"]] > 0 or e["score"] > 0 for e in eps])  # skip 0-vs-0 episodes
                out.setdefault("episode_difference_vs_original", {}).setdefault(run.name, {})[setup] = {
                    "mean_abs_diff": float(diff.mean()),
                    "within_0.01_of_nonzero_episodes": float(np.mean(diff[moved] < 0.01)) if moved.any() else None,
                }
        s_path = run / "eval" / "S.json"
        if s_path.exists():
            out.setdefault("scale_anisotropy", {})[run.name] = _anisotropy(json.loads(s_path.read_text())["episodes"], ref)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


def _anisotropy(episodes: list[dict], ref: dict[int, float]) -> dict:
    """Score(S) - score(original) per episode against the xy aspect ratio of the episode's S scene."""
    env = PushTEnv(scene="S")
    aspect, diff = [], []
    for e in episodes:
        env.reset(seed=e["seed"])
        sx, sy = env.unwrapped.scene_transform.scale[:2]
        aspect.append(max(sx, sy) / min(sx, sy))
        diff.append(e["score"] - ref[e["seed"]])
    aspect, diff = np.array(aspect), np.array(diff)
    low = aspect <= np.median(aspect)
    return {
        "n": len(diff),
        "median_aspect": float(np.median(aspect)),
        "mean_diff_low_aspect": float(diff[low].mean()),
        "mean_diff_high_aspect": float(diff[~low].mean()),
        "corr_diff_aspect": float(np.corrcoef(aspect, diff)[0, 1]) if diff.std() > 0 else None,
    }


if __name__ == "__main__":
    main()
