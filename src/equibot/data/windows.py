"""Windowed training samples from an :class:`~equibot.data.store.EpisodeStore`.

There is one sample per frame ``t`` of every chosen episode. With ``Ho = obs_horizon`` and
``Hp = pred_horizon`` a sample holds

- observations at frames ``t-(Ho-1) ... t``, clipped to the episode (at its start, frame 0 repeats);
- actions at frames ``t ... t+Hp-1``; past the episode's last frame they are padded according to
  ``action_padding``: ``"repeat"`` repeats the last action (right for absolute position targets, and
  what the reference implementation does), ``"zero"`` pads with zeros (right for velocity actions).

Each observed frame's cloud is subsampled to ``num_points`` points *without* replacement,
independently per frame and per call. If a frame has fewer points than asked for, all of its points
are kept and the rest are drawn with replacement (with a one-time warning). With
``num_points=None`` (or equal to the store's N) the clouds are returned whole.

Randomness comes from a per-process numpy Generator created on first use: in the main process it is
seeded from ``seed``; in a DataLoader worker from ``(seed, worker id, worker seed)``, where the worker
seed is the DataLoader's per-epoch base seed plus the worker id. Runs are therefore reproducible given
``seed`` and torch's seed (``torch.manual_seed`` or the DataLoader's ``generator``), and every epoch
and worker draws fresh subsamples.

Samples are dicts of float32 tensors: ``pc`` [Ho, num_points, 3], ``state`` [Ho, S],
``action`` [Hp, A]; a DataLoader batches them to [B, Ho, num_points, 3], [B, Ho, S] and [B, Hp, A].
"""

from __future__ import annotations

import os
import warnings
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from equibot.data.store import EpisodeStore, StoreError
from equibot.geometry import Layout

__all__ = ["WindowDataset"]

_KEYS = ("pc", "state", "action")


