"""Each VN layer commutes with rotations (float64); a control shows the check can fail."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import rel_err, rotate_channels
from equibot.geometry import random_rotation
from equibot.nn.knn import knn
from equibot.nn.vn import (
    VecActivation,
    VecConv1dBlock,
    VecDownsample1d,
    VecLinear,
    VecLinNormAct,
    VecUpsample1d,
)

torch.manual_seed(0)
R = random_rotation(np.random.default_rng(5))
TOL = 1e-12


def _check_vector(layer, v, *extra):
    out = layer(v, *extra)
    out_r = layer(rotate_channels(v, R), *extra)
    out, out_r = (out[0], out_r[0]) if isinstance(out, tuple) else (out, out_r)
    return rel_err(out_r, rotate_channels(out, R))


def test_vec_linear_pure_and_gated():
    v = torch.randn(4, 5, 3, 7, dtype=torch.float64)
    s = torch.randn(4, 2, 7, dtype=torch.float64)
    assert _check_vector(VecLinear(5, 6).double(), v) < TOL
    assert _check_vector(VecLinear(5, 6, s_in=2).double(), v, s) < TOL


def test_vec_linear_readout_is_invariant_under_rotation_and_scale():
    layer = VecLinear(5, 0, s_out=4).double()
    v = torch.randn(3, 5, 3, dtype=torch.float64)
    _, s = layer(v)
    _, s_r = layer(2.5 * rotate_channels(v, R))
    assert s.shape == (3, 4) and rel_err(s_r, s) < TOL


def test_vec_linear_parameter_count_formula():
    layer = VecLinear(8, 6, s_in=3, s_out=5)
    expected = 6 * 8 + (3 * 6 + 6) + (8 * 8 + 8 * 5 + 5) + (3 * 5 + 5)
    assert sum(p.numel() for p in layer.parameters()) == expected


@pytest.mark.parametrize("act", [F.relu, F.mish])
def test_vec_activation(act):
    v = torch.randn(2, 6, 3, 9, dtype=torch.float64)
    layer = VecActivation(6, act).double()
    assert _check_vector(layer, v) < TOL


def test_vn_relu_is_scale_equivariant_and_mish_is_not():
    v = torch.randn(2, 6, 3, 9, dtype=torch.float64)
    relu, mish = VecActivation(6, F.relu).double(), VecActivation(6, F.mish).double()
    mish.lin_dir.load_state_dict(relu.lin_dir.state_dict())
    assert rel_err(relu(3.0 * v), 3.0 * relu(v)) < TOL
    assert rel_err(mish(3.0 * v), 3.0 * mish(v)) > 1e-3


def test_lin_norm_act_fast_path_matches_composition():
    layer = VecLinNormAct(3, 16, F.relu).double()
    v = torch.randn(2, 3, 3, 10, 4, dtype=torch.float64)
    fast, _ = layer(v)
    slow = layer.act(layer.lin(v)[0])
    assert rel_err(fast, slow) < 1e-12
    assert _check_vector(layer, v) < TOL


def test_lin_norm_act_with_scalars():
    layer = VecLinNormAct(4, 8, F.mish, s_in=3, s_out=2).double()
    v, s = torch.randn(2, 4, 3, dtype=torch.float64), torch.randn(2, 3, dtype=torch.float64)
    out, s_out = layer(v, s)
    out_r, s_out_r = layer(rotate_channels(v, R), s)
    assert rel_err(out_r, rotate_channels(out, R)) < TOL and rel_err(s_out_r, s_out) < TOL


@pytest.mark.parametrize(
    "layer",
    [VecDownsample1d(6, 4), VecDownsample1d(6, 4, 1, 1, 0), VecUpsample1d(6), VecConv1dBlock(6, 5)],
    ids=["down", "mixer", "up", "conv_block"],
)
def test_temporal_layers(layer):
    v = torch.randn(3, 6, 3, 8, dtype=torch.float64)
    assert _check_vector(layer.double(), v) < TOL


def test_control_mixing_xyz_breaks_equivariance():
    """A layer whose weights treat x, y and z differently fails the same check by far."""

    class PerAxis(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.randn(3, 5, 5, dtype=torch.float64))

        def forward(self, v):
            return torch.einsum("aoi,biat->boat", self.w, v)

    v = torch.randn(2, 5, 3, 4, dtype=torch.float64)
    assert _check_vector(PerAxis(), v) > 1e-2


def test_knn_matches_brute_force_and_is_chunk_independent():
    pts = torch.randn(2, 200, 3, dtype=torch.float64)
    idx = knn(pts, 8)
    d = torch.cdist(pts, pts)
    ref = d.topk(8, largest=False).indices
    assert idx.shape == (2, 200, 8)
    assert torch.equal(idx[..., 0], torch.arange(200).expand(2, 200))  # self first
    assert torch.allclose(d.gather(2, idx), d.gather(2, ref))
    assert torch.equal(knn(pts, 8, max_chunk_bytes=1), idx)


def test_knn_ranks_in_float32_under_autocast():
    # in bfloat16 the ranking's ||p||² - 2 q·p keeps 8 bits and near neighbours swap
    pts = torch.randn(2, 256, 3, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        idx = knn(pts, 8)
    assert torch.equal(idx, knn(pts, 8))


def test_knn_needs_k_points():
    with pytest.raises(ValueError, match="at least k=8"):
        knn(torch.randn(1, 5, 3), 8)


def test_pooled_global_layer_matches_concatenation():
    from equibot.nn.sim3_encoder import lin_act_with_pooled

    layer = VecLinNormAct(16, 8, F.relu).double()
    y = torch.randn(2, 8, 3, 20, dtype=torch.float64)
    slow = layer(torch.cat([y, y.mean(-1, keepdim=True).expand_as(y)], dim=1))[0]
    out, pooled = lin_act_with_pooled(layer, y)
    assert rel_err(out, slow) < 1e-12 and rel_err(pooled, slow.mean(-1)) < 1e-12



def test_fused_point_layer_is_equivariant():
    from equibot.nn.vn import point_lin_act

    y = torch.randn(2, 6, 3, 9, dtype=torch.float64)
    w, w_dir = torch.randn(4, 6, dtype=torch.float64), torch.randn(4, 4, dtype=torch.float64)
    bias = torch.randn(2, 4, 3, dtype=torch.float64)
    out, pooled = point_lin_act(y, w, w_dir, F.relu, bias=bias)
    out_r, pooled_r = point_lin_act(rotate_channels(y, R), w, w_dir, F.relu, bias=rotate_channels(bias, R))
    assert rel_err(out_r, rotate_channels(out, R)) < TOL and rel_err(pooled_r, rotate_channels(pooled, R)) < TOL


@pytest.mark.parametrize("length,k,stride,pad", [(16, 5, 1, 2), (16, 3, 2, 1), (5, 3, 2, 1), (4, 5, 1, 2), (1, 5, 1, 2), (8, 1, 1, 0)])
def test_im2col_matches_unfold_with_gradients(length, k, stride, pad):
    from equibot.nn.vn import im2col

    x = torch.randn(2, 3, 3, length, dtype=torch.float64, requires_grad=True)
    slow = F.pad(x, (pad, pad)).unfold(-1, k, stride).permute(1, 4, 0, 2, 3).reshape(3 * k, -1)
    fast = im2col(x, k, stride, pad)
    assert torch.equal(fast, slow)
    weight = torch.randn_like(slow)
    (g_slow,) = torch.autograd.grad((slow * weight).sum(), x)
    (g_fast,) = torch.autograd.grad((fast * weight).sum(), x)
    assert rel_err(g_fast, g_slow) < 1e-14
    # control: the comparison notices a one-step shift in time
    if length > 1:
        assert not torch.equal(im2col(x.roll(1, -1), k, stride, pad), slow)
