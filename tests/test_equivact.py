"""EquivAct and EquivAct + diffusion head: the layout rule for end-effectors, SIM(3) equivariance
(float64, with controls that must fail), training through the Trainer, checkpoints and a rollout."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import rel_err
from equibot import SIM3
from equibot.data.store import EpisodeStore
from equibot.data.windows import WindowDataset
from equibot.envs.pusht import PushTEnv
from equibot.evaluation.rollout import evaluate
from equibot.geometry import Layout
from equibot.layouts import eef_state_layout, eef_velocity_action_layout
from equibot.nn.sim3_encoder import SIM3Encoder
from equibot.policies import load_policy
from equibot.policies.equivact import (
    EquivActConfig,
    EquivActDiffusionConfig,
    EquivActDiffusionPolicy,
    EquivActPolicy,
    PerPointSIM3Encoder,
    end_effector_arms,
)
from equibot.tasks import METHODS, build_policy, get_task
from equibot.training import TrainConfig, Trainer
from test_policy_equivariance import _transformed_prediction



@pytest.fixture(autouse=True)
def _one_thread():
    """These models are tiny: one thread is as fast as two alone and much faster on a shared machine."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


STATE = eef_state_layout(2)
ACTION = eef_velocity_action_layout(2)
# one arm whose action is an absolute point target (as Push T) plus a scalar and a direction
POINT_STATE = Layout([("agent_pos", "point"), ("goal_pos", "point"), ("goal_axis", "direction"), ("grip", "scalar")])
POINT_ACTION = Layout([("target_pos", "point"), ("turn", "direction"), ("grip_cmd", "scalar")])


# ------------------------------------------------------------------------------ the layout rule
def test_end_effectors_follow_from_the_task_layouts():
    arms = end_effector_arms(STATE, ACTION)
    assert [(a.prefix, a.eef_field, a.action_vectors) for a in arms] == [
        ("robot0/", "robot0/eef_pos", (0, 1)), ("robot1/", "robot1/eef_pos", (2, 3))]
    pusht = get_task("pusht")
    (arm,) = end_effector_arms(pusht.state_layout, pusht.action_layout)
    assert arm.eef_field == "agent_pos" and arm.action_vectors == (0,)  # the first point field, not the goal
    (arm,) = end_effector_arms(eef_state_layout(1), eef_velocity_action_layout(1))
    assert arm.eef_field == "eef_pos" and arm.action_vectors == (0, 1)
    (arm,) = end_effector_arms(POINT_STATE, POINT_ACTION, eef_fields=("goal_pos",))
    assert arm.eef_field == "goal_pos"


def test_layouts_that_do_not_fit_the_rule_are_explained():
    no_point = Layout([("axis", "direction"), ("grip", "scalar")])
    with pytest.raises(ValueError, match="no point field with that prefix.*eef_fields"):
        end_effector_arms(no_point, POINT_ACTION)
    with pytest.raises(ValueError, match="2 arms"):
        end_effector_arms(STATE, ACTION, eef_fields=("robot0/eef_pos",))
    with pytest.raises(ValueError, match="must be a state point field"):
        end_effector_arms(POINT_STATE, POINT_ACTION, eef_fields=("goal_axis",))
    with pytest.raises(ValueError, match="not a field of the state"):
        end_effector_arms(POINT_STATE, POINT_ACTION, eef_fields=("hand",))
    with pytest.raises(ValueError, match="must be 1"):  # the config refuses horizons EquivAct does not have
        EquivActConfig.preset("tiny", state_layout=STATE, action_layout=ACTION, pred_horizon=16)
    with pytest.raises(ValueError, match="no point field"):  # and layouts, when it is built
        EquivActConfig.preset("tiny", state_layout=no_point, action_layout=POINT_ACTION)


@pytest.mark.parametrize("task_name, eefs", [("pusht", ["agent_pos"]), ("can", ["eef_pos"]),
                                             ("close", ["robot0/eef_pos", "robot1/eef_pos"])])
