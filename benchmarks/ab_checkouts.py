r"""Two checkouts of the package, interleaved round by round (a benchmark, not a test).

On a shared machine whose speed drifts by 10-20 % over minutes, two benchmark runs made one after
the other do not compare fairly. This script alternates ``bench_policies.py`` between the ``src/``
of two checkouts (``PYTHONPATH``; the benchmark script itself is this checkout's), round by round,
A then B, and reports every round's medians side by side with the ratio B / A per round and the
median ratio. Each ``bench_policies.py`` job runs in its own process, as usual.

    git worktree add /tmp/candidate my-branch
    python benchmarks/ab_checkouts.py --a . --b /tmp/candidate --labels main my-branch --rounds 3 \
        --work /tmp/ab --out benchmarks/results-ab-upsampling.md -- \
        --threads 1 --repeats 5 --warmup 2 --configs reference --policies equibot dp --dtypes fp32 --kinds ddim8 train8

``--collect`` only summarises the outputs already in ``--work`` (e.g. after an interruption).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from _common import publish_table

HERE = Path(__file__).resolve().parent


def _job_name(job: dict) -> str:
    kind = f"train B={job['batch']}" if job["kind"] == "train" else f"chunk {job['kind'].upper()} (B=1)"
    return f"{job['policy']} {job['config']} {job['dtype']}, {kind}"


def _medians(path: Path) -> dict[str, float]:
    """``{job name: median seconds}`` from a ``bench_policies.py --out`` run's ``.jobs.json``."""
    return {_job_name(json.loads(k)): v["median_s"] for k, v in json.loads(path.read_text()).items()}


def _fmt(s: float) -> str:
    return f"{s * 1000:.0f} ms" if s < 1 else f"{s:.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", required=True, help="checkout A (its src/ is put first on PYTHONPATH)")
    ap.add_argument("--b", required=True, help="checkout B")
    ap.add_argument("--labels", nargs=2, default=["A", "B"])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--work", required=True, help="folder for each round's bench_policies.py outputs")
    ap.add_argument("--collect", action="store_true", help="only summarise the outputs in --work")
    ap.add_argument("--out", help="also write the markdown table to this file")
    ap.add_argument("bench_args", nargs=argparse.REMAINDER, help="after --: bench_policies.py options")
    args = ap.parse_args()
    bench_args = [a for a in args.bench_args if a != "--"]
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    sides = list(zip(args.labels, (Path(args.a).resolve(), Path(args.b).resolve())))
    for checkout in (Path(args.a), Path(args.b)):
        if not (checkout / "src" / "equibot").is_dir():
            raise SystemExit(f"{checkout} has no src/equibot; pass the root of a checkout of this project")

    if not args.collect:
        for i in range(1, args.rounds + 1):
            for label, checkout in sides:
                env = dict(os.environ, PYTHONPATH=str(checkout / "src"))
                out = work / f"{label}_{i}.md"
                cmd = [sys.executable, str(HERE / "bench_policies.py"), *bench_args, "--out", str(out)]
                print(f"round {i}, {label}: {' '.join(cmd)}", flush=True)
                subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)

    rounds = sorted({int(p.name.rsplit("_", 1)[1].split(".")[0]) for p in work.glob(f"{args.labels[0]}_*.md.jobs.json")})
    a_label, b_label = args.labels
    rows = []
    per_job: dict[str, list[tuple[float, float]]] = {}
    for i in rounds:
        a, b = _medians(work / f"{a_label}_{i}.md.jobs.json"), _medians(work / f"{b_label}_{i}.md.jobs.json")
        for job in a:
            if job in b:
                per_job.setdefault(job, []).append((a[job], b[job]))
    for job, pairs in per_job.items():
        ratios = [b / a for a, b in pairs]
        cells = " · ".join(f"{_fmt(a)} / {_fmt(b)}" for a, b in pairs)
        rows.append(f"| {job} | {cells} | {' · '.join(f'{r:.2f}' for r in ratios)} | **{statistics.median(ratios):.2f}** |")
    table = "\n".join([
        f"A = {a_label} ({sides[0][1]}), B = {b_label} ({sides[1][1]}); bench_policies.py {' '.join(bench_args)}; "
        f"{len(rounds)} rounds, A then B in each.",
        "",
        f"| job | per round: {a_label} / {b_label} (median of the round's repeats) | ratio {b_label} / {a_label} per round | median ratio |",
        "|---|---|---|---:|",
        *rows,
    ])
    publish_table(table, args.out, "ab_checkouts.py")


if __name__ == "__main__":
    main()
