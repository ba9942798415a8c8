"""Object Covering: the coverage reward (exact, on synthetic clouds and on a cloth dropped on the box),
determinism, action checks, R/P/uniform-S scene transforms, and the scripted demonstrator."""

import numpy as np
import pytest

pytest.importorskip("pybullet")
from scipy.spatial import Delaunay  # noqa: E402

from equibot.envs.mobile.cover import ObjectCoveringEnv, box_coverage  # noqa: E402
from equibot.envs.ood import SceneTransform  # noqa: E402
from equibot.experts.mobile import generate_episode as generate_mobile_episode  # noqa: E402

from conftest import run_in_processes, selected  # noqa: E402

LO, HI = np.zeros(3), np.array([0.10, 0.07, 0.05])


def _box_corners(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def test_box_coverage_exact_on_synthetic_hulls():
    # a hull around the box covers all of it; one through its middle half of it; flat or disjoint nothing
    assert box_coverage(_box_corners(LO - 0.01, HI + 0.01), LO, HI) == 1.0
    half = _box_corners(LO - 0.01, np.array([0.05, 0.08, 0.06]))
    assert box_coverage(half, LO, HI) == pytest.approx(0.5, abs=1e-9)
    flat = np.random.default_rng(0).uniform(-0.2, 0.2, size=(50, 3)) * [1, 1, 0]
    assert box_coverage(flat, LO, HI) == 0.0
    assert box_coverage(_box_corners(HI + 0.01, HI + 0.1), LO, HI) == 0.0
    # a random hull: the exact volume agrees with a Monte Carlo estimate
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.02, 0.09, size=(40, 3))
    samples = rng.uniform(LO, HI, size=(200_000, 3))
    mc = float(np.mean(Delaunay(pts).find_simplex(samples) >= 0))
    assert box_coverage(pts, LO, HI) == pytest.approx(mc, abs=5e-3)


def test_reward_zero_at_start_one_with_the_cloth_draped_on_the_box():
    env = ObjectCoveringEnv(num_points=64)
    try:
        _, info = env.reset(seed=1)
        assert info["score"] == 0.0 and not info["success"]
        # the cloud sees both objects: the box and the cloth in front of it
        cloud = env.to_canonical(env.camera_cloud())
        assert cloud[:, 1].min() < -0.3 and cloud[:, 2].max() > 0.045
        # a cloth hull exactly as large as the box covers it, in the world frame of a transformed scene too
        assert env.coverage(env.to_world(_box_corners(*env.box_bounds()))) == pytest.approx(1.0)
        assert env.drop_cloth_on_box(steps=360) > 0.95
    finally:
        env.close()


def test_reward_is_invariant_under_the_scene_transform():
    g = SceneTransform(yaw=0.7, scale=np.array([1.2, 1.5, 1.1]), offset=np.array([0.3, -0.4, 0.0]))
    rng = np.random.default_rng(2)
    canonical_nodes = rng.uniform([-0.04, -0.04, 0.0], [0.04, 0.04, 0.06], size=(60, 3))
    values = []
    for transform in (SceneTransform.identity(), g):
        env = ObjectCoveringEnv(num_points=64)
        try:
            env.reset(seed=0, options={"scene_transform": transform})
            values.append(env.coverage(env.to_world(canonical_nodes)))
            # the box is built at its scaled size and world pose
            lo, hi = (np.array(v) for v in env.sim.getAABB(env._box, -1))
            corners = env.to_world(_box_corners(*env.box_bounds()))
            np.testing.assert_allclose(lo, corners.min(0), atol=3e-3)
            np.testing.assert_allclose(hi, corners.max(0), atol=3e-3)
        finally:
            env.close()
    assert 0.05 < values[0] < 0.95
    assert values[1] == pytest.approx(values[0], abs=1e-9)


@pytest.fixture(scope="module")
def demonstrations(request):
    """{seed: episode} for the selected demonstrator checks, two processes at a time.

    CI-sized: the sketch takes 29 steps; 36 leave 7 for the released cloth to settle (the full
    50-step episodes succeed too, see benchmarks/results-mobile-envs.md)."""
    seeds = selected(request, "test_object_covering_demonstrator_succeeds")
    kwargs = [dict(env_cls=ObjectCoveringEnv, seed=s, num_points=256, horizon=36) for s in seeds]
    return dict(zip(seeds, run_in_processes(generate_mobile_episode, kwargs)))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_object_covering_demonstrator_succeeds(seed, demonstrations):
    ep = demonstrations[seed]
    assert ep["success"], ep["score"]
    assert ep["pc"].shape == (ep["n_steps"], 256, 3) and ep["action"].shape == (ep["n_steps"], 14)


def test_registry_generate_episode_is_the_canonical_1024_point_demo():
    import inspect

    from equibot.tasks import get_task

    task = get_task("cover")
    assert inspect.signature(task.generate_episode).parameters.keys() == {"seed"}
    assert task.num_points == 1024
    assert ObjectCoveringEnv.task_name == "cover" and ObjectCoveringEnv.default_horizon >= 30
