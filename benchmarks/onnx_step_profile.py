r"""Where ONNX Runtime spends one denoising step of the exported policy, by operator type.

Exports the denoising step exactly as ``policy.optimize_for_inference("onnxruntime")`` does
(``equibot.policies.inference._Step``, precomputed FiLM of the first timestep), runs it
``--runs`` times with ONNX Runtime's profiler on, and prints the kernel time per step of each
operator type, largest first. Example::

    python benchmarks/onnx_step_profile.py --policy equibot --runs 6 --out benchmarks/results-onnx-step-profile.md
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import os
from datetime import date

from _common import cpu_description, publish_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="equibot", choices=["equibot", "dp"])
    ap.add_argument("--config", default="reference")
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--out")
    args = ap.parse_args()

    import onnxruntime as ort
    import torch
    from torch.utils._pytree import tree_flatten

    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
    from equibot.policies.inference import _Step

    torch.set_num_threads(1)
    torch.manual_seed(0)
    kw = dict(noise_scheduler="ddim", num_inference_steps=8)
    policy = (EquiBotPolicy(EquiBotConfig.preset(args.config, **kw)) if args.policy == "equibot"
              else DiffusionPolicy(DiffusionPolicyConfig.preset(args.config, **kw))).eval()
    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    obs = {"pc": torch.randn(1, cfg.obs_horizon, cfg.num_points, 3, generator=g),
           "state": torch.randn(1, cfg.obs_horizon, cfg.state_layout.size, generator=g)}
    with torch.no_grad():
        ctx = policy._encode(obs["pc"], obs["state"])
        policy.noise_scheduler.set_timesteps(cfg.num_inference_steps)
        ctx = policy._prepare_sampling(ctx, policy.noise_scheduler.timesteps)
        flat, spec = tree_flatten(policy._film_of(ctx, policy.noise_scheduler.timesteps[0]))
        keys = sorted(k for k, v in ctx.items() if torch.is_tensor(v))
        x = torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=g)
        inputs = (x, *[ctx[k] for k in keys], *flat)
        buf = io.BytesIO()
        torch.onnx.export(_Step(policy, keys, spec), inputs, buf, dynamo=True, optimize=True, verbose=False)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    opts.enable_profiling = True
    opts.profile_file_prefix = "/tmp/equibot_onnx_step_profile"
    sess = ort.InferenceSession(buf.getvalue(), opts, providers=["CPUExecutionProvider"])
    names = ["x"] + [f"args_{i}" for i in range(len(inputs) - 1)]
    used = {i.name for i in sess.get_inputs()}
    feeds = {n: a.numpy() for n, a in zip(names, inputs) if n in used}
    sess.run(None, feeds)  # warm-up (pre-packing, first allocations)
    for _ in range(args.runs):
        sess.run(None, feeds)
    path = sess.end_profiling()
    with open(path) as f:
        events = json.load(f)
    os.remove(path)
    time_us, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            time_us[e["args"]["op_name"]] += e["dur"]
            calls[e["args"]["op_name"]] += 1
    runs = args.runs + 1
    total = sum(time_us.values()) / runs
    lines = [
        f"Conditions: {cpu_description()}, onnxruntime {ort.__version__}, torch {torch.__version__}, one thread, "
        f"{args.policy} {args.config} configuration, one DDIM-8 denoising step at batch 1 (random weights), "
        f"kernel time per step averaged over {runs} runs (the first included), {date.today()}.",
        "",
        "| operator | ms per step | share | nodes |",
        "|---|---:|---:|---:|",
        *(f"| {op} | {t / runs / 1e3:.2f} | {t / runs / total:.0%} | {calls[op] // runs} |" for op, t in time_us.most_common(12)),
        f"| all | {total / 1e3:.2f} | 100% | {sum(calls.values()) // runs} |",
    ]
    publish_table("\n".join(lines), args.out, "onnx_step_profile.py")


if __name__ == "__main__":
    main()
