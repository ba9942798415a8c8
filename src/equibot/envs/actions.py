"""Action validation shared by every environment: bad actions get a clear error *before* the
simulation is touched, so a NaN or a wrong shape never corrupts an episode."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_action(action: Any, size: int, meaning: str, env_name: str) -> np.ndarray:
    """``action`` as a float64 array of shape (size,), or a ValueError naming the problem.

    ``meaning`` describes the expected content (e.g. "the absolute target position (x, y, z)").
    """
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be numeric, an array of shape ({size},): {meaning}; got {action!r}") from None
    if a.shape != (size,):
        raise ValueError(f"action has shape {a.shape}, but {env_name} expects shape ({size},): {meaning}")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(
            f"action {a.tolist()} has non-finite entries (NaN or inf) at index {np.flatnonzero(bad).tolist()}; "
            "the environment state is unchanged"
        )
    return a
