r"""Each test episode's score against how its scene was transformed, from the committed records.

Two properties of an episode's scene transform, read off after redrawing the scene from the episode
seed (the setups are deterministic in the seed):

* **|t|, how far the transform moves the world origin.** Push T's OOD setups rotate and scale the
  scene about the workspace centre c = (256, 256), not about the world origin (0, 0), and P adds an
  offset. Written about the origin, every scene transform is ``x -> A x + t`` with
  ``A = Rz(yaw) diag(scale)`` and ``t = c + offset - A c`` (the image of the origin), so R and S,
  not only P, contain a translation, of up to 2|c| = 724 px under R. A policy equivariant to
  rotation and scale about the origin but not to translation (``equibot_no_trans``) should lose its
  score as |t| grows, in every setup; EquiBot should not.
* **s, the scene's mean scale** (the geometric mean of the x and y scales, 1 in the original scene,
  1-2 under S and R+S+P). A policy without scale equivariance (``equibot_no_scale``) should lose
  its score as s grows; EquiBot, whose remaining loss under S is the non-uniform stretch
  (``analysis.py``'s ``scale_anisotropy``), should depend on it much less.

Per method: the mean score of the original scene's episodes (|t| = 0, s = 1); pooled over the
setups that vary the quantity (R, S, P, R+S+P for |t|; S, R+S+P for s), the mean score in bands of
it; and per setup the correlation of the score with it.

    python experiments/pusht/diagnostics/scene_dependence.py --records experiments/pusht/records.jsonl \
        --methods equibot equibot_no_trans equibot_no_scale --seed 0 \
        --out experiments/pusht/diagnostics/scene_dependence.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from equibot.envs.pusht import PushTEnv
from equibot.evaluation.records import read_records
from equibot.io import atomic_write_text

#: quantity -> (the setups that vary it, the band edges for the pooled table)
QUANTITIES = {
    "shift_px": (("R", "S", "P", "RSP"), (0.0, 100.0, 200.0, 400.0, 800.0, math.inf)),
    "mean_scale": (("S", "RSP"), (1.0, 1.25, 1.5, 1.75, 2.0)),
}
# Bands are [lo, hi), the last one [lo, hi] (a scale of exactly 2 belongs to it).


def scene_properties(setup: str, seeds: list[int]) -> dict[int, dict[str, float]]:
    """Per episode seed: ``shift_px`` (|t|, the xy distance the transform moves the world origin) and
    ``mean_scale`` (sqrt(sx * sy)) of the scene that ``setup`` draws for that seed."""
    env = PushTEnv(scene=setup)
    out = {}
    for seed in seeds:
        env.reset(seed=seed)
        transform = env.unwrapped.scene_transform
        t = transform.apply_points(np.zeros((1, 3)))[0, :2]
        out[seed] = {"shift_px": float(np.linalg.norm(t)), "mean_scale": transform.mean_scale}
    return out


def _corr(x: np.ndarray, y: np.ndarray) -> float | None:
    return float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--records", default="experiments/pusht/records.jsonl", help="per-episode records (JSON lines)")
    ap.add_argument("--methods", nargs="+", required=True, help="method keys of the records' cells")
    ap.add_argument("--seed", type=int, default=0, help="training seed whose episodes are read")
    ap.add_argument("--out", default="experiments/pusht/diagnostics/scene_dependence.json")
    args = ap.parse_args()
    path = Path(args.records)
    try:
        records = read_records(path)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None
    out: dict = {
        "command": f"python experiments/pusht/diagnostics/scene_dependence.py --records {args.records} "
        f"--methods {' '.join(args.methods)} --seed {args.seed} --out {args.out}",
        "train_seed": args.seed,
        "methods": {},
    }
    scenes: dict[str, dict[int, dict[str, float]]] = {}
    for method in args.methods:

        def episodes(setup: str) -> list[dict]:
            eps = [r for r in records if r["cell"] == [method, setup] and r.get("train_seed") == args.seed]
            if not eps:
                raise SystemExit(f"no records for {method} (training seed {args.seed}) under {setup} in {path}")
            return eps

        original = np.array([r["score"] for r in episodes("original")])
        result: dict = {"original": {"n": len(original), "mean_score": float(original.mean())}}
        for quantity, (setups, edges) in QUANTITIES.items():
            pooled_scores, pooled_values = [], []
            per_setup = {}
            for setup in setups:
                eps = episodes(setup)
                if setup not in scenes:
                    scenes[setup] = scene_properties(setup, sorted({r["seed"] for r in records if r["cell"][1] == setup}))
                scores = np.array([r["score"] for r in eps])
                values = np.array([scenes[setup][r["seed"]][quantity] for r in eps])
                per_setup[setup] = {"n": len(scores), "mean_score": float(scores.mean()), "corr": _corr(values, scores)}
                pooled_scores.append(scores)
                pooled_values.append(values)
            scores, values = np.concatenate(pooled_scores), np.concatenate(pooled_values)
            bands = []
            for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
                k = (values >= lo) & ((values < hi) | ((values == hi) & (i == len(edges) - 2)))
                bands.append({"range": [lo, hi if math.isfinite(hi) else None], "n": int(k.sum()),
                              "mean_score": float(scores[k].mean()) if k.any() else None})
            result[quantity] = {"setups": list(setups), "bands": bands, "per_setup": per_setup,
                                "corr_pooled": _corr(values, scores)}
        out["methods"][method] = result
    atomic_write_text(Path(args.out), json.dumps(out, indent=2) + "\n")
    for method, result in out["methods"].items():
        print(f"{method}: original {result['original']['mean_score']:.3f} (n {result['original']['n']})")
        for quantity in QUANTITIES:
            q = result[quantity]
            bands = "  ".join(
                f"[{b['range'][0]:g}, {'inf' if b['range'][1] is None else format(round(b['range'][1], 2), 'g')}): "
                + ("-" if b["mean_score"] is None else f"{b['mean_score']:.3f}") + f" (n {b['n']})"
                for b in q["bands"]
            )
            corr = {s: None if c["corr"] is None else round(c["corr"], 2) for s, c in q["per_setup"].items()}
            print(f"  {quantity} over {', '.join(q['setups'])}: {bands}\n    correlation per setup {corr}")


if __name__ == "__main__":
    main()
