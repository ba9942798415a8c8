r"""The paper's human-demonstration claim in miniature, on Cloth Folding (not yet run; see README.md).

Steps, each resumable (re-running the same command skips what is done):

1. ``equibot human-demos synthesize``: ``--demos`` synthetic human demonstrations (a kinematic hand
   performs the scripted demonstrator's motion, filmed in RGB-D at 15 Hz; successful ones only);
2. ``equibot human-demos process``: recordings -> episode store (alignment, hand -> end-effector,
   15 -> 5 Hz), with its summary;
3. ``equibot demos``: the same number of scripted robot demonstrations (env seeds from 0);
4. ``equibot train``: EquiBot on the human store, EquiBot on the scripted store, DP on the human store;
5. ``equibot eval`` of each run on ``--setups`` with the same fixed episode seeds;
6. ``results.json`` with labels ``equibot_human``, ``equibot_scripted``, ``dp_human``:
   ``{label: {setup: {mean, std, success_rate, n, ...}}}`` (``equibot.evaluation.protocol.aggregate``),
   with the per-episode ``records.jsonl`` it is computed from (``equibot report --records`` recomputes
   it), plus ``run_info.json`` (command, settings, step durations).

``--dry-run`` prints the commands without running them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _runner import EQUIBOT, forward_stop_signals, sh  # noqa: E402

RUNS = {"equibot_human": ("equibot", "human"), "equibot_scripted": ("equibot", "scripted"), "dp_human": ("dp", "human")}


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
    ap.add_argument("--workers", type=int, default=2, help="processes for synthesis, demos and evaluation")
    ap.add_argument("--threads", type=int, default=2, help="threads per training run")
    ap.add_argument("--compile", action="store_true", help="torch.compile EquiBot's networks")
    ap.add_argument("--dry-run", action="store_true")
    a = ap.parse_args()

    work, out = Path(a.work), Path(a.out)
    recs, human, scripted = work / "recordings", work / "human.zarr", work / "scripted.zarr"
    log = work / "log.txt"
    steps: list[tuple[str, list[str], int]] = [
        ("synthesize", EQUIBOT + ["human-demos", "synthesize", "--task", "fold", "--num", str(a.demos), "--out", str(recs),
                                  "--workers", str(a.workers)], 1),
        ("process", EQUIBOT + ["human-demos", "process", str(recs), "--task", "fold", "--out", str(human), "--quiet",
                               "--summary", str(work / "human_summary.json")], 1),
        ("scripted demos", EQUIBOT + ["demos", "--task", "fold", "--num", str(a.demos), "--out", str(scripted),
                                      "--workers", str(a.workers)], 1),
    ]
    for label, (method, source) in RUNS.items():
        run = work / f"{label}_s{a.seed}"
        data = human if source == "human" else scripted
        train = EQUIBOT + ["train", "--task", "fold", "--method", method, "--data", str(data), "--run", str(run),
                           "--seed", str(a.seed), "--steps", str(a.steps), "--lr", str(a.lr), "--state-every", "500"]
        if a.compile and method == "equibot":
            train.append("--compile")
        if (run / "run.json").is_file() and not a.dry_run:  # started before: continue it
            train.append("--resume")
        steps.append((f"train {label}", train, a.threads))
        if all((run / "eval" / f"{s}.json").is_file() for s in a.setups) and not a.dry_run:
            continue  # evaluated already
        steps.append((f"eval {label}", EQUIBOT + ["eval", "--run", str(run), "--setups", *a.setups, "--episodes",
                                                   str(a.episodes), "--workers", str(a.workers), "--videos", "2"], 1))
    if a.dry_run:
        for name, cmd, threads in steps:
            print(f"# {name}\nOMP_NUM_THREADS={threads} {' '.join(cmd)}")
        return
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    forward_stop_signals()
    durations: dict[str, float] = {}
    for name, cmd, threads in steps:
        t0 = time.perf_counter()
        print(f"[{time.strftime('%H:%M:%S')}] {name}", flush=True)
        sh(cmd, log, threads=threads)
        durations[name] = round(time.perf_counter() - t0, 1)

    from equibot.evaluation.records import aggregate_records, records_from_runs, write_records

    records = records_from_runs({label: [work / f"{label}_s{a.seed}"] for label in RUNS}, a.setups)
    write_records(out / "records.jsonl", records)
    results = aggregate_records(records)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    info = {"command": " ".join(sys.argv), "settings": vars(a), "durations_s": durations,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    (out / "run_info.json").write_text(json.dumps(info, indent=2) + "\n")
    for label, cells in results.items():
        print(label, {s: f"{c['mean']:.3f} ± {c['std']:.3f} ({100 * c['success_rate']:.0f} %, n={c['n']})" for s, c in cells.items()})


if __name__ == "__main__":
    main()
