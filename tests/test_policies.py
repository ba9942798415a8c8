"""Policy unit: parameter counts, learning, checkpoints, and clear errors on bad input."""

import json
import os
import shutil

import numpy as np
import pytest
import torch

from equibot import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy, Layout
from equibot.policies import CheckpointError, load_policy

POLICIES = [(EquiBotConfig, EquiBotPolicy), (DiffusionPolicyConfig, DiffusionPolicy)]


def _batch(cfg, b=4, n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "pc": torch.randn(b, cfg.obs_horizon, n, 3, generator=g),
        "state": torch.randn(b, cfg.obs_horizon, cfg.state_layout.size, generator=g),
        "action": torch.randn(b, cfg.pred_horizon, cfg.action_layout.size, generator=g),
    }


def _obs(batch):
    return {"pc": batch["pc"], "state": batch["state"]}


@pytest.mark.parametrize("config_cls, policy_cls, expected", [(EquiBotConfig, EquiBotPolicy, 118_190_930), (DiffusionPolicyConfig, DiffusionPolicy, 40_134_002)])
def test_reference_parameter_counts(config_cls, policy_cls, expected):
    cfg = config_cls.preset("reference")
    assert (cfg.obs_horizon, cfg.pred_horizon, cfg.action_horizon, cfg.num_points) == (2, 16, 8, 1024)
    assert cfg.state_layout.size == 26 and cfg.action_layout.size == 14 and cfg.down_dims == (256, 512, 1024)
    policy = policy_cls(cfg)
    assert sum(p.numel() for p in policy.parameters() if p.requires_grad) == expected


@pytest.mark.parametrize("config_cls, policy_cls", POLICIES)
def test_fresh_policy_predicts_with_identity_normalisation(config_cls, policy_cls):
    cfg = config_cls.preset("tiny")
    policy = policy_cls(cfg).eval()
    out = policy.predict_action_chunk(_obs(_batch(cfg)), generator=torch.Generator().manual_seed(0))
    assert out.shape == (4, cfg.pred_horizon, cfg.action_layout.size) and torch.isfinite(out).all()
    assert policy.config is cfg


@pytest.mark.parametrize("config_cls, policy_cls", POLICIES)
def test_overfits_a_tiny_dataset(config_cls, policy_cls):
    """Four (observation, action, noise, timestep) samples are memorised: the loss falls >= 10x."""
    torch.manual_seed(0)
    cfg = config_cls.preset("tiny")
    policy = policy_cls(cfg)
    g = torch.Generator().manual_seed(0)
    batch = _batch(cfg, b=4)
    noise = torch.randn(batch["action"].shape, generator=g)
    t = torch.randint(0, cfg.num_train_timesteps, (4,), generator=g)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = policy.compute_loss(batch, noise=noise, timesteps=t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10


@pytest.mark.parametrize("config_cls, policy_cls", POLICIES)
def test_save_load_is_bit_identical(tmp_path, config_cls, policy_cls):
    cfg = config_cls.preset("tiny")
    policy = policy_cls(cfg).eval()
    rng = np.random.default_rng(0)
    policy.set_normalization_from_data(rng.normal(size=(10, 32, 3)), rng.normal(size=(10, cfg.state_layout.size)), rng.normal(size=(10, cfg.action_layout.size)))
    policy.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["config.json", "model.safetensors"]
    loaded = policy_cls.from_pretrained(tmp_path / "ckpt")
    also = load_policy(tmp_path / "ckpt")
    assert type(also) is policy_cls and loaded.config.to_dict() == cfg.to_dict()
    obs = _obs(_batch(cfg))
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert meta["policy_type"] == policy_cls.policy_type and "normalization" in meta
    assert meta["config"]["state_layout"][0]["kind"] in ("point", "direction", "vector", "scalar")


@pytest.mark.parametrize("config_cls, policy_cls", POLICIES)
def test_loading_with_other_sampling_settings(tmp_path, config_cls, policy_cls):
    cfg = config_cls.preset("tiny", noise_scheduler="ddpm", num_inference_steps=10)
    policy_cls(cfg).save_pretrained(tmp_path / "ckpt")
    obs = _obs(_batch(cfg))
    ddpm = load_policy(tmp_path / "ckpt").eval()
    ddim = load_policy(tmp_path / "ckpt", noise_scheduler="ddim", num_inference_steps=3, clip_sample="none").eval()
    assert (ddim.config.noise_scheduler, ddim.config.num_inference_steps, ddim.config.clip_sample) == ("ddim", 3, "none")
    assert ddim.config.replace(noise_scheduler="ddpm", num_inference_steps=10, clip_sample=cfg.clip_sample).to_dict() == cfg.to_dict()
    a = ddpm.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    b = ddim.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == b.shape and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="cannot override the config.*sampler_steps"):
        load_policy(tmp_path / "ckpt", sampler_steps=3)
    with pytest.raises(ValueError, match="noise_scheduler must be one of"):
        load_policy(tmp_path / "ckpt", noise_scheduler="euler")
    with pytest.raises(CheckpointError, match="do not match"):  # an architecture field: the weights do not fit
        load_policy(tmp_path / "ckpt", down_dims=(8, 16))


