"""Speed of the Robomimic Can / Square environments on one thread: reset, one control step
(OSC control at 20 Hz + the observation), the camera + cloud alone (one render pass, and the
renderer's two public passes for comparison), and one scripted demonstration's wall time.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_robomimic_envs.py

writes ``benchmarks/results-robomimic-envs.md`` (``--out -`` prints only). Needs the ``[robomimic]`` extra.
Times are medians of repeated calls; a demonstration's time is its mean over ``--demos`` seeds.
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from equibot.envs.mujoco_camera import render_depth_and_segmentation, render_depth_and_segmentation_two_pass  # noqa: E402
from equibot.envs.robomimic import TASKS, RobomimicEnv  # noqa: E402
from equibot.experts.robomimic import generate_episode  # noqa: E402
from equibot.io import atomic_write_text  # noqa: E402

from _common import cpu_description, median_time  # noqa: E402


def bench(task: str, n_steps: int, n_demos: int) -> dict:
    points = int(TASKS[task]["paper_points"])
    env = RobomimicEnv(task, num_points=points)
    try:
        reset = median_time(lambda: env.reset(seed=0), 3)
        env.reset(seed=0)
        zero = np.zeros(7, dtype=np.float32)
        step = median_time(lambda: env.step(zero), n_steps)
        data = env.suite_env.sim.data._data
        one = median_time(lambda: render_depth_and_segmentation(env._renderer, data, env._cam_id), 20)
        two = median_time(lambda: render_depth_and_segmentation_two_pass(env._renderer, data, env._cam_id), 20)
        cloud = median_time(env._render_pc, 20)
    finally:
        env.close()
    demos = []
    for seed in range(n_demos):
        t = time.perf_counter()
        ep = generate_episode(task=task, seed=seed, num_points=points, max_steps=int(TASKS[task]["horizon"]))
        demos.append((time.perf_counter() - t, len(ep["action"]), bool(ep["success"])))
    return {"points": points, "reset_s": reset, "step_s": step, "render_one_ms": one * 1e3, "render_two_ms": two * 1e3,
            "cloud_ms": cloud * 1e3, "demo_s": float(np.mean([d[0] for d in demos])),
            "demo_steps": int(np.mean([d[1] for d in demos])), "demo_success": f"{sum(d[2] for d in demos)}/{len(demos)}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20, help="control steps timed per env")
    ap.add_argument("--demos", type=int, default=3, help="demonstrations timed per env")
    ap.add_argument("--tasks", nargs="+", choices=sorted(TASKS), default=["can", "square"])
    ap.add_argument("--note", default="", help="a line on the conditions (e.g. what else ran on the machine)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results-robomimic-envs.md"))
    args = ap.parse_args()
    rows = []
    for name in args.tasks:
        r = bench(name, args.steps, args.demos)
        rows.append(f"| {name} | {r['points']} | {r['reset_s']:.2f} | {r['step_s'] * 1e3:.0f} | {r['render_one_ms']:.0f} "
                    f"(two passes: {r['render_two_ms']:.0f}) | {r['cloud_ms']:.0f} | {r['demo_s']:.1f} ({r['demo_steps']} steps) "
                    f"| {r['demo_success']} |")
        print(rows[-1], flush=True)
    text = "\n".join([
        "# Robomimic environments: speed on one thread",
        "",
        f"- date: {datetime.date.today().isoformat()}",
        f"- machine: {cpu_description()}, {os.cpu_count()}-core CPU, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
        + (f"; {args.note}" if args.note else ""),
        f"- command: `MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_robomimic_envs.py --steps {args.steps} "
        f"--demos {args.demos} --tasks {' '.join(args.tasks)}`",
        "",
        "| task | points | reset (s) | step (ms) | depth + segmentation render (ms) | camera + cloud (ms) | demonstration (s) | demos successful |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "A step is one 20 Hz action (robosuite's OSC controller, 25 physics sub-steps) plus the observation: "
        "one 320 × 240 depth + segmentation render (`equibot.envs.mujoco_camera`), unprojected and split "
        "between the objects. Medians over repeated calls; a demonstration is the scripted expert with "
        "rendering, seeds 0, 1, ...",
        "",
    ])
    if args.out != "-":
        atomic_write_text(Path(args.out), text)
    print(text)


if __name__ == "__main__":
    main()
