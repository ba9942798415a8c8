"""The fast paths of the VN layers (equibot.nn.vn_fused) equal the reference maths of
equibot.nn.vn, values and gradients, in float64: layer by layer, and whole networks with the switch
(equibot.nn.vn.set_fused) on and off; controls show that the checks can fail."""

import copy

import pytest
import torch
import torch.nn.functional as F

from conftest import rel_err
from equibot.nn import vn, vn_fused
from equibot.nn.sim3_encoder import SIM3Encoder
from equibot.nn.vec_unet1d import VecConditionalUnet1D
from equibot.nn.vn import VecLinNormAct

torch.manual_seed(0)


def test_edge_layer_matches_generic_composition_with_gradients():
    for act in (F.relu, F.mish):
        layer = VecLinNormAct(3, 16, act).double()
        feats = torch.randn(2, 10, 5, 3, 3, dtype=torch.float64, requires_grad=True)  # [B, N, k, C, 3]
        with vn.fused(False):
            slow = vn.edge_lin_act_mean(feats, layer)  # the reference: the layer on every edge, then the mean
        params = [feats, *layer.parameters()]
        weight = torch.randn_like(slow)  # a non-uniform output gradient
        slow_grads = torch.autograd.grad((slow * weight).sum(), params)
        for chunk_rows in (3, 256):  # several chunks with a ragged last one, and a single chunk
            fast = vn_fused.edge_lin_act_mean(feats, layer, chunk_rows=chunk_rows)  # [B, N, C, 3]
            assert rel_err(fast, slow) < 1e-12
            fast_grads = torch.autograd.grad((fast * weight).sum(), params)
            for a, b in zip(fast_grads, slow_grads):
                assert rel_err(a, b) < 1e-10
        # without a gradient for the input (training: the cloud is data), the parameters' still match
        fast = vn_fused.edge_lin_act_mean(feats.detach(), layer, chunk_rows=7)
        for a, b in zip(torch.autograd.grad((fast * weight).sum(), params[1:]), slow_grads[1:]):
            assert rel_err(a, b) < 1e-10


def test_hand_written_vn_backward_matches_autograd():
    for act in (F.relu, F.mish):
        q = torch.randn(2, 3, 3, 5, dtype=torch.float64, requires_grad=True)
        k = torch.randn(2, 3, 3, 5, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b: vn_fused._VNActivation.apply(a, b, act), (q, k))


def test_vn_activation_paths_agree():
    """The fused inference path (no autograd.Function) and training path compute the reference
    formula; and where it matters, the training path records a graph."""
    for act in (F.relu, F.mish):
        q = torch.randn(2, 4, 3, 6, dtype=torch.float64)
        k = torch.randn(2, 4, 3, 6, dtype=torch.float64)
        expected = vn.vn_activation_reference(q, k, act)
        with torch.no_grad():
            assert rel_err(vn_fused.vn_activation(q, k, act), expected) < 1e-14
        qg = q.clone().requires_grad_()
        out = vn_fused.vn_activation(qg, k, act)
        assert out.grad_fn is not None and rel_err(out.detach(), expected) < 1e-14
        with torch.no_grad():
            assert vn_fused.vn_activation(qg, k, act).grad_fn is None


def _point_layer_composition(y, w, w_dir, act, bias=None):
    q = vn._channel_matmul(w, y) + (0 if bias is None else bias[..., None])
    return vn.vn_activation_reference(q, vn._channel_matmul(w_dir, q), act)


def test_fused_point_layer_matches_composition_with_gradients():
    for act in (F.relu, F.mish):
        for with_bias in (False, True):
            y = torch.randn(5, 6, 3, 7, dtype=torch.float64, requires_grad=True)
            w = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
            w_dir = torch.randn(4, 4, dtype=torch.float64, requires_grad=True)
            bias = torch.randn(5, 4, 3, dtype=torch.float64, requires_grad=True) if with_bias else None
            params = [y, w, w_dir] + ([bias] if with_bias else [])
            slow = _point_layer_composition(y, w, w_dir, act, bias)
            with vn.fused(False):
                ref, ref_pooled = vn.point_lin_act(y, w, w_dir, act, bias=bias)
            assert rel_err(ref, slow) < 1e-14 and rel_err(ref_pooled, slow.mean(-1)) < 1e-14
            weight, weight_pooled = torch.randn_like(slow), torch.randn_like(slow[..., 0])

            def losses(out, pooled):
                # the output alone, the pooled output alone, both
                return [(out * weight).sum(), (pooled * weight_pooled).sum(),
                        (out * weight).sum() + (pooled * weight_pooled).sum()]

            slow_grads = [torch.autograd.grad(loss, params, retain_graph=True) for loss in losses(slow, slow.mean(-1))]
            # one cloud per chunk, two per chunk (ragged last chunk), everything in one chunk
            for chunk_elems in (1, 2 * 4 * 3 * 7, 10**9):
                fast, pooled = vn_fused.point_lin_act(y, w, w_dir, act, bias=bias, chunk_elems=chunk_elems)
                assert rel_err(fast, slow) < 1e-12 and rel_err(pooled, slow.mean(-1)) < 1e-12
                for loss, expected in zip(losses(fast, pooled), slow_grads):
                    for a, b in zip(torch.autograd.grad(loss, params, retain_graph=True), expected):
                        assert rel_err(a, b) < 1e-10
            # no gradient for the input: the parameters' still match
            fast, pooled = vn_fused.point_lin_act(y.detach(), w, w_dir, act, bias=bias, chunk_elems=1)
            for a, b in zip(torch.autograd.grad(losses(fast, pooled)[2], params[1:]), slow_grads[2][1:]):
                assert rel_err(a, b) < 1e-10


