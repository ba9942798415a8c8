r"""Does EquiBot's sample clipping hold back the Robomimic policies? Two measurements:

1. ``canonical_action_norms``: per task, the norm of each demonstration frame's linear velocity in
   the canonical frame EquiBot's diffusion runs in (|v| · target_norm / r, with r the frame's mean
   cloud radius and target_norm fitted as in training); the share of frames beyond the unit ball
   that ``per_vector_norm`` clipping at 1 assumes.
2. ``clip_modes``: the action error of one trained run on windows of its own training
   demonstrations (:func:`equibot.evaluation.offline.heldout_action_error`) when sampling with
   clipping at 1 (the default), at 2, or none.

    python experiments/robomimic/diagnostics/clip_check.py --work runs/exp_robomimic --run can/equibot_n25_s0 \\
        --out experiments/robomimic/diagnostics/steps400/clip_check.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from equibot.data.normalize import fit_equibot
from equibot.data.store import EpisodeStore
from equibot.evaluation.offline import heldout_action_error
from equibot.evaluation.protocol import list_checkpoints
from equibot.io import atomic_write_text
from equibot.policies import load_policy


def canonical_norms(data: Path, num_demos: int) -> dict:
    store = EpisodeStore.open(data)
    try:
        d = store.load(["pc", "state", "action"])
        stop = int(store.episode_ends[num_demos - 1])
        layout_s, layout_a = store.state_layout, store.action_layout
    finally:
        store.close()
    pc, state, action = (d[k][:stop].astype(np.float64) for k in ("pc", "state", "action"))
    target = fit_equibot(pc, state, action, layout_s, layout_a)["target_norm"]
    radius = np.linalg.norm(pc - pc.mean(1, keepdims=True), axis=-1).mean(1)
    v = np.linalg.norm(action[:, layout_a.slices["lin_vel"]], axis=1)
    c = v * target / radius
    return {"frames": int(stop), "share_beyond_1": float((c > 1).mean()), "p99": float(np.percentile(c, 99)),
            "max": float(c.max()), "radius_min_mean_max": [float(radius.min()), float(radius.mean()), float(radius.max())]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("runs/exp_robomimic"))
    ap.add_argument("--run", default="can/equibot_n25_s0", help="a run under --work, TASK/METHOD_nN_sS")
    ap.add_argument("--tasks", nargs="+", default=["can", "square"])
    ap.add_argument("--num-demos", type=int, default=100, help="demonstrations the canonical norms are measured on")
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--out", type=Path, default=Path("experiments/robomimic/diagnostics/steps400/clip_check.json"))
    args = ap.parse_args()
    out = {"canonical_action_norms": {t: canonical_norms(args.work / f"{t}_demos.zarr", args.num_demos) for t in args.tasks}}
    run = args.work / args.run
    task = args.run.split("/")[0]
    n = int(run.name.split("_n")[1].split("_")[0])
    policy = load_policy(list_checkpoints(run)[-1])
    out["clip_modes"] = {"run": args.run, "episodes": f"0..{n - 1} (its training demonstrations)", "windows": args.windows}
    for mode, limit in (("per_vector_norm", 1.0), ("per_vector_norm", 2.0), ("none", 1.0)):
        policy.config = dataclasses.replace(policy.config, clip_sample=mode, clip_sample_range=limit)
        res = heldout_action_error(policy, args.work / f"{task}_demos.zarr", list(range(n)), num_windows=args.windows, seed=0)
        key = mode if mode == "none" else f"{mode}@{limit:g}"
        out["clip_modes"][key] = {f: round(v["mean"], 4) for f, v in res["fields"].items()}
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