def test_select_action_receding_horizon():
    cfg = EquiBotConfig.preset("tiny")
    policy = EquiBotPolicy(cfg).eval()
    b = _batch(cfg, b=1)
    policy.reset()
    calls = []
    original = policy.predict_action_chunk
    policy.predict_action_chunk = lambda obs, generator=None: calls.append(obs["pc"].shape) or original(obs, generator=generator)
    for _ in range(cfg.action_horizon + 1):
        a = policy.select_action({"pc": b["pc"][:, 0], "state": b["state"][:, 0]})
        assert a.shape == (1, cfg.action_layout.size)
    assert len(calls) == 2 and calls[0] == (1, cfg.obs_horizon, 32, 3)


# ---------------------------------------------------------------------------------- bad input
def _tiny():
    cfg = EquiBotConfig.preset("tiny")
    return cfg, EquiBotPolicy(cfg).eval()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda o: o["pc"].__setitem__((0, 0, 0, 0), float("nan")), "NaN or inf"),
        (lambda o: o["state"].__setitem__((0, 0, 0), float("inf")), "NaN or inf"),
        (lambda o: o.__setitem__("pc", o["pc"][:, :, :0]), "empty"),
        (lambda o: o.__setitem__("pc", torch.ones_like(o["pc"])), "degenerate"),
        (lambda o: o.__setitem__("pc", o["pc"][:, :, :3]), "at least k=4"),
        (lambda o: o.__setitem__("state", o["state"][..., :-1]), "last dimension"),
        (lambda o: o.__setitem__("pc", o["pc"][:, :1]), "obs_horizon"),
        (lambda o: o.pop("state"), "missing 'state'"),
    ],
    ids=["nan_pc", "inf_state", "empty", "degenerate", "fewer_than_k", "state_size", "horizon", "missing_key"],
)
def test_bad_observations_get_clear_errors(mutate, message):
    cfg, policy = _tiny()
    obs = _obs(_batch(cfg))
    mutate(obs)
    with pytest.raises((ValueError, KeyError), match=message):
        policy.predict_action_chunk(obs)


def test_bad_batch_action_shape():
    cfg, policy = _tiny()
    batch = _batch(cfg)
    batch["action"] = batch["action"][:, :3]
    with pytest.raises(ValueError, match="action must have shape"):
        policy.compute_loss(batch)


