import pytest
import torch
from diffusers import DDPMScheduler

from equibot.diffusion import _ddpm_mean, clip_sample, ddpm_posterior_std, make_scheduler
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
        assert torch.allclose(_ddpm_mean(ours, eps, t, x) + ddpm_posterior_std(ours, t) * z, expected, atol=1e-6)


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


def test_unknown_modes():
    with pytest.raises(ValueError, match="clip_sample"):
        clip_sample(torch.zeros(1, 7), LAYOUT, "sometimes")
    with pytest.raises(ValueError, match="noise_scheduler"):
        make_scheduler("euler")
