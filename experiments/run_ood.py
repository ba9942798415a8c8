r"""Reproduce the paper's OOD comparison (Fig. 4) for one task on this machine.

Steps, each resumable (re-running the same command skips what is done and continues the rest):

1. scripted demonstrations (``equibot demos``);
2. training, one run per method x seed (``equibot train``), ``--jobs`` runs at a time, ``--threads``
   threads each (default one);
3. evaluation of every run on every setup with the same fixed episode seeds (``equibot eval``), each
   run as soon as its training is done;
4. the report: ``results.json``, ``results.md`` and ``results.png`` in the output directory, plus
   ``run_info.json`` with the command, machine, durations and date.

Stopping it (Ctrl-C, or SIGTERM, which it passes on to the step in progress) saves the running
training's state; the same command then continues. For long runs, ``--compile equibot`` compiles
EquiBot's networks (faster steps after minutes of compilation) and ``--state-every N`` bounds what a
hard kill loses.

Example (the Push T experiment; experiments/pusht/README.md has the exact commands behind its tables)::

    python experiments/run_ood.py --task pusht --out experiments/pusht --work runs/exp_pusht_v2 \
        --demos 200 --steps 30000 --lr 1e-3 --compile equibot --state-every 1000 \
        --seeds 0 1 --episodes 50 --jobs 2 --methods dp dp_aug equibot
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from equibot.envs.ood import OOD_SETUPS, PAPER_SETUPS

from _runner import (
    EQUIBOT, add_threads_option, add_training_options, forward_stop_signals, load_run_info, resume_flag, save_run_info, sh,
    train_overrides,
    training_seconds,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="pusht")
    ap.add_argument("--out", required=True, help="where the results are written (committed)")
    ap.add_argument("--work", required=True, help="where demos and runs go (not committed)")
    ap.add_argument("--methods", nargs="+", default=["equibot", "dp", "dp_aug"])
    ap.add_argument("--setups", nargs="+", default=list(PAPER_SETUPS), choices=list(OOD_SETUPS))
    ap.add_argument("--demos", type=int, default=200)
    ap.add_argument("--steps", type=int, default=3000)
    add_training_options(ap)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--checkpoints", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2, help="training/evaluation processes at a time")
    ap.add_argument("--eval-workers", type=int, default=1,
                    help="simulator processes per evaluation (the policy runs batched in the evaluating process "
                         "while they wait, so --jobs 1 --threads 2 --eval-workers 2 keeps both cores busy)")
    add_threads_option(ap)
    args = ap.parse_args()
    forward_stop_signals()

    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    log = work / "log.txt"
    info_path = out / "run_info.json"
    info = load_run_info(info_path, vars(args))
    durations = info["durations_s"]
    exe = EQUIBOT

    t0 = time.perf_counter()
    data = work / f"{args.task}_demos.zarr"
    # Demonstrations use every core the run was given (jobs × threads), one process per core.
    demo_workers = max(1, args.jobs * args.threads)
    sh(exe + ["demos", "--task", args.task, "--num", str(args.demos), "--out", str(data), "--workers", str(demo_workers)], log)
    durations["demos"] = durations.get("demos", 0) + time.perf_counter() - t0

    runs = {(m, s): work / f"{m}_s{s}" for m in args.methods for s in args.seeds}

    def train(key):
        m, s = key
        run = runs[key]
        t = time.perf_counter()
        sh(exe + ["train", "--task", args.task, "--method", m, "--data", str(data), "--run", str(run), "--seed", str(s),
                  "--steps", str(args.steps), *resume_flag(run), *train_overrides(args, m)], log, args.threads)
        return key, time.perf_counter() - t

    def evaluate(key):
        run = runs[key]
        todo = [st for st in args.setups if not (run / "eval" / f"{st}.json").exists()]
        t = time.perf_counter()
        if todo:
            sh(exe + ["eval", "--run", str(run), "--setups", *todo, "--episodes", str(args.episodes),
                      "--checkpoints", str(args.checkpoints), "--workers", str(args.eval_workers), "--videos", "2"], log, args.threads)
        return key, time.perf_counter() - t

    def train_then_evaluate(key):
        # A run is evaluated as soon as it is trained, so a core that finished its (short) DP runs
        # evaluates them while EquiBot's longer run still trains on the other.
        _, dt_train = train(key)
        _, dt_eval = evaluate(key)
        return key, dt_train, dt_eval

    with ThreadPoolExecutor(args.jobs) as pool:
        for key, dt_train, dt_eval in pool.map(train_then_evaluate, runs):
            name = f"{key[0]}_s{key[1]}"
            durations[f"train_{name}"] = durations.get(f"train_{name}", 0) + dt_train
            durations[f"eval_{name}"] = durations.get(f"eval_{name}", 0) + dt_eval
            save_run_info(info_path, info)
    info["training_s_from_metrics"] = {f"{m}_s{s}": training_seconds(run) for (m, s), run in runs.items()}
    sh(exe + ["report", "--runs", *map(str, runs.values()), "--out", str(out), "--setups", *args.setups,
              "--title", f"{args.task}: {args.demos} demos, {args.steps} steps, seeds {args.seeds}, {args.episodes} episodes/setup"], log)
    durations["total_this_invocation"] = time.perf_counter() - t0
    save_run_info(info_path, info)
    print((out / "results.md").read_text())


if __name__ == "__main__":
    main()
