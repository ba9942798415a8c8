r"""Open loop: are a policy's predicted actions as large as its demonstrations'?

For windows of the training demonstrations (from the episode store, no simulator), sample each
policy's action chunk and compare, per geometric field of the action layout, the mean norm of its
executed actions with the demonstrator's on the same windows (padding past an episode's end
excluded). A policy that fits its data but moves too little shows a ratio well below 1.
Printed per field: [predicted, demonstrated] mean norm; the JSON also has, per field, the relative
error (mean |predicted − demonstrated| over mean |demonstrated|) and the median cosine between
them where the demonstrator moves: how well the policy fits these windows at all.
With ``--by-phase`` the same statistics are also given separately, per arm, for the steps where the
scripted demonstrator's noise-free plan moves that arm (faster than ``--moving``) and for the rest,
where it holds the arm still (waiting for the other arm, or after its plan) and the recorded
velocities are its noise: a cosine there measures nothing. The plan is recomputed from each
episode's seed by resetting the task's environment (Original scene, as the demonstrations were
recorded).

    python experiments/mobile/diagnostics/action_magnitude.py --store runs/exp_mobile_v2/close/close_demos.zarr \
        --policy runs/exp_mobile_v2/close/{equibot,dp,dp_aug}_s0/checkpoints/step_0002500 \
        --out experiments/mobile/close/diagnostics/action_magnitude.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from equibot.diffusion import CLIP_MODES
from equibot.evaluation.offline import executed_actions
from equibot.io import atomic_write_text
from equibot.policies import load_policy


def _arm_of(field_name: str) -> int:
    """The arm index of a mobile task's action field (``robot<i>/<quantity>``)."""
    head = field_name.split("/", 1)[0]
    if not head.startswith("robot") or not head[5:].isdigit():
        raise SystemExit(f"--by-phase needs action fields named robot<i>/..., got {field_name!r}")
    return int(head[5:])


def field_statistics(layout, pred: np.ndarray, target: np.ndarray, mask: np.ndarray, moving_above: float) -> dict:
    """Per geometric field of ``layout``: mean norms, their ratio, the relative error and the median
    cosine where the demonstrator moves, over the executed steps selected by ``mask`` [n, Ha]."""
    fields = {}
    for f in layout.fields:
        if f.kind == "scalar":
            continue
        sl = layout.slices[f.name]
        pv, tv = pred[..., sl][mask], target[..., sl][mask]  # [m, 3]
        p, t = np.linalg.norm(pv, axis=-1), np.linalg.norm(tv, axis=-1)
        fields[f.name] = {"steps": int(mask.sum()), "predicted_mean_norm": float(p.mean()) if len(p) else None,
                          "demonstrated_mean_norm": float(t.mean()) if len(t) else None}
        # a field the demonstrator never uses (e.g. Box Closing's angular velocity) has no ratio
        moving = t > moving_above
        if len(t) and t.mean() > 1e-9:
            fields[f.name].update(
                ratio=float(p.mean() / t.mean()),
                # how well the policy fits these windows: mean error over mean demonstrated norm,
                # and the median cosine between predicted and demonstrated vectors where the
                # demonstrator moves (> --moving)
                relative_error=float(np.linalg.norm(pv - tv, axis=-1).mean() / t.mean()),
                moving_steps=int(moving.sum()),
                median_cosine=float(np.median((pv * tv).sum(-1)[moving] / (p[moving] * t[moving]).clip(1e-12)))
                if moving.any() else None,
            )
        else:
            fields[f.name]["ratio"] = None
    return fields


