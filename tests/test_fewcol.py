"""The opt-in batch-1 CPU kernels (equibot.nn.fewcol): the same products and layer outputs as torch, used only where eligible."""

import pytest
import torch

from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
from equibot.nn import fewcol

pytestmark = pytest.mark.skipif(not fewcol.available(), reason="the kernel needs an AVX2 CPU and a C compiler")


@pytest.fixture
def kernel():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the kernel is single-threaded and only used on one thread
    fewcol.enable()
    yield
    fewcol.disable()
    torch.set_num_threads(threads)


def _rel(a, b):
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("o, k, n", [(1024, 3072, 12), (520, 301, 1), (257, 260, 13), (64, 1100, 32), (2048, 64, 24)])
def test_equals_torch_on_parameters_and_their_views(kernel, o, k, n):
    g = torch.Generator().manual_seed(o + k + n)
    w = torch.nn.Parameter(torch.randn(o, k, generator=g))
    x = torch.randn(k, n, generator=g)
    with torch.no_grad():
        # float32 sums in another order: compared with the float64 product, as close as torch's
        assert fewcol.eligible(w, x)
        exact = (w.double() @ x.double()).float()
        assert _rel(fewcol.matmul(w, x), exact) < max(4 * _rel(w @ x, exact), 1e-6)
        wt = w.t()  # a transposed view, as the upsampling layers use (packed from its strides)
        xt = torch.randn(o, n, generator=g)
        exact = (wt.double() @ xt.double()).float()
        assert fewcol.eligible(wt, xt) and _rel(fewcol.matmul(wt, xt), exact) < max(4 * _rel(wt @ xt, exact), 1e-6)


def test_only_eligible_products_use_it(kernel):
    w = torch.nn.Parameter(torch.randn(512, 512))
    x = torch.randn(512, 12)
    assert not fewcol.eligible(w, x)  # gradients enabled: training never sees the kernel
    with torch.no_grad():
        assert fewcol.eligible(w, x)
        assert not fewcol.eligible(w.detach().clone(), x)  # not a parameter: nothing to cache a packed copy on
        assert not fewcol.eligible(w, torch.randn(512, fewcol.MAX_COLUMNS + 1))
        limit, fewcol.MAX_COLUMNS = fewcol.MAX_COLUMNS, 1000
        try:  # a raised limit never sends a product wider than the kernels are built for
            assert fewcol.eligible(w, torch.randn(512, fewcol.KERNEL_COLUMNS))
            assert not fewcol.eligible(w, torch.randn(512, fewcol.KERNEL_COLUMNS + 1))
            assert torch.allclose(fewcol.matmul(w, x48 := torch.randn(512, 48)), w @ x48, atol=1e-4)
        finally:
            fewcol.MAX_COLUMNS = limit
        assert not fewcol.eligible(w.double(), x.double())
        assert not fewcol.eligible(torch.nn.Parameter(torch.randn(8, 512)), x)  # small: stays in cache anyway
        torch.set_num_threads(2)
        assert not fewcol.eligible(w, x)  # torch's products use the threads, the kernel would not
        torch.set_num_threads(1)
    fewcol.disable()
    with torch.no_grad():
        assert not fewcol.eligible(w, x)


def test_an_in_place_update_repacks(kernel):
    w = torch.nn.Parameter(torch.randn(256, 512))
    x = torch.randn(512, 12)
    with torch.no_grad():
        before = fewcol.matmul(w, x)
        w.mul_(2)  # e.g. loading new weights into the same parameter
        after = fewcol.matmul(w, x)
    assert _rel(after, 2 * before) < 1e-6


@pytest.mark.parametrize("config_cls, policy_cls", [(EquiBotConfig, EquiBotPolicy), (DiffusionPolicyConfig, DiffusionPolicy)])
def test_policy_chunks_match_without_the_kernel(kernel, config_cls, policy_cls):
    cfg = config_cls.preset("cpu", noise_scheduler="ddim", num_inference_steps=4, num_points=64)
    policy = policy_cls(cfg).eval()
    g = torch.Generator().manual_seed(0)
    obs = {"pc": torch.randn(1, cfg.obs_horizon, 64, 3, generator=g), "state": torch.randn(1, cfg.obs_horizon, cfg.state_layout.size, generator=g)}
    noise = torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=g)
    with torch.no_grad():
        fast = policy.predict_action_chunk(obs, initial_noise=noise)
        fewcol.disable()
        plain = policy.predict_action_chunk(obs, initial_noise=noise)
    assert any(fewcol._packed.get(p) is not None for p in policy.parameters())  # the kernel did run
    assert _rel(fast, plain) < 1e-4


@pytest.mark.parametrize("b, c, length, k, stride, pad", [(1, 64, 4, 3, 1, 1), (2, 5, 16, 3, 2, 1), (1, 7, 8, 1, 1, 0), (3, 4, 5, 5, 1, 2)])
def test_im2col_equals_unfold(kernel, b, c, length, k, stride, pad):
    from equibot.nn.conv1d import im2col

    g = torch.Generator().manual_seed(length * k)
    x = torch.randn(c, b, 3, length, generator=g).transpose(0, 1)  # a strided view, as the U-Net's inputs are
    with torch.no_grad():
        fast = fewcol.im2col(x, k, stride, pad)
        fewcol.disable()
        plain = im2col(x, k, stride, pad)
    assert fast is not None and torch.equal(fast, plain)


