r"""How large are the actions the diffusion models are trained to produce, per task?

A diffusion policy samples from unit-variance noise, so the size of its training targets in the
space it denoises in matters: targets far inside the unit ball leave little signal above the
noise, and the per-vector-norm clipping at 1 (EquiBot's sampler) cuts the ones outside it. For
each episode store this computes, without a model or simulator, the actions as each method sees
them:

* EquiBot: each vector or point field of the action in the canonical frame, ``v · target_norm /
  r_t`` (``r_t`` the frame's mean cloud radius, ``target_norm`` from
  :func:`equibot.data.normalize.fit_equibot` with the preset's ``action_scale_stat``), point
  actions measured from the frame's centroid;
* Diffusion Policy: every dimension after its min-max normaliser
  (:func:`equibot.data.normalize.fit_diffusion_policy`), ``|x|`` pooled over a field's dimensions;

and reports the distribution of the norms (median, 90th percentile, maximum, the share beyond
1), over the frames where the demonstrator moves (world norm above ``--moving``), plus what sets
EquiBot's joint action scale (the largest world norm, the field and the step of the episode
where it occurs) and the typical moving norm in world units; and, for velocity fields ``P/lin_vel``
with a state field ``P/eef_pos``, how much of each commanded displacement ``v · dt`` the arm
realised by the next frame (``--control-hz``, 5 for the mobile tasks).

    python experiments/mobile/diagnostics/canonical_actions.py \
        --store close=runs/close_demos.zarr --store fold=runs/fold_demos.zarr \
        --out experiments/mobile/close/diagnostics/canonical_actions.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from equibot.data.normalize import fit_diffusion_policy, fit_equibot
from equibot.data.store import EpisodeStore
from equibot.io import atomic_write_text


def _dist(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "median": float(np.median(x)), "p90": float(np.quantile(x, 0.9)),
            "max": float(x.max()), "beyond_1": float((x > 1.0).mean())}


def analyse(store_path: str, moving: float, action_scale_stat: str, control_hz: float = 5.0) -> dict:
    with EpisodeStore.open(store_path) as store:
        data = store.load(["pc", "state", "action"])
        ends = store.episode_ends
        sl, al = store.state_layout, store.action_layout
    pc = data["pc"].astype(np.float64)
    action = data["action"].astype(np.float64)
    step_in_episode = np.arange(len(action)) - np.concatenate([[0], ends[:-1]]).repeat(np.diff(np.concatenate([[0], ends])))
    centroid = pc.mean(axis=1)
    radius = np.linalg.norm(pc - centroid[:, None], axis=-1).mean(axis=1)  # [T]
    eq = fit_equibot(pc, data["state"], action, sl, al, action_scale_stat)
    dp = fit_diffusion_policy(pc, data["state"], action, sl, al)
    dp_action = (action - dp["action"].offset) / dp["action"].scale

    fields = {}
    largest = (0.0, None, None)
    for f in al.fields:
        s = al.slices[f.name]
        if f.kind == "scalar":
            continue
        v = action[:, s].reshape(len(action), -1, 3)
        if f.kind == "point":
            v = v - centroid[:, None]
        world = np.linalg.norm(v, axis=-1)  # [T, n]
        canon = world * eq["target_norm"] / radius[:, None]
        dpn = np.abs(dp_action[:, s]).max(axis=-1)  # per frame: the field's largest normalised coordinate
        mov = world.max(axis=-1) > moving
        i = int(np.argmax(world.max(axis=-1)))
        if world.max() > largest[0]:
            largest = (float(world.max()), f.name, int(step_in_episode[i]))
        tracking = None
        prefix = f.name.rsplit("/", 1)[0] + "/" if "/" in f.name else ""
        if f.name.endswith("lin_vel") and prefix + "eef_pos" in sl.slices:
            # how much of each commanded displacement the arm realised (the next frame's measured
            # end-effector position against v · dt), over moving frames that have a next frame
            pos = data["state"][:, sl.slices[prefix + "eef_pos"]].astype(np.float64)
            has_next = np.ones(len(action), bool)
            has_next[ends - 1] = False
            dt = 1.0 / control_hz
            idx = np.flatnonzero(has_next & mov)
            realised = np.linalg.norm(pos[idx + 1] - pos[idx], axis=-1)
            commanded = np.linalg.norm(action[idx, s], axis=-1) * dt
            tracking = {"median_realised_over_commanded": float(np.median(realised / commanded)),
                        "sum_realised_over_sum_commanded": float(realised.sum() / commanded.sum())}
        fields[f.name] = {
            "tracking": tracking,
            "kind": f.kind,
            "moving_frames": float(mov.mean()),
            "world_norm_moving": _dist(world.max(axis=-1)[mov]),
            "equibot_canonical_norm_moving": _dist(canon.max(axis=-1)[mov]),
            "dp_normalised_abs_moving": _dist(dpn[mov]),
        }
    return {
        "store": store_path, "frames": int(len(action)), "episodes": int(len(ends)),
        "cloud_radius": _dist(radius),
        "equibot_target_norm": float(eq["target_norm"]),
        "equibot_action_scale": {"stat": action_scale_stat, "largest_world_norm": largest[0],
                                 "field": largest[1], "step_in_episode": largest[2]},
        "fields": fields,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", action="append", required=True, metavar="NAME=STORE")
    ap.add_argument("--moving", type=float, default=0.02, help="world norm above which a frame counts as moving (m/s)")
    ap.add_argument("--control-hz", type=float, default=5.0, help="control rate of velocity actions (the mobile tasks: 5)")
    ap.add_argument("--action-scale-stat", default="max", choices=["max", "mean"])
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    out = {"command": "python " + " ".join(sys.argv), "moving": a.moving, "tasks": {}}
    for spec in a.store:
        name, sep, path = spec.partition("=")
        if not sep:
            ap.error(f"--store wants NAME=STORE, got {spec!r}")
        r = out["tasks"][name] = analyse(path, a.moving, a.action_scale_stat, a.control_hz)
        for fname, f in r["fields"].items():
            if f["world_norm_moving"]["n"]:
                print(f"{name} {fname}: world median {f['world_norm_moving']['median']:.3f}, "
                      f"EquiBot canonical median {f['equibot_canonical_norm_moving']['median']:.3f} "
                      f"(beyond 1: {f['equibot_canonical_norm_moving']['beyond_1']:.1%}), "
                      f"DP median {f['dp_normalised_abs_moving']['median']:.3f}", flush=True)
        print(f"{name}: EquiBot's action scale is set by {r['equibot_action_scale']}", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out, json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
