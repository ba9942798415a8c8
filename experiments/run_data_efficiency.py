r"""The paper's data-efficiency experiment (Fig. 5) on this machine: success rate against the number
of demonstrations, in distribution (the Original setup), per task and method.

Steps, each resumable (re-running the same command skips what is done and continues the rest):

1. per task, ``max(--demos)`` scripted demonstrations (``equibot demos``); a run trained on N
   demonstrations uses the first N episodes of that store (``equibot train --num-demos N``), so the
   smaller sets are subsets of the larger ones;
2. training, one run per task x method x N x seed, each job ``--cpus-per-job`` CPUs (its torch
   threads, default one) and ``--gpus-per-job`` GPUs (default none), the smallest N first for every
   method (so a partial report compares methods at the same N);
3. evaluation of every run on the Original setup with the same fixed episode seeds, each run as soon
   as its training is done;
4. the held-out action error of every run (:mod:`equibot.evaluation.offline`): its executed
   actions against the demonstrator's on ``--holdout`` demonstrations no run was trained on (the
   episodes after the largest training set), cached in ``<run>/eval/heldout.json``;
5. the report: ``results.json`` keyed ``{task: {method: {"25": cell, ...}}}`` (cells as in the OOD
   experiments: mean, std, success_rate, n, success_ci95, mean_ci95), ``results.md``,
   ``results.png`` and ``run_info.json`` (command, machine, durations, date) in ``--out``.

Steps 1-3 are the jobs of a sweep (:mod:`equibot.sweep`: Ray tasks with declared resources; needs
``pip install "equibot[sweep]"``) on a local Ray instance of ``--jobs`` x ``--cpus-per-job`` CPUs, or on
a running cluster with ``--address auto`` (the work folder on a filesystem all nodes share). Each
job's output goes to ``<work>/logs/<job>.log``; a failed job is named with its log's tail and the
others go on. Ctrl-C or SIGTERM stops the running jobs with SIGTERM (training saves its state).

Every evaluated run is also recorded in ``--out/runs.json`` (its evaluation episodes and cell, held-out
error, training summary and steps), and the report takes a run that is not under ``--work`` from its
record: the work folder (demos, checkpoints) is not committed, so a later machine that trains only the
missing runs still reports every cell. A run found under ``--work`` always replaces its record.

Robomimic tasks need the ``[robomimic]`` extra and ``MUJOCO_GL=egl`` (set here when unset).

Example (the committed Can result; see experiments/robomimic/README.md)::

    python experiments/run_data_efficiency.py --tasks can --out experiments/robomimic --work runs/exp_robomimic_v2 \
        --demos 25 50 100 --steps 20000 --batch-size 16 --lr 1e-3 --compile equibot --state-every 500 \
        --seeds 0 --episodes 20 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _runner import (
    add_sweep_options, add_training_options, check_sweep_options, forward_stop_signals, job_log, load_run_info,
    resume_flag, run_sweep, save_run_info, train_overrides, training_seconds,
)


def heldout_error(run: Path, data: Path, episodes, num_windows: int) -> dict:
    """The run's held-out action error (newest checkpoint), cached in ``run/eval/heldout.json``."""
    from equibot.evaluation.offline import heldout_action_error
    from equibot.evaluation.protocol import list_checkpoints
    from equibot.io import atomic_write_text
    from equibot.policies import load_policy

    cache = run / "eval" / "heldout.json"
    ckpt = list_checkpoints(run)[-1]
    key = {"checkpoint": ckpt.name, "episodes": list(episodes), "windows": num_windows}
    if cache.exists():
        stored = json.loads(cache.read_text())
        if stored.get("key") == key:
            return stored["result"]
    res = heldout_action_error(load_policy(ckpt), data, list(episodes), num_windows=num_windows, seed=0)
    cache.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(cache, json.dumps({"key": key, "result": res}, indent=1))
    return res


def mean_action_error(run: Path, data: Path, train_episodes, episodes, num_windows: int) -> dict:
    """The held-out error of always predicting the training demonstrations' mean action."""
    from equibot.data.store import EpisodeStore
    from equibot.evaluation.offline import ConstantActionPolicy, heldout_action_error
    from equibot.evaluation.protocol import list_checkpoints
    from equibot.policies import load_policy

    store = EpisodeStore.open(data)
    try:
        actions = store.load(["action"])["action"]
        ends = store.episode_ends
    finally:
        store.close()
    stop = int(ends[max(train_episodes)])
    config = load_policy(list_checkpoints(run)[-1]).config
    return heldout_action_error(ConstantActionPolicy(config, actions[:stop].mean(0)), data, list(episodes),
                                num_windows=num_windows, seed=0)


