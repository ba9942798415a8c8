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

    python experiments/robomimic/diagnostics/square_fit_check.py --store runs/exp_robomimic_v2/square_demos.zarr \\
        --policy runs/exp_robomimic_v2/square/dp_n25_s0/checkpoints/step_0020000 --num-demos 25 \\
        --out /tmp/square_fit_check.json

(the committed results and their commands: ``experiments/robomimic/diagnostics/README.md``).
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
    """Observation windows ``pc`` [W, Ho, N, 3], ``state`` [W, Ho, S], the demo action [W, A] and the step [W].

    The training windows themselves (:class:`~equibot.data.windows.WindowDataset`, whole clouds):
    frame 0 repeats at an episode's start; a step past an episode's end is skipped."""
    from equibot.data.windows import WindowDataset

    ds = WindowDataset(store_path, obs_horizon=obs_horizon, pred_horizon=1, num_points=None,
                       action_padding="zero", episodes=episodes)
    starts = ds.episode_ends - ds.episode_lengths
    samples, times_of = [], []
    for start, length in zip(starts, ds.episode_lengths):
        for t in times:
            if t < length:
                samples.append(ds[int(start + t)])
                times_of.append(t)
    out = {k: np.stack([x[k].numpy() for x in samples]) for k in ("pc", "state", "action")}
    out["action"] = out["action"][:, 0]
    out["time"] = np.array(times_of)
    return out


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

    from equibot.data.store import StoreError
    from equibot.data.windows import WindowDataset
    from equibot.layouts import EEF_STATE, EEF_VELOCITY_ACTION

    try:  # the scores index gripper, v and ω by position: the robomimic layouts only
        WindowDataset(args.store, obs_horizon=1, pred_horizon=1, episodes=[0]).expect_layouts(EEF_STATE, EEF_VELOCITY_ACTION)
    except StoreError as e:
        raise SystemExit(f"{e} (this check needs a can or square store, the robomimic layouts)") from None
    n_eps = len(EpisodeStore.open(args.store).episode_ends)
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
