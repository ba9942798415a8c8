"""policy.optimize_for_inference: every back-end's chunk matches the fp32 eager policy's (1e-2
relative, the bound the benchmarks flag) and keeps EquiBot's rotation equivariance; the sampler and
the encoder stay in float32 whatever the network's dtype."""

import copy
import os

import numpy as np
import pytest
import torch

from conftest import rel_err
from equibot import SIM3, DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy
from equibot.geometry import random_rotation
from equibot.kernels import fewcol
from equibot.layouts import eef_state_layout, eef_velocity_action_layout

STATE = eef_state_layout(2)
ACTION = eef_velocity_action_layout(2)
TOLERANCE = 1e-2
# DP's bfloat16 network: 0.8-1.4 % from fp32 on these random weights and inputs (DDIM keeps the
# network's ε in its direction term, so the network's rounding reaches the chunk directly);
# EquiBot's stays at 0.1-0.4 %.
DP_BF16_TOLERANCE = 2e-2


def _policy(kind: str, clip: str = "default"):
    kw = dict(state_layout=STATE, action_layout=ACTION, noise_scheduler="ddim", num_inference_steps=8)
    if clip != "default":
        kw["clip_sample"] = clip
    torch.manual_seed(0)
    if kind == "equibot":
        return EquiBotPolicy(EquiBotConfig.preset("tiny", **kw)).eval()
    return DiffusionPolicy(DiffusionPolicyConfig.preset("tiny", **kw)).eval()


def _inputs(policy, seed=0):
    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    obs = {"pc": torch.randn(1, cfg.obs_horizon, cfg.num_points, 3, generator=g),
           "state": torch.randn(1, cfg.obs_horizon, cfg.state_layout.size, generator=g)}
    noise = 2.0 * torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=g)  # large: clipping is active
    return obs, noise


def _chunk(policy, obs, noise):
    return policy.predict_action_chunk(obs, initial_noise=noise)


def _equivariance_error(policy, obs, noise, seed=0):
    rot = SIM3(random_rotation(np.random.default_rng(seed)))
    cfg = policy.config
    out = _chunk(policy, obs, noise)
    out_r = _chunk(policy, {"pc": rot.apply_points(obs["pc"]), "state": rot.apply(cfg.state_layout, obs["state"])},
                   rot.apply(cfg.action_layout, noise))
    return rel_err(out_r, rot.apply(cfg.action_layout, out))


_COMPILE = pytest.mark.skipif(os.environ.get("EQUIBOT_COMPILE_TESTS") != "1",
                              reason="compiles for minutes on CPU; set EQUIBOT_COMPILE_TESTS=1 to run")
_FEWCOL = pytest.mark.skipif(not fewcol.available(), reason="the fewcol kernel needs an x86-64 AVX2/FMA CPU and a C compiler")
BACKENDS = ["bf16", pytest.param("fewcol", marks=_FEWCOL), pytest.param("onnxruntime", marks=pytest.mark.slow),
            pytest.param("compile", marks=[pytest.mark.slow, _COMPILE])]


