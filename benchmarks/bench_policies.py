r"""Speed, memory and FLOPs of EquiBot and Diffusion Policy (a benchmark, not a test).

Measures, per policy x configuration x dtype:

* training step (forward, backward, AdamW, EMA) at batch 32 and 8 on random inputs,
* single-observation chunk latency (batch 1) with DDIM-8 and DDPM-100 (the encoder runs once),
* peak resident memory of a process doing one of those jobs (each job runs in its own process),
  over the whole process and over the timed runs only (after the warm-up; with ``+compile`` the
  warm-up includes the compiler's own memory),
* counted FLOPs (matrix products and convolutions) of a training step and of one denoising step,
* for every inference row, what it computed: the chunk's relative difference from the fp32 eager
  policy's on the same observation and noise, and its rotation-equivariance error
  (``_common.check_chunk``); a row whose difference exceeds 1e-2 or is not finite is marked
  **wrong** (its time is not a result);
* for every training row, what its step computes: the noise prediction of the training forward on
  the benchmark's batch, its relative difference from the fp32 prediction with the same weights and
  its rotation-equivariance error (``_common.check_training_forward``; reported, not judged: a
  bf16 step is expected to differ at bf16's precision).

Times are medians over ``--repeats`` runs after ``--warmup`` untimed runs. Examples (what produced
benchmarks/README.md's tables)::

    python benchmarks/bench_policies.py --threads 1 --repeats 5 --warmup 2 --dtypes fp32 bf16 fp32+compile \
        --out benchmarks/results-cpu-1thread.md --resume
    python benchmarks/bench_policies.py --threads 1 --repeats 3 --warmup 1 --configs reference --policies equibot dp \
        --dtypes fp32 bf16 bf16-net onnxruntime fp32+fewcol --kinds ddim8 --out benchmarks/results-cpu-1thread-checked.md --resume
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import sys
import time
from datetime import date

from _common import check_chunk, check_training_forward, cpu_description, publish_table, spawn_job

CONFIGS = {"reference": "reference", "cpu": "cpu"}
# dtype -> policy.optimize_for_inference back-end (inference kinds only)
BACKEND_DTYPES = {"bf16-net": "bf16", "onnxruntime": "onnxruntime", "compile-frozen": "compile", "fp32+fewcol": "fewcol"}
INFERENCE_ONLY = tuple(BACKEND_DTYPES)
# largest relative difference from the fp32 eager chunk that a row may have and still be a result
TOLERANCE = 1e-2


def _policy(name: str, config: str, **overrides):
    from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy

    if name == "equibot":
        return EquiBotPolicy(EquiBotConfig.preset(config, **overrides))
    return DiffusionPolicy(DiffusionPolicyConfig.preset(config, **overrides))


def _inputs(policy, batch: int):
    import torch

    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    return {
        "pc": torch.randn(batch, cfg.obs_horizon, cfg.num_points, 3, generator=g),
        "state": torch.randn(batch, cfg.obs_horizon, cfg.state_layout.size, generator=g),
        "action": torch.randn(batch, cfg.pred_horizon, cfg.action_layout.size, generator=g),
    }


def _autocast(dtype: str):
    import torch

    # "bf16": autocast (weights stay fp32; predict_action_chunk keeps the encoder and the sampler in
    # fp32); a "+compile" suffix: the same with the networks compiled (policy.compile_networks()).
    return torch.autocast("cpu", dtype=torch.bfloat16) if dtype.split("+")[0] == "bf16" else contextlib.nullcontext()


def _reset_peak_rss() -> bool:
    """Reset this process's peak-RSS counter (Linux: VmHWM), so that the timed runs' own peak can be
    read after the warm-up (which, with torch.compile, includes the compiler's memory)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_gib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20
    raise RuntimeError("no VmHWM in /proc/self/status")


def run_job(job: dict) -> dict:
    """One measurement, in this process."""
    import torch

    from equibot.runtime import retain_freed_memory
    from equibot.training import EMA, _adamw

    retain_freed_memory()  # as the trainer does: freed activations are reused, not page-faulted in again
    torch.set_num_threads(job["threads"])
    torch.manual_seed(0)
    overrides = {}
    if job["kind"] in ("ddim8", "ddpm100"):
        steps = 8 if job["kind"] == "ddim8" else 100
        overrides = {"noise_scheduler": "ddim" if steps == 8 else "ddpm", "num_inference_steps": steps}
    policy = _policy(job["policy"], job["config"], **overrides)
    if job["dtype"] in INFERENCE_ONLY and job["kind"] == "train":
        raise ValueError(f"{job['dtype']} is an inference-only setting")
    if job["dtype"] in BACKEND_DTYPES:
        torch.manual_seed(0)
        reference = _policy(job["policy"], job["config"], **overrides).eval()  # the same weights, fp32 eager
        policy.optimize_for_inference(BACKEND_DTYPES[job["dtype"]])
    if job["dtype"].endswith("+compile"):
        policy.compile_networks()  # compiles during the warm-up runs
    out: dict = {"params": sum(p.numel() for p in policy.parameters())}
    times = []
    if job["kind"] == "train":
        batch = _inputs(policy, job["batch"])
        # what the timed step computes, checked first (while the weights are still the reference's)
        torch.manual_seed(0)
        reference = _policy(job["policy"], job["config"], **overrides)
        context = lambda: _autocast(job["dtype"])  # noqa: E731
        out["train_rel_diff"], out["train_equivariance_error"] = check_training_forward(policy, reference, batch, context=context)
        del reference
        opt = _adamw(policy.parameters(), 1e-4, 1e-6)
        ema = EMA(policy)

        def step():
            with _autocast(job["dtype"]):
                loss = policy.compute_loss(batch)
            loss.backward()
            opt.step()
            ema.update(policy)
            opt.zero_grad(set_to_none=True)  # as the trainer: gradients freed before the next forward

        if job.get("flops"):
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as fc:
                with _autocast(job["dtype"]):
                    loss = policy.compute_loss(batch)
                loss.backward()
            out["gflop"] = fc.get_total_flops() / 1e9
            opt.zero_grad(set_to_none=True)
        for i in range(job["repeats"] + job["warmup"]):
            if i == job["warmup"]:
                steady = _reset_peak_rss()
            t0 = time.perf_counter()
            step()
            if i >= job["warmup"]:
                times.append(time.perf_counter() - t0)
    else:
        policy.eval()
        data = _inputs(policy, 1)
        obs = {"pc": data["pc"], "state": data["state"]}
        if job.get("flops"):
            from torch.utils.flop_counter import FlopCounterMode

            with torch.no_grad():
                ctx = policy._encode(obs["pc"], obs["state"])
                x = torch.randn(1, policy.config.pred_horizon, policy.config.action_layout.size)
                with FlopCounterMode(display=False) as fc:
                    policy._predict_noise(x, torch.tensor([10]), ctx)
                out["gflop_denoise_step"] = fc.get_total_flops() / 1e9
                with FlopCounterMode(display=False) as fc:
                    policy._encode(obs["pc"], obs["state"])
                out["gflop_encoder"] = fc.get_total_flops() / 1e9
        for i in range(job["repeats"] + job["warmup"]):
            if i == job["warmup"]:
                steady = _reset_peak_rss()
            t0 = time.perf_counter()
            with torch.no_grad(), _autocast(job["dtype"]):
                policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(i))
            if i >= job["warmup"]:
                times.append(time.perf_counter() - t0)
        context = lambda: _autocast(job["dtype"])  # noqa: E731
        if job["dtype"] not in BACKEND_DTYPES:
            torch.manual_seed(0)
            reference = _policy(job["policy"], job["config"], **overrides).eval()
        out["rel_diff"], out["equivariance_error"] = check_chunk(policy, reference, context=context)
    out["median_s"] = statistics.median(times)
    out["times_s"] = times
    out["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # the whole process
    out["steady_peak_rss_gib"] = _peak_rss_gib() if steady else None  # the timed runs only
    return out


def _spawn(job: dict) -> dict:
    return spawn_job(__file__, job)


def _fmt_time(s: float) -> str:
    return f"{s * 1000:.0f} ms" if s < 1 else f"{s:.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median reported)")
    ap.add_argument("--warmup", type=int, default=2,
                    help="untimed runs first (default 2: the first steps of a process pay for fresh memory pages)")
    ap.add_argument("--policies", nargs="+", default=["equibot", "dp"], choices=["equibot", "dp"])
    ap.add_argument("--configs", nargs="+", default=["reference", "cpu"], choices=list(CONFIGS))
    ap.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"],
                    choices=["fp32", "bf16", "fp32+compile", "bf16+compile", *INFERENCE_ONLY],
                    help="bf16 = autocast; +compile = the networks compiled with torch.compile (compilation happens "
                         "in the warm-up runs); inference kinds only: bf16-net, onnxruntime and compile-frozen = "
                         "policy.optimize_for_inference('bf16' / 'onnxruntime' / 'compile'), fp32+fewcol = "
                         "policy.optimize_for_inference('fewcol'), the batch-1 CPU kernel")
    ap.add_argument("--kinds", nargs="+", default=["train32", "train8", "ddim8", "ddpm100"],
                    choices=["train32", "train8", "ddim8", "ddpm100"])
    ap.add_argument("--note", default="", help="conditions to state with the table (e.g. what else the machine ran)")
    ap.add_argument("--out", help="also write the markdown table to this file")
    ap.add_argument("--resume", action="store_true",
                    help="reuse the finished jobs of an interrupted run with the same --out (kept in OUT.jobs.json)")
    ap.add_argument("--job", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.job:
        print(json.dumps(run_job(json.loads(args.job))))
        return

    from equibot.io import atomic_write_text

    # Each finished job is recorded at once, so an interrupted run can continue (--resume).
    jobs_file = f"{args.out}.jobs.json" if args.out else None
    done: dict = {}
    if args.resume and jobs_file and os.path.exists(jobs_file):
        with open(jobs_file) as f:
            done = json.load(f)

    rows = []
    for config in args.configs:
        for policy in args.policies:
            for dtype in args.dtypes:
                cells = {}
                for kind in args.kinds:
                    if dtype in INFERENCE_ONLY and kind.startswith("train"):
                        continue
                    job = {"policy": policy, "config": config, "dtype": dtype, "threads": args.threads,
                           "repeats": args.repeats, "warmup": args.warmup, "flops": dtype == "fp32" and kind in ("train32", "ddim8")}
                    if kind.startswith("train"):
                        job.update(kind="train", batch=int(kind[5:]))
                    else:
                        job.update(kind=kind)
                    key = json.dumps(job, sort_keys=True)
                    if key in done:
                        print(f"[bench] {config} {policy} {dtype} {kind}: reused (--resume)", file=sys.stderr, flush=True)
                    else:
                        print(f"[bench] {config} {policy} {dtype} {kind} ...", file=sys.stderr, flush=True)
                        done[key] = _spawn(job)
                        if jobs_file:
                            atomic_write_text(jobs_file, json.dumps(done, indent=1))
                    cells[kind] = done[key]
                rows.append((config, policy, dtype, cells))

    import torch

    lines = [
        f"Conditions: {cpu_description()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} thread(s), random inputs, medians (min–max) of {args.repeats} runs after {args.warmup} warm-up runs, "
        f"{date.today()}.{(' ' + args.note) if args.note else ''}",
        "",
        "| config | policy | dtype | params | train step B=32 | train step B=8 | peak RSS, process / timed steps (train B=32) | chunk DDIM-8 (B=1) | chunk DDPM-100 (B=1) | rel. diff vs fp32 (DDIM-8 / DDPM-100) | equivariance error (DDIM-8 / DDPM-100) | peak RSS, process / timed runs (DDIM-8) | GFLOP train B=32 / denoise step / encoder | training's noise prediction: rel. diff vs fp32 / equivariance error (B=32 or 8) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for config, policy, dtype, c in rows:
        def t(kind):
            if kind not in c:
                return "–"
            times = c[kind]["times_s"]
            cell = f"{_fmt_time(c[kind]['median_s'])} ({_fmt_time(min(times))}–{_fmt_time(max(times))})"
            rel = c[kind].get("rel_diff")
            if rel is not None and not rel <= TOLERANCE:  # nan included
                cell += " **wrong**"
            return cell

        def checked(field):
            vals = [c[k].get(field) for k in ("ddim8", "ddpm100") if k in c]
            return " / ".join("–" if v is None else f"{v:.1e}" for v in vals) or "–"

        def mem(kind):
            if kind not in c:
                return "–"
            steady = c[kind].get("steady_peak_rss_gib")
            return f"{c[kind]['peak_rss_gib']:.2f} / {steady:.2f} GiB" if steady else f"{c[kind]['peak_rss_gib']:.2f} GiB"

        fl = "–"
        if "train32" in c and "gflop" in c["train32"] and "ddim8" in c and "gflop_denoise_step" in c["ddim8"]:
            fl = f"{c['train32']['gflop']:.1f} / {c['ddim8']['gflop_denoise_step']:.2f} / {c['ddim8']['gflop_encoder']:.2f}"
        trained = next((c[k] for k in ("train32", "train8") if k in c and "train_rel_diff" in c[k]), None)
        tr = "–" if trained is None else f"{trained['train_rel_diff']:.1e} / {trained['train_equivariance_error']:.1e}"
        params = next(iter(c.values()))["params"]
        lines.append(f"| {config} | {policy} | {dtype} | {params:,} | {t('train32')} | {t('train8')} | {mem('train32')} | "
                     f"{t('ddim8')} | {t('ddpm100')} | {checked('rel_diff')} | {checked('equivariance_error')} | {mem('ddim8')} | {fl} | {tr} |")
    publish_table("\n".join(lines), args.out, "bench_policies.py")


if __name__ == "__main__":
    main()
