"""Score against injected inference latency, with and without the latency rule, through the
deployment runtime (the machinery of ``equibot deploy``), and the runtime's own end-to-end latency.

For every ``--policy TASK:METHOD=DIR``, setup, injected latency ``k`` (control periods) and rule on /
off: ``--episodes`` episodes (seeds ``--first-seed``, +1, ...; evaluation's are 100000, ...) of
``SimRobot(task, setup, seed)`` under ``Runtime(DIR)`` in lockstep. Injection: the chunk predicted from the observation of step ``t``
becomes available at step ``t + k``; the robot executes the previous chunk's last ``k`` actions
meanwhile (``replan_at = k``). With the rule the new chunk is executed from its action ``k`` (the
actions whose time has passed are skipped), without it from action 0 (every action ``k`` periods
late). Always ``Ha`` actions per chunk.

Writes ``--out`` (default experiments/deploy/results.json)::

    {task: {method: {setup: {"latency_<k>": {"rule": {mean, std, success_rate, n, ...},
                                             "no_rule": {mean, std, success_rate, n, ...}}}}}}

its table ``results.md`` next to it (``latency_table.py``), and, unless ``--no-e2e``,
``e2e_latency.json`` next to it: the runtime in real time on this CPU
with no injected latency, per policy, the time from an observation to the first action of the
chunk predicted from it (``first_action_ms``), to the chunk's acceptance at a control tick
(``chunk_ready_ms``) and to the chunk leaving the inference process (``computed_ms``: downsampling,
transport and inference, without the wait for the next tick),
p50 / p90 / max over the chunks of ``--e2e-steps`` control periods, with the CPU's name.

Every episode is recorded in ``records.jsonl`` next to ``--out`` (cells ``[task, method, setup,
"latency_<k>", "rule" | "no_rule"]``, :mod:`equibot.evaluation.records`); ``--out`` is computed from
those records (``equibot report --records`` recomputes it) and both are written after every cell;
re-running with the same ``--out`` skips the cells recorded there. At ``k = 0`` the two schedules are
the same (each chunk from its action 0), so those episodes are played once and recorded under both.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from equibot.evaluation.records import aggregate_records, read_records, write_records
from equibot.io import atomic_write_text
from equibot.evaluation.stats import summarize


def parse_policy(spec: str) -> tuple[str, str, str]:
    try:
        key, directory = spec.split("=", 1)
        task, method = key.split(":", 1)
    except ValueError:
        raise SystemExit(f"run_latency.py: error: --policy {spec!r} must be TASK:METHOD=DIR (e.g. pusht:equibot=runs/x/checkpoints/step_10000)")
    from equibot.cli import resolve_policy_dir

    if not directory.startswith("pretrained:") and not Path(directory).exists():
        raise SystemExit(f"run_latency.py: error: policy directory {directory} does not exist; train one first (see README.md), "
                         "or name a shipped policy (pretrained:pusht/equibot; equibot pretrained lists them)")
    try:
        return task, method, str(resolve_policy_dir(directory))  # a run directory: its latest checkpoint
    except ValueError as e:
        raise SystemExit(f"run_latency.py: error: {e}")


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


def write_results(out: Path, records: list[dict]) -> None:
    """``out`` (results.json) and the markdown table beside it (``results.md``), from the records."""
    from latency_table import markdown, paired_markdown

    results = aggregate_records(records)
    write_json(out, results)
    atomic_write_text(out.with_suffix(".md"), markdown(results) + "\nThe rule's gain, rule − no rule, paired episode by "
                      "episode (mean ± standard error):\n\n" + paired_markdown(records))


def run_of(directory: str) -> tuple[str | None, int | None]:
    """The training run a checkpoint directory belongs to (``RUN/checkpoints/step_N``): its name and seed."""
    meta = Path(directory).parent.parent / "run.json"
    if not meta.is_file():
        return None, None
    seed = json.loads(meta.read_text()).get("seed")
    return meta.parent.name, None if seed is None else int(seed)


def percentiles(xs: list[float]) -> dict:
    a = 1000.0 * np.asarray(xs, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "max": float(a.max()), "n": int(a.size)}


def main(argv: list[str] | None = None) -> None:
    from equibot.deploy.robot import SimRobot
    from equibot.deploy.runtime import Runtime
    from equibot.tasks import get_task

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", action="append", required=True, metavar="TASK:METHOD=DIR",
                   help="a trained policy: a run or checkpoint directory, or pretrained:NAME (repeat)")
    p.add_argument("--setups", nargs="+", default=["original", "RSP"])
    p.add_argument("--latencies", nargs="+", type=int, default=[0, 1, 2, 3], help="injected latencies, control periods")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=100000, help="episode seeds --first-seed, +1, ... (evaluation's are 100000, ...)")
    p.add_argument("--max-steps", type=int, default=None, help="commands per episode at most (a quick check; default the task's horizon)")
    p.add_argument("--sample-seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads for inference")
    p.add_argument("--backend", default="eager", help="the inference back-end of the scored runs (equibot eval --backend; "
                                                      "the end-to-end measurement uses it too)")
    p.add_argument("--e2e-steps", type=int, default=100, help="control periods of the real-time latency measurement")
    p.add_argument("--no-e2e", action="store_true", help="skip the end-to-end latency measurement")
    p.add_argument("--e2e-only", action="store_true",
                   help="only the end-to-end latency measurement (its timing does not depend on the weights: an untrained "
                        "policy of the trained one's size measures the same)")
    p.add_argument("--out", default=str(Path(__file__).with_name("results.json")))
    a = p.parse_args(argv)

    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records_path = out.with_name("records.jsonl")
    records = read_records(records_path) if records_path.exists() else []
    if a.e2e_only and a.no_e2e:
        raise SystemExit("run_latency.py: error: --e2e-only and --no-e2e exclude each other")
    policies = [parse_policy(s) for s in a.policy]
    started = time.time()
    for task_name, method, directory in [] if a.e2e_only else policies:
        task = get_task(task_name)
        task.check_setups(a.setups)
        run, train_seed = run_of(directory)
        with Runtime(policy=directory, sample_seed=a.sample_seed, threads=a.threads, inference_backend=a.backend) as rt:
            ha = rt.info["action_horizon"]
            for setup in a.setups:
                for k in a.latencies:
                    if k >= ha:
                        raise SystemExit(f"run_latency.py: error: latency {k} periods needs Ha > {k}; {directory} has Ha={ha}")
                    # At k = 0 both schedules execute each chunk from its action 0: played once, recorded under both.
                    for rule in ("rule",) if k == 0 else ("rule", "no_rule"):
                        cells = [[task_name, method, setup, f"latency_{k}", r] for r in (("rule", "no_rule") if k == 0 else (rule,))]
                        if all(sum(r["cell"] == c for r in records) >= a.episodes for c in cells):
                            continue
                        records = [r for r in records if r["cell"] not in cells]  # a partial cell is replayed whole
                        episodes = []
                        for seed in range(a.first_seed, a.first_seed + a.episodes):
                            robot = SimRobot(task, setup, seed)
                            try:
                                r = rt.run_episode(robot, seed, latency_periods=k, latency_rule=rule == "rule", max_steps=a.max_steps)
                            finally:
                                robot.close()
                            if r["error"]:
                                raise SystemExit(f"run_latency.py: error: {task_name} {method} {setup} k={k} seed {seed}: {r['error']}")
                            episodes.append({"seed": seed, "score": float(r["score"]), "success": bool(r["success"]),
                                             "steps": int(r["steps"])})
                        records += [{"cell": c, "run": run, "train_seed": train_seed, **e}
                                    for c in cells for e in episodes]
                        write_records(records_path, records)
                        write_results(out, records)
                        c = summarize(episodes)
                        print(f"{task_name} {method} {setup} latency {k} {'/'.join(x[-1] for x in cells)}: {c['mean']:.3f} ± "
                              f"{c['std']:.3f} (success {c['success_rate']:.2f}, n={a.episodes})", flush=True)
    if records:
        write_results(out, records)
    if not a.no_e2e:
        e2e_path = out.with_name("e2e_latency.json")
        e2e = {"cpu": cpu_name(), "cores": os.cpu_count(), "threads": a.threads, "backend": a.backend, "python": sys.version.split()[0],
               "measured": time.strftime("%Y-%m-%d"), "policies": {}}
        for task_name, method, directory in policies:
            task = get_task(task_name)
            with Runtime(policy=directory, sample_seed=a.sample_seed, threads=a.threads, realtime=True,
                         inference_backend=a.backend) as rt:
                robot = SimRobot(task, "original", 0, realtime=True)
                try:
                    r = rt.run_episode(robot, 0, latency_ms=0.0, max_steps=a.e2e_steps)
                finally:
                    robot.close()
            if r["error"] or not r["first_action_latency_s"]:
                raise SystemExit(f"run_latency.py: error: the end-to-end measurement of {directory} failed: {r['error'] or 'no chunk'}")
            e2e["policies"][f"{task_name}:{method}"] = {
                "control_period_ms": 1000.0 * robot.control_period, "first_action_ms": percentiles(r["first_action_latency_s"]),
                "chunk_ready_ms": percentiles(r["latency_s"]), "computed_ms": percentiles(r["computed_latency_s"]), "overruns": r["overruns"], "held": r["held"], "steps": r["steps"]}
            print(f"end to end {task_name}:{method}: observation -> first action p50 "
                  f"{e2e['policies'][f'{task_name}:{method}']['first_action_ms']['p50']:.1f} ms", flush=True)
        write_json(e2e_path, e2e)
    print(f"done in {time.time() - started:.0f} s; results in {out.with_name('e2e_latency.json') if a.e2e_only else out}", flush=True)


if __name__ == "__main__":
    main()
