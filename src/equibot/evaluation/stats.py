"""Summary statistics of a pool of evaluation episodes.

The paper reports mean ± std of the episode score over all rollouts of a method in a setup
(3 training seeds × 5 checkpoints × 10 episodes = 150 in the reference). :func:`summarize` gives
that, the success rate, and 95 % intervals: the Wilson score interval for the success rate and
the normal approximation ``mean ± 1.96 · std / sqrt(n)`` for the mean score.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

__all__ = ["paired_difference", "summarize", "wilson_interval", "Z95"]

#: The two-sided 95 % standard normal quantile, rounded as usual (1.95996...).
Z95 = 1.96


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / n``.

    ``centre = (p + z²/2n) / (1 + z²/n)``, ``half = z / (1 + z²/n) · sqrt(p(1-p)/n + z²/4n²)``;
    it stays inside [0, 1] and is sensible at p = 0 or 1 (unlike the normal approximation).
    """
    if n <= 0:
        raise ValueError("the Wilson interval needs n >= 1 trials")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n={n}], got {successes}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(episodes: Sequence[dict]) -> dict:
    """Summarise episode dicts (each with ``"score"`` and ``"success"``).

    Returns ``{"mean", "std", "success_rate", "n", "success_ci95": [lo, hi], "mean_ci95": [lo, hi]}``:

    - ``std`` is the *population* standard deviation over the episodes (``ddof=0``), as numpy's
      default and the reference's ``np.std`` of the pooled rewards;
    - ``success_ci95`` is the Wilson score interval (z = 1.96) of the success rate;
    - ``mean_ci95`` is the normal approximation ``mean ± 1.96 · std / sqrt(n)`` (with the same
      ddof=0 ``std``).
    """
    if len(episodes) == 0:
        raise ValueError("cannot summarise an empty list of episodes")
    try:
        scores = np.array([float(e["score"]) for e in episodes], dtype=np.float64)
        succ = np.array([bool(e["success"]) for e in episodes], dtype=bool)
    except KeyError as e:
        raise KeyError(f"every episode dict needs 'score' and 'success' entries; one lacks {e}") from None
    if not np.all(np.isfinite(scores)):
        raise ValueError("episode scores must be finite")
    n = int(scores.size)
    mean = float(scores.mean())
    std = float(scores.std(ddof=0))
    k = int(succ.sum())
    half = Z95 * std / math.sqrt(n)
    lo, hi = wilson_interval(k, n)
    return {
        "mean": mean,
        "std": std,
        "success_rate": k / n,
        "n": n,
        "success_ci95": [lo, hi],
        "mean_ci95": [mean - half, mean + half],
    }


def paired_difference(scores: Mapping[int, float], base: Mapping[int, float], tie: float = 1e-9) -> dict:
    """``scores - base`` episode by episode over the episode seeds both have (the same scene, and
    the same diffusion noise where the evaluation fixes it, so the scenes' own difficulty cancels).

    Returns ``{"n", "mean", "sem", "higher", "lower", "per_episode"}``: the mean difference, its
    standard error ``std(ddof=1) / sqrt(n)`` (None for n < 2), how many differences exceed ``tie``
    either way, and the differences in seed order. Raises ValueError if no seed is shared.
    """
    seeds = sorted(set(scores) & set(base))
    if not seeds:
        raise ValueError("the two sets of episodes share no episode seed; paired differences need the same seeds")
    d = np.array([float(scores[s]) - float(base[s]) for s in seeds], dtype=np.float64)
    return {
        "n": len(d),
        "mean": float(d.mean()),
        "sem": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None,
        "higher": int((d > tie).sum()),
        "lower": int((d < -tie).sum()),
        "per_episode": [float(v) for v in d],
    }
