"""The mobile bimanual tasks (Box Closing, Cloth Folding, Object Covering): determinism, rewards,
action checks, OOD scene transforms and the scripted demonstrators. Checks that hold for every
task are parametrised over :data:`ENVS`; Object Covering's own (its coverage reward) are in
test_mobile_cover.py."""

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")
from scipy.spatial import cKDTree  # noqa: E402

from equibot.envs.mobile.close import BoxClosingEnv  # noqa: E402
from equibot.envs.mobile.cover import ObjectCoveringEnv  # noqa: E402
from equibot.envs.mobile.fold import ClothFoldingEnv  # noqa: E402
from equibot.envs.ood import SceneTransform, get_setup  # noqa: E402
from equibot.experts.mobile import generate_episode  # noqa: E402

from conftest import run_in_processes, selected  # noqa: E402

ENVS = [BoxClosingEnv, ClothFoldingEnv, ObjectCoveringEnv]


def _action(rng: np.random.Generator) -> np.ndarray:
    a = np.zeros((2, 7))
    a[:, 0] = rng.uniform(size=2)
    a[:, 1:4] = rng.normal(0, 0.05, size=(2, 3))
    a[:, 4:] = rng.normal(0, 0.1, size=(2, 3))
    return a.reshape(-1)


@pytest.mark.parametrize("env_cls", ENVS)
def test_reset_and_step_are_deterministic(env_cls):
    env = env_cls(num_points=256)
    try:
        runs = []
        for _ in range(2):
            obs, _ = env.reset(seed=3)
            rng = np.random.default_rng(0)
            trace = [obs]
            for _ in range(2):
                obs, r, term, trunc, info = env.step(_action(rng))
                trace.append(obs)
            runs.append(trace)
        for a, b in zip(*runs):
            assert a["pc"].shape == (256, 3) and a["pc"].dtype == np.float32
            assert a["state"].shape == (26,) and a["state"].dtype == np.float32
            np.testing.assert_array_equal(a["pc"], b["pc"])
            np.testing.assert_array_equal(a["state"], b["state"])
        assert 0.0 <= info["score"] <= 1.0 and not term
    finally:
        env.close()


def test_a_step_without_the_camera_repeats_the_last_cloud_and_draws_nothing():
    rng = np.random.default_rng(0)
    actions = [_action(rng) for _ in range(3)]
    seeing, skipping = BoxClosingEnv(num_points=64), BoxClosingEnv(num_points=64)
    try:
        first, _ = seeing.reset(seed=2)
        first_b, _ = skipping.reset(seed=2)
        np.testing.assert_array_equal(first["pc"], first_b["pc"])
        seen = [seeing.step(a)[0] for a in actions[:2]]
        rng_state = skipping.np_random.bit_generator.state
        skipping.observe_clouds = False
        skipped = [skipping.step(a)[0] for a in actions[:2]]
        for obs_seen, obs_skipped in zip(seen, skipped):
            np.testing.assert_array_equal(obs_skipped["pc"], first["pc"])  # the reset's cloud, again
            np.testing.assert_array_equal(obs_skipped["state"], obs_seen["state"])  # the physics is the same
        assert not np.array_equal(seen[-1]["pc"], first["pc"])
        assert skipping.np_random.bit_generator.state == rng_state  # no subsampling draw
        skipping.observe_clouds = True
        obs = skipping.step(actions[2])[0]
        assert not np.array_equal(obs["pc"], first["pc"])
        np.testing.assert_array_equal(obs["state"], seeing.step(actions[2])[0]["state"])
    finally:
        seeing.close()
        skipping.close()


def test_state_layout_fields():
    env = BoxClosingEnv(num_points=64)
    try:
        obs, _ = env.reset(seed=0)
        s = obs["state"].reshape(2, 13)
        np.testing.assert_allclose(s[:, 9:12], [[0, 0, -1]] * 2)  # gravity
        np.testing.assert_allclose(s[:, 6:9], [[0, 0, -1]] * 2, atol=1e-3)  # hand points down
        np.testing.assert_allclose(np.linalg.norm(s[:, 3:6], axis=1), 1.0, atol=1e-4)
        assert np.all((s[:, 12] >= 0) & (s[:, 12] <= 1))
        # an angular velocity is in rad/s: 0.5 rad/s about z for one 0.2 s step turns the hand 0.1 rad
        a = np.zeros(14)
        a[6] = 0.5
        obs2, *_ = env.step(a)
        x0, x1 = s[0, 3:6], obs2["state"][3:6]
        angle = math.atan2(x0[0] * x1[1] - x0[1] * x1[0], float(x0 @ x1))
        assert angle == pytest.approx(0.1, abs=0.01)
    finally:
        env.close()


