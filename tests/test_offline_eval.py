"""Held-out action error (equibot.evaluation.offline): masking of padded steps and per-field errors."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from equibot.data.store import EpisodeStore
from equibot.evaluation.offline import heldout_action_error
from equibot.geometry import Layout

STATE = Layout([("pos", "point", 3)])
ACTION = Layout([("grip", "scalar", 1), ("vel", "vector", 3)])


class ConstantPolicy:
    """Predicts the same action everywhere; records the generator it was given."""

    def __init__(self, value):
        self.config = SimpleNamespace(obs_horizon=2, pred_horizon=6, action_horizon=3, num_points=8, action_layout=ACTION)
        self.value = torch.as_tensor(value, dtype=torch.float32)
        self.training = True

    def eval(self):
        self.training = False

    def train(self, mode=True):
        self.training = mode

    def predict_action_chunk(self, obs, generator=None):
        assert isinstance(generator, torch.Generator) and not self.training
        b = obs["pc"].shape[0]
        return self.value.expand(b, 6, 4).clone()


@pytest.fixture
def store(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "demos.zarr"
    s = EpisodeStore.create(path, STATE, ACTION, num_points=8)
    for t in (5, 2, 7):
        s.append_episode(rng.normal(size=(t, 8, 3)).astype(np.float32), rng.normal(size=(t, 3)).astype(np.float32),
                         rng.normal(size=(t, 4)).astype(np.float32))
    s.close()
    return path


def _expected(path, episodes, value):
    s = EpisodeStore.open(path, "r")
    data = s.load(["action"])["action"]
    lengths = s.episode_lengths
    s.close()
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    grip, vel = [], []
    for e in episodes:
        a = data[starts[e] : starts[e] + lengths[e]].astype(np.float64)
        for t in range(lengths[e]):
            steps = a[t : t + 3]  # the executed part, cut at the episode's end
            grip.append(np.abs(steps[:, 0] - value[0]).mean())
            vel.append(np.linalg.norm(steps[:, 1:] - value[1:], axis=1).mean())
    return np.array(grip), np.array(vel)


def test_errors_match_brute_force_and_skip_padding(store):
    value = np.array([0.5, 0.1, -0.2, 0.3])
    policy = ConstantPolicy(value)
    out = heldout_action_error(policy, store, episodes=[1, 2], num_windows=1000, seed=3, batch_size=4)
    grip, vel = _expected(store, [1, 2], value)
    assert out["windows"] == 9  # all frames of episodes 1 and 2 (2 + 7)
    assert out["fields"]["grip"]["mean"] == pytest.approx(grip.mean(), rel=1e-5)
    assert out["fields"]["vel"]["mean"] == pytest.approx(vel.mean(), rel=1e-5)
    assert out["fields"]["vel"]["std"] == pytest.approx(vel.std(), rel=1e-4)
    assert policy.training  # restored


def test_control_counting_padded_steps_would_change_the_number(store):
    """Control: with zero padding included the brute-force value differs, so the mask matters."""
    value = np.array([0.5, 0.1, -0.2, 0.3])
    out = heldout_action_error(ConstantPolicy(value), store, episodes=[1], num_windows=10, seed=0)
    s = EpisodeStore.open(store, "r")
    a = s.load(["action"])["action"][5:7].astype(np.float64)
    s.close()
    padded = np.concatenate([a, np.zeros((3, 4))])
    with_pad = np.mean([np.linalg.norm(padded[t : t + 3, 1:] - value[1:], axis=1).mean() for t in range(2)])
    assert abs(out["fields"]["vel"]["mean"] - with_pad) > 1e-3


def test_subset_of_windows_is_seeded(store):
    policy = ConstantPolicy(np.zeros(4))
    a = heldout_action_error(policy, store, episodes=[0, 1, 2], num_windows=5, seed=1)
    b = heldout_action_error(policy, store, episodes=[0, 1, 2], num_windows=5, seed=1)
    assert a == b and a["windows"] == 5


def test_constant_action_policy_is_a_valid_reference(store):
    value = np.array([0.5, 0.1, -0.2, 0.3])
    from equibot.evaluation.offline import ConstantActionPolicy

    ref = ConstantActionPolicy(ConstantPolicy(value).config, value)
    out = heldout_action_error(ref, store, episodes=[1, 2], num_windows=100, seed=3)
    grip, vel = _expected(store, [1, 2], value)
    assert out["fields"]["grip"]["mean"] == pytest.approx(grip.mean(), rel=1e-5)
    assert out["fields"]["vel"]["mean"] == pytest.approx(vel.mean(), rel=1e-5)


def test_executed_actions_positions_name_each_windows_episode_and_steps(store):
    """The returned (episode, step) of every executed action points at the demonstrated action it was
    compared with, in a subset of episodes out of order (so store and dataset indices differ)."""
    from equibot.evaluation.offline import executed_actions

    episodes = [2, 0]
    pred, target, valid, episode, step = executed_actions(ConstantPolicy([0.0] * 4), store, episodes, num_windows=100,
                                                           return_positions=True)
    s = EpisodeStore.open(store, "r")
    data, lengths = s.load(["action"])["action"], s.episode_lengths
    s.close()
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    assert len(target) == lengths[episodes].sum() and set(episode) == set(episodes)
    for w in range(len(target)):
        assert (step[w] == step[w, 0] + np.arange(3)).all()
        assert (valid[w] == (step[w] < lengths[episode[w]])).all()
        for k in np.flatnonzero(valid[w]):
            np.testing.assert_allclose(target[w, k], data[starts[episode[w]] + step[w, k]])
