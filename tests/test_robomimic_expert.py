"""The scripted robomimic Can and Square demonstrators (need robosuite; skipped without it)."""

import numpy as np
import pytest

pytest.importorskip("robosuite")

from equibot.experts.robomimic import generate_episode  # noqa: E402

from conftest import run_in_processes  # noqa: E402


@pytest.fixture(scope="module")
def episodes():
    return run_in_processes(generate_episode, [dict(task="can", seed=s, num_points=64, max_steps=250) for s in (0, 1, 2)])


def test_can_expert_succeeds(episodes):
    assert sum(ep["success"] for ep in episodes) >= 2, [(ep["seed"], ep["success"], ep["n_steps"]) for ep in episodes]


def test_can_episode_dict(episodes):
    ep = episodes[0]
    t = ep["n_steps"]
    assert t >= 1
    assert ep["pc"].shape == (t, 64, 3) and ep["pc"].dtype == np.float32
    assert ep["state"].shape == (t, 13) and ep["state"].dtype == np.float32
    assert ep["action"].shape == (t, 7) and ep["action"].dtype == np.float32
    assert np.isfinite(ep["action"]).all() and np.isfinite(ep["state"]).all()
    assert set(np.unique(ep["action"][:, 0])) <= {0.0, 1.0}
    assert isinstance(ep["success"], bool) and ep["score"] == (1.0 if ep["success"] else 0.0)
    assert ep["seed"] == 0 and ep["seconds"] > 0
    # different seeds give different demonstrations
    assert not np.allclose(episodes[0]["state"][0], episodes[1]["state"][0])


@pytest.fixture(scope="module")
def square_episodes():
    return run_in_processes(generate_episode, [dict(task="square", seed=s, num_points=64, max_steps=250) for s in (100, 101, 102)])


def test_square_expert_succeeds(square_episodes):
    summary = [(ep["seed"], ep["success"], ep["n_steps"]) for ep in square_episodes]
    assert sum(ep["success"] for ep in square_episodes) >= 2, summary
    ep = square_episodes[0]
    t = ep["n_steps"]
    assert ep["pc"].shape == (t, 64, 3) and ep["state"].shape == (t, 13) and ep["action"].shape == (t, 7)
    assert np.isfinite(ep["action"]).all() and set(np.unique(ep["action"][:, 0])) <= {0.0, 1.0}
    # the randomised demonstrations differ
    assert not np.allclose(square_episodes[0]["action"][:20], square_episodes[1]["action"][:20])
