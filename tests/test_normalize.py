import json

import numpy as np
import pytest
import torch

from equibot.data.normalize import Normalizer, check_equivariant_normalizer, fit_diffusion_policy, fit_equibot, fit_minmax
from equibot.policies import load_policy
from equibot.geometry import Layout
from equibot.layouts import eef_state_layout, eef_velocity_action_layout

STATE, ACTION = eef_state_layout(1), eef_velocity_action_layout(1)


def test_minmax_maps_to_unit_interval_and_guards_constant_dims():
    x = np.stack([np.linspace(-3, 5, 50), np.full(50, 2.0)], axis=1)
    n = fit_minmax(x, 2)
    y = n.normalize(torch.as_tensor(x))
    assert torch.allclose(y[:, 0].min(), torch.tensor(-1.0, dtype=torch.float64))
    assert torch.allclose(y[:, 0].max(), torch.tensor(1.0, dtype=torch.float64))
    assert n.scale[1] == 1.0 and n.offset[1] == 2.0
    # a test-time value off the constant moves the input by a bounded amount (no 1e12 blow-up)
    assert abs(float(n.normalize(torch.tensor([0.0, 2.5]))[1])) == pytest.approx(0.5)
    assert torch.allclose(n.unnormalize(y), torch.as_tensor(x))


def test_statistics_cover_the_whole_training_set():
    x = np.zeros((1000, 1))
    x[-1] = 10.0  # the one outlier is far from any "first batch"
    assert fit_minmax(x, 1).scale[0] == 5.0


def test_equibot_statistics_follow_the_layouts():
    rng = np.random.default_rng(0)
    t = 200
    pc = rng.normal(size=(t, 64, 3)) * 0.2 + 1.0
    state = rng.normal(size=(t, STATE.size))
    action = rng.normal(size=(t, ACTION.size))
    action[:, 0] = rng.choice([0.0, 1.0], size=t)  # gripper command
    action[:, 4:7] = 0.0  # angular velocity never used
    stats = fit_equibot(pc, state, action, STATE, ACTION)
    s_pc = np.linalg.norm(pc - pc.mean(1, keepdims=True), axis=-1).mean()
    s_ac = np.linalg.norm(action[:, 1:4], axis=-1).max()
    assert stats["target_norm"] == pytest.approx(s_pc / s_ac)
    a = stats["action"]
    assert a.offset[0] == pytest.approx(0.5) and a.scale[0] == pytest.approx(0.5)  # gripper -> [-1, 1]
    assert np.all(a.scale[1:4] == 1.0)  # the linear velocity is scaled by the canonicalisation
    assert np.all(a.scale[4:7] == 1.0)  # all-zero direction field: no division by ~0
    check_equivariant_normalizer(a, ACTION, "action")
    check_equivariant_normalizer(stats["state"], STATE, "state")


def test_non_isotropic_normaliser_is_rejected():
    n = Normalizer(np.zeros(7), np.array([1, 1, 2, 1, 1, 1, 1.0]))
    with pytest.raises(ValueError, match="isotropic|scales the vector"):
        check_equivariant_normalizer(n, ACTION, "action")


def test_bad_data_is_rejected():
    with pytest.raises(ValueError, match="NaN or inf"):
        fit_minmax(np.array([[np.nan]]), 1)
    with pytest.raises(ValueError, match="mean radius 0"):
        fit_equibot(np.ones((3, 5, 3)), np.zeros((3, STATE.size)), np.ones((3, ACTION.size)), STATE, ACTION)
    with pytest.raises(ValueError, match="positive"):
        Normalizer(np.zeros(1), np.zeros(1))


def test_point_actions_are_measured_from_the_cloud_centre():
    layout = Layout([("target", "point")])
    pc = np.zeros((2, 4, 3))
    pc[:, :, 0] = [[-1, 1, -1, 1]] * 2
    action = np.array([[3.0, 0, 0], [1.0, 0, 0]])
    stats = fit_equibot(pc, np.zeros((2, 3)), action, Layout([("p", "point")]), layout)
    assert stats["target_norm"] == pytest.approx(1.0 / 3.0)