def heldout_markdown(heldout: dict, args) -> str:
    """A table of the held-out action errors: one row per task x method, one column per size."""
    sizes = sorted(args.demos)
    fields = list(next(iter(heldout.values()))["fields"])
    lines = [f"## Held-out action error ({args.holdout} demonstrations not used for training, "
             f"{args.holdout_windows} windows, newest checkpoint; lower is better)", "",
             "Per cell: " + ", ".join(f"`{f}`" for f in fields) + " — the mean over windows of the error of the "
             "executed actions (norm for vectors, absolute for scalars), averaged over seeds.", "",
             "| Task | Method | " + " | ".join(f"{n} demos" for n in sizes) + " |",
             "|---|---|" + "---|" * len(sizes)]
    for task in args.tasks:
        for m in args.methods:
            cells = []
            for n in sizes:
                if any((task, m, n, s) not in heldout for s in args.seeds):
                    cells.append("—")
                    continue
                vals = [heldout[(task, m, n, s)]["fields"] for s in args.seeds]
                cells.append(" / ".join(f"{sum(v[f]['mean'] for v in vals) / len(vals):.3f}" for f in fields))
            lines.append(f"| {task} | {m} | " + " | ".join(cells) + " |")
        if (task, "mean_action") in heldout:
            ref = heldout[(task, "mean_action")]["fields"]
            lines.append(f"| {task} | mean action of the {max(sizes)} training demos | "
                         + " / ".join(f"{ref[f]['mean']:.3f}" for f in fields) + " |" + " |" * (len(sizes) - 1))
    return "\n".join(lines) + "\n"


def training_summary(run: Path) -> dict | None:
    """Last-logged training numbers of a run: mean loss over its last 10 log lines, steps, minutes of
    training (:func:`training_seconds`, so stopped-and-resumed runs count only their training).
    None when the run has not logged a step yet."""
    path = run / "metrics.jsonl"
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []
    lines = [x for x in lines if "loss" in x]
    if not lines:
        return None
    tail = lines[-10:]
    return {"steps": int(lines[-1]["step"]), "final_loss": sum(x["loss"] for x in tail) / len(tail),
            "minutes": (training_seconds(run) or 0.0) / 60.0}


def summary_text(x: dict | None, steps: int) -> str:
    if x is None:
        return "not started"
    text = f"{x['final_loss']:.3f} ({x['steps']} steps, {x['minutes']:.0f} min)"
    return text if x["steps"] >= steps else text + f", in progress (of {steps})"


