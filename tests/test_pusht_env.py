"""Tests for the Push T environment (equibot.envs.pusht) and its scripted expert."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from equibot.envs.ood import SceneTransform, get_setup
from equibot.envs.pusht import (
    GOAL_POSE,
    PUSHT_ACTION_LAYOUT,
    PUSHT_STATE_LAYOUT,
    T_BOXES,
    PushTEnv,
    convex_intersection_area,
    t_coverage,
)
from equibot.experts.pusht import PushTExpert, generate_episode


def _rollout(env: PushTEnv, actions: np.ndarray, seed: int) -> list[dict[str, np.ndarray]]:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return out


def _expert_actions(seed: int, n: int) -> np.ndarray:
    """Canonical expert actions for ``n`` steps of episode ``seed`` (they push the block)."""
    env = PushTEnv()
    obs, _ = env.reset(seed=seed)
    expert = PushTExpert(env, seed=seed)
    acts = []
    for _ in range(n):
        a = expert.act(obs)
        acts.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    return np.array(acts)


def test_spaces_layouts_and_registration() -> None:
    env = PushTEnv()
    obs, info = env.reset(seed=0)
    assert obs["pc"].shape == (8, 3) and obs["pc"].dtype == np.float32
    assert obs["state"].shape == (9,) and obs["state"].dtype == np.float32
    assert np.all(obs["pc"][:, 2] == 0) and np.all(obs["state"][[2, 5, 8]] == 0)
    assert env.observation_space.contains(obs)
    assert set(info) >= {"score", "max_score", "success"}
    assert [(f.name, f.kind) for f in PUSHT_STATE_LAYOUT.fields] == [
        ("agent_pos", "point"), ("goal_pos", "point"), ("goal_axis", "direction")]
    # the canonical goal: at (256, 256), its stem pointing along the block frame's +y turned by pi/4
    np.testing.assert_allclose(obs["state"][3:], [256, 256, 0, -math.sqrt(0.5), math.sqrt(0.5), 0], atol=1e-6)
    assert PUSHT_ACTION_LAYOUT.size == 3 and PUSHT_ACTION_LAYOUT.fields[0].kind == "point"
    made = gym.make("equibot/PushT-v0")
    o, _ = made.reset(seed=1)
    assert o["pc"].shape == (8, 3)
    img = env.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8 and img.std() > 0


def test_seeded_reset_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.uniform(50, 460, size=(25, 2)), np.zeros((25, 1))], 1)
    a = _rollout(PushTEnv(), actions, seed=7)
    env = PushTEnv()
    b = _rollout(env, actions, seed=7)
    c = _rollout(env, actions, seed=7)  # the same env, reset again
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x["pc"], y["pc"])
        np.testing.assert_array_equal(x["state"], z["state"])
        np.testing.assert_array_equal(x["pc"], z["pc"])
    d = _rollout(PushTEnv(), actions, seed=8)
    assert not np.array_equal(a[0]["pc"], d[0]["pc"])


def test_coverage_polygon_clipping() -> None:
    sq = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    assert convex_intersection_area(sq, sq + 1.0) == pytest.approx(1.0)
    assert convex_intersection_area(sq, sq + 3.0) == 0.0
    assert t_coverage(GOAL_POSE, GOAL_POSE) == pytest.approx(1.0)
    # shift along the T's own x axis by 6 px: the bar (120 x 30) loses 6*30, the stem (30 x 90) 6*90,
    # of a total area 3600 + 2700 = 6300
    th = GOAL_POSE[2]
    shifted = GOAL_POSE + np.array([6 * math.cos(th), 6 * math.sin(th), 0.0])
    assert t_coverage(shifted, GOAL_POSE, T_BOXES) == pytest.approx(1 - (6 * 30 + 6 * 90) / 6300)


def test_score_is_one_at_goal_and_low_at_random_start() -> None:
    env = PushTEnv()
    _, info = env.reset(seed=0, options={"reset_to_state": [60.0, 450.0, *GOAL_POSE]})
    assert info["score"] == pytest.approx(1.0, abs=1e-9) and info["success"]
    _, _, terminated, _, info = env.step(np.array([60.0, 450.0, 0.0]))
    assert terminated and info["success"]
    scores = [env.reset(seed=s)[1]["score"] for s in range(10)]
    assert max(scores) < 0.5 and np.mean(scores) < 0.2


@pytest.mark.parametrize(
    "action, words",
    [
        (np.array([np.nan, 100.0, 0.0]), "NaN"),
        (np.array([100.0, np.inf, 0.0]), "non-finite"),
        (np.array([100.0, 100.0]), "shape"),
        (np.array([[100.0, 100.0, 0.0]]), "shape"),
        ("left", "numeric"),
    ],
)
def test_bad_actions_raise_and_leave_state_unchanged(action: object, words: str) -> None:
    env = PushTEnv()
    env.reset(seed=3)
    env.step(np.array([250.0, 250.0, 0.0]))
    before = env.sim_state()
    with pytest.raises(ValueError, match=words):
        env.step(action)
    after = env.sim_state()
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)
    assert env._steps == 1


def test_step_before_reset() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        PushTEnv().step(np.zeros(3))


@pytest.mark.parametrize("setup", ["R", "P", "S_uniform", "RSP_uniform"])
def test_similarity_scenes_are_exactly_transformed(setup: str) -> None:
    seed = 5
    actions = _expert_actions(seed, 30)
    base = PushTEnv()
    obs_o = _rollout(base, actions, seed)
    env = PushTEnv(scene=setup)
    env.reset(seed=seed)
    g = env.scene_transform.as_sim3()
    assert not env.scene_transform.is_identity
    obs_t = _rollout(env, g.apply_points(actions), seed)
    size = 512.0 * g.scale
    for o, t in zip(obs_o, obs_t):
        np.testing.assert_allclose(t["pc"], g.apply_points(o["pc"].astype(np.float64)), rtol=0, atol=1e-4 * size)
        want = g.apply(PUSHT_STATE_LAYOUT, o["state"].astype(np.float64))  # agent and goal move, the axis turns
        np.testing.assert_allclose(t["state"], want, rtol=0, atol=1e-4 * size)
    # the episode really pushed the block, and the score is the same
    assert np.abs(obs_o[-1]["pc"][:8] - obs_o[0]["pc"][:8]).max() > 5.0
    assert env.coverage() == pytest.approx(base.coverage(), abs=1e-6)
    np.testing.assert_allclose(env.canonical_to_world(np.array([256.0, 256.0])), g.apply_points(np.array([256.0, 256.0, 0.0])))
    np.testing.assert_allclose(env.world_to_canonical(env.canonical_to_world(np.array([10.0, 20.0, 0.0]))), [10, 20, 0], atol=1e-9)


def test_nonuniform_scale_builds_a_stretched_scene() -> None:
    t = SceneTransform(yaw=0.4, scale=np.array([1.3, 1.1, 1.2]), offset=np.array([30.0, -40.0, 0.0]),
                       center=np.array([256.0, 256.0, 0.0]))
    env = PushTEnv(scene="S")
    obs, info = env.reset(seed=2, options={"scene_transform": t, "reset_to_state": [60.0, 450.0, *GOAL_POSE]})
    assert info["score"] == pytest.approx(1.0, abs=1e-9)
    pc = obs["pc"].astype(np.float64)
    # outline edges: bar bottom 120 * sx, bar side 30 * sy, stem top 30 * sx, stem side 90 * sy
    edge = np.linalg.norm(np.diff(pc, axis=0, append=pc[:1]), axis=1)
    np.testing.assert_allclose(edge[[0, 1, 4, 3]], [120 * 1.3, 30 * 1.1, 30 * 1.3, 90 * 1.1], rtol=1e-5)
    # the goal sits where the scene transform maps the canonical goal position; the block on the
    # goal has its body origin (the midpoint of outline corners 0 and 1) there too
    goal = t.apply_points(np.array([256.0, 256.0, 0.0]))
    np.testing.assert_allclose(obs["state"][3:6], goal, atol=1e-3)
    np.testing.assert_allclose((pc[0] + pc[1]) / 2, goal, atol=1e-3)
    # the goal axis points along the stem: from the bar's midpoint towards the stem's end
    stem_end = (pc[4] + pc[5]) / 2
    axis = (stem_end - goal) / np.linalg.norm(stem_end - goal)
    np.testing.assert_allclose(obs["state"][6:], axis, atol=1e-5)
    # positions of the layout are mapped by the scene transform
    obs, _ = env.reset(seed=2, options={"scene_transform": t, "reset_to_state": [100.0, 120.0, *GOAL_POSE]})
    np.testing.assert_allclose(obs["state"][:3], t.apply_points(np.array([100.0, 120.0, 0.0])), atol=1e-3)
    assert env.agent_radius_world == pytest.approx(15.0 * math.sqrt(1.3 * 1.1))


def test_scene_sampling_follows_env_rng() -> None:
    env = PushTEnv(scene="RSP")
    env.reset(seed=11)
    t1 = env.scene_transform
    env.reset(seed=11)
    t2 = env.scene_transform
    assert t1.yaw == t2.yaw and np.array_equal(t1.scale, t2.scale) and np.array_equal(t1.offset, t2.offset)
    assert not t1.is_similarity
    with pytest.raises(ValueError, match="not uniform"):
        t1.as_sim3()
    # same seed, different setups: the same canonical episode
    a, _ = PushTEnv().reset(seed=11)
    b = PushTEnv(scene=get_setup("P"))
    ob, _ = b.reset(seed=11)
    np.testing.assert_allclose(b.world_to_canonical(ob["state"][:3]), a["state"][:3], atol=1e-3)


def test_expert_succeeds_and_episode_format() -> None:
    eps = [generate_episode(seed) for seed in (0, 1, 2)]
    assert sum(e["success"] for e in eps) >= 2
    for e in eps:
        T = len(e["action"])
        assert e["pc"].shape == (T, 8, 3) and e["state"].shape == (T, 9) and e["action"].shape == (T, 3)
        assert e["pc"].dtype == np.float32 and 0.0 <= e["score"] <= 1.0
        assert T <= 300
    # multi-modal: pushes come from both sides of the T (local -x and +x halves)
    env = PushTEnv()
    sides = []
    for expert_seed in range(3):
        obs, _ = env.reset(seed=0)
        expert = PushTExpert(env, seed=expert_seed)
        for _ in range(60):
            obs, _, term, trunc, _ = env.step(expert.act(obs))
            if term or trunc:
                break
        sides += expert.chosen_sides
    assert {-1, 1} <= set(sides)
    # the expert also works in a transformed (non-uniform) scene
    assert generate_episode(0, scene="RSP")["max_score"] > 0.9
