"""Helpers shared by the benchmark scripts (run as ``python benchmarks/<script>.py``, so this
directory is on ``sys.path``)."""

from __future__ import annotations

import contextlib
import platform
import statistics
import shlex
import sys
import time


def cpu_description() -> str:
    """The CPU's model name and its vector extensions (e.g. ``AMD EPYC (avx2)``): the machines
    these benchmarks run on differ between sessions, and the numbers depend on it."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    name = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    # avx512_bf16, amx_tile (AMX): native bfloat16 arithmetic (elsewhere PyTorch emulates it, several times slower)
    extensions = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_tile") if f in flags]
    return f"{name} ({', '.join(extensions)})" if extensions else name


def run_times(fn, repeats: int, warmup: int = 0) -> list[float]:
    """Wall times in seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def median_time(fn, repeats: int, warmup: int = 0) -> float:
    """Median wall time in seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones."""
    return statistics.median(run_times(fn, repeats, warmup))


def spawn_job(script: str, job: dict) -> dict:
    """Run one measurement ``job`` in a fresh process (``python SCRIPT --job JSON``, its torch and BLAS
    threads set to ``job["threads"]``) and return the JSON the script prints on its last line."""
    import json
    import os
    import subprocess

    env = dict(os.environ, OMP_NUM_THREADS=str(job["threads"]), MKL_NUM_THREADS=str(job["threads"]))
    proc = subprocess.run([sys.executable, script, "--job", json.dumps(job)], capture_output=True, text=True, env=env)
    if proc.returncode:
        raise RuntimeError(f"benchmark job {job} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def publish_table(table: str, out: str | None, script: str) -> None:
    """Print a markdown table and, if ``out`` is given, write it atomically with the command line
    that produced it (``python benchmarks/<script> <this run's arguments>``) on top."""
    from equibot.io import atomic_write_text

    print(table)
    if out:
        atomic_write_text(out, f"Command: `python benchmarks/{script} {shlex.join(sys.argv[1:])}`\n\n{table}\n")


def chunk_inputs(policy, seed: int = 0):
    """A random observation (batch 1) with its initial and per-step noise, and the same rotated
    by a random rotation R: ``(obs, noise, steps, rotated_obs, rotated_noise, rotated_steps, R)``."""
    import numpy as np
    import torch

    from equibot import SIM3
    from equibot.geometry import random_rotation

    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    obs = {"pc": torch.randn(1, cfg.obs_horizon, cfg.num_points, 3, generator=g),
           "state": torch.randn(1, cfg.obs_horizon, cfg.state_layout.size, generator=g)}
    shape = (1, cfg.pred_horizon, cfg.action_layout.size)
    noise = torch.randn(shape, generator=g)
    steps = torch.randn((cfg.num_inference_steps, *shape), generator=g)
    rot = SIM3(random_rotation(np.random.default_rng(seed)))
    robs = {"pc": rot.apply_points(obs["pc"]), "state": rot.apply(cfg.state_layout, obs["state"])}
    return obs, noise, steps, robs, rot.apply(cfg.action_layout, noise), rot.apply(cfg.action_layout, steps), rot


def check_chunk(policy, reference, seed: int = 0, context=contextlib.nullcontext) -> tuple[float, float]:
    """(relative difference of ``policy``'s chunk from ``reference``'s, rotation-equivariance error
    of ``policy``), on the inputs of :func:`chunk_inputs`; ``nan`` where the chunk is not finite.
    ``policy`` runs inside ``context()`` (e.g. autocast), ``reference`` outside it.

    Every inference timing of these benchmarks reports both: a benchmark must not time a path
    whose output it has not checked."""
    import torch

    obs, noise, steps, robs, rnoise, rsteps, rot = chunk_inputs(policy, seed)
    ddpm = policy.config.noise_scheduler == "ddpm"
    with torch.no_grad():
        ref = reference.predict_action_chunk(obs, initial_noise=noise, step_noise=steps if ddpm else None)
        with context():
            out = policy.predict_action_chunk(obs, initial_noise=noise, step_noise=steps if ddpm else None)
            rout = policy.predict_action_chunk(robs, initial_noise=rnoise, step_noise=rsteps if ddpm else None)
    out, rout, ref = out.double(), rout.double(), ref.double()
    if not (torch.isfinite(out).all() and torch.isfinite(rout).all()):
        return float("nan"), float("nan")
    rel = float((out - ref).norm() / ref.norm())
    equi = float((rout - rot.apply(policy.config.action_layout, out)).norm() / out.norm())
    return rel, equi


def check_training_forward(policy, reference, batch: dict, seed: int = 0, context=contextlib.nullcontext) -> tuple[float, float]:
    """What a training step computes, checked: the noise prediction of ``compute_loss``'s forward
    (encoder, canonical action, noised at fixed timesteps, network) on ``batch``, with ``policy``
    inside ``context()`` (e.g. autocast) and ``reference`` (the same weights, fp32) outside it.

    Returns (relative difference of ``policy``'s prediction from ``reference``'s, rotation-
    equivariance error of ``policy``'s: the batch and the noise rotated by a random R against R
    applied to the prediction); ``nan`` where the prediction is not finite. Call it before any
    optimiser step, while both have the same weights."""
    import numpy as np
    import torch

    from equibot import SIM3
    from equibot.geometry import random_rotation

    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    b = batch["pc"].shape[0]
    noise = torch.randn(b, cfg.pred_horizon, cfg.action_layout.size, generator=g)
    t = torch.randint(0, cfg.num_train_timesteps, (b,), generator=g)
    rot = SIM3(random_rotation(np.random.default_rng(seed)))
    rbatch = {"pc": rot.apply_points(batch["pc"]), "state": rot.apply(cfg.state_layout, batch["state"]),
              "action": rot.apply(cfg.action_layout, batch["action"])}

    def predict(p, data, eps):  # compute_loss's forward, up to the loss
        return p.training_prediction(data, eps, t)[0].float()

    rnoise = rot.apply(cfg.action_layout, noise)
    with torch.no_grad():
        ref = predict(reference, batch, noise)
        with context():
            out = predict(policy, batch, noise)
            rout = predict(policy, rbatch, rnoise)
    out, rout, ref = out.double(), rout.double(), ref.double()
    if not (torch.isfinite(out).all() and torch.isfinite(rout).all()):
        return float("nan"), float("nan")
    rel = float((out - ref).norm() / ref.norm())
    equi = float((rout - rot.apply(cfg.action_layout, out)).norm() / out.norm())
    return rel, equi
