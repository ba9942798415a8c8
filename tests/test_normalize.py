import numpy as np
import pytest
import torch

from equibot.data.normalize import Normalizer, check_equivariant_normalizer, fit_equibot, fit_minmax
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
