"""Receding-horizon chunk execution with the latency rule, driven by an explicit clock.

A diffusion policy observes the last ``Ho`` frames, predicts a chunk of ``Hp`` actions and the
robot executes ``Ha`` of them before the next prediction. On a real robot the prediction takes
time: action ``i`` of a chunk is meant for ``t_obs + i·dt`` (``t_obs`` the time of the newest
observation in the window, ``dt`` the control period), and by the time the chunk is ready
(``t_ready``) the first few of those instants have passed. The latency rule of the EquiBot paper
(appendix "Mobile Robot Control Infrastructure"): skip the actions whose time has passed, then
execute the next ``Ha`` — always ``Ha``, however many were skipped::

    skip = ceil((t_ready − t_obs) / dt)     (0 when the chunk is ready at once)
    execute chunk[skip : skip + Ha]

``skip`` is limited to ``Hp − Ha`` so that ``Ha`` actions always remain; a chunk that arrives
later than that is executed from ``Hp − Ha`` and counted in :attr:`ChunkController.late_chunks`.
Without the rule (``latency_rule=False``) the chunk is executed from its start.

The controller does no I/O and reads no clock of its own: every call takes the time it happens
at, so evaluation (simulated time), deployment (wall-clock time) and tests (a fake clock) share
one implementation.

Shapes: a frame is ``pc`` [N, 3] and ``state`` [S]; :meth:`ChunkController.window` returns
``pc`` [Ho, N, 3] and ``state`` [Ho, S]; a chunk is [Hp, A]; an action is [A]. Frames and chunks
may also carry leading batch dimensions that the controller passes through (``pc`` [B, N, 3], a
chunk [Hp, B, A], ``window(axis=1)`` -> [B, Ho, N, 3]), as NumPy arrays or torch tensors.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

# Timestamps within this fraction of a control period of an action's instant count as on time
# (floating-point sums of periods are not exact).
_TIME_TOLERANCE = 1e-6


@dataclass(frozen=True)
class Frame:
    """One observation: its time (seconds), the cloud [N, 3] and the proprioceptive state [S]."""

    time: float
    pc: np.ndarray
    state: np.ndarray


class ObservationHistory:
    """The last ``obs_horizon`` frames; at an episode's start the first frame stands in for the
    frames before it (what the training windows do at an episode's start)."""

    def __init__(self, obs_horizon: int):
        if obs_horizon < 1:
            raise ValueError(f"obs_horizon must be >= 1, got {obs_horizon}")
        self.obs_horizon = int(obs_horizon)
        self._frames: deque[Frame] = deque(maxlen=self.obs_horizon)

    def reset(self) -> None:
        self._frames.clear()

    def copy(self) -> "ObservationHistory":
        """An independent history holding the same frames."""
        other = ObservationHistory(self.obs_horizon)
        other._frames.extend(self._frames)
        return other

    def __len__(self) -> int:
        return len(self._frames)

    def append(self, frame: Frame) -> None:
        if self._frames and frame.time < self._frames[-1].time:
            raise ValueError(
                f"observation at t={frame.time} is older than the previous one (t={self._frames[-1].time}); "
                "timestamps must not decrease"
            )
        self._frames.append(frame)

    @property
    def latest(self) -> Frame:
        if not self._frames:
            raise RuntimeError("no observation yet: call observe() first")
        return self._frames[-1]

    def frames(self) -> list[Frame]:
        """Exactly ``obs_horizon`` frames, oldest first, the first repeated at an episode's start."""
        if not self._frames:
            raise RuntimeError("no observation yet: call observe() first")
        frames = list(self._frames)
        return [frames[0]] * (self.obs_horizon - len(frames)) + frames

    def window(self, axis: int = 0) -> dict[str, np.ndarray]:
        """``{"pc": [Ho, N, 3], "state": [Ho, S], "time": [Ho]}`` (padded frames repeat the first's
        time); the history axis is inserted at ``axis`` (1 for batched frames)."""
        frames = self.frames()
        return {
            "pc": _stack([f.pc for f in frames], axis),
            "state": _stack([f.state for f in frames], axis),
            "time": np.array([f.time for f in frames], dtype=np.float64),
        }


def _stack(items: list, axis: int):
    if isinstance(items[0], torch.Tensor):
        return torch.stack(items, dim=axis)
    return np.stack(items, axis=axis)


def _all_finite(x) -> bool:
    if isinstance(x, torch.Tensor):
        return bool(torch.isfinite(x).all())
    return bool(np.all(np.isfinite(x)))


def actions_to_skip(observed_at: float, ready_at: float, control_period: float, pred_horizon: int,
                    action_horizon: int) -> tuple[int, bool]:
    """(``skip``, ``late``) of the latency rule for a chunk observed at ``observed_at`` and ready at
    ``ready_at`` (seconds): ``skip = ceil((ready − observed) / dt)``, at most ``Hp − Ha``; ``late``
    says it had to be limited."""
    if control_period <= 0:
        raise ValueError(f"control_period must be > 0, got {control_period}")
    latency = max(0.0, ready_at - observed_at)
    skip = max(0, math.ceil(latency / control_period - _TIME_TOLERANCE))
    limit = pred_horizon - action_horizon
    return min(skip, limit), skip > limit


class ChunkController:
    """Observe → predict ``Hp`` → execute ``Ha``, with the latency rule (see the module docstring).

    Use::

        ctl = ChunkController(obs_horizon=2, pred_horizon=16, action_horizon=8, control_period=0.1)
        ctl.observe(Frame(t, pc, state))
        if ctl.needs_chunk():
            window, observed_at = ctl.window(), ctl.observed_at
            chunk = policy(window)                       # [Hp, A], takes some time
            ctl.accept_chunk(chunk, observed_at, ready_at=now())
        action = ctl.next_action()                       # [A], or None when none is queued

    ``needs_chunk()`` is true when fewer than ``replan_at`` actions remain queued (default 0:
    predict when the queue runs out, the synchronous receding horizon). A deployment that
    predicts in the background asks earlier, so that the next chunk is ready when the queue ends.
    """

    def __init__(self, obs_horizon: int, pred_horizon: int, action_horizon: int, control_period: float,
                 latency_rule: bool = True, replan_at: int = 0):
        if not 1 <= action_horizon <= pred_horizon:
            raise ValueError(f"need 1 <= action_horizon ({action_horizon}) <= pred_horizon ({pred_horizon})")
        if not 0 <= replan_at < action_horizon:
            raise ValueError(f"replan_at must be in [0, action_horizon) = [0, {action_horizon}), got {replan_at}")
        if control_period <= 0:
            raise ValueError(f"control_period must be > 0 seconds, got {control_period}")
        self.history = ObservationHistory(obs_horizon)
        self.pred_horizon, self.action_horizon = int(pred_horizon), int(action_horizon)
        self.control_period = float(control_period)
        self.latency_rule = bool(latency_rule)
        self.replan_at = int(replan_at)
        self._queue: deque[np.ndarray] = deque()
        self.chunks = 0
        self.late_chunks = 0
        self.skipped: list[int] = []  # actions skipped, per accepted chunk

    @property
    def obs_horizon(self) -> int:
        return self.history.obs_horizon

    def reset(self) -> None:
        """Start an episode: forget the history and the queued actions."""
        self.history.reset()
        self._queue.clear()
        self.chunks = self.late_chunks = 0
        self.skipped = []

    def observe(self, frame: Frame) -> None:
        self.history.append(frame)

    @property
    def observed_at(self) -> float:
        """The time of the newest observation (what a chunk predicted now is anchored to)."""
        return self.history.latest.time

    def window(self, axis: int = 0) -> dict[str, np.ndarray]:
        """The padded observation window (see :meth:`ObservationHistory.window`)."""
        return self.history.window(axis)

    @property
    def queued(self) -> int:
        return len(self._queue)

    def needs_chunk(self) -> bool:
        return len(self._queue) <= self.replan_at

    def accept_chunk(self, chunk: np.ndarray, observed_at: float, ready_at: float) -> int:
        """Queue ``Ha`` actions of ``chunk`` [Hp, ..., A] (replacing what is queued) and return how
        many of its first actions were skipped. A chunk with a non-finite action is refused whole."""
        if not isinstance(chunk, torch.Tensor):
            chunk = np.asarray(chunk)
        if chunk.ndim < 2 or chunk.shape[0] != self.pred_horizon:
            raise ValueError(f"a chunk must be [pred_horizon={self.pred_horizon}, ..., A], got {list(chunk.shape)}")
        if not _all_finite(chunk):
            raise ValueError("the chunk holds NaN or infinite actions; refusing to execute it")
        skip, late = 0, False
        if self.latency_rule:
            skip, late = actions_to_skip(observed_at, ready_at, self.control_period, self.pred_horizon, self.action_horizon)
        self._queue = deque(chunk[i] for i in range(skip, skip + self.action_horizon))
        self.chunks += 1
        self.late_chunks += int(late)
        self.skipped.append(skip)
        return skip

    def next_action(self) -> np.ndarray | None:
        """The next queued action [A], or None when the queue is empty."""
        return self._queue.popleft() if self._queue else None


__all__ = ["Frame", "ObservationHistory", "ChunkController", "actions_to_skip"]
