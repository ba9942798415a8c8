"""Square: does a policy reproduce its own demonstrations' yaw turns, open loop?

``square_grasp_check.py`` rolls policies out; this script asks the simpler question underneath:
given the *exact* observation window of a demonstration (from the episode store, no simulator),
does the policy's first predicted action turn the gripper the way the demonstrator did? Windows
at the steps ``--times`` of the store's first ``--num-demos`` episodes (the training set of a run
trained with ``--num-demos``) and of its last ``--holdout`` episodes (never trained on), the
observation history padded at the episode's start as in training. For each window the policy
samples ``--samples`` chunks (seeded generators); reported per policy and group:

* ``wz_sign_agreement``: the fraction of windows whose mean predicted yaw rate (first action of the
  chunk) has the demonstration's sign, over windows where the demonstration turns (|ω_z| > 0.3 rad/s);
* ``wz_corr``: the correlation of predicted and demonstrated yaw rates over all windows;
* ``wz_mae`` / ``v_mae``: mean absolute yaw-rate error (rad/s) and mean linear-velocity error norm
  (m/s) of the first action;
* ``early_close``: the fraction of windows where the demonstration's gripper is open (< 0.5) but the
  policy's first action (the mean over samples) closes it (>= 0.5), a grasp attempted too soon.

A policy that fits its training set agrees in (nearly) every training window; chance is 0.5. Any
store with the robomimic action layout (gripper, v, ω) works, Can's too.

    python experiments/robomimic/square_fit_check.py --store runs/exp_robomimic_v2/square_demos.zarr \\
        --policy runs/exp_robomimic_v2/square/dp_n25_s0/checkpoints/step_0020000 --num-demos 25 \\
        --out /tmp/square_fit_check.json

(the committed results and their commands: ``experiments/robomimic/README.md``, section Square).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

TURNING = 0.3  # rad/s: a demonstration action below this |ω_z| counts as "not turning"


def windows(store_path: Path, episodes: list[int], times: list[int], obs_horizon: int) -> dict[str, np.ndarray]:
    """Observation windows ``pc`` [W, Ho, N, 3], ``state`` [W, Ho, S], the demo action [W, A] and the step [W]."""
    from equibot.data.store import EpisodeStore

    store = EpisodeStore.open(store_path)
    data = store.load(["pc", "state", "action"])
    ends = store.episode_ends
    starts = np.r_[0, ends[:-1]]
    pcs, states, actions, times_of = [], [], [], []
    for e in episodes:
        for t in times:
            if starts[e] + t >= ends[e]:
                continue
            idx = [starts[e] + max(t - k, 0) for k in range(obs_horizon - 1, -1, -1)]  # oldest first
            times_of.append(t)
            pcs.append(data["pc"][idx])
            states.append(data["state"][idx])
            actions.append(data["action"][starts[e] + t])
    return {"pc": np.stack(pcs), "state": np.stack(states), "action": np.stack(actions), "time": np.array(times_of)}


def fit_stats(policy, win: dict[str, np.ndarray], samples: int) -> dict:
    obs = {"pc": torch.as_tensor(win["pc"], dtype=torch.float32),
           "state": torch.as_tensor(win["state"], dtype=torch.float32)}
    with torch.no_grad():
        first = np.mean([policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(k))[:, 0].double().numpy()
                         for k in range(samples)], axis=0)  # [W, A]
    demo = win["action"].astype(np.float64)
    turning = np.abs(demo[:, 6]) > TURNING
    agree = np.sign(first[:, 6]) == np.sign(demo[:, 6])
    by_time = {int(t): round(float(agree[turning & (win["time"] == t)].mean()), 3)
               for t in np.unique(win["time"]) if (turning & (win["time"] == t)).any()}
    return {
        "windows": len(demo),
        "turning_windows": int(turning.sum()),
        "wz_sign_agreement": round(float(agree[turning].mean()), 3) if turning.any() else None,
        "wz_sign_agreement_by_time": by_time,
        "wz_corr": round(float(np.corrcoef(first[:, 6], demo[:, 6])[0, 1]), 3),
        "wz_mae": round(float(np.abs(first[:, 6] - demo[:, 6]).mean()), 3),
        "v_mae": round(float(np.linalg.norm(first[:, 1:4] - demo[:, 1:4], axis=1).mean()), 3),
        "early_close": round(float(np.mean((demo[:, 0] < 0.5) & (first[:, 0] >= 0.5))), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True, help="the episode store the policies were trained on")
    ap.add_argument("--policy", nargs="+", required=True, help="checkpoint directories")
    ap.add_argument("--num-demos", type=int, default=25, help="the training set: the store's first N episodes")
    ap.add_argument("--holdout", type=int, default=10, help="the store's last N episodes (never trained on)")
    ap.add_argument("--times", type=int, nargs="+", default=[0, 5, 10, 20, 30, 40], help="steps into each episode")
    ap.add_argument("--samples", type=int, default=4, help="diffusion samples averaged per window")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    from equibot.data.store import EpisodeStore
    from equibot.policies import load_policy

    from equibot.layouts import EEF_VELOCITY_ACTION

    store = EpisodeStore.open(args.store)
    if store.action_layout != EEF_VELOCITY_ACTION:  # the scores index gripper, v and ω by position
        raise SystemExit(f"{args.store} has actions laid out as {store.action_layout}; this check needs the "
                         f"robomimic layout {EEF_VELOCITY_ACTION} (a can or square store)")
    n_eps = len(store.episode_ends)
    if args.num_demos + args.holdout > n_eps:
        raise SystemExit(f"{args.store} has {n_eps} episodes, fewer than --num-demos {args.num_demos} + "
                         f"--holdout {args.holdout}; lower one of them")
    groups = {"training": list(range(args.num_demos)), "held-out": list(range(n_eps - args.holdout, n_eps))}
    report: dict = {"command": "python " + " ".join(sys.argv), "policies": {}}
    for name in args.policy:
        policy = load_policy(name).eval()
        ho = policy.config.obs_horizon
        report["policies"][name] = {g: fit_stats(policy, windows(args.store, eps, args.times, ho), args.samples)
                                    for g, eps in groups.items()}
        print(name, json.dumps(report["policies"][name]), flush=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    tmp.replace(args.out)


if __name__ == "__main__":
    main()