def plan_speeds(store: Path, episodes) -> dict[int, np.ndarray]:
    """``{episode: float [plan steps, arms]}``: per control step, how fast the scripted demonstrator's
    noise-free plan moves each arm's end-effector (m/s, the distance between consecutive plan points,
    the first from the arm's start, times the control rate), for episodes of a mobile task's
    demonstration store (its ``generator.task`` attribute and per-frame ``episode_seed``). Steps past
    the plan hold still (speed 0)."""
    from equibot.data.store import EpisodeStore
    from equibot.envs.mobile.base import CONTROL_HZ
    from equibot.experts.mobile import MobileExpert
    from equibot.tasks import get_task

    s = EpisodeStore.open(store, "r")
    try:
        task = s.generator.get("task")
        if task is None or "episode_seed" not in s.extra_keys:
            raise SystemExit(f"{store} does not say which task and seeds its demonstrations come from "
                             "(attrs generator.task, data/episode_seed); --by-phase needs both")
        seeds = s.load(["episode_seed"])["episode_seed"]
        starts = np.r_[0, np.cumsum(s.episode_lengths)[:-1]]
    finally:
        s.close()
    env = get_task(task).make_env(scene=None)  # the demonstrations' scene
    try:
        out = {}
        for e in episodes:
            seed = int(seeds[starts[e]])
            env.reset(seed=seed)
            expert = MobileExpert(env, seed=seed + 1)
            points = np.concatenate([env.eef_positions()[None], expert.plan_points])  # [L + 1, arms, 3]
            out[int(e)] = np.linalg.norm(np.diff(points, axis=0), axis=-1) * CONTROL_HZ
        return out
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--policy", type=Path, nargs="+", required=True, help="checkpoint directories")
    ap.add_argument("--episodes", type=int, default=10, help="the store's first N episodes")
    ap.add_argument("--windows", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--moving", type=float, default=0.02,
                    help="demonstrated norm above which a step counts as moving, for the median cosine (m/s, rad/s)")
    ap.add_argument("--clip-sample", choices=CLIP_MODES, default=None,
                    help="sample with this clipping instead of the checkpoint's (does clipping shrink the actions?)")
    ap.add_argument("--sampler", default=None, metavar="SCHEDULER:STEPS",
                    help="sample with this scheduler instead of the checkpoint's, e.g. ddpm:100 (the paper's simulation "
                         "setting) against the task presets' ddim:8")
    ap.add_argument("--by-phase", action="store_true",
                    help="also split the statistics, per arm, into the steps where the demonstrator's noise-free plan "
                         "moves the arm and those where it holds it still (mobile tasks)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    overrides = {} if args.clip_sample is None else {"clip_sample": args.clip_sample}
    if args.sampler:
        scheduler, _, steps = args.sampler.partition(":")
        if not steps.isdigit():
            ap.error(f"--sampler wants SCHEDULER:STEPS, e.g. ddpm:100, got {args.sampler!r}")
        overrides.update(noise_scheduler=scheduler, num_inference_steps=int(steps))
    out = {"command": "python " + " ".join(sys.argv), "sampling_overrides": overrides, "policies": {}}
    plans = plan_speeds(args.store, range(args.episodes)) if args.by_phase else None
    if plans is not None:
        out["plan_steps"] = {str(e): len(v) for e, v in plans.items()}
    for ckpt in args.policy:
        policy = load_policy(ckpt, **overrides)
        cfg = policy.config
        pred, target, valid, episode, step = executed_actions(
            policy, args.store, range(args.episodes), args.windows, args.seed, return_positions=True)
        fields = field_statistics(cfg.action_layout, pred, target, valid, args.moving)
        if plans is not None:
            # per window step and arm: does the noise-free plan move the arm there? [n, Ha, arms]
            n_arms = next(iter(plans.values())).shape[1]
            planned = np.zeros(step.shape + (n_arms,))
            for w, (e, st) in enumerate(zip(episode, step)):
                inside = st < len(plans[int(e)])
                planned[w, inside] = plans[int(e)][st[inside]]
            fields["by_phase"] = {}
            for phase, select in (("planned_motion", planned > args.moving), ("holding", planned <= args.moving)):
                per_arm = [field_statistics(cfg.action_layout, pred, target, valid & select[..., arm], args.moving)
                           for arm in range(n_arms)]
                # each field from the mask of its own arm (fields are named robot<i>/...)
                fields["by_phase"][phase] = {name: per_arm[_arm_of(name)][name] for name in per_arm[0]}
        out["policies"][str(ckpt)] = fields
        print(ckpt, json.dumps({k: [round(v["predicted_mean_norm"], 4), round(v["demonstrated_mean_norm"], 4)]
                                for k, v in fields.items() if k != "by_phase"}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
