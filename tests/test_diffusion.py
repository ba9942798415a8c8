"""The sampler's updates against diffusers' own steps, and clipping's equivariance."""

import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from equibot.diffusion import (
    clip_sample,
    ddim_step,
    ddpm_mean,
    ddpm_posterior_std,
    make_scheduler,
    predicted_x0,
    sample_chunk,
)
from equibot.geometry import SIM3, Layout

LAYOUT = Layout([("v", "vector"), ("d", "direction"), ("g", "scalar")])


def test_ddpm_step_matches_diffusers_with_the_same_noise():
    ours = make_scheduler("ddpm")
    ref = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False, prediction_type="epsilon")
    ours.set_timesteps(100)
    ref.set_timesteps(100)
    x, eps = torch.randn(2, 16, 7), torch.randn(2, 16, 7)
    for t in (99, 42, 1, 0):
        expected = ref.step(eps, t, x, generator=torch.Generator().manual_seed(3)).prev_sample
        z = torch.randn(x.shape, generator=torch.Generator().manual_seed(3))
        mean = ddpm_mean(ours, predicted_x0(ours, eps, t, x), t, x)
        assert torch.allclose(mean + ddpm_posterior_std(ours, t) * z, expected, atol=1e-6)


def diffusers_ddim(clip: bool) -> DDIMScheduler:
    """DDIM as the reference implementation configures it (diffusers' defaults otherwise)."""
    return DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=clip,
                         prediction_type="epsilon", set_alpha_to_one=True, steps_offset=0)


@pytest.mark.parametrize("clip", [False, True])
def test_ddim_step_matches_diffusers(clip):
    """Our DDIM update equals ``DDIMScheduler.step`` without clipping, and with per-coordinate
    clipping equals it with ``clip_sample=True`` (``use_clipped_model_output=False``): x̂₀ clipped,
    the direction term keeping the network's ε."""
    ours, ref = make_scheduler("ddim"), diffusers_ddim(clip)
    ours.set_timesteps(8)
    ref.set_timesteps(8)
    g = torch.Generator().manual_seed(0)
    x, eps = 2 * torch.randn(2, 16, 7, generator=g, dtype=torch.float64), torch.randn(2, 16, 7, generator=g, dtype=torch.float64)
    for t in ref.timesteps.tolist():
        expected = ref.step(eps, t, x, eta=0.0).prev_sample
        x0 = predicted_x0(ours, eps, t, x)
        got = ddim_step(ours, clip_sample(x0, LAYOUT, "per_coordinate" if clip else "none"), eps, t)
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6)
    # the convention that re-derives ε from the clipped x̂₀ is a different function (control)
    t = int(ref.timesteps[0])
    x0 = predicted_x0(ours, eps, t, x)
    x0c = clip_sample(x0, LAYOUT, "per_coordinate")
    a = ours.alphas_cumprod[t].double()
    eps_clipped = (x - a.sqrt() * x0c) / (1 - a).sqrt()
    if clip:
        assert not torch.allclose(ddim_step(ours, x0c, eps_clipped, t), ref.step(eps, t, x, eta=0.0).prev_sample, atol=1e-3)


