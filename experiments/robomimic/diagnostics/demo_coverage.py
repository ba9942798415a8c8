r"""Do a run's failures sit where its demonstrations are sparse? Can's initial position per episode.

For every evaluation episode of the given runs, the can's initial xy position (the env reset with
the episode's seed, Original setup) and its distance to the nearest initial can position among the
run's N training demonstrations (demonstration i was recorded from env seed i, as ``equibot demos``
stores in ``episode_seed``). Per run: the success rate, the mean nearest-demonstration distance of
its successes and of its failures, the point-biserial correlation between distance and success, and
the success rate below / above the median distance. The data-efficiency claim says a
non-equivariant policy needs demonstrations near every test scene; this measures whether that is
where Diffusion Policy fails here.

    python experiments/robomimic/diagnostics/demo_coverage.py --work runs/exp_robomimic_v2 \
        --runs can/dp_n25_s0 can/dp_n50_s0 can/equibot_n25_s0 can/equibot_n50_s0 \
        --out experiments/robomimic/diagnostics/demo_coverage.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from equibot.io import atomic_write_text


def initial_can_xy(seeds: list[int]) -> dict[int, list[float]]:
    """The can's xy position (metres, simulator frame) right after ``reset(seed=s)``."""
    from equibot.envs.robomimic import RobomimicEnv

    env = RobomimicEnv(task="can", num_points=32, image_size=(48, 64))  # the render does not touch the physics
    try:
        out = {}
        for s in seeds:
            env.reset(seed=int(s))
            sim = env.suite_env.sim
            out[int(s)] = [float(v) for v in sim.data.body_xpos[sim.model.body_name2id("Can_main")][:2]]
        return out
    finally:
        env.close()


def run_coverage(run: Path, demo_xy: dict[int, list[float]], eval_xy: dict[int, list[float]]) -> dict:
    meta = json.loads((run / "run.json").read_text())
    n = int(meta["num_demos"])
    episodes = json.loads((run / "eval" / "original.json").read_text())["episodes"]
    demos = np.array([demo_xy[i] for i in range(n)])
    dist = np.array([np.linalg.norm(demos - np.array(eval_xy[int(e["seed"])]), axis=1).min() for e in episodes])
    success = np.array([bool(e["success"]) for e in episodes])
    med = float(np.median(dist))
    below, above = dist <= med, dist > med

    def rate(mask):
        return float(success[mask].mean()) if mask.any() else None

    corr = float(np.corrcoef(dist, success)[0, 1]) if 0 < success.sum() < len(success) else None
    return {
        "method": meta["method"], "num_demos": n, "episodes": len(episodes), "success_rate": float(success.mean()),
        "nearest_demo_distance_m": {
            "median": med,
            "mean_of_successes": float(dist[success].mean()) if success.any() else None,
            "mean_of_failures": float(dist[~success].mean()) if (~success).any() else None,
        },
        "success_rate_below_median_distance": rate(below),
        "success_rate_above_median_distance": rate(above),
        "corr_distance_success": corr,
        "per_episode": [{"seed": int(e["seed"]), "success": bool(e["success"]), "can_xy": eval_xy[int(e["seed"])],
                         "nearest_demo_m": float(d)} for e, d in zip(episodes, dist)],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, required=True, help="the experiment's work folder (runs under TASK/)")
    ap.add_argument("--runs", nargs="+", required=True, help="evaluated Can runs under --work, e.g. can/dp_n25_s0")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    from equibot.runtime import use_offscreen_rendering

    use_offscreen_rendering()  # MUJOCO_GL=egl unless set: the Robomimic tasks render offscreen
    runs = [args.work / r for r in args.runs]
    for run in runs:
        if not (run / "eval" / "original.json").is_file():
            raise SystemExit(f"{run} has no eval/original.json; evaluate it first (`equibot eval --run {run} --setups original`)")
        if json.loads((run / "run.json").read_text())["task"] != "can":
            raise SystemExit(f"{run} is not a Can run; this measurement reads the can's position")
    max_demos = max(int(json.loads((r / "run.json").read_text())["num_demos"]) for r in runs)
    eval_seeds = sorted({int(e["seed"]) for r in runs for e in json.loads((r / "eval" / "original.json").read_text())["episodes"]})
    demo_xy = initial_can_xy(list(range(max_demos)))
    eval_xy = initial_can_xy(eval_seeds)
    result = {"runs": {str(Path(r)): run_coverage(args.work / r, demo_xy, eval_xy) for r in args.runs},
              "demo_can_xy": {str(k): v for k, v in demo_xy.items()}}
    atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")
    for name, r in result["runs"].items():
        d = r["nearest_demo_distance_m"]
        fmt = lambda x: "—" if x is None else f"{x:.3f}"  # noqa: E731
        print(f"{name}: success {r['success_rate']:.2f}; nearest demo (m) median {d['median']:.3f}, successes "
              f"{fmt(d['mean_of_successes'])}, failures {fmt(d['mean_of_failures'])}; success below/above median "
              f"{fmt(r['success_rate_below_median_distance'])}/{fmt(r['success_rate_above_median_distance'])}; "
              f"corr {fmt(r['corr_distance_success'])}")


if __name__ == "__main__":
    main()
