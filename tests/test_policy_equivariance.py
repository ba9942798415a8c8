"""End-to-end contract: predict_action_chunk(g·obs) == g·predict_action_chunk(obs) for EquiBot
(full SO(3) rotation, scale, translation; float64; the same initial and per-step noise rotated as
the vectors it stands for), and a wide failure for the controls (DP, per-coordinate clipping)."""

import numpy as np
import pytest
import torch

from conftest import rel_err
from equibot import SIM3, DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
from equibot.layouts import eef_state_layout, eef_velocity_action_layout

STATE = eef_state_layout(2)
ACTION = eef_velocity_action_layout(2)


def _obs(cfg, b=2, n=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    pc = torch.randn(b, cfg.obs_horizon, n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 0.3, 0.1], dtype=torch.float64)
    pc = pc + torch.tensor([1.0, -0.5, 0.3], dtype=torch.float64)
    state = torch.randn(b, cfg.obs_horizon, cfg.state_layout.size, generator=g, dtype=torch.float64)
    return {"pc": pc, "state": state}


def _transformed_prediction(policy, g: SIM3, seed=0):
    cfg = policy.config
    obs = _obs(cfg, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    shape = (2, cfg.pred_horizon, cfg.action_layout.size)
    noise = 2.0 * torch.randn(shape, generator=gen, dtype=torch.float64)  # large: clipping is active
    steps = torch.randn((cfg.num_inference_steps, *shape), generator=gen, dtype=torch.float64)
    rot = SIM3(g.rotation)  # canonical-frame noise only rotates
    out = policy.predict_action_chunk(obs, initial_noise=noise, step_noise=steps)
    obs_g = {"pc": g.apply_points(obs["pc"]), "state": g.apply(cfg.state_layout, obs["state"])}
    out_g = policy.predict_action_chunk(obs_g, initial_noise=rot.apply(cfg.action_layout, noise), step_noise=rot.apply(cfg.action_layout, steps))
    return rel_err(out_g, g.apply(cfg.action_layout, out))


def _equibot(**kw):
    cfg = EquiBotConfig.preset("tiny", state_layout=STATE, action_layout=ACTION, **kw)
    torch.manual_seed(0)
    return EquiBotPolicy(cfg).double().eval()


@pytest.mark.parametrize("clip", ["per_vector_norm", "none"])
@pytest.mark.parametrize("scheduler, steps", [("ddim", 8), ("ddpm", 10)])
def test_equibot_is_sim3_equivariant(sim3, scheduler, steps, clip):
    policy = _equibot(noise_scheduler=scheduler, num_inference_steps=steps, clip_sample=clip)
    # non-trivial normalisation statistics must not break it
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(20, 48, 3))
    policy.set_normalization_from_data(pc, rng.normal(size=(20, STATE.size)), rng.normal(size=(20, ACTION.size)))
    for seed in range(2):
        assert _transformed_prediction(policy, sim3, seed) <= 1e-6


@pytest.mark.parametrize("scheduler, steps", [("ddim", 8), ("ddpm", 10)])
def test_clipping_is_active_in_these_tests(scheduler, steps):
    """The equivariance test above exercises the clipping: per-vector-norm clipping changes the
    chunk, so the test would see a clipping that breaks equivariance."""
    chunks = {}
    for clip in ("per_vector_norm", "none"):
        policy = _equibot(noise_scheduler=scheduler, num_inference_steps=steps, clip_sample=clip)
        cfg = policy.config
        gen = torch.Generator().manual_seed(1)
        shape = (2, cfg.pred_horizon, cfg.action_layout.size)
        noise = 2.0 * torch.randn(shape, generator=gen, dtype=torch.float64)
        step_noise = torch.randn((steps, *shape), generator=gen, dtype=torch.float64)
        chunks[clip] = policy.predict_action_chunk(_obs(cfg), initial_noise=noise, step_noise=step_noise)
    assert rel_err(chunks["per_vector_norm"], chunks["none"]) > 1e-3


def test_equibot_with_per_coordinate_clipping_is_not(sim3):
    policy = _equibot(noise_scheduler="ddim", num_inference_steps=8, clip_sample="per_coordinate")
    assert _transformed_prediction(policy, sim3) > 1e-2


def test_diffusion_policy_is_not(sim3):
    cfg = DiffusionPolicyConfig.preset("tiny", state_layout=STATE, action_layout=ACTION, noise_scheduler="ddim", num_inference_steps=8, clip_sample="none")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).double().eval()
    assert _transformed_prediction(policy, sim3) > 1e-2


def test_translation_and_scale_alone_are_exact_even_with_per_coordinate_clipping():
    policy = _equibot(noise_scheduler="ddim", num_inference_steps=8, clip_sample="per_coordinate")
    g = SIM3(None, translation=[3.0, -2.0, 0.5], scale=1.7)
    assert _transformed_prediction(policy, g) <= 1e-6
