r"""Does a Push T policy know which T is the block? Where the agent spends its time, in closed loop.

For each checkpoint, ``--episodes`` Original episodes (the evaluation seeds 100000, ...) are rolled
out with receding horizon (observe 2, predict 16, execute 8), and at every step we record whether
the agent is nearer the goal T than the block T (distances to the means of their 8 outline
corners). The same fraction over the frames of the demonstrations is the reference. A policy that
pushes the block has a fraction near the demonstrations'; one that cannot tell the two Ts apart
spends much more time at the goal, where there is nothing to push.

Checkpoints trained on the earlier Push T observation (the goal's 8 corners appended to the cloud,
16 points, and the agent position alone as the state; before commit "Push T observes the goal as
state fields") are fed that observation, rebuilt from the same simulation, so both can be compared
with the current code::

    python experiments/pusht/diagnostics/goal_confusion.py --demos runs/exp_pusht_v2/pusht_demos.zarr \\
        --checkpoints runs/pilot2/eq30k_lr1e-3/checkpoints/step_0012000 \\
                      runs/pilot2/dp40k_lr1e-3/checkpoints/step_0016000 \\
        --out experiments/pusht/diagnostics/goal_confusion.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import deque
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

#: Mean of the 8 outline corners in the T's own frame (its stem axis is +y): (0, 45).
CORNER_MEAN_ALONG_AXIS = 45.0


def goal_corner_mean(state: np.ndarray) -> np.ndarray:
    """The goal T's corner mean from the state fields (goal position + 45 along the stem axis)."""
    return state[..., 3:6] + CORNER_MEAN_ALONG_AXIS * state[..., 6:9]


def observe(env, obs: dict, legacy: bool) -> dict:
    """The observation a checkpoint was trained on: the current one, or the legacy 16-point cloud."""
    if not legacy:
        return obs
    from equibot.envs.pusht import pose_points

    g = env.sim_geometry
    goal = g.sim_points_to_world(pose_points(g.goal_pose, g.outline_local)).astype(np.float32)
    return {"pc": np.concatenate([obs["pc"], goal]), "state": obs["state"][:3]}


def nearer_goal_fraction(policy, episodes: int, chunks: int) -> float:
    import torch

    from equibot.envs.pusht import PushTEnv
    from equibot.evaluation.rollout import episode_streams

    legacy = policy.config.num_points == 16
    near = []
    for i in range(episodes):
        seed = 100_000 + i
        env = PushTEnv()
        obs, _ = env.reset(seed=seed)
        history = deque([observe(env, obs, legacy)] * policy.config.obs_horizon, maxlen=policy.config.obs_horizon)
        _, gen = episode_streams(0, seed)
        for _ in range(chunks):
            window = {key: torch.tensor(np.stack([o[key] for o in history]), dtype=torch.float32)[None] for key in ("pc", "state")}
            noise = torch.randn((1, policy.config.pred_horizon, 3), generator=gen)
            actions = policy.predict_action_chunk(window, initial_noise=noise)[0].double().numpy()
            for a in actions[: policy.config.action_horizon]:
                obs, _, terminated, truncated, _ = env.step(a)
                history.append(observe(env, obs, legacy))
                agent, block, goal = obs["state"][:3], obs["pc"].mean(0), goal_corner_mean(obs["state"])
                near.append(bool(np.linalg.norm(agent - goal) < np.linalg.norm(agent - block)))
                if terminated or truncated:
                    break
            if terminated or truncated:
                break
    return float(np.mean(near))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", nargs="+", required=True, help="EMA checkpoint directories of Push T runs")
    ap.add_argument("--demos", required=True, help="a Push T episode store (the reference fraction)")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--chunks", type=int, default=20, help="action chunks per episode (8 steps each)")
    ap.add_argument("--out", help="also write the fractions to this JSON file")
    args = ap.parse_args()

    import torch

    from equibot.data.store import EpisodeStore
    from equibot.policies import load_policy

    torch.set_num_threads(1)
    frames = EpisodeStore.open(args.demos).load(["pc", "state"])
    agent, block, goal = frames["state"][:, :3], frames["pc"].mean(1), goal_corner_mean(frames["state"])
    result = {
        "what": "fraction of steps with the agent nearer the goal T than the block T (corner means), Original scene",
        "command": "python " + " ".join(sys.argv),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "episodes": args.episodes, "chunks": args.chunks,
        "demonstrations": float(np.mean(np.linalg.norm(agent - goal, axis=1) < np.linalg.norm(agent - block, axis=1))),
        "checkpoints": {},
    }
    print(f"demonstrations: {result['demonstrations']:.3f}")
    with torch.no_grad():
        for ckpt in args.checkpoints:
            policy = load_policy(ckpt).eval()
            frac = nearer_goal_fraction(policy, args.episodes, args.chunks)
            result["checkpoints"][ckpt] = {"fraction": frac, "observation": "legacy 16-point cloud" if policy.config.num_points == 16 else "goal as state fields"}
            print(f"{ckpt}: {frac:.3f}")
    if args.out:
        from equibot.io import atomic_write_text

        atomic_write_text(Path(args.out), json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