def test_box_closing_reward_low_at_start_one_when_closed():
    env = BoxClosingEnv(num_points=64)
    try:
        _, info = env.reset(seed=1)
        assert info["score"] < 0.5 and not info["success"]
        env.set_flap_angles([math.pi] * 3)
        assert env._score() == pytest.approx(1.0, abs=1e-6)
    finally:
        env.close()


def test_cloth_folding_reward_low_at_start_high_when_folded():
    env = ClothFoldingEnv(num_points=64)
    try:
        _, info = env.reset(seed=1)
        assert info["score"] < 0.05
        env.set_cloth_folded()
        assert env._score() > 0.95
    finally:
        env.close()


@pytest.mark.parametrize("env_cls", [BoxClosingEnv, ObjectCoveringEnv])  # rigid only / with a cloth
@pytest.mark.parametrize("bad", [np.full(14, np.nan), np.zeros(13), np.zeros((2, 7)), "go"])
def test_bad_action_raises_and_leaves_sim_unchanged(env_cls, bad):
    env = env_cls(num_points=64)
    try:
        env.reset(seed=0)
        env.step(np.zeros(14))
        before = env.sim_snapshot()
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
        after = env.sim_snapshot()
        assert before.keys() == after.keys()
        for k in before:
            np.testing.assert_array_equal(before[k], after[k], err_msg=k)
    finally:
        env.close()


def _full_obs(env_cls, seed, transform):
    env = env_cls(num_points=64)
    try:
        obs, _ = env.reset(seed=seed, options={"scene_transform": transform})
        return env.camera_cloud(), obs["state"].reshape(2, 13).astype(np.float64)
    finally:
        env.close()


@pytest.mark.parametrize("env_cls", ENVS)
@pytest.mark.parametrize("setup", ["R", "P", "S_uniform"])
def test_ood_transform_moves_cloud_and_state_with_the_scene(env_cls, setup):
    g = get_setup(setup).sample(np.random.default_rng(7), 1.0)
    assert not g.is_identity
    cloud0, state0 = _full_obs(env_cls, 5, SceneTransform.identity())
    cloud1, state1 = _full_obs(env_cls, 5, g)
    # the camera moves with the scene: the transformed scene looks the same, every point moved by g
    expected = g.apply_points(cloud0)
    assert abs(len(cloud1) - len(cloud0)) <= 0.02 * len(cloud0)
    d = cKDTree(cloud1).query(expected)[0]
    s = float(g.scale[0])
    assert np.percentile(d, 95) < 3e-3 * s and np.median(d) < 1e-3 * s
    # end-effector positions are points, rotation columns and gravity directions
    np.testing.assert_allclose(state1[:, :3], g.apply_points(state0[:, :3]), atol=2e-3 * s)
    R = g.rotation
    np.testing.assert_allclose(state1[:, 3:6], state0[:, 3:6] @ R.T, atol=2e-3)
    np.testing.assert_allclose(state1[:, 6:9], state0[:, 6:9] @ R.T, atol=2e-3)
    np.testing.assert_allclose(state1[:, 9:], state0[:, 9:])


def test_nonuniform_scale_builds_a_scaled_box():
    g = SceneTransform(scale=np.array([1.2, 1.5, 1.1]))
    env = BoxClosingEnv(num_points=64)
    try:
        env.reset(seed=0, options={"scene_transform": g})
        lo, hi = (np.array(v) for v in env.sim.getAABB(env._box, -1))
        np.testing.assert_allclose(hi - lo, [0.145 * 1.2, 0.12 * 1.5, 0.115 * 1.1], atol=3e-3)
    finally:
        env.close()


