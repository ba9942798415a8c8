r"""Reproduce the paper's OOD comparison (Fig. 4) for one task on this machine or a Ray cluster.

Steps, each a job of a sweep (:mod:`equibot.sweep`: Ray tasks with declared CPUs/GPUs; needs
``pip install "equibot[sweep]"``), each resumable (re-running the same command skips the finished
jobs and continues the rest):

1. scripted demonstrations (``equibot demos``), ``--jobs`` x ``--cpus-per-job`` worker processes;
2. training, one run per method x seed (``equibot train``), each job ``--cpus-per-job`` CPUs (its
   torch threads, default one) and ``--gpus-per-job`` GPUs (default none);
3. evaluation of every run on every setup with the same fixed episode seeds (``equibot eval``), each
   run as soon as its training is done;
4. the report: ``results.json``, ``results.md`` and ``results.png`` in the output directory, the
   per-episode ``records.jsonl`` they are computed from (``equibot report --records`` recomputes
   them), plus ``run_info.json`` with the command, machine, durations and date.

Jobs run on a local Ray instance of ``--jobs`` x ``--cpus-per-job`` CPUs, or on a running cluster
with ``--address auto`` (the work folder must then be on a filesystem all nodes share). Each job's
output goes to ``<work>/logs/<job>.log``; a failed job is named with its log's tail and the others go
on. Stopping it (Ctrl-C, or SIGTERM) stops the running jobs with SIGTERM, so training saves its state;
the same command then continues. For long runs, ``--compile equibot`` compiles EquiBot's networks
(faster steps after minutes of compilation) and ``--state-every N`` bounds what a hard kill loses.

Example (the Push T experiment; experiments/pusht/README.md has the exact commands behind its tables)::

    python experiments/run_ood.py --task pusht --out experiments/pusht --work runs/exp_pusht_v2 \
        --demos 200 --steps 30000 --lr 1e-3 --compile equibot --state-every 1000 \
        --seeds 0 1 --episodes 50 --jobs 2 --methods dp dp_aug equibot
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from equibot.envs.ood import OOD_SETUPS, PAPER_SETUPS

from _runner import (
    EQUIBOT, add_sweep_options, add_training_options, check_sweep_options, forward_stop_signals, job_log, load_run_info,
    resume_flag, run_sweep, save_run_info, sh, train_overrides, training_seconds,
)


def sweep_jobs(args, work: Path) -> tuple[list, dict]:
    """The jobs of the experiment (named by their ``run_info.json`` duration keys) and its runs
    ``{(method, seed): run_dir}``; the work folder's layout: ``<task>_demos.zarr``, ``<method>_s<seed>/``."""
    from equibot.sweep import Job, demos_done, evaluation_todo, training_done

    data = work / f"{args.task}_demos.zarr"
    # Demonstrations use every core a local instance has (jobs × cpus per job), one process per core.
    demo_workers = max(1, args.jobs * args.cpus_per_job)
    jobs = [Job("demos", ["equibot", "demos", "--task", args.task, "--num", str(args.demos), "--out", str(data),
                          "--workers", str(demo_workers)],
                job_log(work, "demos"), done=lambda: demos_done(data, args.demos), cpus=demo_workers)]
    runs = {(m, s): work / f"{m}_s{s}" for m in args.methods
            for s in (args.seeds[:1] if m in args.first_seed_only else args.seeds)}
    for (m, s), run in runs.items():
        name = f"{m}_s{s}"

        def train_cmd(m=m, s=s, run=run):
            return ["equibot", "train", "--task", args.task, "--method", m, "--data", str(data), "--run", str(run),
                    "--seed", str(s), "--steps", str(args.steps), *resume_flag(run), *train_overrides(args, m)]

        def eval_cmd(run=run):
            todo = evaluation_todo(run, args.setups, args.episodes, args.checkpoints)
            return ["equibot", "eval", "--run", str(run), "--setups", *todo, "--episodes", str(args.episodes),
                    "--checkpoints", str(args.checkpoints), "--workers", str(args.eval_workers), "--videos", "2"]

        # listed right after its training: a run is evaluated as soon as it is trained, so a core that
        # finished its (short) DP runs evaluates them while EquiBot's longer run still trains on another
        jobs.append(Job(f"train_{name}", train_cmd, job_log(work, f"train_{name}"), after=["demos"],
                        done=lambda run=run: training_done(run, args.steps), cpus=args.cpus_per_job, gpus=args.gpus_per_job))
        jobs.append(Job(f"eval_{name}", eval_cmd, job_log(work, f"eval_{name}"), after=[f"train_{name}"],
                        done=lambda run=run: not evaluation_todo(run, args.setups, args.episodes, args.checkpoints),
                        cpus=args.cpus_per_job))
    return jobs, runs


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
    ap.add_argument("--first-seed-only", nargs="+", default=[], metavar="METHOD",
                    help="methods trained with the first of --seeds only (e.g. the ablations of a comparison whose "
                         "main methods get every seed)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--checkpoints", type=int, default=1)
    ap.add_argument("--eval-workers", type=int, default=1,
                    help="simulator processes per evaluation (the policy runs batched in the evaluating process "
                         "while they wait, so --jobs 1 --cpus-per-job 2 --eval-workers 2 keeps both cores busy)")
    add_sweep_options(ap)
    args = ap.parse_args()
    check_sweep_options(args)
    if set(args.first_seed_only) - set(args.methods):
        ap.error(f"--first-seed-only names methods not in --methods: {sorted(set(args.first_seed_only) - set(args.methods))}")
    forward_stop_signals()

    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    info_path = out / "run_info.json"
    info = load_run_info(info_path, vars(args))
    durations = info["durations_s"]

    t0 = time.perf_counter()
    jobs, runs = sweep_jobs(args, work)
    run_sweep(jobs, args, info, info_path)
    info["training_s_from_metrics"] = {f"{m}_s{s}": training_seconds(run) for (m, s), run in runs.items()}
    sh(EQUIBOT + ["report", "--runs", *map(str, runs.values()), "--out", str(out), "--setups", *args.setups,
                  "--save-records", str(out / "records.jsonl"),
                  "--title", f"{args.task}: {args.demos} demos, {args.steps} steps, seeds {args.seeds}, "
                             f"{args.episodes} episodes/setup"], work / "log.txt")
    durations["total_this_invocation"] = time.perf_counter() - t0
    save_run_info(info_path, info)
    print((out / "results.md").read_text())


if __name__ == "__main__":
    main()
