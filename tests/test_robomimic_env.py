"""Robomimic Can / Square env (robosuite). Skipped where robosuite is not installed."""

import os

import numpy as np
import pytest

pytest.importorskip("robosuite")
os.environ.setdefault("MUJOCO_GL", "egl")

from equibot.envs.robomimic import (  # noqa: E402
    ROBOMIMIC_ACTION_LAYOUT,
    ROBOMIMIC_STATE_LAYOUT,
    RobomimicEnv,
)


@pytest.fixture(scope="module")
def can_env():
    env = RobomimicEnv("can")
    yield env
    env.close()


@pytest.fixture(scope="module")
def square_env():
    env = RobomimicEnv("square")
    yield env
    env.close()


def _body_pos(env, name):
    sim = env.suite_env.sim
    return np.array(sim.data.body_xpos[sim.model.body_name2id(name)])


def test_layouts():
    assert ROBOMIMIC_STATE_LAYOUT.size == 13
    assert ROBOMIMIC_ACTION_LAYOUT.size == 7


def test_same_seed_same_observations(can_env):
    actions = [np.array([0.0, 0.1, 0.0, 0.1, 0.0, 0.0, 0.3]), np.array([1.0, 0.0, -0.1, 0.0, 0.2, 0.0, 0.0])] * 2

    def rollout(seed):
        obs, _ = can_env.reset(seed=seed)
        out = [obs]
        for a in actions:
            out.append(can_env.step(a)[0])
        return out

    a, b = rollout(3), rollout(3)
    for oa, ob in zip(a, b):
        np.testing.assert_array_equal(oa["pc"], ob["pc"])
        np.testing.assert_array_equal(oa["state"], ob["state"])
    c, _ = can_env.reset(seed=4)
    assert not np.allclose(c["state"], a[0]["state"]) or not np.array_equal(c["pc"], a[0]["pc"])
    # object placement differs with the seed
    can_env.reset(seed=3)
    p3 = _body_pos(can_env, "Can_main")
    can_env.reset(seed=4)
    assert not np.allclose(p3, _body_pos(can_env, "Can_main"))


def test_state_layout(can_env):
    obs, info = can_env.reset(seed=0)
    s = obs["state"]
    assert s.shape == (13,) and s.dtype == np.float32
    x, z, g = s[3:6], s[6:9], s[9:12]
    for d in (x, z, g):
        assert abs(np.linalg.norm(d) - 1.0) < 1e-4
    assert abs(float(np.dot(x, z))) < 1e-4
    np.testing.assert_allclose(g, [0, 0, -1])
    assert 0.0 <= s[12] <= 1.0
    np.testing.assert_allclose(s[:3], can_env.suite_env._observables["robot0_eef_pos"].obs, atol=1e-5)
    assert set(info) >= {"success", "score"} and info["score"] in (0.0, 1.0)


def test_can_point_cloud_on_can(can_env):
    obs, _ = can_env.reset(seed=1)
    pc = obs["pc"]
    assert pc.ndim == 2 and pc.shape[1] == 3 and pc.dtype == np.float32 and len(pc) >= 30
    c = _body_pos(can_env, "Can_main")
    radial = np.linalg.norm(pc[:, :2] - c[:2], axis=1)
    assert radial.max() < 0.05  # the can's radius is ~3.3 cm
    assert abs(float(np.median(pc[:, 2])) - c[2]) < 0.03
    ext = pc.max(0) - pc.min(0)
    assert 0.02 < ext[2] < 0.15 and ext[:2].max() < 0.09


def test_num_points_resampling():
    env = RobomimicEnv("can", num_points=256)
    try:
        obs, _ = env.reset(seed=0)
        assert obs["pc"].shape == (256, 3)
        assert env.observation_space["pc"].shape == (256, 3)
    finally:
        env.close()


def test_square_point_cloud_on_nut_and_peg(square_env):
    obs, _ = square_env.reset(seed=0)
    pc = obs["pc"].astype(np.float64)
    nut, peg = _body_pos(square_env, "SquareNut_main"), _body_pos(square_env, "peg1")
    d_nut = np.linalg.norm(pc[:, :2] - nut[:2], axis=1)
    d_peg = np.linalg.norm(pc[:, :2] - peg[:2], axis=1)
    assert np.all((d_nut < 0.12) | (d_peg < 0.03))  # nut with its handle; peg ~1.7 cm half-width
    assert (d_nut < 0.08).sum() > 20 and (d_peg < 0.03).sum() > 20


def test_bad_actions_raise_and_leave_state(can_env):
    obs, _ = can_env.reset(seed=0)
    qpos = can_env.suite_env.sim.data.qpos.copy()
    t = can_env.suite_env.sim.data.time
    bad = np.zeros(7)
    bad[2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        can_env.step(bad)
    with pytest.raises(ValueError, match="shape"):
        can_env.step(np.zeros(6))
    np.testing.assert_array_equal(can_env.suite_env.sim.data.qpos, qpos)
    assert can_env.suite_env.sim.data.time == t


def test_positive_z_velocity_raises_eef(can_env):
    obs, _ = can_env.reset(seed=0)
    z0 = obs["state"][2]
    for _ in range(5):
        obs, *_ = can_env.step(np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0]))
    assert obs["state"][2] > z0 + 0.005
    xy_drift = np.linalg.norm(obs["state"][:2] - can_env.reset(seed=0)[0]["state"][:2])
    assert xy_drift < 0.01