@pytest.fixture(scope="module")
def demonstrations(request):
    """{(env class, seed): episode} for the selected demonstrator checks below, two processes at a
    time (a Cloth Folding demonstration is about a minute of PyBullet on one core)."""
    cases = [(BoxClosingEnv, s) for s in selected(request, "test_box_closing_demonstrator_succeeds")]
    cases += [(ClothFoldingEnv, s) for s in selected(request, "test_cloth_folding_demonstrator_succeeds")]
    episodes = run_in_processes(generate_episode, [dict(env_cls=cls, seed=s, num_points=256) for cls, s in cases])
    return dict(zip(cases, episodes))


def test_the_mobile_demonstrators_leave_slack_in_the_horizon():
    """A policy that moves the demonstrator's way a little more slowly must still be able to finish:
    at 80 % of the recorded Box Closing demonstrator's pace (plan 94 of 100 steps) no episode
    succeeded (experiments/mobile/close/diagnostics/README.md)."""
    from equibot.experts.mobile import MobileExpert

    for cls in ENVS:
        env = cls(num_points=64)
        try:
            for seed in (0, 1):
                env.reset(seed=seed)
                assert MobileExpert(env, seed=seed + 1).plan_length <= 0.7 * env.horizon, cls.__name__
        finally:
            env.close()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_box_closing_demonstrator_succeeds(seed, demonstrations):
    ep = demonstrations[BoxClosingEnv, seed]
    assert ep["success"], ep["score"]
    assert ep["pc"].shape == (ep["n_steps"], 256, 3) and ep["action"].shape == (ep["n_steps"], 14)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_cloth_folding_demonstrator_succeeds(seed, demonstrations):
    ep = demonstrations[ClothFoldingEnv, seed]
    assert ep["success"], ep["score"]
    assert ep["state"].shape == (ep["n_steps"], 26)


