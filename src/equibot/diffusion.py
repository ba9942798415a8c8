"""Noise schedules (from ``diffusers``) and the sampling loop, with equivariant clipping.

The diffusion variable is an action chunk ``x`` [B, Hp, A] in the action layout's *canonical*
frame (normalised, and for EquiBot centred and scaled by the encoder). The schedules (betas,
cumulative alphas, inference timesteps) are diffusers'; the two updates are written out here,
each with a test against diffusers' own ``step``, because diffusers cannot do two things we need:

* clipping of the predicted clean sample x̂₀ *per 3-vector norm* (rotation-equivariant), besides
  per-coordinate clipping (what diffusers' ``clip_sample=True`` does; it breaks rotation
  equivariance) and no clipping;
* per-step DDPM noise supplied by the caller, so that a rotated run can use rotated noise (this is
  how the equivariance of the whole stochastic sampler is tested).

What clipping changes, per scheduler (the conventions of diffusers' defaults, which the
reference implementation samples with):

* DDPM: the posterior mean μ(x_t, x̂₀) is taken at the clipped x̂₀ (``DDPMScheduler.step`` with
  ``clip_sample=True``).
* DDIM (η = 0): x_{t'} = √ᾱ_{t'} · clip(x̂₀) + √(1 − ᾱ_{t'}) · ε, where ε is the network's own
  prediction, not the ε recomputed from the clipped x̂₀ (``DDIMScheduler.step`` with
  ``clip_sample=True`` and ``use_clipped_model_output=False``).

With ``per_vector_norm`` both updates stay rotation-equivariant: x̂₀ is linear in (x_t, ε), the
clip commutes with rotations, and the update is linear in (clip(x̂₀), x_t) or (clip(x̂₀), ε).

The schedule's coefficients are computed in float64 and cast to the chunk's dtype once they are
combined; call the sampler with a float32 (or float64) chunk: in bfloat16, ᾱ at small t rounds
to 1 and the ε ↔ x̂₀ conversion divides by zero.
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


def _alpha_bar(scheduler, t: int) -> torch.Tensor:
    """ᾱ_t in float64; t < 0 is the step after the last (ᾱ = 1, diffusers' ``one`` /
    ``final_alpha_cumprod`` with ``set_alpha_to_one=True``)."""
    if t < 0:
        return torch.ones((), dtype=torch.float64)
    return scheduler.alphas_cumprod[t].to(torch.float64)


def ddpm_posterior_std(scheduler: DDPMScheduler, t: int) -> float:
    """Standard deviation of DDPM's ``fixed_small`` posterior at timestep t (0 at t = 0)."""
    if t == 0:
        return 0.0
    a_t, a_prev = _alpha_bar(scheduler, t), _alpha_bar(scheduler, scheduler.previous_timestep(t))
    beta_t = 1 - a_t / a_prev
    var = (1 - a_prev) / (1 - a_t) * beta_t
    return float(var.clamp(min=1e-20).sqrt())


def predicted_x0(scheduler, eps: torch.Tensor, t: int, x: torch.Tensor) -> torch.Tensor:
    """x̂₀ = (x_t − √(1 − ᾱ_t) ε) / √ᾱ_t, the clean sample implied by an ε-prediction."""
    a_t = _alpha_bar(scheduler, t)
    return (x - float((1 - a_t).sqrt()) * eps) / float(a_t.sqrt())


def ddpm_mean(scheduler: DDPMScheduler, x0: torch.Tensor, t: int, x: torch.Tensor) -> torch.Tensor:
    """DDPM posterior mean μ(x_t, x̂₀), formula (7) of Ho et al. (2020), as in diffusers'
    ``DDPMScheduler.step``; written out because that step draws its own noise and we supply ours."""
    a_t, a_prev = _alpha_bar(scheduler, t), _alpha_bar(scheduler, scheduler.previous_timestep(t))
    beta_t = 1 - a_t / a_prev
    c0 = a_prev.sqrt() * beta_t / (1 - a_t)
    ct = (1 - beta_t).sqrt() * (1 - a_prev) / (1 - a_t)
    return float(c0) * x0 + float(ct) * x


def ddim_step(scheduler: DDIMScheduler, x0: torch.Tensor, eps: torch.Tensor, t: int) -> torch.Tensor:
    """Deterministic DDIM update (η = 0) from the (possibly clipped) x̂₀ and the network's ε:
    x_{t'} = √ᾱ_{t'} x̂₀ + √(1 − ᾱ_{t'}) ε, with t' = t − T / K (diffusers' ``DDIMScheduler.step``)."""
    prev = t - scheduler.config.num_train_timesteps // scheduler.num_inference_steps
    a_prev = _alpha_bar(scheduler, prev) if prev >= 0 else scheduler.final_alpha_cumprod.to(torch.float64)
    return float(a_prev.sqrt()) * x0 + float((1 - a_prev).sqrt()) * eps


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
    Clipping (``clip_mode``, see :func:`clip_sample`) acts on x̂₀ as described in the module
    docstring. The chunk keeps ``initial_noise``'s dtype throughout.
    """
    if clip_mode not in CLIP_MODES:
        raise ValueError(f"clip_sample must be one of {CLIP_MODES}, got {clip_mode!r}")
    scheduler.set_timesteps(num_inference_steps)
    timesteps = scheduler.timesteps
    is_ddpm = isinstance(scheduler, DDPMScheduler)
    if step_noise is not None and step_noise.shape[:1] != (len(timesteps),):
        raise ValueError(f"step_noise must be [{len(timesteps)}, B, Hp, A] (one per inference step), got {tuple(step_noise.shape)}")
    x = initial_noise
    for i, t in enumerate(timesteps):
        t_int = int(t)
        eps = denoise(x, t).to(x.dtype)
        x0 = clip_sample(predicted_x0(scheduler, eps, t_int, x), layout, clip_mode, clip_limit)
        if is_ddpm:
            mean = ddpm_mean(scheduler, x0, t_int, x)
            std = ddpm_posterior_std(scheduler, t_int)
            if std > 0:
                z = step_noise[i] if step_noise is not None else torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
                mean = mean + std * z.to(x.dtype)
            x = mean
        else:
            x = ddim_step(scheduler, x0, eps, t_int)
    return x


def add_noise(scheduler, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
    """Forward diffusion q(x_t | x_0) in x0's dtype (diffusers' ``add_noise`` with dtype kept)."""
    a = scheduler.alphas_cumprod.to(device=x0.device, dtype=x0.dtype)[timesteps]
    while a.dim() < x0.dim():
        a = a[..., None]
    return a.sqrt() * x0 + (1 - a).sqrt() * noise


__all__ = ["make_scheduler", "clip_sample", "sample_chunk", "add_noise", "predicted_x0", "ddpm_mean", "ddim_step",
           "CLIP_MODES", "SCHEDULERS"]
