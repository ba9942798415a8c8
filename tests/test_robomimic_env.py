"""Robomimic Can / Square env (robosuite). Skipped where robosuite is not installed."""

import numpy as np
import pytest

pytest.importorskip("robosuite")  # MUJOCO_GL: see conftest.py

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


def _in_bin2(env, pc, margin=0.025):  # the walls stand a little outside bin_size
    se = env.suite_env
    lo = se.bin2_pos[:2] - se.bin_size[:2] / 2 - margin
    hi = se.bin2_pos[:2] + se.bin_size[:2] / 2 + margin
    return np.all((pc[:, :2] >= lo) & (pc[:, :2] <= hi), axis=1)


def test_can_point_cloud_on_can_and_goal_bin(can_env):
    obs, _ = can_env.reset(seed=1)
    pc = obs["pc"].astype(np.float64)
    assert pc.ndim == 2 and pc.shape[1] == 3 and obs["pc"].dtype == np.float32 and len(pc) >= 300
    c = _body_pos(can_env, "Can_main")
    on_can = (np.linalg.norm(pc[:, :2] - c[:2], axis=1) < 0.045) & (np.abs(pc[:, 2] - c[2]) < 0.07)
    in_bin = _in_bin2(can_env, pc)
    assert np.all(on_can | in_bin)  # nothing else: no robot, table or the other bin
    assert on_can.sum() >= 30 and in_bin.sum() > on_can.sum()
    can_pts = pc[on_can]
    ext = can_pts.max(0) - can_pts.min(0)
    assert 0.02 < ext[2] < 0.15 and ext[:2].max() < 0.09  # the can: r ~3.3 cm, h ~12 cm


def test_fixed_size_cloud_splits_points_between_objects():
    env = RobomimicEnv("can", num_points=256)
    try:
        obs, _ = env.reset(seed=1)
        pc = obs["pc"].astype(np.float64)
        c = _body_pos(env, "Can_main")
        on_can = np.linalg.norm(pc[:, :2] - c[:2], axis=1) < 0.045
        assert on_can.sum() == 128 and _in_bin2(env, pc[~on_can]).all()
    finally:
        env.close()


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


# ------------------------------------------------------------------------------- OOD scenes
from equibot.envs.ood import SceneTransform  # noqa: E402


def _transform(yaw=0.0, scale=1.0, offset=(0.0, 0.0, 0.0), env=None):
    return SceneTransform(yaw=yaw, scale=np.full(3, scale), offset=np.asarray(offset, float), center=env.center)


@pytest.mark.parametrize("kind", ["R", "P", "S_uniform"])
def test_scene_transform_moves_observations_exactly(can_env, kind):
    t = {"R": dict(yaw=1.1), "P": dict(offset=(0.4, -0.3, 0.0)), "S_uniform": dict(scale=1.6)}[kind]
    T = _transform(env=can_env, **t)
    g = T.as_sim3()
    act = np.array([0.0, 0.15, -0.1, 0.05, 0.0, 0.2, 0.4])
    obs0, _ = can_env.reset(seed=5)
    step0 = can_env.step(act)[0]
    obs1, _ = can_env.reset(seed=5, options={"scene_transform": T})
    assert can_env.scene_transform is T
    # the policy acts in the moved scene: the same motion, expressed there, is g . act
    step1 = can_env.step(g.apply(ROBOMIMIC_ACTION_LAYOUT, act))[0]
    for a, b in ((obs0, obs1), (step0, step1)):
        np.testing.assert_allclose(b["pc"], g.apply_points(a["pc"].astype(np.float64)), atol=2e-5)
        np.testing.assert_allclose(b["state"], g.apply(ROBOMIMIC_STATE_LAYOUT, a["state"].astype(np.float64)), atol=2e-5)


def test_scene_transform_control_wrong_action_frame_differs(can_env):
    """Control: sending the untransformed action into the rotated scene gives a different motion."""
    T = _transform(env=can_env, yaw=1.1)
    g = T.as_sim3()
    act = np.array([0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0])
    can_env.reset(seed=5)
    step0 = can_env.step(act)[0]
    can_env.reset(seed=5, options={"scene_transform": T})
    step1 = can_env.step(act)[0]
    err = np.abs(step1["state"][:3] - g.apply_points(step0["state"][:3].astype(np.float64))).max()
    assert err > 1e-3


def test_setups_share_the_simulated_scene():
    envs = {name: RobomimicEnv("can", num_points=64, scene=name) for name in ("original", "R", "P", "RSP_uniform")}
    try:
        qpos, transforms = {}, {}
        for name, env in envs.items():
            env.reset(seed=11)
            qpos[name] = env.suite_env.sim.data.qpos.copy()
            transforms[name] = env.scene_transform
        for name in envs:
            np.testing.assert_array_equal(qpos[name], qpos["original"])
        assert transforms["original"].is_identity
        assert transforms["R"].yaw != 0 and np.all(transforms["R"].offset == 0) and np.all(transforms["R"].scale == 1)
        assert transforms["P"].yaw == 0 and np.linalg.norm(transforms["P"].offset) > 0
        rsp = transforms["RSP_uniform"]
        assert rsp.yaw == transforms["R"].yaw and np.array_equal(rsp.offset, transforms["P"].offset)
        assert rsp.is_similarity and 1.0 <= rsp.scale[0] <= 2.0
    finally:
        for env in envs.values():
            env.close()


