"""How fast can one action chunk be at batch 1? A memory-bandwidth floor (a benchmark, not a test).

At batch 1 a denoising step does little arithmetic per weight (each weight meets 3·L columns,
L = 4..16), so its time is bounded below by reading the U-Net's weights once from memory. This
script measures, in one process with ``--threads`` threads:

* the bytes of weights a denoising step reads (the U-Net without its FiLM layers, whose outputs are
  computed once per chunk for all steps),
* the machine's streaming read bandwidth (median time of ``tensor.sum()`` over a buffer much larger
  than the weights, so that the caches do not help),
* the encoder's time for one observation (it runs once per chunk),

and prints ``encoder + K x bytes / bandwidth``: no implementation that reads every weight once per
step can beat it. Example (what benchmarks/README.md quotes)::

    python benchmarks/latency_floor.py --threads 1 --out benchmarks/results-latency-floor.md
"""

from __future__ import annotations

import argparse
import os
import platform
from datetime import date

from _common import median_time, publish_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--buffer-gib", type=float, default=2.0, help="size of the bandwidth probe's buffer")
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()

    import torch

    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
    torch.set_num_threads(args.threads)
    buf = torch.ones(int(args.buffer_gib * 2**30 / 4))
    bandwidth = buf.numel() * 4 / median_time(buf.sum, args.repeats, warmup=1)  # bytes / s
    del buf

    rows = []
    for name, policy in (("equibot", EquiBotPolicy(EquiBotConfig.preset("reference"))),
                         ("dp", DiffusionPolicy(DiffusionPolicyConfig.preset("reference")))):
        policy.eval()
        cfg = policy.config
        step_bytes = sum(p.numel() * p.element_size() for n, p in policy.noise_pred_net.named_parameters()
                         if "cond_encoder" not in n)
        pc = torch.randn(1, cfg.obs_horizon, cfg.num_points, 3)
        state = torch.randn(1, cfg.obs_horizon, cfg.state_layout.size)
        with torch.no_grad():
            encoder_s = median_time(lambda: policy._encode(pc, state), args.repeats, warmup=1)
        step_floor = step_bytes / bandwidth
        rows.append((name, step_bytes, encoder_s, step_floor))

    lines = [
        f"Conditions: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} thread(s), fp32, medians of {args.repeats} runs, {date.today()}.",
        "",
        f"Streaming read bandwidth: {bandwidth / 1e9:.1f} GB/s (sum over a {args.buffer_gib:g} GiB buffer).",
        "",
        "| policy | weights read per denoising step | encoder, once per chunk | step floor | DDIM-8 chunk floor | DDPM-100 chunk floor |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, step_bytes, encoder_s, step_floor in rows:
        lines.append(f"| {name} | {step_bytes / 1e6:.0f} MB | {encoder_s * 1e3:.0f} ms | {step_floor * 1e3:.1f} ms | "
                     f"{(encoder_s + 8 * step_floor) * 1e3:.0f} ms | {encoder_s + 100 * step_floor:.2f} s |")
    publish_table("\n".join(lines), args.out, "latency_floor.py")


if __name__ == "__main__":
    main()
