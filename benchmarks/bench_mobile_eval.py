"""Evaluation episodes of a mobile task with every cloud rendered against only the clouds a policy reads.

:func:`equibot.evaluation.rollout.evaluate` skips the camera on the steps whose observation no
policy window contains (``skip_unread_clouds``, the default; ``equibot eval --every-cloud`` turns
it off). This times both ways on the same episode seeds, alternating them round by round in one
process (the policy in this process, the environments in one worker process, one torch thread), with
the task's preset policy (random weights: the cost of a step does not depend on what is learned,
though an episode's motion, and so its contacts, does a little):

    python benchmarks/bench_mobile_eval.py --task close --method equibot --episodes 2 --rounds 3 \\
        --note "the other core ..." --out benchmarks/results-mobile-eval.md

Per round and way: seconds per episode; the table gives the medians over rounds and the median of
the per-round ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time
from datetime import date

import torch

from _common import cpu_description, publish_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="close", choices=["close", "fold", "cover"])
    ap.add_argument("--method", default="equibot")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per round and way (seeds 100000, ...)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--note", default="", help="the machine's conditions (another job running, ...)")
    ap.add_argument("--out", default=None, help="markdown file for the table (default: print it)")
    args = ap.parse_args()

    from equibot.evaluation.rollout import evaluate
    from equibot.tasks import METHODS, build_policy, get_task

    torch.set_num_threads(1)
    torch.manual_seed(0)
    task = get_task(args.task)
    policy = build_policy(task, METHODS[args.method])
    seeds = list(range(100_000, 100_000 + args.episodes))
    times: dict[bool, list[float]] = {False: [], True: []}
    for r in range(args.rounds):
        for skip in ((False, True) if r % 2 == 0 else (True, False)):
            t0 = time.perf_counter()
            evaluate(policy, task, "original", seeds, num_workers=1, progress=False, skip_unread_clouds=skip)
            times[skip].append((time.perf_counter() - t0) / args.episodes)
            print(f"round {r} {'read only' if skip else 'every step'}: {times[skip][-1]:.1f} s per episode", flush=True)
    ratios = [b / a for a, b in zip(times[False], times[True])]
    cfg = policy.config
    table = "\n".join([
        f"# {args.task}: evaluation episodes, every cloud rendered vs only the clouds the policy reads",

        "",
        f"Conditions: {cpu_description()}, torch {torch.__version__}, one torch thread, environments in this "
        f"process, {date.today().isoformat()}; {args.method} preset (Ho {cfg.obs_horizon}, Ha {cfg.action_horizon}, "
        f"{cfg.num_points} points), random weights; {task.max_episode_steps}-step episodes on seeds {seeds[0]}-{seeds[-1]}, "
        f"Original; ways alternated round by round. {args.note}",
        "",
        "| clouds | s per episode, median (min-max) over rounds | per round |",
        "|---|---:|---|",
        *(f"| {'read only' if skip else 'every step'} | {statistics.median(t):.1f} ({min(t):.1f}-{max(t):.1f}) | "
          f"{', '.join(f'{x:.1f}' for x in t)} |" for skip, t in times.items()),
        "",
        f"Read only / every step, median of the per-round ratios: **{statistics.median(ratios):.2f}** "
        f"({', '.join(f'{x:.2f}' for x in ratios)}).",
        "",
    ])
    publish_table(table, args.out, "bench_mobile_eval.py")


if __name__ == "__main__":
    main()
