"""Noise schedules (from ``diffusers``) and the sampling loop, with equivariant clipping.

The diffusion variable is an action chunk ``x`` [B, Hp, A] in the action layout's *canonical*
frame (normalised, and for EquiBot centred and scaled by the encoder). The schedules (betas,
cumulative alphas, inference timesteps, the DDIM update) are diffusers'; what diffusers cannot do
is written here:

* clipping of the predicted clean sample x̂₀ *per 3-vector norm* (rotation-equivariant), besides
  per-coordinate clipping (what diffusers' ``clip_sample`` does; it breaks rotation equivariance)
  and no clipping. Clipping is applied by replacing the network's ε with the ε that corresponds to
  the clipped x̂₀, then calling the scheduler's own step, so the scheduler maths stays diffusers';
* per-step DDPM noise supplied by the caller, so that a rotated run can use rotated noise (this is
  how the equivariance of the whole stochastic sampler is tested).
"""

from __future__ import annotations

from typing import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from .geometry import Layout

CLIP_MODES = ("none", "per_coordinate", "per_vector_norm")
SCHEDULERS = ("ddpm", "ddim")


def make_scheduler(kind: str, num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2"):
    """A diffusers scheduler with epsilon prediction and clipping switched off (we clip ourselves)."""
    common = dict(
        num_train_timesteps=num_train_timesteps,
        beta_schedule=beta_schedule,
        clip_sample=False,
        prediction_type="epsilon",
    )
    if kind == "ddpm":
        return DDPMScheduler(variance_type="fixed_small", **common)
    if kind == "ddim":
        return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)
    raise ValueError(f"noise_scheduler must be one of {SCHEDULERS}, got {kind!r}")


def clip_sample(x0: torch.Tensor, layout: Layout, mode: str, limit: float = 1.0) -> torch.Tensor:
    """Clip a canonical action chunk [..., A].

    ``per_vector_norm``: each 3-vector of a geometric field is shrunk to norm <= ``limit``
    (commutes with rotation); scalar dims are clamped to [-limit, limit]. ``per_coordinate``:
    every coordinate is clamped (the reference's behaviour). ``none``: unchanged.
    """
    if mode == "none":
        return x0
    if mode == "per_coordinate":
        return x0.clamp(-limit, limit)
    if mode != "per_vector_norm":
        raise ValueError(f"clip_sample must be one of {CLIP_MODES}, got {mode!r}")
    out = x0.clone()
    vec_idx = torch.as_tensor(layout.vector_index(("point", "vector", "direction")).reshape(-1), device=x0.device)
    if len(vec_idx):
        v = x0[..., vec_idx].reshape(*x0.shape[:-1], -1, 3)
        norm = v.norm(dim=-1, keepdim=True)
        factor = torch.where(norm > limit, limit / norm.clamp_min(torch.finfo(x0.dtype).tiny), torch.ones_like(norm))
        out[..., vec_idx] = (v * factor).reshape(*x0.shape[:-1], -1)
    sc_idx = torch.as_tensor(layout.scalar_index(), device=x0.device)
    if len(sc_idx):
        out[..., sc_idx] = x0[..., sc_idx].clamp(-limit, limit)
    return out


def ddpm_posterior_std(scheduler: DDPMScheduler, t: int) -> float:
    """Standard deviation of DDPM's ``fixed_small`` posterior at timestep t (0 at t = 0)."""
    if t == 0:
        return 0.0
    prev = scheduler.previous_timestep(t)
    a_t = scheduler.alphas_cumprod[t]
    a_prev = scheduler.alphas_cumprod[prev] if prev >= 0 else scheduler.one
    beta_t = 1 - a_t / a_prev
    var = (1 - a_prev) / (1 - a_t) * beta_t
    return float(var.clamp(min=1e-20).sqrt())


def sample_chunk(
    denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    scheduler,
    num_inference_steps: int,
    initial_noise: torch.Tensor,
    layout: Layout,
    clip_mode: str,
    clip_limit: float = 1.0,
    step_noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Run the reverse diffusion from ``initial_noise`` [B, Hp, A] and return x₀ [B, Hp, A].

    ``denoise(x_t, t)`` predicts ε. ``step_noise`` [K, B, Hp, A] (DDPM only; K = number of
    inference steps) fixes the noise added at each step; otherwise it is drawn from ``generator``.
    """
    scheduler.set_timesteps(num_inference_steps)
    timesteps = scheduler.timesteps
    is_ddpm = isinstance(scheduler, DDPMScheduler)
    if step_noise is not None and step_noise.shape[:1] != (len(timesteps),):
        raise ValueError(f"step_noise must be [{len(timesteps)}, B, Hp, A] (one per inference step), got {tuple(step_noise.shape)}")
    alphas = scheduler.alphas_cumprod.to(dtype=initial_noise.dtype)
    x = initial_noise
    for i, t in enumerate(timesteps):
        t_int = int(t)
        eps = denoise(x, t)
        if clip_mode != "none":
            a = alphas[t_int]
            x0 = (x - (1 - a).sqrt() * eps) / a.sqrt()
            x0_clipped = clip_sample(x0, layout, clip_mode, clip_limit)
            eps = (x - a.sqrt() * x0_clipped) / (1 - a).sqrt()
        if is_ddpm:
            mean = _ddpm_mean(scheduler, eps, t_int, x)
            std = ddpm_posterior_std(scheduler, t_int)
            if std > 0:
                z = step_noise[i] if step_noise is not None else torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
                mean = mean + std * z
            x = mean
        else:
            x = scheduler.step(eps, t, x, eta=0.0).prev_sample
    return x


def _ddpm_mean(scheduler: DDPMScheduler, eps: torch.Tensor, t: int, x: torch.Tensor) -> torch.Tensor:
    """DDPM posterior mean μ(x_t, x̂₀): the formula of diffusers' ``DDPMScheduler.step``, written out
    because that step draws its own noise and we must supply ours (a test checks the two agree)."""
    prev = scheduler.previous_timestep(t)
    a_t = scheduler.alphas_cumprod[t].to(x.dtype)
    a_prev = (scheduler.alphas_cumprod[prev] if prev >= 0 else scheduler.one).to(x.dtype)
    beta_t = 1 - a_t / a_prev
    x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
    # Formula (7) of Ho et al. (2020), as in diffusers' DDPMScheduler.step.
    return (a_prev.sqrt() * beta_t / (1 - a_t)) * x0 + ((1 - beta_t).sqrt() * (1 - a_prev) / (1 - a_t)) * x


def add_noise(scheduler, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
    """Forward diffusion q(x_t | x_0) in x0's dtype (diffusers' ``add_noise`` with dtype kept)."""
    a = scheduler.alphas_cumprod.to(device=x0.device, dtype=x0.dtype)[timesteps]
    while a.dim() < x0.dim():
        a = a[..., None]
    return a.sqrt() * x0 + (1 - a).sqrt() * noise


__all__ = ["make_scheduler", "clip_sample", "sample_chunk", "add_noise", "CLIP_MODES", "SCHEDULERS"]
