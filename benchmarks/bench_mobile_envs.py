"""Speed of the mobile bimanual environments on one thread: reset, one control step (physics + IK +
observation), the camera + cloud alone, and one scripted demonstration's wall time.

Run with ``OMP_NUM_THREADS=1 python benchmarks/bench_mobile_envs.py`` (writes
``benchmarks/results-mobile-envs.md``; ``--out -`` prints only; ``--tasks cover`` times one task, whose row
then goes into the results file by hand, since writing the file keeps only the timed tasks' rows).
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

import numpy as np

from equibot.envs.mobile.close import BoxClosingEnv
from equibot.envs.mobile.cover import ObjectCoveringEnv
from equibot.envs.mobile.fold import ClothFoldingEnv
from equibot.experts.mobile import generate_episode
from equibot.io import atomic_write_text

from _common import cpu_description

TASKS = {"close": BoxClosingEnv, "cover": ObjectCoveringEnv, "fold": ClothFoldingEnv}


def _timeit(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def bench(env_cls, n_steps: int, n_demos: int) -> dict:
    env = env_cls()
    try:
        reset = _timeit(lambda: env.reset(seed=0), 3)
        env.reset(seed=0)
        zero = np.zeros(14)
        step = _timeit(lambda: env.step(zero), n_steps)
        cam = _timeit(env._obs, 10)
    finally:
        env.close()
    demos = [generate_episode(env_cls, seed) for seed in range(n_demos)]
    return {
        "reset_s": reset,
        "step_s": step,
        "substeps": env_cls.sim_hz // 5,
        "camera_cloud_s": cam,
        "demo_s": float(np.mean([d["seconds"] for d in demos])),
        "demo_steps": demos[0]["n_steps"],
        "demo_success": f"{sum(d['success'] for d in demos)}/{len(demos)}",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=10, help="control steps timed per env")
    ap.add_argument("--demos", type=int, default=2, help="demonstrations timed per env")
    ap.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS), help="tasks to time (default: all)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results-mobile-envs.md"))
    args = ap.parse_args()
    rows = []
    for name in args.tasks:
        r = bench(TASKS[name], args.steps, args.demos)
        rows.append(
            f"| {name} | {r['reset_s']:.2f} | {r['step_s']:.3f} ({r['substeps']} sub-steps) | "
            f"{r['camera_cloud_s'] * 1e3:.0f} | {r['demo_s']:.1f} ({r['demo_steps']} steps) | {r['demo_success']} |"
        )
        print(rows[-1], flush=True)
    text = "\n".join(
        [
            "# Mobile bimanual environments: speed on one thread",
            "",
            f"- date: {datetime.date.today().isoformat()}",
            f"- machine: {cpu_description()}, {os.cpu_count()}-core CPU shared with other jobs, "
            f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}",
            f"- command: `OMP_NUM_THREADS=1 python benchmarks/bench_mobile_envs.py --steps {args.steps} --demos {args.demos}"
            f" --tasks {' '.join(args.tasks)}`",
            "",
            "| task | reset (s) | step (s) | camera + cloud (ms) | demonstration (s) | demos successful |",
            "|---|---|---|---|---|---|",
            *rows,
            "",
            "A step is one 5 Hz action: the physics sub-steps with IK for both arms, then the observation "
            "(one 240 × 240 TinyRenderer depth + segmentation image, unprojected and randomly subsampled to 1024 points).",
            "",
        ]
    )
    if args.out != "-":
        atomic_write_text(Path(args.out), text)
    print(text)


if __name__ == "__main__":
    main()
