"""A scripted demonstrator for the mobile bimanual tasks: it follows the task's waypoint sketch.

The sketch (``env.expert_sketch()``, canonical coordinates in object-size units) is mapped to the
world frame through the episode's scene transform, so the expert works in every scene setup. Each
segment between waypoints is a linear path at the waypoint's speed (scaled with the scene), one
plan point per control step; at every step the action is the closed-loop velocity towards the
plan point, ``(plan - measured EEF) · 5 Hz``, clipped to ±``max_speed`` m/s per coordinate, with
zero angular velocity and the waypoint's gripper command. Gaussian action noise with standard
deviation ``noise · U(0, 1)`` m/s (drawn once per episode, as the reference) is added to the linear
velocity of the *executed* action. The *recorded* action is the noise-free command
(:attr:`MobileExpert.last_command`), as in the reference's demonstrations: the data shows states
perturbed by the noise together with the command that steers back to the plan, and never the noise
itself, which no policy could predict (``record="executed"`` stores the noisy action instead, as
this project's demonstrations did before 2026-12-22, :data:`DEMONSTRATOR`). After the sketch the
expert holds still until the episode ends. Success filtering is the caller's job
(``result["success"]``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from equibot.envs.mobile.base import CONTROL_HZ, MobileBimanualEnv
from equibot.experts.recording import record_episode

__all__ = ["DEMONSTRATOR", "MobileExpert", "generate_episode"]

#: What the demonstration stores of the mobile tasks hold (written into a store's ``generator``
#: attributes by ``equibot demos``, which refuses to continue a store made by another version).
DEMONSTRATOR = "waypoint sketch; records the noise-free command, executes it with noise"


class MobileExpert:
    """Waypoint-following demonstrator for a :class:`MobileBimanualEnv` (see the module docstring).

    Args:
        env: the (reset) environment.
        seed: seed of the expert's noise RNG.
        noise: action-noise scale (m/s); the episode's std is ``noise · U(0, 1)``.
        max_speed: per-coordinate clip of the commanded linear velocity (m/s).
    """

    def __init__(self, env: MobileBimanualEnv, seed: int | None = None, noise: float = 0.02, max_speed: float = 1.0):
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.std = float(noise) * float(self.rng.uniform())
        self.max_speed = float(max_speed)
        self._plan: list[tuple[np.ndarray, np.ndarray]] = []
        self._t = 0
        #: the noise-free command [14] behind the last :meth:`act` (None before the first call)
        self.last_command: np.ndarray | None = None
        self._build_plan()

    def _build_plan(self) -> None:
        env = self.env
        g = env.scene_transform
        grow = float(np.max(g.scale))
        prev = env.eef_positions()
        plan = []
        for wp in env.expert_sketch():
            target = env.to_world(np.asarray(wp.pos, dtype=np.float64))
            dist = float(np.max(np.linalg.norm(target - prev, axis=1)))
            n = max(1, math.ceil(dist / (wp.speed * grow) * CONTROL_HZ))
            grip = np.asarray(wp.grip, dtype=np.float64)
            for k in range(1, n + 1):
                plan.append((prev + (target - prev) * (k / n), grip))
            prev = target
        self._plan = plan

    @property
    def plan_points(self) -> np.ndarray:
        """The noise-free plan: each control step's end-effector target per arm, world frame,
        float64 [plan_length, 2, 3] (a copy; after the plan the expert holds its last point)."""
        return np.stack([point for point, _ in self._plan])

    @property
    def plan(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The plan the expert follows, one ``(targets [2, 3] world frame, grip [2])`` per control step
        (a copy; :meth:`replace_plan` changes it)."""
        return [(point.copy(), grip.copy()) for point, grip in self._plan]

    def replace_plan(self, plan: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Follow ``plan`` (as :attr:`plan` gives it) from the next step on: a perturbed demonstrator,
        for diagnostics that ask how sensitive the task is to the plan's tempo or targets."""
        checked = []
        for i, (point, grip) in enumerate(plan):
            point, grip = np.asarray(point, dtype=np.float64), np.asarray(grip, dtype=np.float64)
            if point.shape != (2, 3) or grip.shape != (2,) or not np.all(np.isfinite(point)):
                raise ValueError(f"plan step {i}: want finite targets [2, 3] and grip [2], got {point.shape} and {grip.shape}")
            checked.append((point, grip))
        if not checked:
            raise ValueError("a plan needs at least one step")
        self._plan = checked

    @property
    def plan_length(self) -> int:
        """Control steps the sketch takes (the env's horizon should be at least this)."""
        return len(self._plan)

    def act(self, obs: dict) -> np.ndarray:
        """The world-frame action [14] for the current step."""
        # After the sketch, keep aiming at its last point (closed loop: noise does not accumulate).
        point, grip = self._plan[min(self._t, len(self._plan) - 1)]
        self._t += 1
        eef = obs["state"].reshape(2, 13)[:, :3].astype(np.float64)
        v = np.clip((point - eef) * CONTROL_HZ, -self.max_speed, self.max_speed)
        command = np.zeros((2, 7))
        command[:, 0] = grip
        command[:, 1:4] = v
        self.last_command = command.reshape(-1)
        action = command.copy()
        if self.std > 0:
            action[:, 1:4] += self.rng.normal(0.0, self.std, size=v.shape)
        return action.reshape(-1)


def generate_episode(
    env_cls: type[MobileBimanualEnv],
    seed: int,
    scene: Any = None,
    num_points: int = 1024,
    horizon: int | None = None,
    expert_kwargs: dict[str, Any] | None = None,
    record: str = "command",
) -> dict[str, Any]:
    """Roll out the expert for one episode of ``env_cls``.

    ``record``: ``"command"`` stores the expert's noise-free command for each step (the default, as
    the reference), ``"executed"`` the noisy action the environment was stepped with.

    Returns what :func:`~equibot.experts.recording.record_episode` returns: ``pc`` float32
    [T, num_points, 3], ``state`` float32 [T, 26], ``action`` float32 [T, 14] (world frame),
    ``success`` (final score >= the task's threshold), ``score`` (final), ``max_score``, ``seed``,
    ``n_steps``, ``seconds``. The env is seeded with ``seed`` and the expert's noise with ``seed + 1``.
    """
    t0 = time.perf_counter()
    if record not in ("command", "executed"):
        raise ValueError(f"record must be 'command' or 'executed', got {record!r}")
    env = env_cls(scene=scene, num_points=num_points, horizon=horizon)
    try:
        obs, _ = env.reset(seed=seed)
        expert = MobileExpert(env, seed=seed + 1, **(expert_kwargs or {}))
        recorded = (lambda executed: expert.last_command) if record == "command" else None
        return record_episode(env, obs, expert.act, seed, t0, recorded=recorded)
    finally:
        env.close()
