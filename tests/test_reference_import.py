"""Importing checkpoints saved by the authors' reference code (``equibot.reference_import``).

Synthetic reference checkpoints are built two ways: at full size from the key lists of real ones
(``tests/data/reference/reference-checkpoint-keys-*.tsv``: every key, shape and dtype), and small,
from the state dict of a small freshly initialised model (our modules carry the reference's names).
The function checks re-state the reference's forward pass (``EquiBotPolicy.forward`` /
``EquiBotAgent.update`` / ``DPPolicy.forward`` of yjy0625/equibot) from the raw observation, in
the reference's channel order, and compare it with the imported policy;
``tests/test_reference_fixtures.py`` checks against the authors' code itself.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from equibot.nn.pointnet import PointNetEncoder
from equibot.nn.sim3_encoder import SIM3Encoder
from equibot.nn.unet1d import ConditionalUnet1D
from equibot.nn.vec_unet1d import VecConditionalUnet1D
from equibot.policies import DiffusionPolicy, DiffusionPolicyConfig, EquiBotConfig, EquiBotPolicy, load_policy
from equibot.layouts import eef_state_layout, eef_velocity_action_layout
from equibot.reference_import import (
    cond_channel_permutation,
    convert_reference_checkpoint,
    import_reference_checkpoint,
    main_args,
)

REF_DIR = Path(__file__).parent / "data" / "reference"


@pytest.fixture(autouse=True)
def _cpu_settings():
    """One thread (the small models here gain nothing from more, and a shared machine's other
    processes then cannot stall a parallel region), and subnormal floats flushed to zero (randomly
    initialised deep VN nets can produce them; they are very slow on CPU and far below every
    tolerance used here)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    flushed = torch.set_flush_denormal(True)
    yield
    torch.set_num_threads(threads)
    if flushed:
        torch.set_flush_denormal(False)
E, HO = 2, 2
V_MAX, GRIP_MAX, PC_SCALE = 0.5, 0.8, 0.37  # gripper max != 1 so that its normaliser is not the identity
COND_L1 = re.compile(r"noise_pred_net\..*cond_encoder_l1\.lin\.weight$")


# ------------------------------------------------------------------------------------------------
# Building synthetic reference checkpoints
# ------------------------------------------------------------------------------------------------


def read_tsv(name: str) -> dict[str, list[tuple[str, tuple[int, ...]]]]:
    out: dict[str, list] = {}
    for line in (REF_DIR / name).read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        top, key, shape, dtype = line.split("\t")
        assert dtype == "torch.float32"
        out.setdefault(top, []).append((key, tuple(int(s) for s in re.findall(r"\d+", shape))))
    return out


def equibot_stats(e: int = E, omega_max: float = 0.0) -> dict:
    """Stats the way EquiBotAgent._init_normalizers builds them: symmetric groups, tiled over E."""
    per_eef = torch.tensor([GRIP_MAX, V_MAX, V_MAX, V_MAX, omega_max, omega_max, omega_max])
    ac = {"min": torch.zeros(7 * e), "max": per_eef.tile((e,))}
    state = {"min": ac["min"][1:4].clone(), "max": ac["max"][1:4].clone()}
    return {
        "pc_scale": torch.tensor(PC_SCALE),
        "pc_normalizer": state,  # the same object in the reference
        "state_normalizer": state,
        "ac_normalizer": ac,
    }


def dp_stats(e: int = E, seed: int = 0) -> dict:
    """Per-dim min/max as DPAgent._init_normalizers computes them; gravity and ω constant."""
    g = torch.Generator().manual_seed(seed)
    pc_min = -0.5 + 0.1 * torch.rand(3, generator=g)
    st_min = -1 + 0.2 * torch.rand(13 * e, generator=g)
    st_max = st_min + 0.5 + torch.rand(13 * e, generator=g)
    ac_min = -1 + 0.2 * torch.rand(7 * e, generator=g)
    ac_max = ac_min + 0.5 + torch.rand(7 * e, generator=g)
    for i in range(e):
        st_min[13 * i + 9 : 13 * i + 12] = st_max[13 * i + 9 : 13 * i + 12] = torch.tensor([0.0, 0.0, -1.0])
        st_min[13 * i + 12], st_max[13 * i + 12] = 0.0, 1.0
        ac_min[7 * i + 4 : 7 * i + 7] = ac_max[7 * i + 4 : 7 * i + 7] = 0.0
        ac_min[7 * i], ac_max[7 * i] = 0.0, 1.0
    return {
        "pc_normalizer": {"min": pc_min, "max": pc_min + 1.0},
        "state_normalizer": {"min": st_min, "max": st_max},
        "ac_normalizer": {"min": ac_min, "max": ac_max},
    }


