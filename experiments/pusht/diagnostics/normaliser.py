r"""Where Diffusion Policy's normalised inputs land in each OOD setup, under both normalisers.

Diffusion Policy maps every input dimension to [-1, 1] from its training min and max. Push T's goal
is constant in the training data, so its scale is a choice (``constant_scale``,
:mod:`equibot.data.normalize`): ``"unit"`` (scale 1 in raw units, pixels: the earlier default) or
``"layout"`` (the range shared by the task's point fields: the fair one). For the first observation
of each evaluation episode (seeds 100000, ...; the scenes every committed Push T table uses), this
writes per setup and normaliser the largest |normalised value| of the cloud, the agent position and
the goal position, over the episodes' median and maximum. Inputs far outside [-1, 1] are outside
everything the network was trained on.

With ``--policies``, each policy also plays ``--rollouts`` episodes in Original and under P (the
same seeds), and
the file records where it left the block: its coverage of the moved goal (what the score measures)
and of the goal's place in the training scenes (the canonical goal pose, in world coordinates: P
only translates), the best of each over the episode; how close the agent came to the block (the
cloud's mean) and how far the block moved. A policy that ignores the goal input pushes
the block to where the goal always was in training.

    python experiments/pusht/diagnostics/normaliser.py --demos runs/exp_pusht/pusht_demos.zarr \
        --episodes 50 --policies runs/exp_pusht/dp_s0 runs/exp_pusht/dp_aug_s0 runs/exp_pusht/equibot_s0 \
        --rollouts 20 --out experiments/pusht/diagnostics/normaliser.json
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
    ap.add_argument("--demos", required=True, help="the Push T episode store the policies were trained on")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--setups", nargs="+", default=["original", "R", "S", "P", "RSP"])
    ap.add_argument("--policies", nargs="*", default=[], help="run or checkpoint directories to roll out under P")
    ap.add_argument("--rollouts", type=int, default=20, help="episodes per policy under P")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    import torch

    from equibot.data.normalize import fit_diffusion_policy
    from equibot.data.store import EpisodeStore
    from equibot.envs.pusht import PushTEnv
    from equibot.io import atomic_write_text

    with EpisodeStore.open(a.demos) as store:
        data = store.load(["pc", "state", "action"])
        sl, al = store.state_layout, store.action_layout
    fields = {name: sl.slices[name] for name in ("agent_pos", "goal_pos")}
    norms = {cs: fit_diffusion_policy(data["pc"], data["state"], data["action"], sl, al, cs) for cs in ("unit", "layout")}
    out: dict = {"command": "python " + " ".join(sys.argv), "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
                 "episodes": a.episodes, "seeds": [100000, 100000 + a.episodes - 1], "setups": {}}
    for setup in a.setups:
        env = PushTEnv(scene=None if setup == "original" else setup)
        per: dict[str, dict[str, list[float]]] = {cs: {"pc": [], "agent_pos": [], "goal_pos": []} for cs in norms}
        for seed in range(100000, 100000 + a.episodes):
            obs, _ = env.reset(seed=seed)
            for cs, nz in norms.items():
                pc = nz["pc"].normalize(torch.as_tensor(obs["pc"], dtype=torch.float64)).numpy()
                st = nz["state"].normalize(torch.as_tensor(obs["state"], dtype=torch.float64)).numpy()
                per[cs]["pc"].append(float(np.abs(pc).max()))
                for name, sl_ in fields.items():
                    per[cs][name].append(float(np.abs(st[sl_]).max()))
        env.close()
        out["setups"][setup] = {cs: {k: {"median": float(np.median(v)), "max": float(np.max(v))} for k, v in d.items()}
                                for cs, d in per.items()}
    if a.policies:
        out["rollouts"] = {Path(p).name: {s: where_the_block_goes(p, a.rollouts, s) for s in ("original", "P")} for p in a.policies}
    atomic_write_text(Path(a.out), json.dumps(out, indent=1) + "\n")
    print("setup     normaliser  max|x_n| (median over episodes): cloud  agent  goal")
    for setup, d in out["setups"].items():
        for cs, v in d.items():
            print(f"{setup:9s} {cs:10s} {v['pc']['median']:8.2f} {v['agent_pos']['median']:6.2f} {v['goal_pos']['median']:8.2f}")
    for name, by_setup in out.get("rollouts", {}).items():
        for setup, r in by_setup.items():
            print(f"{name} {setup}: best coverage of the goal {r['moved_goal']['mean']:.3f}, of the training goal's place "
                  f"{r['training_goal']['mean']:.3f}; agent-block distance at least {r['agent_to_block_min']['median']:.0f}, "
                  f"block moved {r['block_displacement']['median']:.0f} (medians, world units; n={r['n']})")


def where_the_block_goes(policy_dir: str, episodes: int, setup: str) -> dict:
    """Roll ``policy_dir`` out in ``setup`` ("original" or "P") (observe 2, predict 16, execute 8; the evaluation's noise
    streams) and return the mean (and per-episode) best coverage of the moved goal and of the
    canonical goal pose in world coordinates."""
    from collections import deque

    import torch

    from equibot.cli import resolve_policy_dir
    from equibot.envs.pusht import GOAL_POSE, PushTEnv, t_coverage
    from equibot.evaluation.rollout import episode_streams
    from equibot.policies import load_policy

    torch.set_num_threads(1)
    policy = load_policy(resolve_policy_dir(policy_dir)).eval()
    cfg = policy.config
    moved, trained, approach, pushed = [], [], [], []
    with torch.no_grad():
        for i in range(episodes):
            seed = 100_000 + i
            env = PushTEnv(scene=None if setup == "original" else setup)
            obs, _ = env.reset(seed=seed)
            history = deque([obs] * cfg.obs_horizon, maxlen=cfg.obs_horizon)
            _, gen = episode_streams(0, seed)
            best_moved = best_trained = 0.0
            block0 = env.block_pose_world[:2].copy()
            nearest = np.inf
            done = False
            while not done:
                window = {k: torch.tensor(np.stack([o[k] for o in history]), dtype=torch.float32)[None] for k in ("pc", "state")}
                noise = torch.randn((1, cfg.pred_horizon, cfg.action_layout.size), generator=gen)
                for act in policy.predict_action_chunk(window, initial_noise=noise)[0].double().numpy()[: cfg.action_horizon]:
                    obs, _, terminated, truncated, _ = env.step(act)
                    history.append(obs)
                    best_moved = max(best_moved, env.coverage())
                    best_trained = max(best_trained, t_coverage(env.block_pose_world, GOAL_POSE))
                    nearest = min(nearest, float(np.linalg.norm(obs["state"][:2] - obs["pc"].mean(0)[:2])))
                    done = terminated or truncated
                    if done:
                        break
            pushed.append(float(np.linalg.norm(env.block_pose_world[:2] - block0)))
            env.close()
            moved.append(best_moved)
            trained.append(best_trained)
            approach.append(nearest)
    return {"n": episodes, "moved_goal": {"mean": float(np.mean(moved)), "episodes": moved},
            "training_goal": {"mean": float(np.mean(trained)), "episodes": trained},
            "agent_to_block_min": {"median": float(np.median(approach)), "episodes": approach},
            "block_displacement": {"median": float(np.median(pushed)), "episodes": pushed}}


if __name__ == "__main__":
    main()
