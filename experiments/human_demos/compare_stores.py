r"""What the human-demonstration store gives a policy, against the scripted store of the same scenes.

The synthetic human recordings (``equibot human-demos synthesize``, env seeds 0, 1, ...) film a
hand performing the scripted demonstrator's motion in the same scenes as the scripted
demonstrations (``equibot demos``, env seeds 0, 1, ...), so episode ``i`` of one store and the
episode of seed ``i`` of the other show the same fold. Frame by frame (both at the task's 5 Hz
control rate, compared over the shorter episode), this measures how the processed human data
differs from the robot's own: end-effector positions, linear-velocity actions (difference, and
the human speed as a fraction of the robot's), gripper states and commands, and frame counts.

    python experiments/human_demos/compare_stores.py --human runs/exp_human_demos/human.zarr \
        --scripted runs/exp_human_demos/scripted.zarr --out experiments/human_demos/compare_stores.json
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--human", required=True)
    ap.add_argument("--scripted", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    from equibot.data.store import EpisodeStore
    from equibot.io import atomic_write_text

    with EpisodeStore.open(a.human) as h, EpisodeStore.open(a.scripted) as s:
        sl, al = s.state_layout, s.action_layout
        seeds = s.load(["episode_seed"])["episode_seed"]
        by_seed = {int(seeds[s.episode_range(i)[0]]): s.episode(i) for i in range(s.num_episodes)}
        humans = [h.episode(i) for i in range(h.num_episodes)]
    st, ac = sl.slices, al.slices
    rows = []
    for i, he in enumerate(humans):
        se = by_seed.get(i)
        if se is None:
            continue
        n = min(len(he["state"]), len(se["state"]))
        row = {"seed": i, "frames_human": len(he["state"]), "frames_scripted": len(se["state"])}
        pos_err, vel_err, speed_h, speed_s, grip_state, grip_cmd = [], [], [], [], [], []
        for arm in ("robot0", "robot1"):
            p = st[f"{arm}/eef_pos"]
            pos_err.append(np.linalg.norm(he["state"][:n, p] - se["state"][:n, p], axis=1))
            v = ac[f"{arm}/lin_vel"]
            vh, vs = he["action"][:n, v], se["action"][:n, v]
            vel_err.append(np.linalg.norm(vh - vs, axis=1))
            speed_h.append(np.linalg.norm(vh, axis=1))
            speed_s.append(np.linalg.norm(vs, axis=1))
            g = st[f"{arm}/gripper"]
            grip_state.append((he["state"][:n, g] > 0.5) == (se["state"][:n, g] > 0.5))
            gc = ac[f"{arm}/gripper"]
            grip_cmd.append((he["action"][:n, gc] > 0.5) == (se["action"][:n, gc] > 0.5))
        row.update(
            eef_pos_rms_m=float(np.sqrt(np.mean(np.concatenate(pos_err) ** 2))),
            lin_vel_rms_diff=float(np.sqrt(np.mean(np.concatenate(vel_err) ** 2))),
            lin_vel_rms_scripted=float(np.sqrt(np.mean(np.concatenate(speed_s) ** 2))),
            human_speed_over_scripted=float(np.concatenate(speed_h).sum() / max(np.concatenate(speed_s).sum(), 1e-12)),
            gripper_state_agreement=float(np.concatenate(grip_state).mean()),
            gripper_command_agreement=float(np.concatenate(grip_cmd).mean()),
        )
        rows.append(row)
    if not rows:
        raise SystemExit("no episode of the human store has a scripted episode of the same seed")
    keys = [k for k in rows[0] if k not in ("seed",)]
    summary = {k: {"median": float(np.median([r[k] for r in rows])), "min": float(np.min([r[k] for r in rows])),
                   "max": float(np.max([r[k] for r in rows]))} for k in keys}
    out = {"command": "python " + " ".join(sys.argv), "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
           "episodes": len(rows), "summary": summary, "per_episode": rows}
    atomic_write_text(Path(a.out), json.dumps(out, indent=1) + "\n")
    for k, v in summary.items():
        print(f"{k}: median {v['median']:.4g} (min {v['min']:.4g}, max {v['max']:.4g})")


if __name__ == "__main__":
    main()
