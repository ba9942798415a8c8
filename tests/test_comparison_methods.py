"""The paper's comparison methods (DP3, DP3+Aug, DP3 w/ Equivariance, EquiBot's three ablations):
which of rotation (R), translation (T) and uniform scale (S) each is equivariant to, both
directions asserted in float64 (<= 1e-6 where it is, > 1e-3 where it is not: an untrained tiny
network is not very sensitive to its conditioning, and no_trans without clipping misses
translation equivariance by about 4e-3 here), and that each one
trains through the task registry and the trainer and reloads with the same prediction.

Conventions as in tests/test_policy_equivariance.py (whose helpers this reuses): the initial and
DDPM per-step noise are rotated with the scene (canonical-frame noise only rotates), and EquiBot's
variants clip per vector norm or not at all."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from conftest import rel_err
from equibot import SIM3
from equibot.data.augment import AugmentationConfig, AugmentedWindows
from equibot.data.store import EpisodeStore
from equibot.data.windows import WindowDataset
from equibot.layouts import eef_state_layout, eef_velocity_action_layout
from equibot.policies import load_policy
from equibot.tasks import METHODS, TaskSpec, build_policy
from equibot.training import TrainConfig, Trainer
from test_policy_equivariance import _obs, _transformed_prediction

STATE = eef_state_layout(2)
ACTION = eef_velocity_action_layout(2)
TASK = TaskSpec("toy", make_env=None, generate_episode=None, state_layout=STATE, action_layout=ACTION, num_points=32,
                max_episode_steps=10, workspace_center=np.array([1.0, -0.5, 0.3]), workspace_size=1.0)

# method -> (equivariant to R, to T, to S); T and S are about the world origin.
EXPECTED = {
    "dp3": (False, False, False),
    "dp3_aug": (False, False, False),
    "equibot_dp3": (True, True, True),
    "equibot_no_rot": (False, True, True),
    "equibot_no_trans": (True, False, True),
    "equibot_no_scale": (True, True, False),
}
SYMMETRY = ("R", "T", "S")


def _policy(name: str, **overrides) -> torch.nn.Module:
    method = dataclasses.replace(METHODS[name], preset="tiny")
    torch.manual_seed(0)
    policy = build_policy(TASK, method, noise_scheduler=overrides.pop("noise_scheduler", "ddim"),
                          num_inference_steps=overrides.pop("num_inference_steps", 8), **overrides)
    # non-trivial statistics, fitted as the trainer fits them
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(20, 48, 3)) * [0.4, 0.3, 0.1] + [1.0, -0.5, 0.3]
    policy.set_normalization_from_data(pc, rng.normal(size=(20, STATE.size)), rng.normal(size=(20, ACTION.size)))
    return policy.double().eval()


def _transform(sim3: SIM3, which: str) -> SIM3:
    if which == "R":
        return SIM3(sim3.rotation)
    if which == "T":
        return SIM3(None, translation=[3.0, -2.0, 0.5])
    return SIM3(None, scale=1.7)


def _cases():
    for name, expected in EXPECTED.items():
        clips = ["per_vector_norm", "none"] if METHODS[name].policy == "equibot" else [None]
        for clip in clips:
            for which, equivariant in zip(SYMMETRY, expected):
                yield pytest.param(name, clip, which, equivariant, id=f"{name}-{clip or 'default'}-{which}")


def test_every_comparison_method_is_registered():
    assert set(EXPECTED) <= set(METHODS)
    assert METHODS["dp3_aug"].augment and not METHODS["dp3"].augment
    assert {METHODS[m].policy for m in EXPECTED} == {"dp3", "equibot"}


def test_every_method_has_its_paper_name_in_tables():
    from equibot.evaluation.report import method_display_name

    names = {m: method_display_name(m) for m in METHODS}
    assert all(names[m] != m for m in METHODS), [m for m in METHODS if names[m] == m]
    assert len(set(names.values())) == len(names)  # no two methods share a row label


@pytest.mark.parametrize("name, clip, which, equivariant", list(_cases()))
def test_symmetries_of_each_method(sim3, name, clip, which, equivariant):
    policy = _policy(name, **({} if clip is None else {"clip_sample": clip}))
    err = max(_transformed_prediction(policy, _transform(sim3, which), seed) for seed in range(2))
    if equivariant:
        assert err <= 1e-6, f"{name} should be {which}-equivariant, relative error {err:.2e}"
    else:
        assert err > 1e-3, f"{name} should not be {which}-equivariant, relative error only {err:.2e}"


def test_ddpm_with_per_step_noise_keeps_the_equivariance_of_dp3_with_equivariance(sim3):
    policy = _policy("equibot_dp3", noise_scheduler="ddpm", num_inference_steps=10)
    assert _transformed_prediction(policy, sim3) <= 1e-6


def _backbone_and_cloud(n=256):
    from equibot.nn.dp3_encoder import VecDP3Backbone

    torch.manual_seed(0)
    backbone = VecDP3Backbone((16, 32, 64), latent_dim=8, knn=8).double()
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.normal(size=(2, n, 3)) * [0.4, 0.3, 0.1])
    return backbone, x - x.mean(dim=1, keepdim=True)


def test_dp3_with_equivariance_pools_by_the_clouds_shape_not_by_rounding():
    """A point alone is one vector channel, and a per-point VN layer maps one vector to a multiple
    of it, so a VN port of DP3's MLP fed the point alone makes every point's max-pool projection
    the same number (its LayerNorm removes |x|) and picks a point by rounding. The backbone's kNN
    edge input gives the pool distinct projections, so the latent does not depend on the points'
    order (with tied projections it would: the arg-max takes the first)."""
    backbone, x = _backbone_and_cloud()
    latent, _ = backbone(x)
    perm = torch.randperm(x.shape[1], generator=torch.Generator().manual_seed(1))
    assert torch.allclose(backbone(x[:, perm])[0], latent, rtol=0, atol=1e-12)
    features = {}
    backbone.pool.register_forward_hook(lambda m, args, out: features.update(v=args[0]))
    backbone(x)
    v = features["v"]  # [B, C, 3, N]
    projections = (v * backbone.pool.direction(v)[0]).sum(dim=2)  # [B, C, N]
    top2 = projections.topk(2, dim=-1).values
    assert (top2[..., 0] - top2[..., 1]).min() > 1e-6 * projections.abs().max()


def test_dp3_with_equivariance_backbone_rotates_with_its_cloud(sim3):
    from conftest import rotate_channels

    backbone, x = _backbone_and_cloud()
    R = torch.as_tensor(sim3.rotation)
    assert rel_err(backbone(x @ R.T)[0], rotate_channels(backbone(x)[0], sim3.rotation)) <= 1e-10
    # control: a reflection of one axis is not a rotation, and the cross products see it
    flip = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=x.dtype))
    assert rel_err(backbone(x @ flip)[0], rotate_channels(backbone(x)[0], flip.numpy())) > 1e-3


def test_no_scale_keeps_the_training_clouds_at_equibots_radius():
    """The ablation's one constant scale is the training clouds' mean radius / target_norm: on
    the training data its backbone sees what EquiBot's does, on average."""
    policy = _policy("equibot_no_scale")
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(20, 48, 3)) * [0.4, 0.3, 0.1] + [1.0, -0.5, 0.3]
    mean_radius = np.linalg.norm(pc - pc.mean(1, keepdims=True), axis=-1).mean()
    assert policy.fixed_scale == pytest.approx(mean_radius / policy.target_norm)
    assert policy.normalization_dict()["fixed_scale"] == policy.fixed_scale
    assert "fixed_scale" not in _policy("equibot_no_trans").normalization_dict()


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("store") / "demos.zarr"
    st = EpisodeStore.create(path, STATE, ACTION, num_points=40)
    rng = np.random.default_rng(0)
    for _ in range(2):
        pc = rng.normal(size=(12, 40, 3)) * 0.3 + [1.0, -0.5, 0.3]
        st.append_episode(pc, rng.normal(size=(12, STATE.size)), rng.normal(size=(12, ACTION.size)))
    st.close()
    return str(path)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_trains_saves_and_reloads(store, tmp_path, name):
    method = dataclasses.replace(METHODS[name], preset="tiny")
    torch.manual_seed(0)
    policy = build_policy(TASK, method, noise_scheduler="ddim", num_inference_steps=4)
    cfg = policy.config
    dataset = WindowDataset(store, cfg.obs_horizon, cfg.pred_horizon, num_points=cfg.num_points)
    if method.augment:
        dataset = AugmentedWindows(dataset, AugmentationConfig.for_workspace(TASK.workspace_center, TASK.workspace_size))
    tc = TrainConfig(steps=2, batch_size=4, warmup_steps=1, log_every=1, save_every=100)
    trainer = Trainer(policy, dataset, tc, tmp_path / "run", progress=False)
    result = trainer.train()
    assert result["step"] == 2 and all(np.isfinite(result["losses"]))
    trained = trainer.ema_policy()
    checkpoints = sorted((tmp_path / "run" / "checkpoints").glob("step_*"))
    assert checkpoints, "the trainer wrote no checkpoint"
    loaded = load_policy(checkpoints[-1])
    assert type(loaded) is type(trained) and loaded.config.to_dict() == cfg.to_dict()
    assert loaded.normalization_dict() == trained.normalization_dict()
    obs = {k: v.float() for k, v in _obs(cfg, n=32).items()}
    a = trained.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    # and a save_pretrained / from_pretrained round trip of the trained policy itself
    trained.save_pretrained(tmp_path / "again")
    again = type(trained).from_pretrained(tmp_path / "again")
    assert torch.equal(again.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1)), a)
    assert torch.isfinite(a).all()


def test_configs_written_before_the_switches_read_as_equibot():
    """The new fields are left out of EquiBot's config while they hold EquiBot's values, so that
    the config.json and run.json of older EquiBot runs read, and compare, the same."""
    from equibot import EquiBotConfig

    cfg = EquiBotConfig.preset("cpu")
    d = cfg.to_dict()
    assert not {"encoder", "equivariance", "dp3_point_dims", "n_groups"} & set(d)
    assert EquiBotConfig.from_dict(d) == cfg
    ablation = cfg.replace(equivariance=("rot", "trans"), encoder="vn_dp3")
    d = json.loads(json.dumps(ablation.to_dict()))
    assert d["equivariance"] == ["rot", "trans"] and d["encoder"] == "vn_dp3"
    assert EquiBotConfig.from_dict(d) == ablation
    with pytest.raises(ValueError, match="equivariance must be"):
        cfg.replace(equivariance=("rot", "shear"))
    with pytest.raises(ValueError, match="encoder must be one of"):
        cfg.replace(encoder="pointnet")
