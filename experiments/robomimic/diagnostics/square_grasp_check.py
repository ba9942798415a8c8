"""Square: where a policy (or the scripted expert) closes the gripper, and its first yaw command.

For each env seed, one episode of the original scene is rolled out (receding horizon as the
evaluation: observe 2, predict 16, execute 8 or ``--action-horizon``; for DDIM policies the same
noise as ``equibot eval``) until the gripper command first reaches "close" (>= 0.5), then 30 more
steps. Recorded per episode:

* ``grip_in_nut_frame_mm``: the grip site relative to the nut's handle site at that moment, in the
  nut's frame (x along the handle, outwards from the hole; y across it; z up), millimetres;
* ``yaw_err_deg``: the gripper's yaw against "fingers across the handle" (nut yaw + 90°), mod 180°;
* ``nut_lift_mm``: how far the nut rose in the 30 steps after closing (a held nut rises);
* ``first_wz``: the yaw rate (rad/s) of the first action at the first observation, and, for a
  policy, of the first action of ``--samples`` diffusion samples (their spread shows whether the
  policy's turn depends on the scene); ``expert_first_wz``: the scripted expert's in the same scene.

A store's demonstrations come from env seeds 0, 1, 2, ... with the failed ones skipped (its
``episode_seed`` says which), so the first 25 seeds of that list are scenes of the
25-demonstration training set; 100000+ are the evaluation's. ``--stores`` adds, per episode
store, the angular-velocity norms of its actions (percentiles) and the first yaw rate of its first
``--num-demos`` episodes (what a policy trained on them sees at a scene's start). The expert is
the current :class:`~equibot.experts.robomimic.SquareExpert`, whatever demonstrator a policy was
trained on.

    MUJOCO_GL=egl python experiments/robomimic/diagnostics/square_grasp_check.py \\
        --policy expert runs/exp_robomimic_v2/square/equibot_n25_s0/checkpoints/step_0008000 \\
        --seeds 0 1 2 3 4 100000 100001 100002 100003 100004 100005 \\
        --stores runs/exp_robomimic_v2/square_demos.zarr --out /tmp/square_grasp_check.json

(the committed results and their commands: ``experiments/robomimic/diagnostics/README.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import deque
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

FOLLOW_STEPS = 30  # steps after closing before the nut's lift is read
MAX_STEPS = 250  # give up if the gripper never closes


def _scene(env) -> dict:
    """Privileged pose quantities of the current state."""
    from equibot.experts.robomimic import _wrap, _yaw

    sim = env.suite_env.sim
    nut = sim.model.body_name2id("SquareNut_main")
    handle = np.array(sim.data.site_xpos[sim.model.site_name2id("SquareNut_handle_site")], dtype=np.float64)
    r_nut = np.array(sim.data.body_xmat[nut], dtype=np.float64).reshape(3, 3)
    grip = np.array(sim.data.site_xpos[env.eef_site_id], dtype=np.float64)
    grip_yaw = _yaw(np.array(sim.data.site_xmat[env.eef_site_id], dtype=np.float64).reshape(3, 3))
    return {
        "grip_in_nut_frame_mm": (r_nut.T @ (grip - handle) * 1000.0).round(1).tolist(),
        "yaw_err_deg": round(float(np.degrees(_wrap(grip_yaw - (_yaw(r_nut) + np.pi / 2), np.pi))), 1),
        "nut_z": float(sim.data.body_xpos[nut][2]),
    }


class _PolicyActor:
    """Receding-horizon actor for one episode, with ``equibot eval``'s per-episode noise streams.

    Like the policy's own ``reset()`` / ``select_action()``, except that each chunk's initial noise
    is drawn from the episode's stream (``select_action`` takes only a generator), so a seed's
    episode here is the one ``equibot eval`` runs for that seed."""

    def __init__(self, policy, seed: int, obs: dict, action_horizon: int | None = None):
        from equibot.evaluation.rollout import episode_streams, subsample_cloud

        self.policy, self.cfg, self._sub = policy, policy.config, subsample_cloud
        self.action_horizon = action_horizon or self.cfg.action_horizon
        self.rng, self.gen = episode_streams(0, seed)
        frame = (subsample_cloud(obs["pc"], self.cfg.num_points, self.rng), obs["state"].copy())
        self.hist = deque([frame] * self.cfg.obs_horizon, maxlen=self.cfg.obs_horizon)
        self.queue: list[np.ndarray] = []

    def window(self) -> dict:
        return {
            "pc": torch.as_tensor(np.stack([h[0] for h in self.hist])[None], dtype=torch.float32),
            "state": torch.as_tensor(np.stack([h[1] for h in self.hist])[None], dtype=torch.float32),
        }

    def observe(self, obs: dict) -> None:
        self.hist.append((self._sub(obs["pc"], self.cfg.num_points, self.rng), obs["state"].copy()))

    def act(self) -> np.ndarray:
        if not self.queue:
            noise = torch.randn((1, self.cfg.pred_horizon, self.cfg.action_layout.size), generator=self.gen)
            with torch.no_grad():
                pred = self.policy.predict_action_chunk(self.window(), initial_noise=noise)[0]
            self.queue.extend(pred.double().numpy()[: self.action_horizon])
        return self.queue.pop(0)


def check_episode(policy, seed: int, samples: int, action_horizon: int | None = None) -> dict:
    from equibot.envs.robomimic import RobomimicEnv
    from equibot.experts.robomimic import SquareExpert

    env = RobomimicEnv("square", num_points=512, horizon=400)
    try:
        obs, _ = env.reset(seed=seed)
        expert = SquareExpert(env, seed=seed + 1)  # the seed the demonstrations used
        res: dict = {"seed": seed, "expert_first_wz": round(float(expert.act(obs)[6]), 2)}
        if policy is None:
            expert = SquareExpert(env, seed=seed + 1)  # fresh: act() above advanced its state
            act, observe = (lambda: expert.act(obs)), (lambda o: None)
        else:
            actor = _PolicyActor(policy, seed, obs, action_horizon)
            with torch.no_grad():
                gens = [torch.Generator().manual_seed(k) for k in range(samples)]
                res["policy_first_wz_samples"] = [
                    round(float(policy.predict_action_chunk(actor.window(), generator=g)[0, 0, 6]), 2) for g in gens
                ]
            act, observe = actor.act, actor.observe
        closed, t = None, 0
        while t < MAX_STEPS:
            a = act()
            if t == 0:
                res["first_wz"] = round(float(a[6]), 2)
            if closed is None and a[0] >= 0.5:
                closed, res["close_step"] = _scene(env), t
            obs, *_ = env.step(a)
            observe(obs)
            t += 1
            if closed is not None and t >= res["close_step"] + FOLLOW_STEPS:
                break
        if closed is None:
            res["closed"] = False
        else:
            res.update(closed=True, grip_in_nut_frame_mm=closed["grip_in_nut_frame_mm"], yaw_err_deg=closed["yaw_err_deg"],
                       nut_lift_mm=round((_scene(env)["nut_z"] - closed["nut_z"]) * 1000.0, 1))
        return res
    finally:
        env.close()


def summarise(rows: list[dict]) -> dict:
    closed = [r for r in rows if r.get("closed")]
    if not closed:
        return {"episodes": len(rows), "closed": 0}
    dist = [float(np.linalg.norm(r["grip_in_nut_frame_mm"][:2])) for r in closed]
    return {
        "episodes": len(rows),
        "closed": len(closed),
        "median_xy_offset_mm": round(float(np.median(dist)), 1),
        "median_abs_yaw_err_deg": round(float(np.median([abs(r["yaw_err_deg"]) for r in closed])), 1),
        "lifted_nut": sum(r["nut_lift_mm"] > 20.0 for r in closed),
    }


def demo_stats(path: Path, num_demos: int) -> dict:
    """Angular-velocity statistics of an episode store's actions (the 7-d robomimic action layout)."""
    from equibot.data.store import EpisodeStore

    store = EpisodeStore.open(path)
    actions = store.load(["action"])["action"]
    norms = np.linalg.norm(actions[:, 4:7], axis=1)
    starts = np.r_[0, store.episode_ends[:-1]][:num_demos]
    first_wz = actions[starts, 6]
    return {
        "episodes": len(store.episode_ends),
        "ang_vel_norm_percentiles_50_90_99_100": np.percentile(norms, [50, 90, 99, 100]).round(3).tolist(),
        f"first_wz_of_first_{len(starts)}": {"mean": round(float(first_wz.mean()), 2),
                                              "positive": int((first_wz > 0).sum()),
                                              "min": round(float(first_wz.min()), 2), "max": round(float(first_wz.max()), 2)},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", nargs="+", required=True, help="checkpoint directories, or 'expert'")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--samples", type=int, default=4, help="diffusion samples of the first chunk")
    ap.add_argument("--stores", type=Path, nargs="*", default=[], help="episode stores to summarise")
    ap.add_argument("--num-demos", type=int, default=25, help="training-set size for --stores' first-action summary")
    ap.add_argument("--action-horizon", type=int, default=None,
                    help="actions executed per predicted chunk (default: the policy's own, 8); 1 replans every step")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    from equibot.policies import load_policy

    report: dict = {"command": "python " + " ".join(sys.argv), "seeds": args.seeds, "policies": {},
                    "stores": {str(p): demo_stats(p, args.num_demos) for p in args.stores}}
    for p, v in report["stores"].items():
        print(p, json.dumps(v))
    for name in args.policy:
        policy = None if name == "expert" else load_policy(name).eval()
        if policy is not None and args.action_horizon is not None and not 1 <= args.action_horizon <= policy.config.pred_horizon:
            raise SystemExit(f"--action-horizon must be in 1..{policy.config.pred_horizon} (the chunk length), "
                             f"got {args.action_horizon}")
        rows = [check_episode(policy, s, args.samples, args.action_horizon) for s in args.seeds]
        groups = {"training scenes (seeds < 100000)": [r for r in rows if r["seed"] < 100000],
                  "evaluation scenes": [r for r in rows if r["seed"] >= 100000]}
        report["policies"][name] = {"summary": {k: summarise(v) for k, v in groups.items() if v}, "episodes": rows}
        print(name, json.dumps(report["policies"][name]["summary"]))
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    tmp.replace(args.out)


if __name__ == "__main__":
    main()