def _vn_reference(q, k, act, scale, bias):
    from equibot.nn.vn import vn_activation_reference

    out = vn_activation_reference(q.double(), k.double(), act)
    if scale is not None:
        out = scale.double()[:, :, None, None] * out + bias.double()[..., None]
    return out


@pytest.mark.parametrize("act", [torch.nn.functional.relu, torch.nn.functional.mish])
@pytest.mark.parametrize("shape, film", [((1, 256, 3, 4), True), ((2, 9, 3, 16), False), ((24, 40, 3), False)])
def test_fused_vn_activation_equals_the_formula(kernel, act, shape, film):
    g = torch.Generator().manual_seed(len(shape))
    q = 4 * torch.randn(shape, generator=g)  # Mish's tails (p up to about +-20) included
    k = torch.randn(shape, generator=g)
    k[:, 0] = 0  # |k| = 0: the nonlinearity is the identity there (eps clamp)
    scale = torch.randn(shape[:2], generator=g) if film else None
    bias = torch.randn(*shape[:2], 3, generator=g) if film else None
    other = torch.nn.functional.relu if act is torch.nn.functional.mish else torch.nn.functional.mish
    with torch.no_grad():
        fast = fewcol.vn_activation(q, k, act, 1e-12, scale, bias)
        wrong = fewcol.vn_activation(q, k, other, 1e-12, scale, bias)  # a control: the check can fail
    exact = _vn_reference(q, k, act, scale, bias)
    assert fast is not None and fast.shape == q.shape
    assert float((fast.double() - exact).norm() / exact.norm()) < 1e-6
    assert float((wrong.double() - exact).norm() / exact.norm()) > 1e-3
    if not film:
        assert torch.equal(fast[:, 0], q[:, 0])  # |k| = 0: exactly the identity


def test_fused_helpers_step_aside_when_not_eligible(kernel):
    q = torch.randn(1, 8, 3, 4)
    with torch.no_grad():
        assert fewcol.vn_activation(q, q, torch.nn.functional.gelu, 1e-12) is None  # only ReLU and Mish are in C
        assert fewcol.vn_activation(q.double(), q.double(), torch.nn.functional.relu, 1e-12) is None
    assert fewcol.vn_activation(q, q, torch.nn.functional.relu, 1e-12) is None  # gradients enabled (training)
    assert fewcol.im2col(q, 3, 1, 1) is None
    fewcol.disable()
    with torch.no_grad():
        assert fewcol.vn_activation(q, q, torch.nn.functional.relu, 1e-12) is None and fewcol.im2col(q, 3, 1, 1) is None


@pytest.mark.parametrize("b, n, k", [(2, 1024, 8), (3, 50, 1), (1, 17, 17)])
def test_knn_equals_torch(kernel, b, n, k):
    from equibot.nn.knn import knn

    g = torch.Generator().manual_seed(n)
    points = torch.randn(b, n, 3, generator=g)
    fast = fewcol.knn(points, k)
    fewcol.disable()
    plain = knn(points, k)
    assert fast is not None and fast.dtype == torch.int64
    assert torch.equal(fast[..., 0], torch.arange(n).expand(b, n))  # self first
    # the same neighbours in the same order; where two distances tie to float32 rounding, either order
    d = (points[:, :, None] - points.gather(1, fast.reshape(b, -1, 1).expand(-1, -1, 3)).view(b, n, k, 3)).norm(dim=-1)
    d_plain = (points[:, :, None] - points.gather(1, plain.reshape(b, -1, 1).expand(-1, -1, 3)).view(b, n, k, 3)).norm(dim=-1)
    assert torch.allclose(d, d_plain, atol=1e-5) and (fast == plain).float().mean() > 0.99


@pytest.mark.parametrize("c, o, d, length, k", [(256, 512, 3, 4, 3), (300, 256, 1, 16, 5), (512, 256, 3, 8, 3), (256, 300, 1, 2, 5)])
def test_conv1d_same_equals_the_convolution(kernel, c, o, d, length, k):
    g = torch.Generator().manual_seed(c + length)
    w = torch.nn.Parameter(torch.randn(o, c, k, generator=g) / c**0.5)
    x = torch.randn(c, 1, d, length, generator=g).transpose(0, 1)  # a strided view [1, C, D, L]
    with torch.no_grad():
        fast = fewcol.conv1d_same(x, w, k // 2)
        exact = torch.nn.functional.conv1d(x[0].transpose(0, 1).double(), w.double(), padding=k // 2)  # [D, O, L]
    assert fast is not None and fast.shape == (1, o, d, length)
    assert _rel(fast[0].transpose(0, 1).double(), exact) < 1e-6
    with torch.no_grad():
        assert fewcol.conv1d_same(x, w, k // 2 + 1) is None  # not length-keeping: the general path
        assert fewcol.conv1d_same(torch.cat([x, x]), w, k // 2) is None  # batch 2: the general path
