"""experiments/mobile/diagnostics/closed_loop_trace.py: what its wrapper records and how an episode is summarised."""

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "mobile" / "diagnostics"))
from closed_loop_trace import TracedEnv, summarize_episode  # noqa: E402


class _Arms(gym.Env):
    """Two end-effectors that move by the action ([2, 3] m per step) in a scene shifted by +1 m in x, with flaps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(1,))
    action_space = gym.spaces.Box(-np.inf, np.inf, shape=(6,))

    def reset(self, *, seed=None, options=None):
        self.eef = np.array([[1.0, 0.0, 0.2], [1.5, 0.0, 0.3]])
        self.t = 0
        return np.zeros(1), {"score": 0.0}

    def step(self, action):
        self.eef = self.eef + np.asarray(action).reshape(2, 3)
        self.t += 1
        return np.zeros(1), 0.1 * self.t, False, self.t >= 3, {"score": 0.1 * self.t}

    def eef_positions(self):
        return self.eef

    def to_canonical(self, points):
        return points - np.array([1.0, 0.0, 0.0])

    def flap_angles(self):
        return np.radians([30.0 * self.t, 90.0 - 10.0 * self.t, 45.0])


def test_traced_env_records_canonical_positions_flaps_and_scores_per_seed():
    traces = {}
    env = TracedEnv(_Arms(), traces)
    env.reset(seed=7)
    for dz in (-0.05, -0.05, 0.08):
        env.step(np.array([0.0, 0.0, dz, 0.1, 0.0, 0.0]))
    trace = traces[7]
    assert len(trace) == 4  # the reset and three steps
    assert trace[0]["eef"] == [[0.0, 0.0, 0.2], [0.5, 0.0, 0.3]]  # canonical: the scene's +1 m undone
    assert trace[-1]["score"] == pytest.approx(0.3)
    assert trace[2]["flaps"] == pytest.approx([60.0, 70.0, 45.0])
    env.reset(seed=8)
    assert len(traces[8]) == 1 and len(traces[7]) == 4  # a new episode does not touch the last one

    s = summarize_episode(trace)
    env.reset(seed=7)
    assert len(traces[7]) == 1  # playing a seed again starts its trace afresh
    assert s["steps"] == 3 and s["score"] == pytest.approx(0.3)
    assert s["lowest_height_m"] == pytest.approx([0.1, 0.3])  # arm 0 went down 10 cm, then up
    assert s["path_length_m"] == pytest.approx([0.18, 0.3])
    assert s["final_flap_deg"] == pytest.approx([90.0, 60.0, 45.0])
    assert s["largest_flap_deg"] == pytest.approx([90.0, 90.0, 45.0])