def test_checkpoint_errors(tmp_path):
    cfg, policy = _tiny()
    policy.save_pretrained(tmp_path / "ok")
    with pytest.raises(CheckpointError, match="does not exist"):
        EquiBotPolicy.from_pretrained(tmp_path / "nothing")
    # truncated weights
    (tmp_path / "trunc").mkdir()
    (tmp_path / "trunc" / "config.json").write_text((tmp_path / "ok" / "config.json").read_text())
    data = (tmp_path / "ok" / "model.safetensors").read_bytes()
    (tmp_path / "trunc" / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        EquiBotPolicy.from_pretrained(tmp_path / "trunc")
    # corrupt config
    (tmp_path / "trunc" / "config.json").write_text('{"format": "equibot-pol')
    with pytest.raises(CheckpointError, match="not valid JSON"):
        EquiBotPolicy.from_pretrained(tmp_path / "trunc")
    # wrong class
    with pytest.raises(CheckpointError, match="not 'dp'"):
        DiffusionPolicy.from_pretrained(tmp_path / "ok")
    # weights that do not match the config's architecture
    meta = json.loads((tmp_path / "ok" / "config.json").read_text())
    meta["config"]["down_dims"] = [8, 16]
    (tmp_path / "arch").mkdir()
    (tmp_path / "arch" / "config.json").write_text(json.dumps(meta))
    (tmp_path / "arch" / "model.safetensors").write_bytes(data)
    with pytest.raises(CheckpointError, match="do not match"):
        EquiBotPolicy.from_pretrained(tmp_path / "arch")


def test_observation_layout_must_match_checkpoint(tmp_path):
    cfg, policy = _tiny()
    policy.save_pretrained(tmp_path / "ok")
    loaded = EquiBotPolicy.from_pretrained(tmp_path / "ok")
    other = Layout([("pos", "point")])
    with pytest.raises(ValueError, match="layout"):
        loaded.predict_action_chunk({"pc": torch.randn(1, 2, 32, 3), "state": torch.randn(1, 2, other.size)})


def test_config_errors():
    with pytest.raises(ValueError, match="unknown EquiBotConfig preset"):
        EquiBotConfig.preset("huge")
    with pytest.raises(ValueError, match="clip_sample"):
        EquiBotConfig.preset("tiny", clip_sample="sometimes")
    with pytest.raises(ValueError, match="divisible"):
        EquiBotConfig.preset("tiny", pred_horizon=7)
    with pytest.raises(ValueError, match="no fields"):
        EquiBotConfig.preset("tiny", hidden=3)


@pytest.mark.parametrize("config_cls,policy_cls", [(EquiBotConfig, EquiBotPolicy), (DiffusionPolicyConfig, DiffusionPolicy)])
@pytest.mark.parametrize("scheduler", ["ddim", "ddpm"])
def test_precomputed_film_gives_the_same_chunk(monkeypatch, config_cls, policy_cls, scheduler):
    cfg = config_cls.preset("tiny", noise_scheduler=scheduler, num_inference_steps=4)
    policy = policy_cls(cfg).double().eval()
    batch = _batch(cfg)
    obs = {k: v.double() for k, v in _obs(batch).items()}
    noise = torch.randn(4, cfg.pred_horizon, cfg.action_layout.size, dtype=torch.float64)
    block = policy.noise_pred_net._blocks()[0]
    # DP: the Linear of cond_encoder = (Mish, Linear), which the batched pass calls directly
    film_layer = block.cond_encoder[1] if hasattr(block, "cond_encoder") else block.cond_encoder_l1
    calls = []
    film_layer.register_forward_hook(lambda *_: calls.append(1))
    fast = policy.predict_action_chunk(obs, initial_noise=noise, generator=torch.Generator().manual_seed(0))
    assert len(calls) == 1  # one batched FiLM pass per chunk
    monkeypatch.setattr(policy_cls, "MAX_PRECOMPUTED_FILM_ROWS", 0)  # FiLM inside every step
    slow = policy.predict_action_chunk(obs, initial_noise=noise, generator=torch.Generator().manual_seed(0))
    assert len(calls) == 1 + 4
    assert torch.allclose(fast, slow, rtol=1e-10, atol=1e-12)


def _loss_and_grads(policy, batch, noise, timesteps):
    loss = policy.compute_loss(batch, noise=noise, timesteps=timesteps)
    params = [p for p in policy.parameters() if p.requires_grad]
    return loss, torch.autograd.grad(loss, params, allow_unused=True)


def _assert_same_loss_and_grads(a, b, rtol, atol):
    assert torch.allclose(a[0], b[0], rtol=rtol, atol=atol)
    for ga, gb in zip(a[1], b[1]):
        if ga is None or gb is None:
            assert ga is None and gb is None  # the reference's unused parameters
            continue
        assert torch.allclose(ga, gb, rtol=rtol, atol=atol)


def test_compile_path_formula_matches_the_hand_written_backward(monkeypatch):
    # Under torch.compile the VN layers trace a plain formula instead of their hand-written
    # backward; run that branch eagerly (float64) and compare loss and every gradient.
    torch.manual_seed(0)
    policy = EquiBotPolicy(EquiBotConfig.preset("tiny")).double()
    batch = {k: v.double() for k, v in _batch(policy.config, b=3).items()}
    noise = torch.randn(3, policy.config.pred_horizon, policy.config.action_layout.size, dtype=torch.float64)
    timesteps = torch.tensor([0, 4, 9])
    reference = _loss_and_grads(policy, batch, noise, timesteps)
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    _assert_same_loss_and_grads(_loss_and_grads(policy, batch, noise, timesteps), reference, 1e-10, 1e-12)


def test_compile_networks_keeps_checkpoint_names():
    policy = EquiBotPolicy(EquiBotConfig.preset("tiny"))
    names = list(policy.state_dict())
    assert policy.compile_networks() is policy  # compiles lazily, at the first call
    assert list(policy.state_dict()) == names


@pytest.mark.skipif(os.environ.get("EQUIBOT_COMPILE_TESTS") != "1",
                    reason="compiles for minutes on CPU; set EQUIBOT_COMPILE_TESTS=1 to run")
@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("clang++") is None,
                    reason="torch.compile on CPU needs a C++ compiler")