@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
@pytest.mark.parametrize("mode", ["per_vector_norm", "none"])
def test_sampler_is_rotation_equivariant(scheduler, mode):
    """With an equivariant ε (here a fixed rotation-commuting map of x_t) and rotated noise, the
    whole chunk rotates, with clipping per vector norm or without clipping; per-coordinate
    clipping does not (control). float64."""
    g = torch.Generator().manual_seed(1)
    rot = SIM3.random(generator=2, scale=1.0, translation=0.0)

    def denoise(x, t):  # ε = 0.6 x + 0.5 v / (1 + |v|) per 3-vector: equivariant, nonlinear, bounded
        out = 0.6 * x
        v = x[..., :6].reshape(*x.shape[:-1], 2, 3)
        out[..., :6] = out[..., :6] + 0.5 * (v / (1 + v.norm(dim=-1, keepdim=True))).reshape(*x.shape[:-1], 6)
        return out

    x_T = 3 * torch.randn(2, 16, LAYOUT.size, generator=g, dtype=torch.float64)
    steps = 8 if scheduler == "ddim" else 20
    step_noise = torch.randn(steps, 2, 16, LAYOUT.size, generator=g, dtype=torch.float64) if scheduler == "ddpm" else None

    def run(x, noise, m):
        return sample_chunk(denoise, make_scheduler(scheduler), steps, x, LAYOUT, m, step_noise=noise)

    rotated_noise = None if step_noise is None else rot.apply(LAYOUT, step_noise)
    out = run(x_T, step_noise, mode)
    torch.testing.assert_close(run(rot.apply(LAYOUT, x_T), rotated_noise, mode), rot.apply(LAYOUT, out), rtol=1e-9, atol=1e-9)
    out_pc = run(x_T, step_noise, "per_coordinate")
    assert not torch.allclose(run(rot.apply(LAYOUT, x_T), rotated_noise, "per_coordinate"), rot.apply(LAYOUT, out_pc), atol=1e-4)


def test_per_vector_norm_clipping_commutes_with_rotation_and_per_coordinate_does_not():
    x = 3 * torch.randn(4, 8, LAYOUT.size, dtype=torch.float64)
    rot = SIM3.random(generator=0, scale=1.0, translation=0.0)
    clipped = clip_sample(x, LAYOUT, "per_vector_norm")
    assert clipped[..., :3].norm(dim=-1).max() <= 1 + 1e-12 and clipped[..., 6].abs().max() <= 1
    assert torch.allclose(clip_sample(rot.apply(LAYOUT, x), LAYOUT, "per_vector_norm"), rot.apply(LAYOUT, clipped))
    pc = clip_sample(x, LAYOUT, "per_coordinate")
    assert not torch.allclose(clip_sample(rot.apply(LAYOUT, x), LAYOUT, "per_coordinate"), rot.apply(LAYOUT, pc))
    small = 0.1 * x
    assert torch.equal(clip_sample(small / small.abs().max() * 0.5, LAYOUT, "per_vector_norm"), small / small.abs().max() * 0.5)


def test_per_vector_norm_clipping_shrinks_long_vectors_to_the_limit_keeping_their_direction():
    x = torch.zeros(1, LAYOUT.size, dtype=torch.float64)
    x[0, :3] = torch.tensor([3.0, -4.0, 0.0])  # norm 5 -> norm 1.5
    x[0, 3:6] = torch.tensor([0.3, 0.4, 0.0])  # norm 0.5: unchanged
    x[0, 6] = -2.5
    out = clip_sample(x, LAYOUT, "per_vector_norm", limit=1.5)
    torch.testing.assert_close(out[0, :3], torch.tensor([0.9, -1.2, 0.0], dtype=torch.float64))
    torch.testing.assert_close(out[0, 3:6], x[0, 3:6])
    assert out[0, 6] == -1.5


def test_forward_diffusion_matches_diffusers():
    """q(x_t | x_0) = √ᾱ_t x_0 + √(1 − ᾱ_t) ε, as diffusers' ``add_noise``."""
    from equibot.diffusion import add_noise

    ours = make_scheduler("ddpm")
    ref = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False, prediction_type="epsilon")
    g = torch.Generator().manual_seed(4)
    x0, noise = torch.randn(5, 16, 7, generator=g), torch.randn(5, 16, 7, generator=g)
    t = torch.tensor([0, 10, 50, 90, 99])
    torch.testing.assert_close(add_noise(ours, x0, noise, t), ref.add_noise(x0, noise, t))


def test_unknown_modes():
    with pytest.raises(ValueError, match="clip_sample"):
        clip_sample(torch.zeros(1, 7), LAYOUT, "sometimes")
    with pytest.raises(ValueError, match="noise_scheduler"):
        make_scheduler("euler")
    with pytest.raises(ValueError, match="clip_sample"):
        sample_chunk(lambda x, t: x, make_scheduler("ddim"), 2, torch.zeros(1, 2, 7), LAYOUT, "sometimes")
