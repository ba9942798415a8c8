"""The SIM(3) encoder and the SO(3) U-Net honour their equivariance contracts (float64)."""

import torch

from conftest import rel_err, rotate_channels
from equibot.geometry import SIM3
from equibot.nn.sim3_encoder import SIM3Encoder
from equibot.nn.unet1d import ConditionalUnet1D
from equibot.nn.vec_unet1d import VecConditionalUnet1D

torch.manual_seed(0)


def test_encoder_sim3_equivariance(sim3):
    enc = SIM3Encoder(hidden_dim=16, latent_dim=8, num_layers=2, knn=6).double()
    pc = torch.randn(3, 80, 3, dtype=torch.float64) * torch.tensor([1.0, 0.5, 0.2], dtype=torch.float64) + 2.0
    out, out_g = enc(pc, target_norm=0.7), enc(sim3.apply_points(pc), target_norm=0.7)
    R = torch.as_tensor(sim3.rotation)
    assert rel_err(out_g["so3"], out["so3"] @ R.T) < 1e-10
    assert rel_err(out_g["inv"], out["inv"]) < 1e-10
    assert rel_err(out_g["center"], sim3.apply_points(out["center"])) < 1e-12
    assert rel_err(out_g["scale"], sim3.scale * out["scale"]) < 1e-12
    assert out["so3"].shape == (3, 8, 3) and out["inv"].shape == (3, 8) and out["scale"].shape == (3,)


def test_encoder_control_non_uniform_scale_is_not_a_symmetry():
    enc = SIM3Encoder(hidden_dim=16, latent_dim=8, num_layers=2, knn=6).double()
    pc = torch.randn(2, 80, 3, dtype=torch.float64)
    stretched = pc * torch.tensor([1.0, 1.0, 3.0], dtype=torch.float64)
    assert rel_err(enc(stretched)["inv"], enc(pc)["inv"]) > 1e-3


def test_encoder_reference_parameter_count():
    assert sum(p.numel() for p in SIM3Encoder(32, 32, 4, 8).parameters()) == 26_816


def _unet_inputs(b=2, length=8, cv=3, cs=2, vc=6, sc=3):
    g = torch.Generator().manual_seed(1)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    return r(b, length, cv, 3), torch.tensor([3, 7]), r(b, length, cs), r(b, vc, 3), r(b, sc)


def test_vec_unet_so3_equivariance(sim3):
    net = VecConditionalUnet1D(3, 6, scalar_input_dim=2, scalar_cond_dim=3, diffusion_step_embed_dim=8, down_dims=(16, 32)).double()
    x, t, xs, cond, scond = _unet_inputs()
    R = torch.as_tensor(sim3.rotation)
    eps, eps_s = net(x, t, xs, cond, scond)
    eps_r, eps_s_r = net(x @ R.T, t, xs, cond @ R.T, scond)
    assert eps.shape == (2, 8, 3, 3) and eps_s.shape == (2, 8, 2)
    assert rel_err(eps_r, eps @ R.T) < 1e-10
    assert rel_err(eps_s_r, eps_s) < 1e-10


def test_vec_unet_without_scalar_actions():
    net = VecConditionalUnet1D(2, 6, scalar_input_dim=0, scalar_cond_dim=0, diffusion_step_embed_dim=8, down_dims=(16, 32)).double()
    x, t, _, cond, _ = _unet_inputs(cv=2)
    eps, eps_s = net(x, t, None, cond, None)
    assert eps.shape == (2, 8, 2, 3) and eps_s is None


def test_control_plain_unet_is_not_rotation_equivariant(sim3):
    net = ConditionalUnet1D(6, 4, diffusion_step_embed_dim=8, down_dims=(16, 32), n_groups=4).double()
    x = torch.randn(2, 8, 2, 3, dtype=torch.float64)
    cond = torch.randn(2, 4, dtype=torch.float64)
    R = torch.as_tensor(sim3.rotation)
    out = net(x.reshape(2, 8, 6), 5, cond).reshape(2, 8, 2, 3)
    out_r = net((x @ R.T).reshape(2, 8, 6), 5, cond).reshape(2, 8, 2, 3)
    assert rel_err(out_r, out @ R.T) > 1e-2


def test_reference_unet_parameter_count():
    net = VecConditionalUnet1D(4, 80, scalar_input_dim=2, scalar_cond_dim=4, diffusion_step_embed_dim=80)
    assert sum(p.numel() for p in net.parameters()) == 118_164_114


def test_unused_rotate_helper_consistent():
    v = torch.randn(2, 3, 3, dtype=torch.float64)
    R = SIM3.random(generator=2).rotation
    assert torch.allclose(rotate_channels(v, R), v @ torch.as_tensor(R).T)
