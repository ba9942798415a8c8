"""The batch-1 CPU kernel (equibot.kernels.fewcol) and its backend: every custom op equals its torch
twin, the ``"fewcol"`` backend's policies equal the eager ones and run on the ops only where
eligible, and nothing in equibot.nn knows about it."""

import copy
import re
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
from equibot.kernels import fewcol, fewcol_modules

needs_kernel = pytest.mark.skipif(not fewcol.available(), reason="the fewcol kernel needs an x86-64 AVX2/FMA CPU and a C compiler")


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the kernel is single-threaded and only used on one thread
    yield
    torch.set_num_threads(threads)


def _rel(a, b):
    return float((a.double() - b.double()).norm() / b.double().norm())


@needs_kernel
@pytest.mark.parametrize("o, k, n", [(1024, 3072, 12), (520, 301, 1), (257, 260, 13), (64, 1100, 32), (2048, 64, 24), (30, 7, 9)])
def test_matmul_equals_its_twin(o, k, n):
    g = torch.Generator().manual_seed(o + k + n)
    w = torch.randn(o, k, generator=g)
    x = torch.randn(k, n, generator=g)
    exact = w.double() @ x.double()
    for weight in (w, w.t().contiguous().t()):  # any strides: packing copies
        panels = fewcol.pack(weight, n)
        out = fewcol.OPS["matmul"](panels, x, o)
        assert out.shape == (o, n)
        # float32 sums in another order: as close to the float64 product as torch's
        assert _rel(out, exact) < max(4 * _rel(w @ x, exact), 1e-6)
        assert _rel(fewcol.matmul_reference(panels, x, o), exact) < 1e-6  # the twin reads the same panels
    wrong = fewcol.OPS["matmul"](fewcol.pack(w.roll(1, 0), n), x, o)  # a control: the check can fail
    assert _rel(wrong, exact) > 1e-2


@needs_kernel
def test_matmul_rejects_panels_that_do_not_fit():
    x = torch.randn(64, 20)
    with pytest.raises(ValueError, match="pack the weight"):
        fewcol.OPS["matmul"](fewcol.pack(torch.randn(32, 64), 8), x, 32)  # packed for 8 columns, given 20
    with pytest.raises(ValueError, match="float32"):
        fewcol.OPS["matmul"](fewcol.pack(torch.randn(32, 64), 20).double(), x.double(), 32)


@needs_kernel
@pytest.mark.parametrize("b, c, length, k, stride, pad", [(1, 64, 4, 3, 1, 1), (2, 5, 16, 3, 2, 1), (1, 7, 8, 1, 1, 0), (3, 4, 5, 5, 1, 2)])
def test_im2col_equals_its_twin_and_the_layers(b, c, length, k, stride, pad):
    from equibot.nn.conv1d import im2col

    g = torch.Generator().manual_seed(length * k)
    x = torch.randn(c, b, 3, length, generator=g).transpose(0, 1)  # a strided view, as the U-Net's inputs are
    out = fewcol.OPS["im2col"](x, k, stride, pad)
    assert torch.equal(out, fewcol.im2col_reference(x, k, stride, pad))
    with torch.no_grad():
        assert torch.equal(out, im2col(x, k, stride, pad))


@needs_kernel
@pytest.mark.parametrize("c, d, length, k", [(6, 3, 8, 3), (5, 1, 16, 5), (4, 3, 2, 5), (3, 2, 4, 1)])
def test_im2col_taps_equals_its_twin_and_the_convolution(c, d, length, k):
    g = torch.Generator().manual_seed(c * length + k)
    x = torch.randn(c, d * length, generator=g)
    pad = k // 2
    cols = fewcol.OPS["im2col_taps"](x, length, k, pad)
    assert torch.equal(cols, fewcol.im2col_taps_reference(x, length, k, pad))
    w = torch.randn(7, c, k, generator=g, dtype=torch.float64)
    conv = F.conv1d(x.double().view(c, d, length).transpose(0, 1), w, padding=pad)  # [D, O, L]
    taps = w.permute(0, 2, 1).reshape(7, k * c)  # column j·C + c: W[:, c, j]
    assert _rel(taps @ cols.double(), conv.transpose(0, 1).reshape(7, -1)) < 1e-12


@needs_kernel
@pytest.mark.parametrize("act", [F.relu, F.mish])
@pytest.mark.parametrize("shape, film", [((1, 256, 3, 4), True), ((2, 9, 3, 16), False), ((24, 40, 3), True), ((24, 40, 3), False)])
def test_vn_act_equals_its_twin(act, shape, film):
    g = torch.Generator().manual_seed(len(shape))
    q = 4 * torch.randn(shape, generator=g)  # Mish's tails (p up to about +-20) included
    k = torch.randn(shape, generator=g)
    k[:, 0] = 0  # |k| = 0: the nonlinearity is the identity there (eps clamp)
    scale = torch.randn(shape[:2], generator=g) if film else None
    bias = torch.randn(*shape[:2], 3, generator=g) if film else None
    code, other = fewcol.ACTIVATIONS[act], 1 - fewcol.ACTIVATIONS[act]
    fast = fewcol.OPS["vn_act"](q, k, code, 1e-12, scale, bias)
    wrong = fewcol.OPS["vn_act"](q, k, other, 1e-12, scale, bias)  # a control: the check can fail
    f64 = (lambda t: None if t is None else t.double())
    exact = fewcol.vn_act_reference(q.double(), k.double(), code, 1e-12, f64(scale), f64(bias))
    assert fast.shape == q.shape and _rel(fast, exact) < 1e-6
    assert _rel(wrong, exact) > 1e-3
    if not film:
        assert torch.equal(fast[:, 0], q[:, 0])  # |k| = 0: exactly the identity
        from equibot.nn.vn import vn_activation_reference  # the twin is the layers' formula

        assert _rel(exact, vn_activation_reference(q.double(), k.double(), act)) < 1e-12


