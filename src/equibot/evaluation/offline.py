"""Offline evaluation: how well a policy predicts held-out demonstrations' actions.

Rollouts answer the question that matters (does the policy succeed?) but cost a simulated episode
each and say nothing until a policy is good enough to succeed. The held-out action
error is a cheap, graded companion: for windows of demonstrations the policy was *not* trained on,
sample an action chunk from the policy's observations and compare its first ``action_horizon``
actions (the part that would be executed) with the demonstrator's.

Per window the error is averaged over the executed steps, field by field of the action layout:
the Euclidean norm of the difference for geometric fields (e.g. linear velocity in m/s, angular
velocity in rad/s), the absolute difference for scalar fields (e.g. the gripper command). Steps
past an episode's end (padding) are excluded. Windows are drawn without replacement from all
frames of the chosen episodes with a fixed seed, and the diffusion noise is seeded too, so the
number is reproducible and every run is scored on the same windows.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..data.windows import WindowDataset

__all__ = ["executed_actions", "heldout_action_error", "ConstantActionPolicy"]


class ConstantActionPolicy(torch.nn.Module):
    """A reference for :func:`heldout_action_error`: predicts the same action at every step.

    With the training demonstrations' mean action it is the best constant predictor (in squared
    error), so a learned policy should beat it before its rollouts can be expected to work.

    Args:
        config: the compared policy's config (horizons, ``num_points``, ``action_layout``).
        action: float [A], the action to predict.
    """

    def __init__(self, config, action):
        super().__init__()
        self.config = config
        self.register_buffer("action", torch.as_tensor(action, dtype=torch.float32).reshape(-1))

    def predict_action_chunk(self, obs, generator=None):
        b = obs["pc"].shape[0]
        return self.action.expand(b, int(self.config.pred_horizon), -1).clone()


@torch.no_grad()
def executed_actions(
    policy,
    data: Path,
    episodes: Sequence[int],
    num_windows: int = 256,
    seed: int = 0,
    batch_size: int = 64,
    action_padding: str = "zero",
    return_positions: bool = False,
) -> tuple[np.ndarray, ...]:
    """The policy's executed actions next to the demonstrator's, on windows of the store.

    Windows are drawn without replacement from all frames of ``episodes`` with ``seed`` (all
    frames if fewer than ``num_windows``), the clouds' subsamples and the diffusion noise are
    seeded too, and the policy is called on ``batch_size`` windows at a time.

    Args:
        policy: has ``config`` (``obs_horizon``, ``pred_horizon``, ``action_horizon``,
            ``num_points``) and ``predict_action_chunk(obs, generator=...)`` returning [B, Hp, A]
            in the world frame.
        data: the episode store; ``episodes``: the episode indices to draw windows from.
        action_padding: the task's end-of-episode padding (padded steps are marked invalid).

    Returns:
        ``(predicted, demonstrated, valid)``: [n, Ha, A] float64 each, and [n, Ha] bool, False for
        steps past an episode's end. With ``return_positions``, also ``episode`` int64 [n] (the
        store's episode index of each window) and ``step`` int64 [n, Ha] (each executed action's
        step within its episode; steps past the end continue the count).
    """
    cfg = policy.config
    ds = WindowDataset(data, cfg.obs_horizon, cfg.pred_horizon, num_points=cfg.num_points,
                       action_padding=action_padding, episodes=list(episodes), seed=seed)
    if len(ds) == 0:
        raise ValueError(f"no frames in episodes {list(episodes)} of {data}")
    rng = np.random.default_rng(seed)
    picks = np.sort(rng.choice(len(ds), size=min(num_windows, len(ds)), replace=False))
    ha = int(cfg.action_horizon)
    gen = torch.Generator().manual_seed(int(seed))
    preds, targets, valids = [], [], []
    positions = np.array([ds.frame_position(int(i)) for i in picks], dtype=np.int64).reshape(-1, 2)
    was_training = policy.training
    policy.eval()
    try:  # gradients are off for the whole function (the decorator)
        for start in range(0, len(picks), batch_size):
            idx = picks[start : start + batch_size]
            samples = [ds[int(i)] for i in idx]
            obs = {k: torch.stack([s[k] for s in samples]) for k in ("pc", "state")}
            targets.append(torch.stack([s["action"] for s in samples])[:, :ha].double().numpy())
            preds.append(policy.predict_action_chunk(obs, generator=gen)[:, :ha].double().cpu().numpy())
            valids.append(np.stack([~ds.window_indices(int(i))[2][:ha] for i in idx]))
    finally:
        policy.train(was_training)
    out = (np.concatenate(preds), np.concatenate(targets), np.concatenate(valids))
    if return_positions:
        out += (positions[:, 0], positions[:, 1:] + np.arange(ha))
    return out


def heldout_action_error(
    policy,
    data: Path,
    episodes: Sequence[int],
    num_windows: int = 256,
    seed: int = 0,
    batch_size: int = 64,
    action_padding: str = "zero",
) -> dict:
    """Mean per-field error of the policy's executed actions against the demonstrations'.

    Args: as :func:`executed_actions` (``episodes``: the held-out ones); the policy's config also
    has ``action_layout``.

    Returns:
        ``{"windows": n, "fields": {name: {"mean", "std"}}}``: per field the mean and the population
        std over windows of the per-window average error.
    """
    pred, target, valid = executed_actions(policy, data, episodes, num_windows, seed, batch_size, action_padding)
    layout = policy.config.action_layout
    slices = layout.slices
    fields = {}
    for f in layout.fields:
        sl = slices[f.name]
        diff = pred[..., sl] - target[..., sl]
        err = np.linalg.norm(diff, axis=-1) if f.kind != "scalar" else np.abs(diff).mean(-1)
        e = (err * valid).sum(1) / valid.sum(1)
        fields[f.name] = {"mean": float(e.mean()), "std": float(e.std())}
    return {"windows": int(len(pred)), "fields": fields}