def test_every_equivact_method_builds_for_each_layout_family(task_name, eefs):
    task = get_task(task_name)
    for name in ("equivact", "equivact_diffusion", "equivact_diffusion_h16"):
        policy = build_policy(task, METHODS[name])
        cfg = policy.config
        assert cfg.down_dims == () and cfg.noise_scheduler == "ddim"  # the task's EquiBot settings apply
        assert [a.eef_field for a in policy.arms] == eefs
        assert type(cfg).from_dict(cfg.to_dict()) == cfg
    assert build_policy(get_task("pusht"), METHODS["equivact"]).config.encoder_layers == 2
    h16 = build_policy(get_task("pusht"), METHODS["equivact_diffusion_h16"]).config
    assert (h16.obs_horizon, h16.pred_horizon, h16.action_horizon) == (2, 16, 8)


def test_per_point_encoder_matches_the_sim3_encoder():
    torch.manual_seed(0)
    enc = PerPointSIM3Encoder(8, 8, 2, 4).double()
    ref = SIM3Encoder(8, 8, 2, 4).double()
    ref.load_state_dict(enc.state_dict())
    pc = torch.randn(2, 30, 3, dtype=torch.float64) * 0.3 + 1.0
    out, want = enc(pc, 0.7, per_point=True), ref(pc, 0.7)
    for key in ("so3", "center", "scale"):
        assert torch.allclose(out[key], want[key], atol=1e-12), key
    assert out["per_point"].shape == (2, 8, 3, 30)
    assert torch.allclose(out["per_point"].mean(-1), want["so3"], atol=1e-12)


# ------------------------------------------------------------------------------ equivariance
def _equivact(state=STATE, action=ACTION, **kw):
    cfg = EquivActConfig.preset("tiny", state_layout=state, action_layout=action, **kw)
    torch.manual_seed(0)
    policy = EquivActPolicy(cfg).double().eval()
    rng = np.random.default_rng(0)  # non-trivial normalisation statistics
    policy.set_normalization_from_data(rng.normal(size=(20, 48, 3)), rng.normal(size=(20, state.size)), rng.normal(size=(20, action.size)))
    return policy


def _obs(cfg, b=3, n=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    pc = torch.randn(b, cfg.obs_horizon, n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 0.3, 0.1], dtype=torch.float64)
    state = torch.randn(b, cfg.obs_horizon, cfg.state_layout.size, generator=g, dtype=torch.float64) * 0.5
    return {"pc": pc + torch.tensor([1.0, -0.5, 0.3], dtype=torch.float64), "state": state}


def _deterministic_error(policy, g: SIM3, seed=0) -> float:
    cfg = policy.config
    obs = _obs(cfg, seed=seed)
    out = policy.predict_action_chunk(obs)
    out_g = policy.predict_action_chunk({"pc": g.apply_points(obs["pc"]), "state": g.apply(cfg.state_layout, obs["state"])})
    return rel_err(out_g, g.apply(cfg.action_layout, out))


ROT = SIM3.random(rotation="so3", scale=1.0, translation=0.0, generator=1)
TRANS = SIM3(None, translation=[3.0, -2.0, 0.5])
SCALE = SIM3(None, scale=1.7)


@pytest.mark.parametrize("layouts", ["bimanual", "point_target"])
def test_equivact_is_sim3_equivariant(sim3, layouts):
    policy = _equivact() if layouts == "bimanual" else _equivact(POINT_STATE, POINT_ACTION)
    for g in (ROT, TRANS, SCALE, sim3):
        for seed in range(2):
            assert _deterministic_error(policy, g, seed) <= 1e-6


def _break(policy, monkeypatch, what: str):
    """Controls: the output not scaled back, a point action not moved back, a world-frame bias."""
    r = policy.action_routing
    original = r.canonicalize

    def canonicalize(v, center, scale, inverse=False):
        if inverse and what == "no_scale_back":
            return original(v, center, torch.ones_like(scale), inverse=True)
        if inverse and what == "no_recentre":
            return original(v, torch.zeros_like(center), scale, inverse=True)
        if inverse and what == "world_bias":
            return original(v, center, scale, inverse=True) + torch.tensor([0.0, 0.0, 0.3], dtype=v.dtype)
        return original(v, center, scale, inverse)

    monkeypatch.setattr(r, "canonicalize", canonicalize)