# ---- Diffusion Policy's constant dimensions -------------------------------------------------

PUSHT_STATE = Layout([("agent_pos", "point"), ("goal_pos", "point"), ("goal_axis", "direction")])
PUSHT_ACTION = Layout([("target_pos", "point")])


def _pusht_like(t=300, seed=0):
    """Pixels: the block's 8 corners and the agent wander over the table; the goal never moves."""
    rng = np.random.default_rng(seed)
    block = rng.uniform(80, 430, size=(t, 1, 3)) + rng.uniform(-30, 30, size=(t, 8, 3))
    block[..., 2] = 0.0
    agent = np.concatenate([rng.uniform(20, 490, size=(t, 2)), np.zeros((t, 1))], axis=1)
    goal = np.tile([256.0, 256.0, 0.0], (t, 1))
    axis = np.tile([np.sqrt(0.5), np.sqrt(0.5), 0.0], (t, 1))
    state = np.concatenate([agent, goal, axis], axis=1)
    action = agent + rng.normal(0, 5, size=agent.shape)
    action[:, 2] = 0.0
    return block, state, action


def test_layout_scale_gives_a_constant_point_the_shared_point_range():
    pc, state, action = _pusht_like()
    stats = fit_diffusion_policy(pc, state, action, PUSHT_STATE, PUSHT_ACTION, constant_scale="layout")
    r_point = max((pc[..., :2].max((0, 1)) - pc[..., :2].min((0, 1))).max(), np.ptp(state[:, :2], 0).max(), np.ptp(action[:, :2], 0).max()) / 2
    s = stats["state"]
    assert np.allclose(s.scale[3:6], r_point) and np.allclose(s.offset[3:6], [256, 256, 0])  # the goal
    assert np.allclose(s.scale[6:9], 1.0)  # the goal's direction
    assert s.scale[2] == pytest.approx(r_point) and stats["pc"].scale[2] == pytest.approx(r_point)  # z = 0 throughout
    # varying dims are min-max as before
    unit = fit_diffusion_policy(pc, state, action, PUSHT_STATE, PUSHT_ACTION, constant_scale="unit")
    for key in ("pc", "state", "action"):
        varying = unit[key].scale != 1.0
        assert np.array_equal(stats[key].scale[varying], unit[key].scale[varying])
        assert np.array_equal(stats[key].offset, unit[key].offset)


def test_a_moved_goal_moves_the_normalised_input_as_much_as_a_moved_block():
    """Scene offset P by 100 px: under "unit" the goal input moves by 100, under "layout" by about
    as much as the block's cloud input does (both O(1))."""
    pc, state, action = _pusht_like()
    shift = np.array([100.0, 0.0, 0.0])
    layout = fit_diffusion_policy(pc, state, action, PUSHT_STATE, PUSHT_ACTION, constant_scale="layout")
    unit = fit_diffusion_policy(pc, state, action, PUSHT_STATE, PUSHT_ACTION, constant_scale="unit")

    def moved(norm, x, dims):
        x = torch.as_tensor(x, dtype=torch.float64)
        y = x.clone()
        y[..., dims] += torch.as_tensor(shift)
        return float((norm.normalize(y) - norm.normalize(x))[..., dims].norm(dim=-1).max())

    goal_unit = moved(unit["state"], state[:1], slice(3, 6))
    goal_layout = moved(layout["state"], state[:1], slice(3, 6))
    block = moved(layout["pc"], pc[:1, :1], slice(0, 3))
    assert goal_unit == pytest.approx(100.0)
    assert 0.1 < goal_layout < 2.0
    assert 0.5 < goal_layout / block < 2.0


