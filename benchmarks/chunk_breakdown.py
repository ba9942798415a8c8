"""Where a batch-1 action chunk's time goes, timed inside ``predict_action_chunk`` (a benchmark, not a test).

For each policy (reference configuration, DDIM-8 by default, one thread) this runs whole chunks and
attributes their wall time to the encoder (``_encode``), the FiLM pass (``_prepare_sampling``), the
denoising steps (``_predict_noise``) and the rest (scheduler, normalisation, checks), and, with
``--fewcol`` (``policy.optimize_for_inference("fewcol")``), the time spent inside the kernel's
products by their column count. The
attribution wraps those methods and the kernel's entry point, which costs a few microseconds per
call. Example (what benchmarks/README.md quotes)::

    python benchmarks/chunk_breakdown.py --fewcol --out benchmarks/results-chunk-breakdown.md
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import time
from datetime import date

from _common import cpu_description, publish_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policies", nargs="+", default=["equibot", "dp"], choices=["equibot", "dp"])
    ap.add_argument("--steps", type=int, default=8, help="DDIM inference steps")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--fewcol", action="store_true", help="the fewcol inference backend (needs an AVX2 CPU and a C compiler)")
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()

    import torch

    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
    from equibot.kernels import fewcol
    from equibot.runtime import retain_freed_memory

    retain_freed_memory()  # as the trainer and bench_policies.py do
    torch.set_num_threads(1)
    if args.fewcol:
        fewcol.check_available()
    kernel = fewcol._state["lib"] and fewcol._state["lib"]["matmul"]
    builders = {"equibot": (EquiBotConfig, EquiBotPolicy), "dp": (DiffusionPolicyConfig, DiffusionPolicy)}
    rows = []
    for name in args.policies:
        config_cls, policy_cls = builders[name]
        policy = policy_cls(config_cls.preset("reference", noise_scheduler="ddim", num_inference_steps=args.steps)).eval()
        if args.fewcol:
            policy.optimize_for_inference("fewcol")
        cfg = policy.config
        gen = torch.Generator().manual_seed(0)
        obs = {"pc": torch.randn(1, cfg.obs_horizon, cfg.num_points, 3, generator=gen),
               "state": torch.randn(1, cfg.obs_horizon, cfg.state_layout.size, generator=gen)}
        noise = torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=gen)
        spent = collections.defaultdict(float)

        def timed(fn, key):
            def wrapper(*a, **kw):
                start = time.perf_counter()
                try:
                    return fn(*a, **kw)
                finally:
                    spent[key] += time.perf_counter() - start
            return wrapper

        for part in ("_encode", "_prepare_sampling", "_predict_noise"):
            setattr(policy, part, timed(getattr(policy, part), part))
        if args.fewcol:  # fewcol._state["lib"]["matmul"]: {panel rows: the C product for that panel shape}
            def kernel_timed(fn):
                def call(p, x, y, n_panels, k, n, o):
                    start = time.perf_counter()
                    fn(p, x, y, n_panels, k, n, o)
                    spent[f"kernel, {n} columns"] += time.perf_counter() - start
                return call
            fewcol._state["lib"]["matmul"] = {rows: kernel_timed(fn) for rows, fn in kernel.items()}
        with torch.no_grad():
            for _ in range(2):  # warm-up: packing, first-touch pages
                policy.predict_action_chunk(obs, initial_noise=noise)
            spent.clear()
            chunks = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                policy.predict_action_chunk(obs, initial_noise=noise)
                chunks.append(time.perf_counter() - start)
        if args.fewcol:
            fewcol._state["lib"]["matmul"] = kernel
        per = {k: v / args.repeats * 1e3 for k, v in spent.items()}
        rest = sum(chunks) / args.repeats * 1e3 - per.get("_encode", 0) - per.get("_prepare_sampling", 0) - per.get("_predict_noise", 0)
        by_columns = sorted((int(k.split(", ")[1].split()[0]), v) for k, v in per.items() if k.startswith("kernel"))
        kernels = ", ".join(f"{n} columns: {v:.0f} ms" for n, v in by_columns)
        rows.append(f"| {name}{' + fewcol' if args.fewcol else ''} | {statistics.median(chunks) * 1e3:.0f} ms "
                    f"({min(chunks) * 1e3:.0f}–{max(chunks) * 1e3:.0f}) | {per.get('_encode', 0):.0f} ms | "
                    f"{per.get('_prepare_sampling', 0):.0f} ms | {per.get('_predict_noise', 0):.0f} ms | {rest:.0f} ms | {kernels or '–'} |")
        del policy
    table = (f"Conditions: {cpu_description()}, {os.cpu_count()} cores, torch {torch.__version__}, one thread, fp32, batch 1, "
             f"reference configuration, DDIM-{args.steps}, {args.repeats} chunks after 2 warm-up chunks, {date.today()}. "
             "Parts are means per chunk; the kernel's time is inside the parts.\n\n"
             "| policy | chunk, median (min–max) | encoder | FiLM pass | denoising steps | rest | kernel products by columns |\n"
             "|---|---:|---:|---:|---:|---:|---|\n" + "\n".join(rows))
    publish_table(table, args.out, "chunk_breakdown.py")


if __name__ == "__main__":
    main()