@pytest.mark.parametrize("what, g, passes", [
    ("no_scale_back", SCALE, [ROT, TRANS]),
    ("no_recentre", TRANS, [ROT, SCALE]),
    ("world_bias", ROT, [TRANS]),
])
def test_controls_break_exactly_their_symmetry(monkeypatch, what, g, passes):
    # velocity actions for the scale control (a point target's error would be dominated by the centroid)
    policy = _equivact() if what == "no_scale_back" else _equivact(POINT_STATE, POINT_ACTION)
    _break(policy, monkeypatch, what)
    assert _deterministic_error(policy, g) > 1e-2
    for h in passes:
        assert _deterministic_error(policy, h) <= 1e-6


def _diffusion(**kw):
    cfg = EquivActDiffusionConfig.preset("tiny", state_layout=STATE, action_layout=ACTION, **kw)
    torch.manual_seed(0)
    policy = EquivActDiffusionPolicy(cfg).double().eval()
    rng = np.random.default_rng(0)
    policy.set_normalization_from_data(rng.normal(size=(20, 48, 3)), rng.normal(size=(20, STATE.size)), rng.normal(size=(20, ACTION.size)))
    return policy


H16 = dict(obs_horizon=2, pred_horizon=16, action_horizon=8)


@pytest.mark.parametrize("horizons", [{}, H16], ids=["h1", "h16"])
@pytest.mark.parametrize("scheduler, steps", [("ddim", 4), ("ddpm", 10)])
def test_equivact_diffusion_is_sim3_equivariant(sim3, horizons, scheduler, steps):
    policy = _diffusion(noise_scheduler=scheduler, num_inference_steps=steps, **horizons)
    # R, T and S alone with DDIM; the combined element with both samplers (DDPM's per-step noise rotated too)
    for g in (ROT, TRANS, SCALE, sim3) if scheduler == "ddim" else (sim3,):
        assert _transformed_prediction(policy, g) <= 1e-6


def test_equivact_diffusion_controls_fail(sim3, monkeypatch):
    clipped = _diffusion(noise_scheduler="ddim", num_inference_steps=4, clip_sample="per_coordinate")
    assert _transformed_prediction(clipped, sim3) > 1e-2  # per-coordinate clipping breaks rotation
    policy = _diffusion(noise_scheduler="ddim", num_inference_steps=4)
    _break(policy, monkeypatch, "no_scale_back")
    assert _transformed_prediction(policy, SCALE) > 1e-2


# ------------------------------------------------------------------------------ training, checkpoints, rollout
@pytest.fixture(scope="module")
def pusht_store(tmp_path_factory) -> str:
    """Two short synthetic Push T episodes (8-point clouds, the task's layouts)."""
    task = get_task("pusht")
    path = tmp_path_factory.mktemp("equivact") / "demos.zarr"
    st = EpisodeStore.create(path, task.state_layout, task.action_layout, num_points=8)
    rng = np.random.default_rng(0)
    for _ in range(2):
        t = 12
        pc = rng.normal(size=(t, 8, 3)) * [40.0, 40.0, 0.0] + [256.0, 256.0, 0.0]
        state = np.concatenate([rng.normal(size=(t, 6)) * 50 + 256, rng.normal(size=(t, 3))], axis=1)
        state[:, [2, 5, 8]] = 0.0
        action = state[:, :3] + rng.normal(size=(t, 3)) * [10.0, 10.0, 0.0]
        st.append_episode(pc, state, action)
    st.close()
    return str(path)


TINY = dict(encoder_hidden_dim=8, encoder_latent_dim=8, knn=4, head_dim=32, num_train_timesteps=10, num_inference_steps=2,
            noise_scheduler="ddim")


def _tiny_policy(method: str):
    torch.manual_seed(0)
    return build_policy(get_task("pusht"), METHODS[method], **TINY)


