"""Tests for the DP baseline networks: PointNetEncoder and ConditionalUnet1D."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
import torch

from equibot.nn.pointnet import PointNetEncoder
from equibot.nn.unet1d import ConditionalUnet1D, SinusoidalPosEmb

KEYS_TSV = Path(__file__).parent / "data" / "reference" / "reference-checkpoint-keys-dp.tsv"

DP_KW = dict(
    input_dim=14,
    global_cond_dim=116,
    diffusion_step_embed_dim=116,
    down_dims=(256, 512, 1024),
    cond_predict_scale=False,
)
SMALL_KW = dict(input_dim=3, global_cond_dim=10, diffusion_step_embed_dim=16, down_dims=(32, 64))


def n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.fixture(scope="module")
def dp_unet() -> ConditionalUnet1D:
    torch.manual_seed(0)
    return ConditionalUnet1D(**DP_KW)


def reference_shapes(prefix: str) -> dict[str, tuple[int, ...]]:
    out = {}
    for line in KEYS_TSV.read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        cols = line.split("\t")
        if cols[0] != "actor" or not cols[1].startswith(prefix):
            continue
        shape = ast.literal_eval(cols[2])
        out[cols[1][len(prefix):]] = tuple(shape)
    assert out, f"no rows for {prefix}"
    return out


# ---------------------------------------------------------------- parameter counts


def test_encoder_param_count():
    assert n_params(PointNetEncoder(in_dim=3, hidden_dim=32, out_dim=32, num_layers=4)) == 16_800


def test_unet_param_count(dp_unet):
    assert n_params(dp_unet) == 40_117_202
    assert n_params(dp_unet) + n_params(PointNetEncoder()) == 40_134_002


# ---------------------------------------------------------------- key names / shapes


def test_encoder_keys_match_reference():
    ref = reference_shapes("encoder.")
    ours = {k: tuple(v.shape) for k, v in PointNetEncoder().state_dict().items()}
    assert ours == ref


def test_unet_keys_match_reference(dp_unet):
    ref = reference_shapes("noise_pred_net.")
    ours = {k: tuple(v.shape) for k, v in dp_unet.state_dict().items()}
    assert set(ours) == set(ref), (sorted(set(ours) - set(ref)), sorted(set(ref) - set(ours)))
    assert ours == ref


def test_reference_state_dict_loads():
    """State dicts built from the reference names/shapes (prefix stripped) load strictly."""
    torch.manual_seed(0)
    for prefix, model in (("encoder.", PointNetEncoder()), ("noise_pred_net.", ConditionalUnet1D(**DP_KW))):
        sd = {k: 0.01 * torch.randn(s) for k, s in reference_shapes(prefix).items()}
        result = model.load_state_dict(sd, strict=True)
        assert not result.missing_keys and not result.unexpected_keys
        for k, v in model.state_dict().items():
            assert torch.equal(v, sd[k])


# ---------------------------------------------------------------- forward shapes


def test_dp_unet_forward_shape(dp_unet):
    B, T = 2, 16
    x = torch.randn(B, T, 14)
    cond = torch.randn(B, 116)
    with torch.no_grad():
        y_int = dp_unet(x, 5, cond)
        y_0d = dp_unet(x, torch.tensor(5), cond)
        y_vec = dp_unet(x, torch.tensor([5, 5]), cond)
    assert y_int.shape == (B, T, 14)
    assert torch.allclose(y_int, y_0d) and torch.allclose(y_int, y_vec)
    assert torch.isfinite(y_int).all()


@pytest.mark.parametrize("B", [1, 3])
def test_small_unet_forward_shape(B):
    torch.manual_seed(0)
    net = ConditionalUnet1D(**SMALL_KW)
    x = torch.randn(B, 16, 3)
    cond = torch.randn(B, 10)
    t = torch.randint(0, 100, (B,))
    y = net(x, t, cond)
    assert y.shape == (B, 16, 3)
    # per-sample timesteps: sample i depends on t[i] only
    if B > 1:
        y1 = net(x[1:2], t[1:2], cond[1:2])
        assert torch.allclose(y[1:2], y1, atol=1e-5)


def test_small_unet_scale_film_forward_shape():
    net = ConditionalUnet1D(**SMALL_KW, cond_predict_scale=True)
    y = net(torch.randn(2, 16, 3), 3, torch.randn(2, 10))
    assert y.shape == (2, 16, 3)


def test_sinusoidal_embedding_formula():
    dim = 116
    emb = SinusoidalPosEmb(dim)(torch.tensor([0, 7, 99]))
    half = dim // 2
    i = torch.arange(half, dtype=torch.float64)
    f = torch.exp(-math.log(1e4) * i / (half - 1))
    arg = torch.tensor([0.0, 7.0, 99.0], dtype=torch.float64)[:, None] * f
    expected = torch.cat([arg.sin(), arg.cos()], dim=-1)
    assert emb.shape == (3, dim)
    assert torch.allclose(emb.double(), expected, atol=1e-5)


def test_encoder_forward_shape():
    enc = PointNetEncoder()
    assert enc(torch.randn(4, 100, 3)).shape == (4, 32)
    enc2 = PointNetEncoder(hidden_dim=16, out_dim=24, num_layers=2)
    assert enc2(torch.randn(2, 50, 3)).shape == (2, 24)


def test_encoder_matches_conv1d_definition():
    """The channels-last implementation equals the Conv1d-on-[B, C, N] definition."""
    torch.manual_seed(0)
    enc = PointNetEncoder().double()
    pc = torch.randn(2, 64, 3, dtype=torch.float64)
    relu = torch.relu
    x = relu(enc.conv_in(pc.transpose(1, 2)))
    feats = []
    for loc, glob in zip(enc.layers, enc.global_layers):
        x = relu(loc(x))
        g = x.max(dim=2, keepdim=True).values.expand_as(x)
        x = relu(glob(torch.cat([x, g], dim=1)))
        feats.append(x)
    ref = enc.conv_out(torch.cat(feats, dim=1)).max(dim=2).values
    out = enc(pc)
    assert torch.allclose(out, ref, atol=1e-12)
    weight = torch.randn_like(ref)
    grads = torch.autograd.grad((out * weight).sum(), list(enc.parameters()))
    ref_grads = torch.autograd.grad((ref * weight).sum(), list(enc.parameters()))
    for a, b in zip(grads, ref_grads):
        assert torch.allclose(a, b, atol=1e-10)


def _assert_same_function_and_gradients(module, reference, x):
    """module(x) equals reference(x), and so do the gradients of x and of the parameters; returns reference(x)."""
    ref, out = reference(x), module(x)
    assert out.shape == ref.shape and torch.allclose(out, ref, atol=1e-12)
    weight = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad((out * weight).sum(), [x, *module.parameters()]),
                    torch.autograd.grad((ref * weight).sum(), [x, *reference.parameters()])):
        assert torch.allclose(a, b, atol=1e-10)
    return ref.detach()


@pytest.mark.parametrize("k,stride,pad", [(5, 1, 2), (3, 2, 1), (1, 1, 0)])
def test_gemm_conv1d_equals_conv1d_with_gradients(k, stride, pad):
    from equibot.nn.conv1d import GemmConv1d

    torch.manual_seed(0)
    conv = torch.nn.Conv1d(6, 4, k, stride, pad).double()
    gemm = GemmConv1d(6, 4, k, stride, pad).double()
    gemm.load_state_dict(conv.state_dict())
    x = torch.randn(3, 6, 16, dtype=torch.float64, requires_grad=True)
    _assert_same_function_and_gradients(gemm, conv, x)
    with pytest.raises(ValueError, match="groups=1"):
        GemmConv1d(6, 4, 3, groups=2)


@pytest.mark.parametrize("k,stride,pad,length", [(4, 2, 1, 4), (4, 2, 1, 1), (3, 1, 1, 5), (5, 3, 2, 6), (2, 2, 0, 3)])
def test_gemm_conv_transpose1d_equals_conv_transpose1d_with_gradients(k, stride, pad, length):
    from equibot.nn.conv1d import GemmConvTranspose1d

    torch.manual_seed(0)
    conv = torch.nn.ConvTranspose1d(6, 4, k, stride, pad).double()
    gemm = GemmConvTranspose1d(6, 4, k, stride, pad).double()
    gemm.load_state_dict(conv.state_dict())
    x = torch.randn(3, 6, length, dtype=torch.float64, requires_grad=True)
    ref = _assert_same_function_and_gradients(gemm, conv, x)
    with torch.no_grad():  # inference: the cached contiguous copy of the weight
        assert torch.allclose(gemm(x), ref, atol=1e-12)
    # control: a kernel flipped in time is a different operator (and the cached copy follows the update)
    with torch.no_grad():
        gemm.weight.copy_(gemm.weight.flip(-1))
        conv.weight.copy_(conv.weight.flip(-1))
        assert torch.allclose(gemm(x), conv(x), atol=1e-12)
    assert not torch.allclose(gemm(x), ref, atol=1e-3)
    with pytest.raises(ValueError, match="output_padding=0"):
        GemmConvTranspose1d(6, 4, 3, 2, 1, output_padding=1)


def test_encoder_permutation_invariant():
    torch.manual_seed(0)
    enc = PointNetEncoder()
    pc = torch.randn(3, 256, 3)
    perm = torch.randperm(256)
    with torch.no_grad():
        a = enc(pc)
        b = enc(pc[:, perm])
    assert torch.allclose(a, b, atol=1e-6)


# ---------------------------------------------------------------- gradients


def _assert_all_grads(module: torch.nn.Module):
    for name, p in module.named_parameters():
        assert p.grad is not None, f"no grad for {name}"
        assert torch.isfinite(p.grad).all(), f"non-finite grad for {name}"
        assert p.grad.abs().sum() > 0, f"zero grad for {name}"


@pytest.mark.parametrize("scale", [False, True])
def test_gradients_reach_every_parameter_small(scale):
    torch.manual_seed(0)
    enc = PointNetEncoder(hidden_dim=16, out_dim=16)
    net = ConditionalUnet1D(input_dim=3, global_cond_dim=16, diffusion_step_embed_dim=16,
                            down_dims=(32, 64), cond_predict_scale=scale)
    pc = torch.randn(2, 64, 3)
    x = torch.randn(2, 16, 3)
    loss = net(x, torch.tensor([3, 40]), enc(pc)).pow(2).mean()
    loss.backward()
    _assert_all_grads(enc)
    _assert_all_grads(net)


def test_gradients_reach_every_parameter_dp(dp_unet):
    """Full DP configuration: encoder features (2 frames) -> 116-d cond -> U-Net."""
    torch.manual_seed(1)
    enc = PointNetEncoder()
    B, Ho = 2, 2
    pc = torch.randn(B * Ho, 128, 3)
    feat = enc(pc).reshape(B, Ho * 32)
    state = torch.randn(B, Ho * 26)
    cond = torch.cat([feat, state], dim=-1)
    assert cond.shape == (B, 116)
    dp_unet.zero_grad(set_to_none=True)
    loss = (dp_unet(torch.randn(B, 16, 14), torch.tensor([1, 90]), cond) - torch.randn(B, 16, 14)).pow(2).mean()
    loss.backward()
    _assert_all_grads(enc)
    _assert_all_grads(dp_unet)
