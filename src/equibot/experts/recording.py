"""Recording a scripted expert's episode, shared by every demonstrator."""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np


def record_episode(env, obs: dict, act: Callable[[dict], np.ndarray], seed: int, t0: float,
                   recorded: Callable[[np.ndarray], np.ndarray] | None = None) -> dict[str, Any]:
    """Step ``env`` from ``obs`` (its observation after reset) with ``act(obs) -> action`` until the
    episode ends, recording the observation *before* each action.

    ``recorded(action) -> action`` gives the action that is stored for an executed one (default:
    the executed action itself). A demonstrator that perturbs its execution (exploration noise)
    records its unperturbed command this way, so the data shows the noisy states together with
    the command that corrects them, not the noise.

    Returns ``pc`` float32 [T, N, 3], ``state`` float32 [T, S], ``action`` float32 [T, A],
    ``success``, ``score`` (and ``max_score`` when the env reports one), ``seed``, ``n_steps`` and
    ``seconds`` (wall time since ``t0``).
    """
    pcs, states, actions = [], [], []
    terminated = truncated = False
    info: dict = {}
    while not (terminated or truncated):
        action = act(obs)
        pcs.append(obs["pc"])
        states.append(obs["state"])
        actions.append(np.asarray(action if recorded is None else recorded(action), dtype=np.float32))
        obs, _, terminated, truncated, info = env.step(action)
    out = {
        "pc": np.stack(pcs).astype(np.float32),
        "state": np.stack(states).astype(np.float32),
        "action": np.stack(actions),
        "success": bool(info["success"]),
        "score": float(info["score"]),
        "seed": int(seed),
        "n_steps": len(actions),
        "seconds": time.perf_counter() - t0,
    }
    if "max_score" in info:
        out["max_score"] = float(info["max_score"])
    return out