class WindowDataset(Dataset):
    """Fixed-length windows over the frames of a store's episodes, held in memory.

    Args:
        store_or_path: an open :class:`EpisodeStore` or the path of one (opened read-only).
        obs_horizon: Ho, observation frames per sample (>= 1).
        pred_horizon: Hp, action frames per sample (>= 1).
        num_points: points per cloud in a sample; ``None`` keeps the store's N.
        action_padding: ``"repeat"`` or ``"zero"``, how actions past an episode's end are padded.
        episodes: store indices of the episodes to use (e.g. ``range(K)`` for the first K demos);
            ``None`` uses all. Order is kept; repeats are not allowed.
        seed: seed of the point-subsampling RNG.
    """

    def __init__(
        self,
        store_or_path: EpisodeStore | str | os.PathLike,
        obs_horizon: int = 2,
        pred_horizon: int = 16,
        num_points: int | None = None,
        action_padding: str = "repeat",
        episodes: Sequence[int] | None = None,
        seed: int = 0,
    ):
        for name, value in (("obs_horizon", obs_horizon), ("pred_horizon", pred_horizon)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} is {value!r}; it must be a positive integer")
        if num_points is not None and (not isinstance(num_points, (int, np.integer)) or num_points < 1):
            raise ValueError(f"num_points is {num_points!r}; it must be a positive integer or None (keep all)")
        if action_padding not in ("repeat", "zero"):
            raise ValueError(
                f"action_padding is {action_padding!r}; use 'repeat' (absolute targets) or 'zero' (velocities)"
            )
        store = store_or_path if isinstance(store_or_path, EpisodeStore) else EpisodeStore.open(store_or_path, "r")
        self.obs_horizon = int(obs_horizon)
        self.pred_horizon = int(pred_horizon)
        self.action_padding = action_padding
        self.seed = int(seed)
        self.source = str(store.path)
        self._state_layout = store.state_layout
        self._action_layout = store.action_layout
        self.store_num_points = store.num_points
        self.num_points = None if num_points is None or num_points == store.num_points else int(num_points)

        n_store = store.num_episodes
        if n_store == 0:
            raise StoreError(f"the episode store at {store.path} has no episodes; generate demos first (`equibot demos`)")
        if episodes is None:
            chosen = list(range(n_store))
        else:
            if isinstance(episodes, (int, np.integer)):
                raise TypeError(f"episodes is the integer {episodes}; pass a list of indices, e.g. range({episodes}) for the first {episodes}")
            chosen = [int(e) for e in episodes]
            if not chosen:
                raise ValueError("episodes is empty; choose at least one episode (or None for all)")
            bad = [e for e in chosen if not 0 <= e < n_store]
            if bad:
                shown = f"{bad}" if len(bad) <= 5 else f"[{', '.join(map(str, bad[:5]))}, ...] ({len(bad)} indices)"
                raise IndexError(f"episode indices {shown} are out of range; the store at {store.path} has {n_store} episodes (0..{n_store - 1})")
            if len(set(chosen)) != len(chosen):
                raise ValueError(f"episodes {chosen} has repeated indices; each episode may be chosen once")
        self.episodes = chosen

        ranges = [store.episode_range(e) for e in chosen]
        lengths = np.array([b - a for a, b in ranges], dtype=np.int64)
        short = [e for e, n in zip(chosen, lengths) if n < 1]
        if short:
            raise StoreError(f"episodes {short} of {store.path} have fewer than 1 frame; every episode needs at least one")
        full = store.load(_KEYS)
        if chosen == list(range(n_store)):
            data = full
        else:
            frames = np.concatenate([np.arange(a, b) for a, b in ranges])
            data = {k: v[frames] for k, v in full.items()}
        for v in data.values():
            v.setflags(write=False)
        self._data = data
        self._lengths = lengths
        self._ends = np.cumsum(lengths)
        starts = self._ends - lengths
        self._start = np.repeat(starts, lengths)  # [F] first frame of each frame's episode
        self._last = np.repeat(self._ends - 1, lengths)  # [F] last frame of each frame's episode
        self._rng: np.random.Generator | None = None
        self._rng_owner: tuple[int, int | None] | None = None
        if self.num_points is not None and self.num_points > self.store_num_points:
            warnings.warn(
                f"num_points={self.num_points} but the store's clouds have {self.store_num_points} points; "
                "each cloud keeps all its points and the rest are drawn with replacement",
                stacklevel=2,
            )

    # ---- metadata --------------------------------------------------------------------------
    @property
    def state_layout(self) -> Layout:
        return self._state_layout

    @property
    def action_layout(self) -> Layout:
        return self._action_layout

    @property
    def episode_lengths(self) -> np.ndarray:
        """Frames of each chosen episode, int64 [E]."""
        return self._lengths.copy()

    @property
    def episode_ends(self) -> np.ndarray:
        """Cumulative ends of the chosen episodes within :meth:`all_frames`, int64 [E]."""
        return self._ends.copy()

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def expect_layouts(self, state_layout: Layout, action_layout: Layout) -> "WindowDataset":
        """Raise :class:`StoreError` unless the store's layouts equal the given ones; returns ``self``."""
        problems = []
        if self._state_layout != state_layout:
            problems.append(f"state layout {self._state_layout}, expected {state_layout}")
        if self._action_layout != action_layout:
            problems.append(f"action layout {self._action_layout}, expected {action_layout}")
        if problems:
            raise StoreError(
                f"the episode store at {self.source} has " + "; and ".join(problems)
                + ". Regenerate the demos for this task, or use a policy configured for these layouts"
            )
        return self

    def all_frames(self) -> dict[str, np.ndarray]:
        """Every frame of the chosen episodes (read-only numpy views, for normalisation statistics).

        Returns ``pc`` float32 [F, N, 3] (the store's full clouds), ``state`` float32 [F, S] and
        ``action`` float32 [F, A], where F is the number of frames of the chosen episodes.
        """
        return dict(self._data)

    # ---- sampling --------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._ends[-1])

    def _generator(self) -> np.random.Generator:
        info = torch.utils.data.get_worker_info()
        owner = (os.getpid(), None if info is None else info.id)
        if self._rng is None or self._rng_owner != owner:
            entropy = [self.seed] if info is None else [self.seed, info.id, info.seed % (1 << 64)]
            self._rng = np.random.default_rng(np.random.SeedSequence(entropy))
            self._rng_owner = owner
        return self._rng

    def reseed(self, seed: int | None = None) -> None:
        """Restart this process's subsampling RNG (from ``seed``, or the constructor's seed)."""
        if seed is not None:
            self.seed = int(seed)
        self._rng = None

    def window_indices(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame indices (into :meth:`all_frames`) of sample ``index``.

        Returns ``obs`` int64 [Ho], ``act`` int64 [Hp] (clipped to the episode) and ``pad`` bool [Hp]
        (True where the action lies past the episode's last frame).
        """
        n = len(self)
        if isinstance(index, torch.Tensor):
            index = index.item()
        if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
            raise TypeError(f"sample index must be an integer, got {type(index).__name__}")
        if not -n <= index < n:
            raise IndexError(f"sample index {index} is out of range; the dataset has {n} samples (frames)")
        t = int(index) % n
        start, last = self._start[t], self._last[t]
        obs = np.clip(np.arange(t - self.obs_horizon + 1, t + 1), start, last)
        act = np.arange(t, t + self.pred_horizon)
        pad = act > last
        return obs, np.minimum(act, last), pad

    def frame_position(self, index: int) -> tuple[int, int]:
        """Where sample ``index``'s current frame lies: ``(episode, step)``, the store's episode index
        (one of :attr:`episodes`) and the frame's step within that episode (0 = the first)."""
        obs, _, _ = self.window_indices(index)  # validates index
        t = int(obs[-1])
        episode = int(np.searchsorted(self._ends, t, side="right"))
        return self.episodes[episode], t - int(self._start[t])

    def _subsample(self, pc: np.ndarray) -> np.ndarray:
        """[Ho, N, 3] -> [Ho, num_points, 3], independently per frame."""
        if self.num_points is None:
            return pc
        rng = self._generator()
        ho, n, _ = pc.shape
        k = self.num_points
        if k < n:
            idx = np.argpartition(rng.random((ho, n)), k - 1, axis=1)[:, :k]
        else:  # fewer points than asked: keep every point, then draw the rest with replacement
            idx = np.concatenate([rng.permuted(np.tile(np.arange(n), (ho, 1)), axis=1), rng.integers(0, n, (ho, k - n))], axis=1)
        return np.take_along_axis(pc, idx[:, :, None], axis=1)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        """Sample ``index``: ``pc`` [Ho, num_points, 3], ``state`` [Ho, S], ``action`` [Hp, A] (float32)."""
        obs, act, pad = self.window_indices(index)
        pc = self._subsample(self._data["pc"][obs])
        state = self._data["state"][obs]
        action = self._data["action"][act]
        if self.action_padding == "zero" and pad.any():
            action[pad] = 0.0
        return {
            "pc": torch.from_numpy(np.ascontiguousarray(pc, dtype=np.float32)),
            "state": torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32)),
            "action": torch.from_numpy(np.ascontiguousarray(action, dtype=np.float32)),
        }

    def __repr__(self) -> str:
        return (
            f"WindowDataset({self.source!r}, episodes={self.num_episodes}, samples={len(self)}, "
            f"obs_horizon={self.obs_horizon}, pred_horizon={self.pred_horizon}, num_points={self.num_points}, "
            f"action_padding={self.action_padding!r})"
        )