def test_environments_do_not_import_the_demonstrators():
    """``equibot.envs.mobile`` stands alone: the task registry composes environment and expert."""
    import subprocess
    import sys

    code = ("import sys, equibot.envs.mobile.close, equibot.envs.mobile.cover, equibot.envs.mobile.fold; "
            "print(sorted(m for m in sys.modules if m.startswith('equibot.experts')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_experts_read_no_private_attribute_of_an_environment():
    """The scripted demonstrators use an environment's public API only (``env._x`` or ``self.env._x``)."""
    import ast
    from pathlib import Path

    import equibot.experts

    offences = []
    for path in sorted(Path(equibot.experts.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")):
                continue
            base = node.value
            is_env = (isinstance(base, ast.Name) and base.id == "env") or (
                isinstance(base, ast.Attribute) and base.attr in ("env", "unwrapped"))
            if is_env:
                offences.append(f"{path.name}:{node.lineno}: .{node.attr}")
    assert offences == []


def test_the_mobile_demonstrator_records_its_noise_free_command():
    """The stored action is the command that steers back to the plan (as the reference records it),
    the environment is stepped with that command plus the episode's noise: the two recording modes
    give the same trajectory, and their actions differ by exactly the noise of the expert's RNG."""
    from equibot.envs.mobile.base import CONTROL_HZ
    from equibot.experts.mobile import MobileExpert

    seed, horizon = 3, 12
    command = generate_episode(BoxClosingEnv, seed, num_points=64, horizon=horizon)
    executed = generate_episode(BoxClosingEnv, seed, num_points=64, horizon=horizon, record="executed")
    np.testing.assert_array_equal(command["state"], executed["state"])
    env = BoxClosingEnv(num_points=64, horizon=horizon)
    try:
        env.reset(seed=seed)
        expert = MobileExpert(env, seed=seed + 1)
        plan = expert.plan_points
    finally:
        env.close()
    rng = np.random.default_rng(seed + 1)
    std = 0.02 * rng.uniform()
    assert std > 0
    for t in range(horizon):
        a_cmd, a_exe = command["action"][t].reshape(2, 7), executed["action"][t].reshape(2, 7)
        eef = command["state"][t].reshape(2, 13)[:, :3].astype(np.float64)
        np.testing.assert_allclose(a_cmd[:, 1:4], np.clip((plan[t] - eef) * CONTROL_HZ, -1, 1), atol=1e-5)
        np.testing.assert_allclose(a_exe[:, 1:4] - a_cmd[:, 1:4], rng.normal(0.0, std, size=(2, 3)), atol=1e-5)
        np.testing.assert_array_equal(a_exe[:, [0, 4, 5, 6]], a_cmd[:, [0, 4, 5, 6]])
    with pytest.raises(ValueError, match="record"):
        generate_episode(BoxClosingEnv, seed, num_points=64, horizon=2, record="noisy")


def test_demos_will_not_continue_a_store_of_the_earlier_demonstrator(tmp_path):
    """A Box Closing store written before the demonstrator recorded its noise-free command (no
    ``demonstrator`` in its generator attributes) is not continued with the new kind of episode."""
    from equibot.cli import generate_demos
    from equibot.data.store import EpisodeStore
    from equibot.tasks import get_task

    task = get_task("close")
    path = tmp_path / "close.zarr"
    EpisodeStore.create(path, task.state_layout, task.action_layout, num_points=task.num_points,
                        generator={"task": "close", "generator": "scripted expert"},
                        extra_keys={"episode_seed": ((), np.int64)}).close()
    with pytest.raises(SystemExit, match="another version of the 'close' demonstrator.*new --out"):
        generate_demos("close", 1, path, workers=1, progress=False)
    new = tmp_path / "new.zarr"
    EpisodeStore.create(new, task.state_layout, task.action_layout, num_points=task.num_points,
                        generator={"task": "close", "demonstrator": task.demonstrator},
                        extra_keys={"episode_seed": ((), np.int64)}).close()
    assert generate_demos("close", 0, new, workers=1, progress=False)["episodes"] == 0


def test_box_closing_presets_use_the_mean_action_scale_and_a_256_point_cloud():
    """Box Closing's task settings (the validation pilot's): EquiBot's joint action scale from the mean
    action norm, clipped at the data's largest action; every method (and the ablations and EquivAct,
    which take EquiBot's settings) sees 256 points. The other mobile tasks keep the shared settings."""
    from equibot.tasks import METHODS, build_policy, get_task

    close = get_task("close")
    small = {"equibot": dict(down_dims=(16, 32)), "equibot_no_scale": dict(down_dims=(16, 32)), "equivact": {}}
    for name, sizes in small.items():
        cfg = build_policy(close, METHODS[name], **sizes).config
        assert (cfg.action_scale_stat, cfg.clip_sample_range_from_data, cfg.num_points) == ("mean", True, 256)
    for name in ("dp", "dp_aug", "dp3"):
        assert build_policy(close, METHODS[name], down_dims=(16, 32)).config.num_points == 256
    fold = build_policy(get_task("fold"), METHODS["equibot"], down_dims=(16, 32)).config
    assert (fold.action_scale_stat, fold.clip_sample_range_from_data, fold.num_points) == ("max", False, 1024)


def test_a_replaced_plan_is_what_the_demonstrator_follows():
    """``MobileExpert.plan`` is a copy; ``replace_plan`` steers the next step to the new targets and
    refuses malformed plans (the perturbation diagnostics use it instead of the private plan)."""
    from equibot.envs.mobile.base import CONTROL_HZ
    from equibot.experts.mobile import MobileExpert

    env = BoxClosingEnv(num_points=64, horizon=4)
    try:
        obs, _ = env.reset(seed=5)
        expert = MobileExpert(env, seed=6, noise=0.0)
        plan = expert.plan
        before = expert.plan_points[0].copy()
        plan[0][0][:] += 1.0  # editing the copy changes nothing
        np.testing.assert_array_equal(expert.plan_points[0], before)
        lifted = [(point + np.array([0.0, 0.0, 0.01]), grip) for point, grip in expert.plan]
        expert.replace_plan(lifted)
        eef = obs["state"].reshape(2, 13)[:, :3].astype(np.float64)
        action = expert.act(obs).reshape(2, 7)
        np.testing.assert_allclose(action[:, 1:4], np.clip((lifted[0][0] - eef) * CONTROL_HZ, -1, 1), rtol=1e-12)
        with pytest.raises(ValueError, match="plan step 0"):
            expert.replace_plan([(np.zeros(3), np.zeros(2))])
        with pytest.raises(ValueError, match="at least one step"):
            expert.replace_plan([])
    finally:
        env.close()