@pytest.fixture
def fewcol_on_tiny_weights(monkeypatch):
    """The fewcol kernel's conditions (one thread) and every product on it, small weights too."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    monkeypatch.setattr(fewcol, "MIN_WEIGHT_ELEMS", 0)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", ["equibot", "dp"])
def test_backend_matches_fp32_eager(kind, backend, request):
    if backend == "onnxruntime":
        pytest.importorskip("onnxruntime")
        pytest.importorskip("onnxscript")
    if backend == "fewcol":
        request.getfixturevalue("fewcol_on_tiny_weights")
    reference = _policy(kind)
    policy = copy.deepcopy(reference).optimize_for_inference(backend)
    assert policy.inference_backend == backend and reference.inference_backend == "eager"
    assert reference.config.clip_sample != "none"  # the clipped path, where bf16 arithmetic used to divide by zero
    for seed in range(2):
        obs, noise = _inputs(reference, seed)
        expected = _chunk(reference, obs, noise)
        out = _chunk(policy, obs, noise)
        assert out.dtype == torch.float32 and torch.isfinite(out).all()
        assert rel_err(out, expected) <= (DP_BF16_TOLERANCE if (kind, backend) == ("dp", "bf16") else TOLERANCE)
        assert rel_err(out, expected) > 0 or backend not in ("bf16", "fewcol")  # bf16 / the kernel really ran
    if kind == "equibot":
        obs, noise = _inputs(reference)
        assert _equivariance_error(reference, obs, noise) <= 1e-5
        assert _equivariance_error(policy, obs, noise) <= TOLERANCE
    else:  # the control: DP is not equivariant, and the check can fail
        obs, noise = _inputs(reference)
        assert _equivariance_error(policy, obs, noise) > 5e-2


def test_wholesale_bf16_policy_is_refused_with_the_fix():
    policy = _policy("equibot").to(torch.bfloat16)
    obs, noise = _inputs(policy)
    with pytest.raises(ValueError, match="optimize_for_inference"):
        _chunk(policy, obs, noise)


def test_bf16_network_keeps_encoder_and_sampler_in_fp32():
    policy = _policy("equibot").optimize_for_inference("bf16")
    assert next(policy.noise_pred_net.parameters()).dtype == torch.bfloat16
    assert next(policy.encoder.parameters()).dtype == torch.float32
    seen = []
    step = policy._inference_backend.step

    def spy(pol, x, t, ctx):
        seen.append(x.dtype)
        return step(pol, x, t, ctx)

    policy._inference_backend.step = spy
    obs, noise = _inputs(policy)
    out = _chunk(policy, obs, noise)
    assert set(seen) == {torch.bfloat16} and out.dtype == torch.float32


def test_autocast_inference_keeps_encoder_in_fp32():
    reference = _policy("equibot")
    obs, noise = _inputs(reference)
    expected = _chunk(reference, obs, noise)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = _chunk(reference, obs, noise)
    assert torch.isfinite(out).all() and rel_err(out, expected) <= TOLERANCE


def test_switch_is_validated():
    policy = _policy("dp")
    with pytest.raises(ValueError, match="backend must be one of"):
        policy.optimize_for_inference("tensorrt")
    assert policy.optimize_for_inference("eager") is policy
    policy.optimize_for_inference("bf16")
    assert policy.optimize_for_inference("bf16") is policy
    with pytest.raises(RuntimeError, match="fresh copy"):
        policy.optimize_for_inference("onnxruntime")


def test_runtime_loads_a_checkpoint_onto_a_backend(tmp_path):
    from equibot.runtime import load_for_inference

    reference = _policy("equibot")
    reference.save_pretrained(tmp_path / "ckpt")
    policy = load_for_inference(tmp_path / "ckpt", "bf16")
    assert policy.inference_backend == "bf16" and not policy.training
    obs, noise = _inputs(reference)
    assert rel_err(_chunk(policy, obs, noise), _chunk(reference, obs, noise)) <= TOLERANCE


def test_exported_columns_and_products_equal_eager():
    # Under export im2col is written as strided slices and the weight products with the weight on
    # the right (equibot.nn.conv1d); the exported graph must compute the same numbers.
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    import io

    import onnxruntime as ort

    from equibot.nn.conv1d import im2col, weight_matmul

    w = torch.randn(6, 15)

    class Columns(torch.nn.Module):
        def forward(self, x):
            return im2col(x, 3, 1, 1), im2col(x, 3, 2, 1), im2col(x, 4, 1, 0), weight_matmul(w, im2col(x, 3, 1, 1))

    x = torch.randn(2, 5, 3, 8)
    buf = io.BytesIO()
    torch.onnx.export(Columns(), (x,), buf, dynamo=True, verbose=False)
    sess = ort.InferenceSession(buf.getvalue(), providers=["CPUExecutionProvider"])
    outs = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})
    with torch.no_grad():
        expected = [im2col(x, 3, 1, 1), im2col(x, 3, 2, 1), im2col(x, 4, 1, 0), w @ im2col(x, 3, 1, 1)]
    for out, exp in zip(outs[:3], expected[:3]):
        assert torch.equal(torch.from_numpy(out), exp)
    assert rel_err(torch.from_numpy(outs[3]), expected[3]) < 1e-6