def test_compiled_networks_compute_the_same_loss_and_gradients():
    torch.manual_seed(0)
    eager = EquiBotPolicy(EquiBotConfig.preset("tiny"))
    compiled = EquiBotPolicy(EquiBotConfig.preset("tiny"))
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_networks()
    batch = _batch(eager.config, b=3)
    noise = torch.randn(3, eager.config.pred_horizon, eager.config.action_layout.size)
    timesteps = torch.tensor([0, 4, 9])
    _assert_same_loss_and_grads(_loss_and_grads(compiled, batch, noise, timesteps),
                                _loss_and_grads(eager, batch, noise, timesteps), 1e-4, 1e-6)


@pytest.mark.parametrize("config_cls, policy_cls", POLICIES)
def test_bf16_autocast_training_step(config_cls, policy_cls):
    # TrainConfig(mixed_precision="bf16") runs the loss under autocast; every layer must accept it.
    torch.manual_seed(0)
    policy = policy_cls(config_cls.preset("tiny"))
    batch = _batch(policy.config, b=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = policy.compute_loss(batch)
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert torch.isfinite(loss) and grads and all(torch.isfinite(g).all() for g in grads)


def test_under_autocast_the_training_forward_keeps_the_encoder_in_float32():
    # mixed precision reaches only the noise-prediction network (EquivAct: its heads); the encoder
    # computes in training what it computes at inference, where it never runs under autocast
    from equibot.tasks import METHODS, build_policy, get_task

    task = get_task("pusht")
    for method in ("equibot", "dp", "equivact"):
        torch.manual_seed(0)
        policy = build_policy(task, METHODS[method], **({"down_dims": (16, 32)} if method != "equivact" else {}))
        batch = _batch(policy.config, b=2, n=policy.config.num_points)
        outputs = []
        policy.encoder.register_forward_hook(lambda m, args, out: outputs.append(out))
        policy.compute_loss(batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            policy.compute_loss(batch)
        plain, mixed = outputs
        pairs = plain.items() if isinstance(plain, dict) else [("out", plain)]
        for key, value in pairs:
            other = mixed[key] if isinstance(mixed, dict) else mixed
            if torch.is_tensor(value) and value.is_floating_point():
                assert other.dtype == value.dtype and torch.equal(other, value), (method, key)


# ------------------------------------------------------------------------- clip radius from data
def test_clip_radius_from_data_reaches_the_sampler_and_survives_a_checkpoint(tmp_path, monkeypatch):
    import equibot.policies.base as base

    cfg = EquiBotConfig.preset("tiny", action_scale_stat="mean", clip_sample_range_from_data=True, clip_sample_range=2.0)
    policy = EquiBotPolicy(cfg).eval()
    rng = np.random.default_rng(0)
    action = rng.normal(size=(40, cfg.action_layout.size))
    policy.set_normalization_from_data(rng.normal(size=(40, 32, 3)), rng.normal(size=(40, cfg.state_layout.size)), action)
    ratio = policy.max_action_norm
    assert ratio > 1.5  # largest / mean norm of Gaussian 3-vectors
    assert policy.clip_limit() == pytest.approx(2.0 * ratio)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt").eval()
    assert loaded.clip_limit() == pytest.approx(2.0 * ratio)
    seen = []
    original = base.sample_chunk
    monkeypatch.setattr(base, "sample_chunk", lambda *a, **k: seen.append(a[6]) or original(*a, **k))
    loaded.predict_action_chunk(_obs(_batch(cfg)), generator=torch.Generator().manual_seed(0))
    assert seen == [pytest.approx(2.0 * ratio)]
    # without the option the config's range is the limit, whatever the data
    plain = EquiBotPolicy(cfg.replace(clip_sample_range_from_data=False))
    plain.set_normalization_from_data(rng.normal(size=(40, 32, 3)), rng.normal(size=(40, cfg.state_layout.size)), action)
    assert plain.clip_limit() == 2.0 and "max_action_norm" not in plain.normalization_dict()
    # statistics that lack the radius are refused, not silently clipped at 1
    stats = plain.normalization_dict()
    with pytest.raises(ValueError, match="max_action_norm.*refit"):
        EquiBotPolicy(cfg).set_normalization(stats)
