"""The opt-in few-column kernel (equibot.nn.fewcol): same products as torch, used only where eligible."""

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
