r"""The paper's human-demonstration claim in miniature, on Cloth Folding (see README.md).

Jobs of a sweep (:mod:`equibot.sweep`: Ray tasks with declared CPUs; needs ``pip install
"equibot[sweep]"``), each resumable (re-running the same command skips what is done and continues
the rest; ``--jobs 2`` runs two at a time, e.g. one training beside another's evaluation):

1. ``equibot human-demos synthesize``: ``--demos`` synthetic human demonstrations (a kinematic hand
   performs the scripted demonstrator's motion, filmed in RGB-D at 15 Hz; successful ones only);
2. ``equibot human-demos process``: recordings -> episode store (alignment, hand -> end-effector,
   15 -> 5 Hz), with its summary;
3. ``equibot demos``: the same number of scripted robot demonstrations (env seeds from 0);
4. ``equibot train``: EquiBot on the human store, EquiBot on the scripted store, DP on the human store;
5. ``equibot eval`` of each run on ``--setups`` with the same fixed episode seeds, as soon as it is trained;
6. ``results.json`` with labels ``equibot_human``, ``equibot_scripted``, ``dp_human``:
   ``{label: {setup: {mean, std, success_rate, n, ...}}}`` (``equibot.evaluation.records``),
   with the per-episode ``records.jsonl`` it is computed from (``equibot report --records`` recomputes
   it), plus ``run_info.json`` (command, settings, job durations).

``--dry-run`` prints the commands without running them. Each job's output goes to
``<work>/logs/<job>.log``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _runner import (  # noqa: E402
    add_sweep_options, check_sweep_options, forward_stop_signals, job_log, load_run_info, resume_flag, run_sweep,
    save_run_info, training_seconds,
)

RUNS = {"equibot_human": ("equibot", "human"), "equibot_scripted": ("equibot", "scripted"), "dp_human": ("dp", "human")}


def recordings_done(recs: Path, num: int) -> bool:
    from equibot.human_demos.recording import is_recording

    return recs.is_dir() and sum(1 for p in recs.iterdir() if is_recording(p) and not p.name.startswith(".")) >= num


def processing_done(recs: Path, store: Path, summary: Path) -> bool:
    """Every recording in ``recs`` was processed (or failed, named in the summary) into ``store``."""
    from equibot.human_demos.recording import is_recording

    if not (summary.is_file() and (store / "zarr.json").is_file()):
        return False
    s = json.loads(summary.read_text())
    seen = len(s.get("processed", [])) + len(s.get("skipped", [])) + len(s.get("failed", []))
    return seen == sum(1 for p in recs.iterdir() if is_recording(p) and not p.name.startswith("."))


def sweep_jobs(a, work: Path) -> tuple[list, dict]:
    from equibot.sweep import Job, demos_done, evaluation_todo, training_done

    recs, human, scripted, summary = work / "recordings", work / "human.zarr", work / "scripted.zarr", work / "human_summary.json"
    jobs = [
        Job("synthesize", ["equibot", "human-demos", "synthesize", "--task", "fold", "--num", str(a.demos), "--out", str(recs),
                           "--workers", str(a.workers)], job_log(work, "synthesize"),
            done=lambda: recordings_done(recs, a.demos), cpus=a.workers),
        Job("process", ["equibot", "human-demos", "process", str(recs), "--task", "fold", "--out", str(human), "--quiet",
                        "--summary", str(summary)], job_log(work, "process"),
            done=lambda: processing_done(recs, human, summary), after=["synthesize"]),
        Job("scripted_demos", ["equibot", "demos", "--task", "fold", "--num", str(a.demos), "--out", str(scripted),
                               "--workers", str(a.workers)], job_log(work, "scripted_demos"),
            done=lambda: demos_done(scripted, a.demos), cpus=a.workers),
    ]
    runs = {}
    for label, (method, source) in RUNS.items():
        run = runs[label] = work / f"{label}_s{a.seed}"
        data, data_job = (human, "process") if source == "human" else (scripted, "scripted_demos")

        def train_cmd(method=method, run=run, data=data):
            return ["equibot", "train", "--task", "fold", "--method", method, "--data", str(data), "--run", str(run),
                    "--seed", str(a.seed), "--steps", str(a.steps), "--lr", str(a.lr), "--state-every", "500",
                    *(["--compile"] if a.compile and method == "equibot" else []), *resume_flag(run)]

        def eval_cmd(run=run):
            return ["equibot", "eval", "--run", str(run), "--setups", *evaluation_todo(run, a.setups, a.episodes),
                    "--episodes", str(a.episodes), "--workers", str(a.workers), "--videos", "2"]

        jobs.append(Job(f"train_{label}", train_cmd, job_log(work, f"train_{label}"), after=[data_job],
                        done=lambda run=run: training_done(run, a.steps), cpus=a.cpus_per_job))
        jobs.append(Job(f"eval_{label}", eval_cmd, job_log(work, f"eval_{label}"), after=[f"train_{label}"],
                        done=lambda run=run: not evaluation_todo(run, a.setups, a.episodes), cpus=a.workers))
    return jobs, runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/human_demos", help="where results.json goes")
    ap.add_argument("--work", default="runs/exp_human_demos", help="recordings, stores, runs (not committed)")
    ap.add_argument("--demos", type=int, default=15, help="demonstrations per source (the paper: 15 recordings per task)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per setup")
    ap.add_argument("--setups", nargs="+", default=["original", "RSP"])
    ap.add_argument("--workers", type=int, default=2, help="processes for synthesis, demos and each evaluation")
    ap.add_argument("--compile", action="store_true", help="torch.compile EquiBot's networks")
    ap.add_argument("--dry-run", action="store_true")
    add_sweep_options(ap, jobs_default=1)
    a = ap.parse_args()
    check_sweep_options(a)

    work, out = Path(a.work), Path(a.out)
    jobs, runs = sweep_jobs(a, work)
    if a.dry_run:
        for job in jobs:
            cmd = job.cmd() if callable(job.cmd) else job.cmd
            print(f"# {job.name} (after {', '.join(job.after) or 'nothing'}; {job.cpus} CPU)\n{' '.join(cmd)}")
        return
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    forward_stop_signals()
    info_path = out / "run_info.json"
    info = load_run_info(info_path, vars(a))
    t0 = time.perf_counter()
    run_sweep(jobs, a, info, info_path)

    from equibot.evaluation.records import aggregate_records, records_from_runs, write_records

    records = records_from_runs({label: [run] for label, run in runs.items()}, a.setups)
    write_records(out / "records.jsonl", records)
    results = aggregate_records(records)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    info["training_s_from_metrics"] = {label: training_seconds(run) for label, run in runs.items()}
    info["durations_s"]["total_this_invocation"] = time.perf_counter() - t0
    save_run_info(info_path, info)
    for label, cells in results.items():
        print(label, {s: f"{c['mean']:.3f} ± {c['std']:.3f} ({100 * c['success_rate']:.0f} %, n={c['n']})" for s, c in cells.items()})


if __name__ == "__main__":
    main()
