r"""Batch-1 action-chunk latency of each inference back-end, side by side in one process.

Every back-end of ``policy.optimize_for_inference`` (``fewcol``: the hand-written CPU kernel of
:mod:`equibot.kernels.fewcol`) runs on its own copy of the same policy (random weights, seed 0), the variants interleaved round by
round so that the machine's drift affects them alike; the table reports medians with min–max.
Each row also reports what it computed: the chunk's relative difference from the fp32 eager
policy's on the same observation and noise (``rel. diff vs fp32``), and its rotation-equivariance
error ``|f(R·obs, R·noise) - R·f(obs, noise)| / |f(obs, noise)|`` (EquiBot's contract; Diffusion
Policy is not equivariant, its row is the control). A row whose difference exceeds ``--tolerance``
or is not finite is marked **wrong** and its time is not to be read as a result. Example::

    python benchmarks/inference_backends.py --threads 1 --rounds 4 --warmup 1 --policies equibot dp \
        --variants eager fewcol onnxruntime compile --out benchmarks/results-inference-backends.md
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
from datetime import date

from _common import check_chunk, chunk_inputs, cpu_description, publish_table


def _policy(name: str, config: str, scheduler: str, steps: int):
    import torch

    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy

    torch.manual_seed(0)
    kw = dict(noise_scheduler=scheduler, num_inference_steps=steps)
    if name == "equibot":
        return EquiBotPolicy(EquiBotConfig.preset(config, **kw)).eval()
    return DiffusionPolicy(DiffusionPolicyConfig.preset(config, **kw)).eval()


def make_variant(base, variant: str):
    """A copy of ``base`` set up for ``variant`` (``policy.optimize_for_inference``) and the
    function that runs one chunk with it."""
    import torch

    policy = copy.deepcopy(base)
    if variant != "eager":
        policy.optimize_for_inference(variant)

    def run(obs, noise):
        with torch.no_grad():
            return policy.predict_action_chunk(obs, initial_noise=noise)

    return policy, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds (each runs every variant once)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed rounds first (exports and compilation happen here)")
    ap.add_argument("--policies", nargs="+", default=["equibot"], choices=["equibot", "dp"])
    ap.add_argument("--config", default="reference")
    ap.add_argument("--scheduler", default="ddim", choices=["ddim", "ddpm"])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--variants", nargs="+", default=["eager", "onnxruntime"],
                    choices=["eager", "fewcol", "bf16", "compile", "onnxruntime"])
    ap.add_argument("--tolerance", type=float, default=1e-2, help="largest relative difference from fp32 eager accepted")
    ap.add_argument("--clock", default="wall", choices=["wall", "cpu"],
                    help="time chunks by the wall clock (default) or by this process's CPU time (time.process_time: "
                         "with one thread, what a chunk costs even on a machine shared with other work)")
    ap.add_argument("--out")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from equibot.runtime import retain_freed_memory

    retain_freed_memory()
    rows = []
    for name in args.policies:
        base = _policy(name, args.config, args.scheduler, args.steps)
        variants = {}
        for v in args.variants:
            print(f"[backends] {name} {v}: setting up", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            policy, run = make_variant(base, v)
            obs, noise = chunk_inputs(base)[:2]
            run(obs, noise)  # exports / compiles / builds the kernel
            setup = time.perf_counter() - t0
            variants[v] = (policy, run, setup)
        checks = {}
        for v, (policy, run, _) in variants.items():
            checks[v] = check_chunk(policy, base)
        obs, noise = chunk_inputs(base)[:2]
        times = {v: [] for v in variants}
        clock = time.process_time if args.clock == "cpu" else time.perf_counter
        for r in range(args.warmup + args.rounds):
            for v, (_, run, _) in variants.items():
                t0 = clock()
                run(obs, noise)
                if r >= args.warmup:
                    times[v].append(clock() - t0)
            print(f"[backends] {name} round {r + 1}: " + ", ".join(f"{v} {t[-1] * 1e3:.0f} ms" for v, t in times.items() if t),
                  file=sys.stderr, flush=True)
        eager = statistics.median(times["eager"]) if "eager" in times else None
        for v in variants:
            med = statistics.median(times[v])
            rel, equi = checks[v]
            ok = rel == rel and rel <= args.tolerance
            ratio = f"{med / eager:.2f}" if eager else "–"
            rows.append(f"| {name} | {v} | {med * 1e3:.0f} ms ({min(times[v]) * 1e3:.0f}–{max(times[v]) * 1e3:.0f}) | {ratio} | "
                        f"{rel:.1e} | {equi:.1e} | {'ok' if ok else '**wrong**'} | {variants[v][2]:.0f} s |")
        del variants, base
        # after each policy, so that a long run that is stopped keeps the policies it finished
        lines = [
            f"Conditions: {cpu_description()}, {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} thread(s), "
            f"{args.config} configuration, {args.scheduler.upper()}-{args.steps} chunk at batch 1, random weights and inputs, "
            f"medians (min–max) of {args.rounds} interleaved rounds after {args.warmup} warm-up rounds, "
            f"{'CPU time of the process' if args.clock == 'cpu' else 'wall-clock time'}, {date.today()}.",
            "",
            "| policy | variant | chunk | / eager | rel. diff vs fp32 | equivariance error | output | set-up (export, compile) |",
            "|---|---|---:|---:|---:|---:|---|---:|",
            *rows,
        ]
        print("\n".join(lines[-len(rows):]), file=sys.stderr, flush=True)
        publish_table("\n".join(lines), args.out, "inference_backends.py")


if __name__ == "__main__":
    main()
