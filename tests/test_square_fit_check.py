"""experiments/robomimic/diagnostics/square_fit_check.py: the demonstration windows it builds and its agreement scores."""

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "robomimic" / "diagnostics"))
from square_fit_check import fit_stats, windows  # noqa: E402

from equibot.data.store import EpisodeStore  # noqa: E402
from equibot.layouts import EEF_STATE, EEF_VELOCITY_ACTION  # noqa: E402

N = 8


def _store(path, lengths=(6, 4)):
    """Episodes whose frame t of episode e has state[0] = 100 e + t and yaw rate ±(1 + t) (sign alternating)."""
    store = EpisodeStore.create(path, EEF_STATE, EEF_VELOCITY_ACTION, N)
    for e, T in enumerate(lengths):
        code = 100.0 * e + np.arange(T)
        state = np.zeros((T, EEF_STATE.size))
        state[:, 0] = code
        action = np.zeros((T, EEF_VELOCITY_ACTION.size))
        action[:, 6] = (1.0 + np.arange(T)) * np.where(np.arange(T) % 2 == 0, 1.0, -1.0)
        store.append_episode(pc=np.repeat(code[:, None, None], N, axis=1) * np.ones((T, N, 3)), state=state, action=action)
    return store


def test_windows_pad_the_start_and_skip_steps_past_the_end(tmp_path):
    _store(tmp_path / "s.zarr")
    w = windows(tmp_path / "s.zarr", [0, 1], [0, 3, 5], obs_horizon=2)
    # episode 0: t = 0, 3, 5; episode 1 (4 frames): t = 0, 3 (5 is past its end)
    assert w["time"].tolist() == [0, 3, 5, 0, 3]
    assert w["state"][:, :, 0].tolist() == [[0, 0], [2, 3], [4, 5], [100, 100], [102, 103]]  # oldest first, padded
    assert w["pc"].shape == (5, 2, N, 3) and w["pc"][1, 0, 0, 0] == 2
    assert w["action"][:, 6].tolist() == [1, -4, -6, 1, -4]


class _Replay:
    """A stand-in policy whose chunk starts with the demonstration's action (or, flipped, its mirror
    image in yaw with the gripper closed)."""

    def __init__(self, demo_action, flip=False):
        self.demo, self.flip = torch.as_tensor(demo_action, dtype=torch.float32), flip

    def predict_action_chunk(self, obs, generator=None):
        a = self.demo.clone()
        if self.flip:
            a[:, 6] = -a[:, 6]
            a[:, 0] = 1.0
        return a[:, None].repeat(1, 16, 1)


def test_fit_stats_scores_a_perfect_policy_one_and_a_mirrored_one_zero(tmp_path):
    _store(tmp_path / "s.zarr")
    w = windows(tmp_path / "s.zarr", [0, 1], [0, 1, 2, 3], obs_horizon=2)
    good = fit_stats(_Replay(w["action"]), w, samples=2)
    assert good["wz_sign_agreement"] == 1.0 and good["wz_corr"] == 1.0 and good["wz_mae"] == 0.0
    assert set(good["wz_sign_agreement_by_time"]) == {0, 1, 2, 3} and good["early_close"] == 0.0
    bad = fit_stats(_Replay(w["action"], flip=True), w, samples=2)  # the control: turns the other way
    assert bad["wz_sign_agreement"] == 0.0 and bad["wz_corr"] == -1.0 and bad["early_close"] == 1.0


def test_a_store_with_another_action_layout_is_refused(tmp_path):
    import subprocess

    from equibot.geometry import Layout

    store = EpisodeStore.create(tmp_path / "p.zarr", EEF_STATE, Layout([("vel", "vector")]), N)
    store.append_episode(pc=np.zeros((3, N, 3)), state=np.zeros((3, EEF_STATE.size)), action=np.zeros((3, 3)))
    script = Path(__file__).resolve().parents[1] / "experiments" / "robomimic" / "diagnostics" / "square_fit_check.py"
    r = subprocess.run([sys.executable, str(script), "--store", str(tmp_path / "p.zarr"), "--policy", "x",
                        "--out", str(tmp_path / "o.json")], capture_output=True, text=True)
    assert r.returncode != 0 and "robomimic layouts" in r.stderr and "Traceback" not in r.stderr