@needs_kernel
def test_ops_have_fake_implementations_for_tracing():
    args = {
        "matmul": (fewcol.pack(torch.randn(40, 30), 5), torch.randn(30, 5), 40),
        "im2col": (torch.randn(1, 4, 3, 8), 3, 1, 1),
        "im2col_taps": (torch.randn(4, 24), 8, 3, 1),
        "vn_act": (torch.randn(1, 4, 3, 8), torch.randn(1, 4, 3, 8), 1, 1e-12, torch.randn(1, 4), torch.randn(1, 4, 3)),
    }
    for name, a in args.items():
        torch.library.opcheck(fewcol.OPS[name], a, test_utils=("test_schema", "test_faketensor"))


def _cpu_policy(kind):
    torch.manual_seed(0)
    kw = dict(noise_scheduler="ddim", num_inference_steps=2, num_points=64)
    if kind == "equibot":
        return EquiBotPolicy(EquiBotConfig.preset("cpu", **kw)).eval()
    return DiffusionPolicy(DiffusionPolicyConfig.preset("cpu", **kw)).eval()


def _inputs(cfg):
    g = torch.Generator().manual_seed(0)
    obs = {"pc": torch.randn(1, cfg.obs_horizon, 64, 3, generator=g),
           "state": torch.randn(1, cfg.obs_horizon, cfg.state_layout.size, generator=g)}
    return obs, torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=g)


@pytest.fixture
def counted(monkeypatch):
    """Calls of each op made through the backend's layers."""
    calls = {name: 0 for name in fewcol.OPS}
    for name, op in fewcol.OPS.items():
        def spy(*a, _op=op, _name=name, **kw):
            calls[_name] += 1
            return _op(*a, **kw)
        monkeypatch.setitem(fewcol_modules.OPS, name, spy)
    return calls


@needs_kernel
@pytest.mark.parametrize("kind", ["equibot", "dp"])
def test_backend_chunks_match_eager_and_run_on_the_ops(one_thread, counted, kind):
    reference = _cpu_policy(kind)
    policy = copy.deepcopy(reference).optimize_for_inference("fewcol")
    assert policy.inference_backend == "fewcol"
    assert policy.state_dict().keys() == reference.state_dict().keys()
    obs, noise = _inputs(reference.config)
    with torch.no_grad():
        fast, plain = policy.predict_action_chunk(obs, initial_noise=noise), reference.predict_action_chunk(obs, initial_noise=noise)
    assert counted["matmul"] > 0 and counted["im2col_taps"] > 0 and (kind == "dp" or counted["vn_act"] > 0)
    assert 0 < _rel(fast, plain) < 1e-4  # float32 rounding, not bit for bit: the kernel did run


@needs_kernel
def test_only_eligible_calls_use_the_ops(one_thread, counted):
    policy = _cpu_policy("dp").optimize_for_inference("fewcol")
    net = policy.noise_pred_net
    x = torch.randn(1, 16, net.final_conv[1].out_channels)
    cond = torch.randn(1, net.down_modules[0][0].cond_encoder[1].in_features - net.diffusion_step_encoder[0].dim)
    with torch.no_grad():
        expected = net(x, 3, cond)
    made = counted["matmul"]
    assert made > 0
    net(x, 3, cond)  # gradients enabled (training): the torch layers
    torch.set_num_threads(2)  # torch's products use the threads, the kernel would not
    with torch.no_grad():
        net(x, 3, cond)
    assert counted["matmul"] == made
    torch.set_num_threads(1)
    with torch.no_grad():  # batch 3: the products that still have few columns on the kernel, the rest in torch
        batch = net(torch.cat([x, x, x]), 3, torch.cat([cond, cond, cond]))
    assert _rel(batch[2:], expected) < 1e-5


@needs_kernel
def test_an_in_place_update_repacks(one_thread):
    layer = torch.nn.Linear(512, 256)
    fewcol_modules.install(layer)
    s = torch.randn(4, 512)
    with torch.no_grad():
        before = layer(s) - layer.bias
        layer.weight.mul_(2)  # e.g. loading new weights into the same parameter
        after = layer(s) - layer.bias
    assert isinstance(layer, fewcol_modules.FewcolLinear) and layer.__dict__["_fewcol_panels"]
    assert _rel(after, 2 * before) < 1e-6


def test_the_layers_do_not_know_about_the_kernel():
    import equibot.nn

    for path in Path(equibot.nn.__file__).parent.glob("*.py"):
        assert not re.search(r"fewcol|equibot\.kernels|from \.\.kernels", path.read_text()), path.name


def test_a_machine_without_the_kernel_gets_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(fewcol._state, "lib", None)
    monkeypatch.setitem(fewcol._state, "error", None)
    monkeypatch.setattr(fewcol, "_cpu_has_avx2", lambda: False)
    policy = DiffusionPolicy(DiffusionPolicyConfig.preset("tiny")).eval()
    with pytest.raises(fewcol.FewcolUnavailableError, match="AVX2 and FMA.*another inference backend"):
        policy.optimize_for_inference("fewcol")
    assert policy.inference_backend == "eager"
    monkeypatch.setattr(fewcol, "_cpu_has_avx2", lambda: True)
    monkeypatch.setenv("EQUIBOT_CACHE", str(tmp_path))  # nothing cached: it must build
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(ValueError, match="no C compiler.*C compiler with AVX2"):  # a ValueError too: the CLI reports it as bad input
        policy.optimize_for_inference("fewcol")
    assert not fewcol.available()