def actor_aliases(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The reference actor state_dict: ``encoder.*``, ``noise_pred_net.*`` plus ``nets.*`` / ``*_handle.*``."""
    out = dict(sd)
    for k, v in sd.items():
        out["nets." + k] = v
        head, rest = k.split(".", 1)
        out[f"{head}_handle.{rest}"] = v
    return out


def small_equibot_config(**kw) -> EquiBotConfig:
    return EquiBotConfig.preset(
        "reference", encoder_hidden_dim=8, encoder_latent_dim=8, encoder_layers=2, down_dims=(16, 32), **kw
    )


def small_dp_config(**kw) -> DiffusionPolicyConfig:
    return DiffusionPolicyConfig.preset("reference", encoder_hidden_dim=8, encoder_layers=2, down_dims=(16, 32), **kw)


def small_ckpt(kind: str, seed: int = 0, omega_max: float = 0.0) -> dict:
    torch.manual_seed(seed)
    cls, cfg = (EquiBotPolicy, small_equibot_config()) if kind == "equibot" else (DiffusionPolicy, small_dp_config())
    ema = {k: v.clone() for k, v in cls(cfg).state_dict().items()}
    actor = cls(cfg).state_dict()  # different (non-EMA) weights: must not be used
    stats = equibot_stats(omega_max=omega_max) if kind == "equibot" else dp_stats()
    return {"actor": actor_aliases(actor), "ema_model": ema, **stats}


def tsv_ckpt(kind: str) -> dict:
    keys = read_tsv(f"reference-checkpoint-keys-{kind}.tsv")
    g = torch.Generator().manual_seed(1)
    ema = {k: torch.randn(shape, generator=g) * 0.02 for k, shape in keys["ema_model"]}
    # actor entries with the listed shapes; zero-stride views keep the file small
    actor = {k: torch.zeros(()).expand(shape) for k, shape in keys["actor"]}
    stats = equibot_stats() if kind == "equibot" else dp_stats()
    for top in ("pc_scale", "pc_normalizer", "state_normalizer", "ac_normalizer"):
        listed = {k: s for k, s in keys.get(top, [])}
        if top == "pc_scale":
            assert (top in listed or "-" in listed) == (kind == "equibot")
        elif top in stats:
            assert {k: tuple(v.shape) for k, v in stats[top].items()} == listed
    return {"actor": actor, "ema_model": ema, **stats}


def expected_perm(c: int, e: int, ho: int) -> list[int]:
    """Written out independently: our frame = [latent, (pos, dir1, dir2, gravity) of eef 0, of eef 1, ...];
    the reference frame = [latent, pos of all eefs, dir1 of all, dir2 of all, gravity of all]."""
    frame = list(range(c)) + [c + k * e + i for i in range(e) for k in range(4)]
    return [f * (c + 4 * e) + j for f in range(ho) for j in frame]


def check_weights(policy, ema: dict[str, torch.Tensor], c: int | None) -> int:
    own = policy.state_dict()
    assert set(own) == set(ema), "every EMA tensor is mapped and nothing is left over"
    perm = expected_perm(c, E, HO) if c is not None else None
    permuted = 0
    for k, v in ema.items():
        if perm is not None and COND_L1.match(k):
            torch.testing.assert_close(own[k], v[:, perm], rtol=0, atol=0)
            permuted += 1
        else:
            torch.testing.assert_close(own[k], v, rtol=0, atol=0)
    return permuted


# ------------------------------------------------------------------------------------------------
# Full-size checkpoints from the key lists
# ------------------------------------------------------------------------------------------------


def test_permutation_formula():
    assert expected_perm(32, 2, 2)[32:40] == [32, 34, 36, 38, 33, 35, 37, 39]
    perm = cond_channel_permutation(eef_state_layout(2), 2, 32)
    assert perm.tolist() == expected_perm(32, 2, 2)
    assert sorted(perm.tolist()) == list(range(80))
    assert cond_channel_permutation(eef_state_layout(1), 2, 8).tolist() == list(range(24))  # one eef: identity
    assert cond_channel_permutation(eef_state_layout(3), 1, 4).tolist() == expected_perm(4, 3, 1)


def test_full_size_equibot_from_key_list(tmp_path):
    path = tmp_path / "ckpt01999.pth"
    torch.save(tsv_ckpt("equibot"), path)  # freed right away: the comparison reads the file back
    policy, summary = convert_reference_checkpoint(path)
    cfg = policy.config
    assert summary.policy_type == "equibot" and summary.num_eef == 2
    assert summary.num_parameters == 118_190_930
    assert (cfg.encoder_hidden_dim, cfg.encoder_latent_dim, cfg.encoder_layers, cfg.down_dims, cfg.kernel_size) == (32, 32, 4, (256, 512, 1024), 3)
    assert cfg.obs_horizon == 2 and cfg.diffusion_step_embed_dim is None and cfg.cond_predict_scale
    assert (cfg.noise_scheduler, cfg.num_inference_steps, cfg.num_train_timesteps, cfg.clip_sample) == ("ddpm", 100, 100, "per_coordinate")
    assert cfg.state_layout == eef_state_layout(2) and cfg.action_layout == eef_velocity_action_layout(2)
    ema = torch.load(path, map_location="cpu", weights_only=True, mmap=True)["ema_model"]
    assert check_weights(policy, ema, c=32) == 12 == len(summary.permuted)
    assert policy.target_norm == pytest.approx(PC_SCALE, rel=1e-7)


def test_full_size_dp_from_key_list(tmp_path):
    path = tmp_path / "ckpt01999.pth"
    ckpt = tsv_ckpt("dp")
    torch.save(ckpt, path)
    policy, summary = convert_reference_checkpoint(path, policy_type="dp")
    cfg = policy.config
    assert summary.policy_type == "dp" and summary.num_parameters == 40_134_002
    assert (cfg.encoder_hidden_dim, cfg.encoder_layers, cfg.down_dims, cfg.kernel_size, cfg.cond_predict_scale) == (32, 4, (256, 512, 1024), 3, False)
    assert cfg.obs_horizon == 2 and cfg.diffusion_step_embed_dim is None and cfg.clip_sample == "per_coordinate"
    assert check_weights(policy, ckpt["ema_model"], c=None) == 0
    # constant dims (gravity in the state, ω in the action) are reported
    assert any("state dims" in n for n in summary.notes) and any("action dims" in n for n in summary.notes)


# ------------------------------------------------------------------------------------------------
# Small checkpoints: mapping, normalisers, the function
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def equibot_ckpt(tmp_path_factory):
    ckpt = small_ckpt("equibot")
    path = tmp_path_factory.mktemp("ref") / "ckpt_equibot.pth"
    torch.save(ckpt, path)
    return path, ckpt


@pytest.fixture(scope="module")
def dp_ckpt(tmp_path_factory):
    ckpt = small_ckpt("dp")
    path = tmp_path_factory.mktemp("ref") / "ckpt_dp.pth"
    torch.save(ckpt, path)
    return path, ckpt


def test_small_equibot_mapping_and_normalisers(equibot_ckpt):
    path, ckpt = equibot_ckpt
    policy, summary = convert_reference_checkpoint(path)
    assert summary.policy_type == "equibot" and policy.config.encoder_hidden_dim == 8 and policy.config.down_dims == (16, 32)
    assert check_weights(policy, ckpt["ema_model"], c=8) == 8  # residual blocks of 2 levels: 4 down, 2 mid, 2 up
    # normalisers: target_norm = pc_scale; state identity (positions cancel, dirs raw, gripper raw)
    assert policy.target_norm == pytest.approx(PC_SCALE, rel=1e-7)
    np.testing.assert_array_equal(policy.state_normalizer.offset, 0)
    np.testing.assert_array_equal(policy.state_normalizer.scale, 1)
    a = policy.action_normalizer
    np.testing.assert_array_equal(a.offset, 0)
    for i in range(E):
        assert a.scale[7 * i] == pytest.approx(GRIP_MAX + 1e-12, rel=1e-7)  # gripper: max - min + 1e-12
        np.testing.assert_array_equal(a.scale[7 * i + 1 : 7 * i + 4], 1)  # linear velocity: cancels in canonicalisation
        np.testing.assert_allclose(a.scale[7 * i + 4 : 7 * i + 7], 1e-12, rtol=1e-6)  # ω max = 0: 0 + 1e-12
    assert any("angular-velocity max is 0" in n for n in summary.notes)


def test_small_dp_mapping_and_normalisers(dp_ckpt):
    path, ckpt = dp_ckpt
    policy, summary = convert_reference_checkpoint(path)
    assert summary.policy_type == "dp"
    check_weights(policy, ckpt["ema_model"], c=None)
    for ours, key in (("pc", "pc_normalizer"), ("state", "state_normalizer"), ("action", "ac_normalizer")):
        n = getattr(policy, f"{ours}_normalizer")
        lo, hi = ckpt[key]["min"], ckpt[key]["max"]
        np.testing.assert_array_equal(n.offset, lo.double().numpy())
        np.testing.assert_array_equal(n.scale, (hi - lo + 1e-12).double().numpy())  # float32, as the reference computes it


# ---- the reference's forward pass, re-stated ---------------------------------------------------


def ref_normalize(x, stats):
    return (x - stats["min"]) / (stats["max"] - stats["min"] + 1e-12)


def ref_unnormalize(x, stats):
    return x * (stats["max"] - stats["min"]) + stats["min"]


def sub_state(sd: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}


class RefEquiBot:
    """EquiBotPolicy.forward / EquiBotAgent.update of the reference, for dof 7, ac_mode "rel"."""

    def __init__(self, ckpt: dict, cfg: EquiBotConfig, dtype=torch.float32):
        ema = {k: v.to(dtype) for k, v in ckpt["ema_model"].items()}
        self.c = cfg.encoder_latent_dim
        self.encoder = SIM3Encoder(cfg.encoder_hidden_dim, self.c, cfg.encoder_layers, cfg.knn).to(dtype)
        self.encoder.load_state_dict(sub_state(ema, "encoder."))
        obs_dim = self.c + E * (13 // 3)
        self.unet = VecConditionalUnet1D(
            input_dim=2 * E, cond_dim=obs_dim * HO, scalar_input_dim=E, scalar_cond_dim=E * HO,
            diffusion_step_embed_dim=obs_dim * HO, down_dims=cfg.down_dims, cond_predict_scale=True,
        ).to(dtype)
        self.unet.load_state_dict(sub_state(ema, "noise_pred_net."))  # NOT permuted
        # the statistics stay float32 tensors, as in the reference (denominators computed in float32)
        self.state_norm = ckpt["state_normalizer"]
        self.pc_norm = self.state_norm  # load_snapshot: pc_normalizer = state_normalizer
        self.ac_norm = ckpt["ac_normalizer"]
        self.pc_scale = ckpt["pc_scale"].to(dtype)

    def cond(self, pc, state):
        B = pc.shape[0]
        pc = ref_normalize(pc, self.pc_norm)
        feat = self.encoder(pc.reshape(B * HO, -1, 3), self.pc_scale)
        center = feat["center"].reshape(B, HO, 1, 3)[:, [-1]].repeat(1, HO, 1, 1)
        scale = feat["scale"].reshape(B, HO, 1, 1)[:, [-1]].repeat(1, HO, 1, 1)
        s = state.view(B, HO, E, -1)
        z_pos = (ref_normalize(s[..., :3], self.state_norm) - center) / scale
        z_dir = torch.cat([s[..., 3:6], s[..., 6:9], s[..., 9:12]], dim=2)
        z = torch.cat([feat["so3"].reshape(B, HO, -1, 3), z_pos, z_dir], dim=-2)
        return z.reshape(B, -1, 3), s[..., 12].reshape(B, -1), center[:, 0, 0], scale[:, 0, 0, 0]

    def canonical_action(self, action, scale):
        B, Hp = action.shape[:2]
        a = ref_normalize(action, self.ac_norm).reshape(B, Hp, E, 7)
        a = torch.cat([a[..., :1], a[..., 1:4] / scale[:, None, None, None], a[..., 4:]], dim=-1)
        return a.reshape(B, Hp, 7 * E)

    @staticmethod
    def split(x):  # flat [B, Hp, 7E] -> (vectors [B, Hp, 2E, 3], gripper [B, Hp, E])
        B, Hp = x.shape[:2]
        x = x.reshape(B, Hp, E, 7)
        return x[..., 1:].reshape(B, Hp, 2 * E, 3), x[..., 0]

    @staticmethod
    def join(vec, grip):  # _convert_action_to_scalar
        B, Hp = vec.shape[:2]
        return torch.cat([grip[..., None], vec.reshape(B, Hp, E, 6)], dim=-1).reshape(B, Hp, 7 * E)

    def eps(self, x, t, cond, scalar_cond):
        vec, grip = self.split(x)
        ev, eg = self.unet(vec, t, grip, cond, scalar_cond)
        return self.join(ev, eg)

    def sample(self, pc, state, scheduler, steps, gen, **step_kw):
        """The reference's inference loop (scheduler.step per part) + the agent's unnormalize."""
        B = pc.shape[0]
        cond, scalar_cond, _, scale = self.cond(pc, state)
        vec = torch.randn((B, 16, 2 * E, 3), generator=gen, dtype=pc.dtype)
        grip = torch.randn((B, 16, E), generator=gen, dtype=pc.dtype)
        scheduler.set_timesteps(steps)
        for k in scheduler.timesteps:
            ev, eg = self.unet(vec, k, grip, cond, scalar_cond)
            vec = scheduler.step(ev, k, vec, generator=gen, **step_kw).prev_sample
            grip = scheduler.step(eg, k, grip, generator=gen, **step_kw).prev_sample
        a = self.join(vec, grip).reshape(B, 16, E, 7)
        a[..., 1:4] = a[..., 1:4] * scale[:, None, None, None]
        return ref_unnormalize(a.reshape(B, 16, 7 * E), self.ac_norm)


def random_obs(B=2, N=40, seed=0, dtype=torch.float32, grip_flat=False):
    g = torch.Generator().manual_seed(seed)
    pc = 0.3 + 0.15 * torch.randn(B, HO, N, 3, generator=g, dtype=torch.float64)
    state = torch.zeros(B, HO, E, 13, dtype=torch.float64)
    q, _ = torch.linalg.qr(torch.randn(B, HO, E, 3, 3, generator=g, dtype=torch.float64))
    state[..., :3] = 0.3 + 0.2 * torch.randn(B, HO, E, 3, generator=g, dtype=torch.float64)
    state[..., 3:6], state[..., 6:9] = q[..., :, 0], q[..., :, 2]
    state[..., 9:12] = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    state[..., 12] = (torch.rand(B, HO, E, generator=g) > 0.5).double()
    action = torch.zeros(B, 16, E, 7, dtype=torch.float64)
    action[..., 0] = (torch.rand(B, 16, E, generator=g) > 0.5).double()
    action[..., 1:4] = V_MAX * (2 * torch.rand(B, 16, E, 3, generator=g, dtype=torch.float64) - 1)
    return pc.to(dtype), state.reshape(B, HO, 13 * E).to(dtype), action.reshape(B, 16, 7 * E).to(dtype)


def ref_scheduler(cls, dtype):
    """A scheduler as the reference configures it (clip_sample=True). Its cumulative alphas are
    cast to ``dtype`` (same float32 values as ours) so that the comparison measures the algorithm,
    not diffusers' float32 coefficient arithmetic."""
    s = cls(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")
    s.alphas_cumprod = s.alphas_cumprod.to(dtype)
    s.one = torch.tensor(1.0, dtype=dtype)
    if hasattr(s, "final_alpha_cumprod"):
        s.final_alpha_cumprod = s.final_alpha_cumprod.to(dtype)
    return s


def f64_schedule(policy):
    """Give the policy's scheduler the same float64 schedule as :func:`ref_scheduler`."""
    policy.noise_scheduler.alphas_cumprod = policy.noise_scheduler.alphas_cumprod.double()
    policy.noise_scheduler.one = torch.tensor(1.0, dtype=torch.float64)
    if hasattr(policy.noise_scheduler, "final_alpha_cumprod"):
        policy.noise_scheduler.final_alpha_cumprod = policy.noise_scheduler.final_alpha_cumprod.double()
    return policy


def replay_step_noise(seed, B, steps_t, dtype):
    """The draws of RefEquiBot.sample's generator, assembled into our layout: x_T and per-step noise."""
    gen = torch.Generator().manual_seed(seed)
    vec = torch.randn((B, 16, 2 * E, 3), generator=gen, dtype=dtype)
    grip = torch.randn((B, 16, E), generator=gen, dtype=dtype)
    x_T = RefEquiBot.join(vec, grip)
    noise = []
    for t in steps_t:
        if int(t) > 0:  # diffusers' DDPM draws variance noise only for t > 0, vectors first, then gripper
            nv = torch.randn((B, 16, 2 * E, 3), generator=gen, dtype=dtype)
            ng = torch.randn((B, 16, E), generator=gen, dtype=dtype)
            noise.append(RefEquiBot.join(nv, ng))
        else:
            noise.append(torch.zeros_like(x_T))
    return x_T, (torch.stack(noise) if noise else None)


def test_equibot_conditioning_canonical_action_and_eps_match_reference(equibot_ckpt):
    path, ckpt = equibot_ckpt
    policy, _ = convert_reference_checkpoint(path)
    ref = RefEquiBot(ckpt, policy.config)
    pc, state, action = random_obs()
    with torch.no_grad():
        cond_ref, scalar_ref, center_ref, scale_ref = ref.cond(pc, state)
        ctx = policy._encode(pc, state)
        perm = expected_perm(8, E, HO)
        assert cond_ref.shape == (2, HO * (8 + 4 * E), 3)
        torch.testing.assert_close(ctx["cond"], cond_ref[:, perm], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(ctx["scalar_cond"], scalar_ref, rtol=0, atol=0)  # raw gripper states
        d = V_MAX + 1e-12  # our centre/scale are in world units, the reference's in units of v_max
        torch.testing.assert_close(ctx["center"], center_ref * d, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(ctx["scale"], scale_ref * d, rtol=1e-6, atol=1e-7)
        # canonical action (training target)
        x0_ref = ref.canonical_action(action, scale_ref)
        torch.testing.assert_close(policy.to_canonical(action, ctx), x0_ref, rtol=1e-5, atol=1e-5)
        # one noise-net call on the same canonical input: reference-ordered cond + unpermuted weights
        # vs our cond + permuted weights
        g = torch.Generator().manual_seed(3)
        x_t = torch.randn(x0_ref.shape, generator=g)
        for t in (0, 37, 99):
            eps_ref = ref.eps(x_t, torch.tensor(t), cond_ref, scalar_ref)
            eps = policy._predict_noise(x_t, torch.tensor(t), ctx)
            torch.testing.assert_close(eps, eps_ref, rtol=1e-4, atol=1e-5)
        # the permutation matters: without it the outputs differ
        wrong = policy._predict_noise(x_t, torch.tensor(37), {**ctx, "cond": cond_ref})
        assert (wrong - ref.eps(x_t, torch.tensor(37), cond_ref, scalar_ref)).abs().max() > 1e-3


def test_equibot_ddpm_chunk_matches_reference_sampler(equibot_ckpt):
    """The whole reference inference (DDPM-100, diffusers clip_sample=True) vs predict_action_chunk,
    same observation, same initial and per-step noise; float64 so that the comparison is tight."""
    path, ckpt = equibot_ckpt
    policy, _ = convert_reference_checkpoint(path)
    policy = f64_schedule(policy.double())
    ref = RefEquiBot(ckpt, policy.config, dtype=torch.float64)
    pc, state, _ = random_obs(dtype=torch.float64, seed=5)
    sched = ref_scheduler(DDPMScheduler, torch.float64)
    with torch.no_grad():
        a_ref = ref.sample(pc, state, sched, 100, torch.Generator().manual_seed(11))
        sched.set_timesteps(100)
        x_T, step_noise = replay_step_noise(11, 2, sched.timesteps, torch.float64)
        a = policy.predict_action_chunk({"pc": pc, "state": state}, initial_noise=x_T, step_noise=step_noise)
    torch.testing.assert_close(a, a_ref, rtol=1e-7, atol=1e-8)
    assert a[..., 1:4].abs().max() > 1e-3  # a non-trivial chunk
    torch.testing.assert_close(a[..., 4:7], torch.zeros_like(a[..., 4:7]), rtol=0, atol=1e-11)  # ω max 0 -> ω = 0


def test_equibot_ddim_override(equibot_ckpt):
    """DDIM-8 by override, against diffusers' DDIM as the reference configures it (``clip_sample=True``,
    ``use_clipped_model_output=False``: x̂₀ clipped, the direction term keeps the network's ε)."""
    path, ckpt = equibot_ckpt
    policy, summary = convert_reference_checkpoint(path, noise_scheduler="ddim", num_inference_steps=8)
    assert (summary.config["noise_scheduler"], summary.config["num_inference_steps"]) == ("ddim", 8)
    policy = f64_schedule(policy.double())
    ref = RefEquiBot(ckpt, policy.config, dtype=torch.float64)
    pc, state, _ = random_obs(dtype=torch.float64, seed=6)
    sched = ref_scheduler(DDIMScheduler, torch.float64)
    with torch.no_grad():
        a_ref = ref.sample(pc, state, sched, 8, torch.Generator().manual_seed(12))
        x_T, _ = replay_step_noise(12, 2, [], torch.float64)
        a = policy.predict_action_chunk({"pc": pc, "state": state}, initial_noise=x_T)
    torch.testing.assert_close(a, a_ref, rtol=1e-7, atol=1e-8)


class RefDP:
    """DPPolicy.forward of the reference (pc mode) + the agent's unnormalize."""

    def __init__(self, ckpt: dict, cfg: DiffusionPolicyConfig, dtype=torch.float32):
        ema = {k: v.to(dtype) for k, v in ckpt["ema_model"].items()}
        h = cfg.encoder_hidden_dim
        self.encoder = PointNetEncoder(3, h, h, cfg.encoder_layers).to(dtype)
        self.encoder.load_state_dict(sub_state(ema, "encoder."))
        obs_dim = h + E * 13
        self.unet = ConditionalUnet1D(
            input_dim=7 * E, global_cond_dim=obs_dim * HO, diffusion_step_embed_dim=obs_dim * HO, down_dims=cfg.down_dims
        ).to(dtype)
        self.unet.load_state_dict(sub_state(ema, "noise_pred_net."))
        self.norms = {k: ckpt[k] for k in ("pc_normalizer", "state_normalizer", "ac_normalizer")}  # float32, as saved

    def cond(self, pc, state):
        B = pc.shape[0]
        pc = ref_normalize(pc, self.norms["pc_normalizer"])
        state = ref_normalize(state, self.norms["state_normalizer"])
        z = self.encoder(pc.reshape(B * HO, *pc.shape[-2:])).reshape(B, HO, -1)
        return torch.cat([z, state], dim=-1).reshape(B, -1)

    def sample(self, pc, state, scheduler, gen):
        B = pc.shape[0]
        cond = self.cond(pc, state)
        x = torch.randn((B, 16, 7 * E), generator=gen, dtype=pc.dtype)
        scheduler.set_timesteps(100)
        for k in scheduler.timesteps:
            x = scheduler.step(self.unet(x, k, cond), k, x, generator=gen).prev_sample
        return ref_unnormalize(x, self.norms["ac_normalizer"])


def test_dp_function_matches_reference(dp_ckpt):
    path, ckpt = dp_ckpt
    policy, _ = convert_reference_checkpoint(path)
    ref = RefDP(ckpt, policy.config)
    stats = ckpt["state_normalizer"]
    pc, state, action = random_obs(seed=2)
    lo, hi = stats["min"], stats["max"]
    const = hi == lo
    state = torch.where(const, lo, lo + (hi - lo) * torch.rand(state.shape, generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        ctx = policy._encode(pc, state)
        cond_ref = ref.cond(pc, state)
        torch.testing.assert_close(ctx["global_cond"], cond_ref, rtol=1e-6, atol=1e-6)
        x_t = torch.randn(2, 16, 7 * E, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(policy._predict_noise(x_t, torch.tensor(50), ctx), ref.unet(x_t, 50, cond_ref), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(policy.to_canonical(action, ctx), ref_normalize(action, ckpt["ac_normalizer"]))
        # full DDPM-100 with the reference's clip_sample=True, float64
        policy, ref = f64_schedule(policy.double()), RefDP(ckpt, policy.config, dtype=torch.float64)
        pc, state = pc.double(), state.double()
        sched = ref_scheduler(DDPMScheduler, torch.float64)
        a_ref = ref.sample(pc, state, sched, torch.Generator().manual_seed(13))
        gen = torch.Generator().manual_seed(13)
        x_T = torch.randn((2, 16, 7 * E), generator=gen, dtype=torch.float64)
        sched.set_timesteps(100)
        noise = torch.stack([torch.randn(x_T.shape, generator=gen, dtype=torch.float64) if int(t) > 0 else torch.zeros_like(x_T)
                             for t in sched.timesteps])
        a = policy.predict_action_chunk({"pc": pc, "state": state}, initial_noise=x_T, step_noise=noise)
    torch.testing.assert_close(a, a_ref, rtol=1e-7, atol=1e-8)


# ------------------------------------------------------------------------------------------------
# Writing, loading back, the CLI helper
# ------------------------------------------------------------------------------------------------


def test_import_writes_a_loadable_checkpoint(equibot_ckpt, dp_ckpt, tmp_path, capsys):
    for (path, _), kind in ((equibot_ckpt, "equibot"), (dp_ckpt, "dp")):
        out = import_reference_checkpoint(path, tmp_path / kind)
        assert out == tmp_path / kind
        assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors"]
        loaded = load_policy(out)
        assert loaded.policy_type == kind and loaded.config.clip_sample == "per_coordinate"
        direct, _ = convert_reference_checkpoint(path)
        pc, state, _ = random_obs(seed=9)
        if kind == "dp":  # stay on the training value of the constant dims
            st = torch.load(path, weights_only=True)["state_normalizer"]
            state = torch.where(st["max"] == st["min"], st["min"], state)
        noise = torch.randn(2, 16, 14, generator=torch.Generator().manual_seed(0))
        loaded.config.num_inference_steps = direct.config.num_inference_steps = 4
        a1 = loaded.predict_action_chunk({"pc": pc, "state": state}, initial_noise=noise, generator=torch.Generator().manual_seed(1))
        a2 = direct.predict_action_chunk({"pc": pc, "state": state}, initial_noise=noise, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    assert main_args(equibot_ckpt[0], tmp_path / "cli", None) == 0
    printed = capsys.readouterr().out
    assert "imported reference equibot checkpoint" in printed and "8 with permuted conditioning columns" in printed


@pytest.mark.parametrize("kind", ["equibot", "dp"])
def test_single_end_effector(kind, tmp_path):
    """E = 1: unprefixed layouts, identity permutation, normalisers of 7 / 13 dims."""
    torch.manual_seed(7)
    common = dict(state_layout=eef_state_layout(1), action_layout=eef_velocity_action_layout(1), obs_horizon=1)
    if kind == "equibot":
        cfg = small_equibot_config(**common)
        ema = EquiBotPolicy(cfg).state_dict()
        stats = equibot_stats(e=1, omega_max=0.8)
    else:
        cfg = small_dp_config(**common)
        ema = DiffusionPolicy(cfg).state_dict()
        stats = dp_stats(e=1)
    torch.save({"ema_model": ema, **stats}, tmp_path / "one.pth")
    policy, summary = convert_reference_checkpoint(tmp_path / "one.pth")
    assert summary.num_eef == 1 and policy.config.obs_horizon == 1
    assert policy.config.state_layout == eef_state_layout(1)
    own = policy.state_dict()
    assert set(own) == set(ema) and all(torch.equal(own[k], v) for k, v in ema.items())
    if kind == "equibot":
        np.testing.assert_allclose(policy.action_normalizer.scale, [GRIP_MAX, 1, 1, 1, 0.8, 0.8, 0.8], rtol=1e-7)


def test_old_key_names_and_handles_are_fixed_as_the_reference_does(tmp_path):
    ckpt = small_ckpt("equibot", seed=4)
    ema = ckpt["ema_model"]
    ckpt["ema_model"] = {k.replace("encoder.", "encoder.encoder.", 1) if k.startswith("encoder.") else k: v for k, v in ema.items()}
    ckpt["ema_model"]["noise_pred_net_handle.final_conv.1.conv.weight"] = torch.zeros(1)
    torch.save(ckpt, tmp_path / "old.pth")
    policy, _ = convert_reference_checkpoint(tmp_path / "old.pth")
    check_weights(policy, ema, c=8)


# ------------------------------------------------------------------------------------------------
# Errors
# ------------------------------------------------------------------------------------------------


class NotATensor:
    pass


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_not_a_reference_checkpoint_gives_clear_errors(tmp_path, equibot_ckpt):
    missing = tmp_path / "nope.pth"
    with pytest.raises(ValueError, match=r"nope\.pth does not exist"):
        import_reference_checkpoint(missing, tmp_path / "out")
    text = tmp_path / "notes.txt"
    text.write_text("hello, not a checkpoint\n")
    with pytest.raises(ValueError, match=r"notes\.txt is not a readable torch checkpoint"):
        import_reference_checkpoint(text, tmp_path / "out")
    pickled = tmp_path / "object.pth"
    torch.save({"ema_model": {}, "obj": NotATensor()}, pickled)
    with pytest.raises(ValueError, match=r"object\.pth could not be loaded with weights_only=True"):
        import_reference_checkpoint(pickled, tmp_path / "out")
    legacy = tmp_path / "legacy.pkl"
    legacy.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ValueError, match=r"legacy\.pkl"):
        import_reference_checkpoint(legacy, tmp_path / "out")
    tensor = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(ValueError, match=r"tensor\.pth holds a Tensor"):
        import_reference_checkpoint(tensor, tmp_path / "out")
    ours = tmp_path / "ours.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "step": torch.tensor(3)}, ours)
    with pytest.raises(ValueError, match=r"ours\.pth has no 'ema_model' entry"):
        import_reference_checkpoint(ours, tmp_path / "out")
    with pytest.raises(ValueError, match="is a directory"):
        import_reference_checkpoint(tmp_path, tmp_path / "out")
    assert not (tmp_path / "out").exists()

    path, ckpt = equibot_ckpt
    for drop in ("ac_normalizer", "state_normalizer", "pc_scale"):
        broken = tmp_path / f"no_{drop}.pth"
        torch.save({k: v for k, v in ckpt.items() if k != drop}, broken)
        with pytest.raises(ValueError, match=rf"no_{drop}\.pth has no '{drop}' entry"):
            import_reference_checkpoint(broken, tmp_path / "out")
    with pytest.raises(ValueError, match="weights are those of a 'equibot' policy"):
        import_reference_checkpoint(path, tmp_path / "out", policy_type="dp")
    with pytest.raises(ValueError, match="policy_type must be one of"):
        import_reference_checkpoint(path, tmp_path / "out", policy_type="diffusion")
    with pytest.raises(ValueError, match="contradicts the checkpoint's weights"):
        import_reference_checkpoint(path, tmp_path / "out", encoder_hidden_dim=64)
    # statistics that the reference itself never produces and that cannot be expressed exactly
    bad = dict(ckpt, state_normalizer={"min": torch.zeros(3), "max": torch.full((3,), 2 * V_MAX)})
    torch.save(bad, tmp_path / "bad_stats.pth")
    with pytest.raises(ValueError, match="linear-velocity normaliser"):
        import_reference_checkpoint(tmp_path / "bad_stats.pth", tmp_path / "out")
    # weights that do not fit the inferred architecture
    bad = dict(ckpt, ema_model={**ckpt["ema_model"], "noise_pred_net.extra.weight": torch.zeros(2)})
    torch.save(bad, tmp_path / "extra.pth")
    with pytest.raises(ValueError, match=r"extra\.pth: the EMA weights do not fit .*unexpected 1 tensors"):
        import_reference_checkpoint(tmp_path / "extra.pth", tmp_path / "out")
    assert not (tmp_path / "out").exists()