@pytest.mark.parametrize("method, steps, lr", [("equivact", 25, 3e-3), ("equivact_diffusion_h16", 40, 1e-2)])
def test_trains_saves_reloads_and_rolls_out(pusht_store, tmp_path, method, steps, lr):
    policy = _tiny_policy(method)
    cfg = policy.config
    ds = WindowDataset(pusht_store, cfg.obs_horizon, cfg.pred_horizon, num_points=cfg.num_points, action_padding="repeat", seed=0)
    fixed = {k: torch.stack([ds[i][k] for i in range(8)]) for k in ("pc", "state", "action")}
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(8, cfg.pred_horizon, cfg.action_layout.size, generator=g)
    timesteps = torch.randint(0, cfg.num_train_timesteps, (8,), generator=g)

    tc = TrainConfig(steps=steps, batch_size=8, lr=lr, warmup_steps=1, log_every=5, save_every=steps, seed=0)
    trainer = Trainer(policy, ds, tc, tmp_path / "run", progress=False)  # fits the normalisation on the data
    with torch.no_grad():
        before = float(trainer.policy.compute_loss(fixed, noise=noise, timesteps=timesteps))
    trainer.train()
    with torch.no_grad():
        after = float(trainer.policy.compute_loss(fixed, noise=noise, timesteps=timesteps))
    assert after < 0.8 * before, (before, after)

    # save and reload: the same prediction (the same initial noise for the diffusion head)
    trained = trainer.policy.eval()
    trained.save_pretrained(tmp_path / "policy")
    loaded = load_policy(tmp_path / "policy")
    assert type(loaded) is type(trained) and loaded.config == cfg
    obs = {"pc": fixed["pc"][:2], "state": fixed["state"][:2]}
    kw = {}
    if isinstance(trained, EquivActDiffusionPolicy):
        kw["initial_noise"] = torch.randn(2, cfg.pred_horizon, cfg.action_layout.size, generator=g)
    assert torch.allclose(loaded.predict_action_chunk(obs, **kw), trained.predict_action_chunk(obs, **kw), atol=1e-6)

    # one short Push T episode through the evaluation rollout (and its ChunkController)
    task = dataclasses.replace(get_task("pusht"), make_env=lambda scene=None, render_mode=None: PushTEnv(scene=scene, horizon=10),
                               max_episode_steps=10)
    (res,) = evaluate(loaded, task, "RSP", [0], num_workers=1, progress=False)
    assert res["steps"] == 10 and 0.0 <= res["score"] <= 1.0


def test_select_action_runs_one_action_per_prediction():
    policy = _equivact()
    obs = _obs(policy.config)
    policy.reset()
    a = policy.select_action({"pc": obs["pc"][:, 0], "state": obs["state"][:, 0]})
    assert a.shape == (3, ACTION.size)
    assert torch.allclose(a, policy.predict_action_chunk(obs)[:, 0])
    with pytest.raises(ValueError, match="only 'eager'"):
        policy.optimize_for_inference("bf16")


def test_each_arm_reads_the_per_point_head_at_its_nearest_point():
    """The head evaluated at every point, read at each arm's nearest cloud point, is the policy's
    (canonical) action: the shortcut of evaluating it at those points only changes nothing."""
    policy = _equivact()
    obs = _obs(policy.config)
    pc, state = obs["pc"], obs["state"]
    state[1, 0, :3] = pc[1, 0, 5]  # arm 0 of sample 1 sits on point 5
    with torch.no_grad():
        ctx = policy._encode(pc, state)
        assert int(ctx["nearest"][1, 0]) == 5
        full = policy.encoder(pc[:, -1], policy.target_norm, per_point=True)["per_point"]  # [B, c, 3, N]
        vec, _ = policy.head(full, ctx["global_feat"], ctx["z"], ctx["scalar_cond"])  # [B, 4, 3, N]
        chunk = policy._heads(ctx)[:, 0]
    r = policy.action_routing
    got = r.vectors(chunk)  # [B, 4, 3]
    for i, arm in enumerate(policy.arms):
        idx = ctx["nearest"][:, i]
        for k in arm.action_vectors:
            want = vec[torch.arange(len(idx)), k, :, idx]
            assert torch.allclose(got[:, k], want, atol=1e-12)