@pytest.mark.parametrize("setup", ["S", "RSP"])
def test_non_uniform_scale_is_refused_with_the_alternative(setup):
    with pytest.raises(ValueError, match="S_uniform"):
        RobomimicEnv("can", scene=setup)


def test_rgb_render(can_env):
    env = RobomimicEnv("can", num_points=32, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 5
    finally:
        env.close()
    assert can_env.render() is None  # no render_mode: nothing rendered


def test_an_object_out_of_view_is_observed_where_it_was_last_seen():
    env = RobomimicEnv("can", num_points=None)
    try:
        obs, info = env.reset(seed=2)
        assert info["occluded_objects"] == 0
        can = _body_pos(env, "Can_main")
        seen = obs["pc"][np.linalg.norm(obs["pc"][:, :2] - can[:2], axis=1) < 0.05]
        assert len(seen) > 30
        # take the can out of every camera's view (far below the floor) and hold it there
        sim = env.suite_env.sim
        adr = sim.model.get_joint_qpos_addr(env.suite_env.objects[env.suite_env.object_id].joints[0])[0]
        sim.data.qpos[adr : adr + 3] = [0.0, 0.0, -5.0]
        sim.forward()
        obs, _, _, _, info = env.step(np.zeros(7))
        assert info["occluded_objects"] == 1
        near = obs["pc"][np.linalg.norm(obs["pc"][:, :2] - can[:2], axis=1) < 0.05]
        np.testing.assert_array_equal(np.sort(near, axis=0), np.sort(seen, axis=0))
    finally:
        env.close()


def test_one_pass_depth_and_segmentation_equal_the_renderers_two_passes(square_env):
    from equibot.envs.mujoco_camera import render_depth_and_segmentation, render_depth_and_segmentation_two_pass

    square_env.reset(seed=2)
    square_env.step(np.array([0.3, -0.2, -0.4, 0.1, 0.0, 0.2, 1.0], dtype=np.float32))
    data = square_env.suite_env.sim.data._data
    depth, seg = render_depth_and_segmentation(square_env._renderer, data, square_env._cam_id)
    depth2, seg2 = render_depth_and_segmentation_two_pass(square_env._renderer, data, square_env._cam_id)
    assert depth.dtype == depth2.dtype == np.float32 and seg.shape == seg2.shape == depth.shape + (2,)
    np.testing.assert_array_equal(depth, depth2)
    np.testing.assert_array_equal(seg, seg2)
    assert np.ptp(depth) > 0.1 and len(np.unique(seg[..., 0])) > 5  # a real scene, not a blank image


_WORKERS_AFTER_RENDERING = r"""
import dataclasses
import torch
from types import SimpleNamespace
from equibot.envs.robomimic import RobomimicEnv
from equibot.evaluation.rollout import evaluate
from equibot.tasks import get_task

class StandStill:
    config = SimpleNamespace(obs_horizon=2, pred_horizon=4, action_horizon=2, num_points=64)
    def predict_action_chunk(self, obs, initial_noise=None):
        return torch.zeros(obs["pc"].shape[0], 4, 7)

if __name__ == "__main__":  # the workers are spawned: they import this file as a module
    env = RobomimicEnv("can")
    env.reset(seed=0)  # renders in this process: the GL library now runs threads here
    task = dataclasses.replace(get_task("can"), max_episode_steps=3)
    res = evaluate(StandStill(), task, "original", [0, 1], num_workers=2, progress=False)
    assert [r["steps"] for r in res] == [3, 3], res
    print("ok")
"""


def test_evaluation_workers_start_after_the_parent_rendered(tmp_path):
    """Episode workers must not be forked from a process that has rendered: a forked worker
    inherits the software rasteriser's state without its threads and waits forever on its first
    frame. Run in a subprocess so that a regression fails on the timeout instead of hanging."""
    import os
    import subprocess
    import sys

    script = tmp_path / "workers.py"
    script.write_text(_WORKERS_AFTER_RENDERING)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("evaluation with 2 workers hung after the parent process had rendered (forked workers?)")
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-2000:]


def test_skipping_the_camera_repeats_the_last_cloud_and_draws_nothing():
    env = RobomimicEnv("can", num_points=64, scene="R")
    try:
        first, _ = env.reset(seed=3)
        renders = []
        real = env._render_pc
        env._render_pc = lambda: (renders.append(1), real())[1]
        rng_state = env.np_random.bit_generator.state
        env.observe_clouds = False
        up = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
        for _ in range(2):
            obs = env.step(up)[0]
            np.testing.assert_array_equal(obs["pc"], first["pc"])  # the reset's cloud, in the scene frame
            expected = env.scene_transform.as_sim3().apply(ROBOMIMIC_STATE_LAYOUT, env._state()).astype(np.float32)
            np.testing.assert_array_equal(obs["state"], expected)  # the state is current
        assert not np.allclose(obs["state"], first["state"])
        assert renders == [] and env.np_random.bit_generator.state == rng_state
        env.observe_clouds = True
        obs = env.step(up)[0]
        assert renders == [1] and not np.array_equal(obs["pc"], first["pc"])
        env.observe_clouds = False
        env.reset(seed=3)  # a reset always renders, whatever the switch
        assert renders == [1, 1]
    finally:
        env.close()
