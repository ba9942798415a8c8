"""How fast can one action chunk be at batch 1? A floor from bandwidth and arithmetic (a benchmark, not a test).

A chunk is the encoder (once), the FiLM pass (EquiBot: the conditioning of all K denoising steps
at once) and K denoising steps. At batch 1 a step does little arithmetic per weight (each weight
meets 3·L columns, L = 4..16), so a step can be no faster than the larger of

* reading its weights once from memory (bytes / streaming read bandwidth), and
* doing its matrix products at the machine's peak (counted FLOPs / the GFLOP/s of a large square
  fp32 product on the same threads).

This script measures, in one process with ``--threads`` threads: the bandwidth (median time of
``tensor.sum()`` over a buffer much larger than the weights), the peak product rate, and for each
policy the bytes and FLOPs of the FiLM pass and of one step next to their measured times, then
prints ``encoder + FiLM floor + K x step floor``. Example (what benchmarks/README.md quotes)::

    python benchmarks/latency_floor.py --threads 1 --out benchmarks/results-latency-floor.md
"""

from __future__ import annotations

import argparse
import copy
import os
from datetime import date

from _common import cpu_description, median_time, publish_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--buffer-gib", type=float, default=2.0, help="size of the bandwidth probe's buffer")
    ap.add_argument("--fewcol", action="store_true",
                    help="also measure each part on the fewcol inference backend (its network; needs one thread, an AVX2 CPU and a C compiler)")
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()

    import torch

    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
    torch.set_num_threads(args.threads)
    buf = torch.ones(int(args.buffer_gib * 2**30 / 4))
    bandwidth = buf.numel() * 4 / median_time(buf.sum, args.repeats, warmup=1)  # bytes / s
    del buf

    square = torch.randn(2048, 2048)
    peak_flops = 2 * 2048**3 / median_time(lambda: square @ square, args.repeats, warmup=1)  # FLOP / s

    def counted_flops(fn) -> float:
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            fn()
        return counter.get_total_flops()

    def floor(nbytes: float, flops: float) -> float:
        return max(nbytes / bandwidth, flops / peak_flops)

    rows = []
    for name, policy in (("equibot", EquiBotPolicy(EquiBotConfig.preset("reference", noise_scheduler="ddim", num_inference_steps=8))),
                         ("dp", DiffusionPolicy(DiffusionPolicyConfig.preset("reference", noise_scheduler="ddim", num_inference_steps=8)))):
        policy.eval()
        cfg = policy.config
        weights = dict(policy.noise_pred_net.named_parameters())
        film_bytes = sum(p.numel() * p.element_size() for n, p in weights.items() if "cond_encoder" in n)
        step_bytes = sum(p.numel() * p.element_size() for n, p in weights.items() if "cond_encoder" not in n)
        pc = torch.randn(1, cfg.obs_horizon, cfg.num_points, 3)
        state = torch.randn(1, cfg.obs_horizon, cfg.state_layout.size)
        x = torch.randn(1, cfg.pred_horizon, cfg.action_layout.size)
        with torch.no_grad():
            ctx = policy._encode(pc, state)
            policy.noise_scheduler.set_timesteps(8)
            timesteps = policy.noise_scheduler.timesteps
            sampling_ctx = policy._prepare_sampling(ctx, timesteps)
            precomputed = "film" in sampling_ctx
            if not precomputed:  # the FiLM layers run inside every step
                step_bytes, film_bytes = step_bytes + film_bytes, 0
            film_flops = counted_flops(lambda: policy._prepare_sampling(ctx, timesteps)) if precomputed else 0.0
            step_flops = counted_flops(lambda: policy._predict_noise(x, timesteps[0], sampling_ctx))
            for kernel in ([False, True] if args.fewcol else [False]):
                if kernel:
                    policy = copy.deepcopy(policy).optimize_for_inference("fewcol")
                encoder_s = median_time(lambda: policy._encode(pc, state), args.repeats, warmup=1)
                film_s = median_time(lambda: policy._prepare_sampling(ctx, timesteps), args.repeats, warmup=1) if precomputed else 0.0
                step_s = median_time(lambda: policy._predict_noise(x, timesteps[0], sampling_ctx), args.repeats, warmup=1)
                rows.append(dict(name=name + (" + fewcol kernel" if kernel else ""), encoder_s=encoder_s, film_s=film_s,
                                 step_s=step_s, film_bytes=film_bytes, film_flops=film_flops,
                                 film_floor=floor(film_bytes, film_flops), step_bytes=step_bytes, step_flops=step_flops,
                                 step_floor=floor(step_bytes, step_flops)))

    lines = [
        f"Conditions: {cpu_description()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} thread(s), fp32, batch 1, medians of {args.repeats} runs, {date.today()}.",
        "",
        f"Streaming read bandwidth: {bandwidth / 1e9:.1f} GB/s (sum over a {args.buffer_gib:g} GiB buffer); "
        f"peak product rate: {peak_flops / 1e9:.0f} GFLOP/s (2048 x 2048 fp32 matrix product).",
        "",
        "| policy | encoder, once (measured) | FiLM pass for 8 steps: weights, GFLOP, floor, measured "
        "| denoising step: weights, GFLOP, floor, measured | DDIM-8 chunk: floor, sum of measured parts |",
        "|---|---:|---|---|---|",
    ]
    for r in rows:
        film = (f"{r['film_bytes'] / 1e6:.0f} MB, {r['film_flops'] / 1e9:.2f}, {r['film_floor'] * 1e3:.1f} ms, "
                f"{r['film_s'] * 1e3:.1f} ms") if r["film_bytes"] else "– (inside each step)"
        step = (f"{r['step_bytes'] / 1e6:.0f} MB, {r['step_flops'] / 1e9:.2f}, {r['step_floor'] * 1e3:.1f} ms, "
                f"{r['step_s'] * 1e3:.1f} ms")
        chunk_floor = r["encoder_s"] + r["film_floor"] + 8 * r["step_floor"]
        chunk_measured = r["encoder_s"] + r["film_s"] + 8 * r["step_s"]
        lines.append(f"| {r['name']} | {r['encoder_s'] * 1e3:.0f} ms | {film} | {step} | "
                     f"{chunk_floor * 1e3:.0f} ms, {chunk_measured * 1e3:.0f} ms |")
    publish_table("\n".join(lines), args.out, "latency_floor.py")


if __name__ == "__main__":
    main()
