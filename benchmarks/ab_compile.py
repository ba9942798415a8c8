"""fp32 eager vs ``policy.compile_networks()`` or bf16 autocast, interleaved in one process (a
benchmark, not a test).

On a shared machine whose speed drifts by more than 10 % from one minute to the next, two
separate benchmark processes do not compare fairly. This script builds two copies of the same
policy, turns one into the variant (``--against compile``: compiled; ``--against bf16``: run
under bfloat16 autocast, as ``equibot train --mixed-precision bf16`` trains and as
``predict_action_chunk`` runs under autocast) and alternates them run by run: training steps
(forward, backward, fused AdamW, EMA — as ``bench_policies.py``) at one batch size, then DDIM-8
action chunks at batch 1. It prints medians, minima and maxima, and writes them to ``--out``.
Examples (what benchmarks/README.md quotes)::

    python benchmarks/ab_compile.py --threads 1 --pairs 8 --out benchmarks/results-ab-compile.md
    python benchmarks/ab_compile.py --against bf16 --threads 1 --batch 8 --pairs 8 --out benchmarks/results-ab-bf16.md
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import statistics
import sys
import time
from datetime import date

from _common import cpu_description, publish_table


def _fmt(times: list[float]) -> str:
    def one(s: float) -> str:
        return f"{s * 1000:.0f} ms" if s < 1 else f"{s:.2f} s"

    return f"{one(statistics.median(times))} ({one(min(times))}–{one(max(times))})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--policy", choices=["equibot", "dp"], default="equibot")
    ap.add_argument("--config", default="reference")
    ap.add_argument("--batch", type=int, default=32, help="training batch size")
    ap.add_argument("--pairs", type=int, default=8, help="timed (eager, variant) pairs per measurement")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs of each first (compilation happens here)")
    ap.add_argument("--against", choices=["compile", "bf16"], default="compile",
                    help="the variant: compile_networks(), or bf16 autocast (fast only on CPUs with avx512_bf16 or AMX)")
    ap.add_argument("--note", default="", help="conditions to state with the table (e.g. what else the machine ran)")
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()

    import torch

    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
    from equibot.runtime import retain_freed_memory
    from equibot.training import EMA, _adamw

    retain_freed_memory()  # as the trainer does
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.policy == "equibot":
        build = lambda **kw: EquiBotPolicy(EquiBotConfig.preset(args.config, **kw))  # noqa: E731
    else:
        build = lambda **kw: DiffusionPolicy(DiffusionPolicyConfig.preset(args.config, **kw))  # noqa: E731
    eager = build(noise_scheduler="ddim", num_inference_steps=8)
    variant = args.against if args.against == "bf16" else "compiled"
    other = copy.deepcopy(eager)
    if args.against == "compile":
        other.compile_networks()
    autocast = {"eager": contextlib.nullcontext,
                variant: (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if args.against == "bf16" else contextlib.nullcontext}
    cfg = eager.config
    g = torch.Generator().manual_seed(0)
    batch = {"pc": torch.randn(args.batch, cfg.obs_horizon, cfg.num_points, 3, generator=g),
             "state": torch.randn(args.batch, cfg.obs_horizon, cfg.state_layout.size, generator=g),
             "action": torch.randn(args.batch, cfg.pred_horizon, cfg.action_layout.size, generator=g)}
    obs = {"pc": batch["pc"][:1], "state": batch["state"][:1]}
    noise = torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=g)

    def trainer(policy, name):
        opt, ema = _adamw(policy.parameters(), 1e-4, 1e-6), EMA(policy)

        def step():
            with autocast[name]():
                loss = policy.compute_loss(batch)
            loss.backward()
            opt.step()
            ema.update(policy)
            opt.zero_grad(set_to_none=True)

        return step

    def chunk(policy, name):
        def run():
            with torch.no_grad(), autocast[name]():
                return policy.predict_action_chunk(obs, initial_noise=noise)

        return run

    rows = []
    for label, make in ((f"training step, batch {args.batch}", trainer), ("DDIM-8 chunk, batch 1", chunk)):
        for p in (eager, other):
            p.train(make is trainer)
        fns = {"eager": make(eager, "eager"), variant: make(other, variant)}
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(args.warmup):
                fn()
            print(f"[ab] {label}: {name} warm-up {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        times = {"eager": [], variant: []}
        for _ in range(args.pairs):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        ratio = statistics.median(c / e for e, c in zip(times["eager"], times[variant]))
        rows.append((label, _fmt(times["eager"]), _fmt(times[variant]), f"{ratio:.2f}"))

    lines = [
        f"Conditions: {cpu_description()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} thread(s), eager in fp32, {args.policy} `{args.config}` preset, random inputs, {args.pairs} interleaved "
        f"pairs after {args.warmup} warm-up runs each, {date.today()}.{(' ' + args.note) if args.note else ''}",
        "",
        f"| measurement | eager: median (min–max) | {variant}: median (min–max) | median of {variant} / eager per pair |",
        "|---|---:|---:|---:|",
    ] + [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    publish_table("\n".join(lines), args.out, "ab_compile.py")


if __name__ == "__main__":
    main()