def test_fused_point_layer_check_has_teeth():
    # Control: the same comparison against a composition with the direction vector dropped from
    # the activation (k = q) fails by a wide margin.

    y = torch.randn(3, 6, 3, 7, dtype=torch.float64)
    w, w_dir = torch.randn(4, 6, dtype=torch.float64), torch.randn(4, 4, dtype=torch.float64)
    q = vn._channel_matmul(w, y)
    assert rel_err(vn_fused.point_lin_act(y, w, w_dir, F.relu)[0], vn.vn_activation_reference(q, q, F.relu)) > 1e-2



def test_switch_selects_the_reference():
    assert vn._use_fused()
    with vn.fused(False):
        assert not vn._use_fused()
        with vn.fused(True):
            assert vn._use_fused()
        assert not vn._use_fused()
    assert vn.set_fused(True) is True and vn._use_fused()


def _networks():
    torch.manual_seed(1)
    enc = SIM3Encoder(hidden_dim=8, latent_dim=6, num_layers=2, knn=4).double()
    net = VecConditionalUnet1D(input_dim=2, cond_dim=6, scalar_input_dim=1, scalar_cond_dim=3,
                               diffusion_step_embed_dim=8, down_dims=(8, 16), kernel_size=3).double()
    return enc, net


def _forward(enc, net, pc, sample, scalar, scalar_cond):
    so3 = enc(pc)["so3"]
    eps, eps_s = net(sample, torch.tensor(3), scalar, so3, scalar_cond)
    film = net.precompute_film(torch.tensor([5, 2]), so3, scalar_cond)
    eps_f, _ = net(sample, torch.tensor(5), scalar, so3, scalar_cond, film=film[0])
    return so3, eps, eps_s, eps_f


@pytest.mark.parametrize("grad", [True, False])
def test_whole_networks_fused_equal_reference(grad):
    enc, net = _networks()
    g = torch.Generator().manual_seed(2)
    pc = torch.randn(2, 32, 3, generator=g, dtype=torch.float64)
    sample = torch.randn(2, 8, 2, 3, generator=g, dtype=torch.float64)
    scalar = torch.randn(2, 8, 1, generator=g, dtype=torch.float64)
    scalar_cond = torch.randn(2, 3, generator=g, dtype=torch.float64)
    params = [*enc.parameters(), *net.parameters()]

    def run():
        with torch.set_grad_enabled(grad):
            outs = _forward(enc, net, pc, sample, scalar, scalar_cond)
        grads = None
        if grad:
            loss = sum((o * torch.linspace(-1, 1, o.numel(), dtype=o.dtype).view_as(o)).sum() for o in outs)
            grads = torch.autograd.grad(loss, params, allow_unused=True)
        return outs, grads

    fast, fast_grads = run()
    with vn.fused(False):
        ref, ref_grads = run()
    for a, b in zip(fast, ref):
        assert rel_err(a, b) < 1e-12
    if grad:
        for a, b in zip(fast_grads, ref_grads):
            assert (a is None) == (b is None)
            if a is not None and b.abs().max() > 0:
                assert rel_err(a, b) < 1e-10


def test_whole_network_check_has_teeth():
    # Control: one weight changed by 1e-3 relative shows up far above the tolerance above.
    enc, net = _networks()
    pc = torch.randn(2, 32, 3, dtype=torch.float64)
    other = copy.deepcopy(enc)
    with torch.no_grad():
        other.backbone.layers[0].lin.weight.mul_(1.001)
    with torch.no_grad():
        with vn.fused(False):
            ref = other(pc)["so3"]
        assert rel_err(enc(pc)["so3"], ref) > 1e-6
