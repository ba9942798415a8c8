r"""Open loop: are a policy's predicted actions as large as its demonstrations'?

For windows of the training demonstrations (from the episode store, no simulator), sample each
policy's action chunk and compare, per geometric field of the action layout, the mean norm of its
executed actions with the demonstrator's on the same windows (padding past an episode's end
excluded). A policy that fits its data but moves too little shows a ratio well below 1.
Printed per field: [predicted, demonstrated] mean norm; the JSON also has, per field, the relative
error (mean |predicted − demonstrated| over mean |demonstrated|) and the median cosine between
them where the demonstrator moves: how well the policy fits these windows at all.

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
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    overrides = {} if args.clip_sample is None else {"clip_sample": args.clip_sample}
    if args.sampler:
        scheduler, _, steps = args.sampler.partition(":")
        if not steps.isdigit():
            ap.error(f"--sampler wants SCHEDULER:STEPS, e.g. ddpm:100, got {args.sampler!r}")
        overrides.update(noise_scheduler=scheduler, num_inference_steps=int(steps))
    out = {"command": "python " + " ".join(sys.argv), "sampling_overrides": overrides, "policies": {}}
    for ckpt in args.policy:
        policy = load_policy(ckpt, **overrides)
        cfg = policy.config
        pred, target, valid = executed_actions(policy, args.store, range(args.episodes), args.windows, args.seed)
        fields = {}
        for f in cfg.action_layout.fields:
            if f.kind == "scalar":
                continue
            sl = cfg.action_layout.slices[f.name]
            pv, tv = pred[..., sl][valid], target[..., sl][valid]  # [m, 3]
            p, t = np.linalg.norm(pv, axis=-1), np.linalg.norm(tv, axis=-1)
            fields[f.name] = {"predicted_mean_norm": float(p.mean()), "demonstrated_mean_norm": float(t.mean())}
            # a field the demonstrator never uses (e.g. Box Closing's angular velocity) has no ratio
            moving = t > args.moving
            if t.mean() > 1e-9:
                fields[f.name].update(
                    ratio=float(p.mean() / t.mean()),
                    # how well the policy fits these windows: mean error over mean demonstrated norm,
                    # and the median cosine between predicted and demonstrated vectors where the
                    # demonstrator moves (> --moving)
                    relative_error=float(np.linalg.norm(pv - tv, axis=-1).mean() / t.mean()),
                    median_cosine=float(np.median((pv * tv).sum(-1)[moving] / (p[moving] * t[moving]).clip(1e-12)))
                    if moving.any() else None,
                )
            else:
                fields[f.name]["ratio"] = None
        out["policies"][str(ckpt)] = fields
        print(ckpt, json.dumps({k: [round(v["predicted_mean_norm"], 4), round(v["demonstrated_mean_norm"], 4)] for k, v in fields.items()}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
