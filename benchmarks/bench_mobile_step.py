r"""EquiBot's training step in a mobile task's configuration, by point count: where the time goes.

The mobile bimanual tasks (``close``, ``fold``, ``cover``) train EquiBot with the task preset of
``equibot.tasks`` (two end-effectors, hidden 32, k = 8, U-Net widths 64/128/256, observe 2, predict
16) on 1024-point clouds at batch 16. This measures, per task and point count, in its own process
(random inputs, one step as the trainer takes it: forward, backward, fused AdamW, EMA):

* the whole training step,
* the SIM(3) encoder's forward + backward alone (both observation frames of every sample, with
  a fixed random cotangent on its outputs), so the encoder's share of the step is visible,
* the step's counted GFLOP (``torch.utils.flop_counter``: matrix products and convolutions) and
  the floor they set at this CPU's measured single-thread fp32 matrix-product rate
  (``train_step_flops.sgemm_gflops``).

Times are medians (min–max) of ``--repeats`` runs after ``--warmup`` untimed runs. What the point
count does to the *score* is a separate question (``experiments/mobile/``); this only prices it::

    python benchmarks/bench_mobile_step.py --tasks close --points 256 512 1024 --out benchmarks/results-mobile-step.md

``--bf16`` adds a row per point count with the step under bfloat16 autocast, as ``equibot train
--mixed-precision bf16`` takes it (the encoder stays float32 inside it, so its row's encoder time
is the float32 one).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_description, publish_table, run_times, spawn_job  # noqa: E402

MOBILE_TASKS = ("close", "fold", "cover")


def _policy(task_name: str, num_points: int, compile_networks: bool):
    import dataclasses

    from equibot.tasks import build_policy, get_method, get_task

    task = get_task(task_name)
    overrides = dict(task.policy_overrides.get("equibot", {}), num_points=num_points)
    task = dataclasses.replace(task, policy_overrides={**task.policy_overrides, "equibot": overrides})
    policy = build_policy(task, get_method("equibot"))
    if compile_networks:
        policy.compile_networks()
    return policy


def run_job(job: dict) -> dict:
    """One (task, points, variant) measurement, in this process."""
    import torch

    from equibot.runtime import retain_freed_memory
    from equibot.training import EMA, _adamw

    retain_freed_memory()  # as the trainer does
    torch.set_num_threads(job["threads"])
    torch.manual_seed(0)
    policy = _policy(job["task"], job["points"], job["compile"])
    cfg, b = policy.config, job["batch"]
    g = torch.Generator().manual_seed(0)
    batch = {
        "pc": torch.randn(b, cfg.obs_horizon, cfg.num_points, 3, generator=g),
        "state": torch.randn(b, cfg.obs_horizon, cfg.state_layout.size, generator=g),
        "action": torch.randn(b, cfg.pred_horizon, cfg.action_layout.size, generator=g),
    }
    opt = _adamw(policy.parameters(), 1e-4, 1e-6)
    ema = EMA(policy)

    import contextlib

    # "bf16": the trainer's --mixed-precision bf16 (the forward under autocast, the backward following it)
    autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if job.get("bf16") else contextlib.nullcontext

    def step():
        with autocast():
            loss = policy.compute_loss(batch)
        loss.backward()
        opt.step()
        ema.update(policy)
        opt.zero_grad(set_to_none=True)

    n_frames = b * cfg.obs_horizon
    clouds = batch["pc"].reshape(n_frames, cfg.num_points, 3)
    with torch.no_grad():
        outputs = policy.encoder(clouds, policy.target_norm, policy.fixed_scale)
    cotangents = {k: torch.randn(v.shape, generator=g) for k, v in outputs.items() if v.is_floating_point()}

    def encoder_step():  # float32 in every variant: compute_loss keeps the encoder out of autocast
        out = policy.encoder(clouds, policy.target_norm, policy.fixed_scale)
        live = [(out[k], c) for k, c in cotangents.items() if out[k].requires_grad]
        torch.autograd.backward([o for o, _ in live], [c for _, c in live])
        opt.zero_grad(set_to_none=True)

    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        policy.compute_loss(batch).backward()
    opt.zero_grad(set_to_none=True)
    result = {"params": sum(p.numel() for p in policy.parameters()), "gflop": fc.get_total_flops() / 1e9}
    result["step_s"] = run_times(step, job["repeats"], job["warmup"])
    result["encoder_s"] = run_times(encoder_step, job["repeats"], job["warmup"])
    from train_step_flops import sgemm_gflops

    result["sgemm_gflops"] = sgemm_gflops(1024, 5)
    return result


def _cell(times: list[float]) -> str:
    return f"{statistics.median(times):.3f} s ({min(times):.3f}–{max(times):.3f})"


def _variant(job: dict) -> str:
    return "compiled" if job["compile"] else "bf16 autocast" if job.get("bf16") else "eager"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["close"], choices=MOBILE_TASKS)
    ap.add_argument("--points", type=int, nargs="+", default=[256, 512, 1024], help="points per cloud (the tasks: 1024)")
    ap.add_argument("--batch", type=int, default=16, help="training batch (the tasks' preset: 16)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--compile", action="store_true", help="also measure the networks compiled (policy.compile_networks())")
    ap.add_argument("--bf16", action="store_true",
                    help="also measure the step with bf16 autocast (equibot train --mixed-precision bf16; fast only on "
                         "CPUs with avx512_bf16 or AMX)")
    ap.add_argument("--note", default="", help="conditions to state under the table (e.g. what else the machine ran)")
    ap.add_argument("--out", help="also write the markdown table to this file")
    ap.add_argument("--job", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.job:
        print(json.dumps(run_job(json.loads(args.job))))
        return
    if any(n < 16 for n in args.points):
        ap.error("--points: each cloud needs at least 16 points (the encoder's kNN graph uses k = 8)")

    import torch

    rows = []
    for task in args.tasks:
        for points in args.points:
            variants = [(False, False)] + [(True, False)] * args.compile + [(False, True)] * args.bf16
            for compiled, bf16 in variants:
                job = {"task": task, "points": points, "compile": compiled, "bf16": bf16, "batch": args.batch,
                       "threads": args.threads, "repeats": args.repeats, "warmup": args.warmup}
                print(f"[bench] {task} {points} points {_variant(job)} ...", file=sys.stderr, flush=True)
                rows.append((job, spawn_job(__file__, job)))
    lines = [
        f"Conditions: {cpu_description()}, {os.cpu_count()} cores, torch {torch.__version__}, {args.threads} thread(s), "
        f"EquiBot with the task's preset, batch {args.batch}, random inputs, medians (min–max) of {args.repeats} runs "
        f"after {args.warmup} warm-up runs, {date.today()}.{(' ' + args.note) if args.note else ''}",
        "",
        "| task | points | variant | params | training step | encoder fwd + bwd | encoder share | GFLOP per step | floor at the sgemm rate |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for job, r in rows:
        share = statistics.median(r["encoder_s"]) / statistics.median(r["step_s"])
        floor = r["gflop"] / r["sgemm_gflops"]
        lines.append(f"| {job['task']} | {job['points']} | {_variant(job)} | {r['params']:,} | "
                     f"{_cell(r['step_s'])} | {_cell(r['encoder_s'])} | {share:.0%} | {r['gflop']:.1f} | "
                     f"{floor:.3f} s ({r['sgemm_gflops']:.0f} GFLOP/s) |")
    publish_table("\n".join(lines), args.out, "bench_mobile_step.py")


if __name__ == "__main__":
    main()