def test_layout_scale_of_constant_vectors_directions_and_scalars():
    rng = np.random.default_rng(0)
    t = 50
    pc = rng.normal(size=(t, 16, 3))
    state = rng.normal(size=(t, STATE.size)) * 3.0
    state[:, 9:12] = [0.0, 0.0, -1.0]  # gravity: a constant direction
    state[:, 12] = 0.04  # a gripper that never moves
    action = rng.normal(size=(t, ACTION.size)) * 0.2
    action[:, 1] = 0.0  # one linear-velocity axis never used
    stats = fit_diffusion_policy(pc, state, action, STATE, ACTION)
    r_vector = np.ptp(action[:, 2:4], 0).max() / 2
    assert stats["action"].scale[1] == pytest.approx(r_vector)  # the varying vector coordinates' range
    assert np.all(stats["state"].scale[9:12] == 1.0) and stats["state"].scale[12] == 1.0
    with pytest.raises(ValueError, match="constant_scale must be one of"):
        fit_diffusion_policy(pc, state, action, STATE, ACTION, constant_scale="pixels")


def test_unit_scale_is_the_old_fit():
    pc, state, action = _pusht_like(t=40)
    stats = fit_diffusion_policy(pc, state, action, PUSHT_STATE, PUSHT_ACTION, constant_scale="unit")
    for key, x, dim in (("pc", pc, 3), ("state", state, PUSHT_STATE.size), ("action", action, PUSHT_ACTION.size)):
        old = fit_minmax(x, dim)
        assert np.array_equal(stats[key].offset, old.offset) and np.array_equal(stats[key].scale, old.scale)


def test_checkpoint_from_before_constant_scale_loads_and_behaves_as_before(tmp_path):
    """A DP checkpoint as written before the setting existed (no ``constant_scale`` in its config,
    statistics with scale 1 on constant dims) loads with its own statistics, predicts the same, and
    reports "unit", so that a refit keeps its behaviour; new DP configs default to "layout" and
    record it."""
    from equibot import DiffusionPolicy, DiffusionPolicyConfig

    pc, state, action = _pusht_like(t=40)
    cfg = DiffusionPolicyConfig.preset("tiny", state_layout=PUSHT_STATE, action_layout=PUSHT_ACTION, num_points=8,
                                       constant_scale="unit")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval()
    policy.set_normalization_from_data(pc, state, action)
    assert policy.state_normalizer.scale[3] == 1.0
    policy.save_pretrained(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "config.json").read_text())
    assert "constant_scale" not in meta["config"]  # "unit" is written as configs were before the setting
    loaded = load_policy(tmp_path / "old")
    assert loaded.config.constant_scale == "unit"
    assert loaded.normalization_dict() == policy.normalization_dict()
    obs = {"pc": torch.as_tensor(pc[None, :2], dtype=torch.float32), "state": torch.as_tensor(state[None, :2], dtype=torch.float32)}
    a = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    b = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    assert DiffusionPolicyConfig.preset("tiny").to_dict()["constant_scale"] == "layout"
    fresh = DiffusionPolicy(DiffusionPolicyConfig.preset("tiny", state_layout=PUSHT_STATE, action_layout=PUSHT_ACTION))
    fresh.set_normalization_from_data(pc, state, action)
    assert fresh.state_normalizer.scale[3] > 50  # the default fit gives the goal the point range


def test_max_action_norm_is_the_largest_action_in_units_of_the_scale_statistic():
    rng = np.random.default_rng(3)
    pc = rng.normal(size=(50, 16, 3))
    action = rng.normal(size=(50, ACTION.size))
    largest_norm = np.linalg.norm(action[:, 1:4], axis=-1)  # lin_vel, the layout's only vector field
    largest = fit_equibot(pc, np.zeros((50, STATE.size)), action, STATE, ACTION, "max")
    mean = fit_equibot(pc, np.zeros((50, STATE.size)), action, STATE, ACTION, "mean")
    assert largest["max_action_norm"] == 1.0
    # the ratio of the two target norms: the largest action's canonical norm under "mean"
    assert mean["max_action_norm"] == pytest.approx(mean["target_norm"] / largest["target_norm"])
    assert mean["max_action_norm"] == pytest.approx(largest_norm.max() / largest_norm.mean())