def training_markdown(summaries: dict, args) -> str:
    """``summaries``: ``{(task, method, n, seed): training_summary(...)}`` (None: not started)."""
    sizes = sorted(args.demos)
    lines = ["## Training (final loss: the mean of the last 10 logged losses; minutes of training, from each run's metrics)", "",
             "| Task | Method | " + " | ".join(f"{n} demos" for n in sizes) + " |", "|---|---|" + "---|" * len(sizes)]
    for task in args.tasks:
        for m in args.methods:
            cells = []
            for n in sizes:
                t = [summaries.get((task, m, n, s)) for s in args.seeds]
                cells.append(" / ".join(summary_text(x, args.steps) for x in t))
            lines.append(f"| {task} | {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def save_json_atomic(path: Path, obj) -> None:
    from equibot.io import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def record_key(key) -> str:
    return "/".join(map(str, key))


def load_records(path: Path) -> dict:
    """``runs.json``: ``{"task/method/n/seed": record}`` of the runs evaluated so far ({} when absent)."""
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SystemExit(f"{path} is corrupt ({e}); restore it from git (`git checkout -- {path}`)") from e


def run_record(run: Path, heldout: dict | None) -> dict:
    """What the report needs of an evaluated run, so that it can be reported without its folder."""
    from equibot.evaluation.protocol import summarize

    # episodes as `equibot eval` stores them: {"seed", "score", "success", "steps", "checkpoint"}
    episodes = json.loads((run / "eval" / "original.json").read_text())["episodes"]
    return {"steps": json.loads((run / "train_config.json").read_text())["steps"], "cell": summarize(episodes),
            "episodes": episodes, "heldout": heldout, "training": training_summary(run)}


def pooled_cell(records: list[dict]) -> dict:
    """The cell of one task x method x size from its seeds' records: their episodes pooled (as
    :func:`equibot.evaluation.protocol.aggregate` does for run folders), or a single seed's cell."""
    from equibot.evaluation.protocol import summarize

    if len(records) == 1:
        return records[0]["cell"]
    if any("episodes" not in r for r in records):
        raise SystemExit("a record without episodes cannot be pooled over seeds; re-evaluate its run")
    return summarize([e for r in records for e in r["episodes"]])


def sweep_jobs(args, work: Path, data: dict, runs: dict, todo: list) -> list:
    """The jobs that train and evaluate the runs ``todo`` (keys ``(task, method, n, seed)``), named by
    their ``run_info.json`` duration keys: per task its demonstrations, then per run its training and,
    right after it, its evaluation (so each run is evaluated as soon as it is trained)."""
    from equibot.sweep import Job, demos_done, evaluation_todo, training_done

    jobs = []
    num = max(args.demos) + args.holdout
    for task in args.tasks:
        if any(k[0] == task for k in todo):
            jobs.append(Job(f"demos_{task}", ["equibot", "demos", "--task", task, "--num", str(num), "--out",
                                              str(data[task]), "--workers", str(args.jobs)],
                            job_log(work, f"demos_{task}"), done=lambda task=task: demos_done(data[task], num),
                            cpus=args.jobs))
    for key in todo:
        task, m, n, s = key
        run, name = runs[key], f"{task}_{m}_n{n}_s{s}"

        def train_cmd(task=task, m=m, n=n, s=s, run=run):
            return ["equibot", "train", "--task", task, "--method", m, "--data", str(data[task]), "--run", str(run),
                    "--num-demos", str(n), "--seed", str(s), "--steps", str(args.steps), *resume_flag(run),
                    *train_overrides(args, m)]

        jobs.append(Job(f"train_{name}", train_cmd, job_log(work, f"train_{name}"), after=[f"demos_{task}"],
                        done=lambda run=run: training_done(run, args.steps), cpus=args.cpus_per_job, gpus=args.gpus_per_job))
        jobs.append(Job(f"eval_{name}", ["equibot", "eval", "--run", str(run), "--setups", "original", "--episodes",
                                         str(args.episodes), "--checkpoints", str(args.checkpoints), "--workers", "1",
                                         "--videos", "1"],
                        job_log(work, f"eval_{name}"), after=[f"train_{name}"],
                        done=lambda run=run: not evaluation_todo(run, ["original"], args.episodes, args.checkpoints),
                        cpus=args.cpus_per_job))
    return jobs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["can", "square"])
    ap.add_argument("--out", required=True, help="where the results are written (committed)")
    ap.add_argument("--work", required=True, help="where demos and runs go (not committed)")
    ap.add_argument("--methods", nargs="+", default=["equibot", "dp"])
    ap.add_argument("--demos", type=int, nargs="+", default=[25, 50, 100], help="training-set sizes")
    ap.add_argument("--steps", type=int, default=1500, help="training steps per run")
    add_training_options(ap)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--episodes", type=int, default=10, help="evaluation episodes per run")
    ap.add_argument("--checkpoints", type=int, default=1, help="last checkpoints evaluated per run")
    ap.add_argument("--holdout", type=int, default=10, help="extra demonstrations kept out of training")
    ap.add_argument("--holdout-windows", type=int, default=256, help="held-out windows scored per run")
    add_sweep_options(ap)
    ap.add_argument("--report-only", action="store_true",
                    help="only pool the evaluated runs into the report, leaving the others' cells empty "
                         "(a partial report while training continues; each task keeps the steps it was trained with)")
    args = ap.parse_args()
    check_sweep_options(args)
    forward_stop_signals()
    from equibot.runtime import use_offscreen_rendering

    use_offscreen_rendering()  # MUJOCO_GL=egl unless set: the Robomimic tasks render offscreen

    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    info_path = out / "run_info.json"
    info = load_run_info(info_path, vars(args))
    durations = info["durations_s"]
    t0 = time.perf_counter()

    # smallest training sets first, every method at a size before the next size: an interrupted
    # invocation leaves comparable cells (both methods at 25 demos) rather than one method's curve
    keys = [(task, m, n, s) for task in args.tasks for n in sorted(args.demos) for m in args.methods for s in args.seeds]
    runs = {k: work / k[0] / f"{k[1]}_n{k[2]}_s{k[3]}" for k in keys}

    # a run recorded in runs.json whose folder is not under --work was trained and evaluated elsewhere:
    # it is reported from its record, not trained again (delete the record to train it anew)
    records_path = out / "runs.json"
    recorded = {k for k in keys if record_key(k) in load_records(records_path) and not runs[k].exists()}
    todo = [k for k in keys if k not in recorded]
    if recorded and not args.report_only:
        print(f"{len(recorded)} run(s) reported from {records_path}, not trained here: "
              + ", ".join(record_key(k) for k in keys if k in recorded))

    data = {task: work / f"{task}_demos.zarr" for task in args.tasks}
    if not args.report_only:
        run_sweep(sweep_jobs(args, work, data, runs, todo), args, info, info_path)

    from equibot.evaluation.report import write_data_efficiency_results

    # after a full invocation every run is evaluated; --report-only may find some still training
    records = load_records(records_path)
    on_disk = [k for k in keys if (runs[k] / "eval" / "original.json").exists()]
    t = time.perf_counter()
    holdout_eps = range(max(args.demos), max(args.demos) + args.holdout)
    for k in on_disk:
        held = heldout_error(runs[k], data[k[0]], holdout_eps, args.holdout_windows) if args.holdout else None
        records[record_key(k)] = run_record(runs[k], held)
    if args.holdout:  # the reference: the best constant prediction
        for task in {k[0] for k in on_disk}:
            first = next(k for k in on_disk if k[0] == task)
            records[f"{task}/mean_action"] = {"heldout": mean_action_error(
                runs[first], data[task], range(max(args.demos)), holdout_eps, args.holdout_windows)}
    durations["heldout_error"] = time.perf_counter() - t
    save_json_atomic(records_path, records)
    evaluated = [k for k in keys if record_key(k) in records]
    if not evaluated:
        raise SystemExit(f"no run under {work} is evaluated yet (and {records_path} records none); "
                         "run without --report-only first")

    results: dict = {}
    for task in args.tasks:
        results[task] = {}
        for m in args.methods:
            results[task][m] = {}
            for n in sorted(args.demos):
                if all((task, m, n, s) in evaluated for s in args.seeds):
                    results[task][m][str(n)] = pooled_cell([records[record_key((task, m, n, s))] for s in args.seeds])
    results = {t: {m: row for m, row in bm.items() if row} for t, bm in results.items()}
    results = {t: bm for t, bm in results.items() if bm}
    steps = {task: sorted({records[record_key(k)]["steps"] for k in evaluated if k[0] == task}) for task in args.tasks}
    steps_text = "; ".join(f"{task} {'/'.join(map(str, st))} steps" for task, st in steps.items() if st)
    title = f"Data efficiency, Original setup: {steps_text}, seeds {args.seeds}, {args.episodes} episodes per run"
    if len(evaluated) < len(keys):
        title += f" (partial: {len(evaluated)} of {len(keys)} runs evaluated)"
    heldout = {k: records[record_key(k)]["heldout"] for k in evaluated if records[record_key(k)].get("heldout")}
    heldout.update({(task, "mean_action"): records[f"{task}/mean_action"]["heldout"]
                    for task in args.tasks if f"{task}/mean_action" in records})
    # training numbers: a run folder's metrics (also for runs still training), else its record
    summaries = {k: training_summary(runs[k]) for k in keys}
    summaries.update({k: records[record_key(k)]["training"] for k in evaluated if k not in on_disk})
    notes = (heldout_markdown(heldout, args) + "\n" if heldout else "") + training_markdown(summaries, args)
    if heldout:
        save_json_atomic(out / "heldout_action_error.json", {"/".join(f"{x}" for x in k): v for k, v in heldout.items()})
    md = write_data_efficiency_results(results, out, title, notes=notes)
    durations["total_this_invocation"] = time.perf_counter() - t0
    # keep the numbers of runs that are reported from their records
    info["training_s_from_metrics"] = {**info.get("training_s_from_metrics", {}),
                                       **{record_key(k): training_seconds(run) for k, run in runs.items()
                                          if training_seconds(run) is not None}}
    save_run_info(info_path, info)
    print(md)
    print(json.dumps({k: round(v) for k, v in durations.items()}, indent=1))


if __name__ == "__main__":
    main()
