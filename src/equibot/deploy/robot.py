"""The robot interface the deployment runtime drives, and the simulated tasks as robots.

A robot is anything with these five members (:class:`Robot`, a :class:`typing.Protocol`)::

    control_period: float          # seconds between two commands (the policy's action spacing)
    reset(seed) -> Frame            # start an episode; the first observation
    observe() -> Frame              # the newest observation: timestamped cloud [N, 3] + state [S]
    act(action, time) -> None       # execute one action [A], meant for `time` (seconds)
    stop() -> None                  # hold the safe command: zero velocity, gripper unchanged
    done: bool                      # the episode is over (a real robot: operator stop, time limit)

Contracts:

* ``observe()`` returns at once with the newest frame the sensors have (a real robot's camera
  thread keeps it fresh); the runtime's observation process does the slow work (segmentation,
  downsampling). ``Frame.time`` is when the frame was captured, on the clock the runtime runs on:
  :func:`time.monotonic` for a real-time run, the simulated time (``steps × control_period``) for
  a lockstep simulated run.
* ``act(action, time)`` sends one command and returns without waiting for it to complete.
* ``stop()`` holds the robot in place until the next ``act``: velocities zero, gripper commands as
  last sent. It must be safe to call at any moment, repeatedly.

Frames: the policy sees the cloud and the state, and returns actions, in one fixed world (camera)
frame — the frame the demonstrations were recorded in. A fixed-base arm whose base is that frame
needs no transform. A mobile manipulator's arm is commanded in its base frame and the base moves,
so the transform happens in the robot adapter, in ``act``, at the time of each command: read the
base pose in the world frame (the paper uses motion capture), map the world-frame action into the
base frame (positions ``p_base = R_wb^T (p_world - t_wb)``, velocities and rotation vectors
``R_wb^T v``; grippers unchanged), and convert to the arm's command (the paper: fingertip target
to end-effector pose to arm velocity). The state returned by ``observe`` is mapped the other way,
into the world frame. Nothing upstream of ``act`` and ``observe`` knows the base pose.

:class:`SimRobot` makes one of the project's simulated tasks such a robot: its environment is
``task.make_env(scene=setup)``, reset with ``seed``, and its clock is simulated — one
``control_period`` per ``act``/``stop`` — or, with ``realtime=True``, :func:`time.monotonic`
(the simulator then steps when commanded, as fast as it can).
"""

from __future__ import annotations

import time as _time
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .controller import Frame

__all__ = ["Robot", "SimRobot", "safe_command"]


@runtime_checkable
class Robot(Protocol):
    """What the runtime needs of a robot (see the module docstring for the contracts)."""

    control_period: float

    def reset(self, seed: int | None = None) -> Frame: ...

    def observe(self) -> Frame: ...

    def act(self, action: np.ndarray, time: float) -> None: ...

    def stop(self) -> None: ...

    @property
    def done(self) -> bool: ...


def safe_command(action_layout: Any, action_padding: str, last_action: np.ndarray | None, state: np.ndarray,
                 state_layout: Any) -> np.ndarray:
    """The command that holds a robot in place, [A].

    * velocity actions (``action_padding == "zero"``): every point, vector and direction field
      zero, scalar fields (grippers) as in ``last_action`` (0 before the first command: the
      grippers start open);
    * an absolute position target (``"repeat"``) that is one point field: the robot's current
      position, the state's first point field (Push T: the agent's position);
    * any other absolute target: ``last_action`` (hold the last target); before the first command
      there is nothing safe to send and a ValueError says so.
    """
    if action_padding == "zero":
        out = np.zeros(action_layout.size, dtype=np.float64)
        if last_action is not None:
            idx = action_layout.scalar_index()
            out[idx] = np.asarray(last_action, dtype=np.float64)[idx]
        return out
    fields = list(action_layout.fields)
    points = [f for f in state_layout.fields if f.kind == "point"]
    if len(fields) == 1 and fields[0].kind == "point" and points:
        return np.asarray(state, dtype=np.float64)[state_layout.slices[points[0].name]].copy()
    if last_action is None:
        raise ValueError("no safe command before the first action for an absolute-target action layout; "
                         "send one action first or define the robot's hold pose")
    return np.asarray(last_action, dtype=np.float64).copy()


class SimRobot:
    """A simulated task as a :class:`Robot`.

    Args:
        task: a :class:`~equibot.tasks.TaskSpec` or a task name (``"pusht"``, ``"fold"``, ...).
        setup: the OOD setup the scene is built with (``"original"``, ``"RSP"``, ...).
        seed: the episode seed of the first :meth:`reset` (``env.reset(seed=seed)``: the same
            scene as :func:`equibot.evaluation.rollout.evaluate` builds for that seed).
        realtime: stamp frames with :func:`time.monotonic` instead of the simulated clock.
        control_period: seconds per action (default: the environment's ``metadata["render_fps"]``,
            its control rate).

    After an episode, :attr:`result` is ``{"seed", "score", "success", "steps"}`` with the score
    and success conventions of evaluation (``task.score_key``; for ``"max_score"`` success is
    "reached at some step"); the episode ends at ``terminated or truncated`` or after
    ``task.max_episode_steps`` commands. :attr:`scene_rotation` [3, 3] is the scene's rotation
    (identity without one). :attr:`log` records ``(time, "act" | "stop", command)`` per command.
    """

    def __init__(self, task: Any, setup: str = "original", seed: int = 0, realtime: bool = False,
                 control_period: float | None = None):
        from ..tasks import get_task

        self.task = get_task(task) if isinstance(task, str) else task
        self.task.check_setups([setup])
        self.setup, self.seed, self.realtime = setup, int(seed), bool(realtime)
        self.env = self.task.make_env(scene=setup)
        if control_period is None:
            fps = getattr(self.env, "metadata", {}).get("render_fps")
            if not fps:
                raise ValueError(f"task {self.task.name!r}'s environment states no control rate (metadata['render_fps']); pass control_period")
            control_period = 1.0 / float(fps)
        self.control_period = float(control_period)
        self.log: list[tuple[float, str, np.ndarray]] = []
        self._obs: dict[str, np.ndarray] | None = None
        self.steps, self._done = 0, False

    # ------------------------------------------------------------------ clock
    def clock(self) -> float:
        """Now, on the clock the frames are stamped with."""
        return _time.monotonic() if self.realtime else self.steps * self.control_period

    # ------------------------------------------------------------------ Robot
    def reset(self, seed: int | None = None) -> Frame:
        if seed is not None:
            self.seed = int(seed)
        obs, info = self.env.reset(seed=self.seed)
        transform = getattr(self.env.unwrapped, "scene_transform", None)
        self.scene_rotation = np.eye(3) if transform is None else np.asarray(transform.rotation, dtype=np.float64)
        self.steps, self._done, self._ever_success = 0, False, False
        self._last_action: np.ndarray | None = None
        self.log = []
        self._record(obs, info)
        return self.observe()

    def observe(self) -> Frame:
        if self._obs is None:
            raise RuntimeError("the robot has not been reset; call reset(seed) first")
        return Frame(self.clock(), self._obs["pc"], self._obs["state"])

    def act(self, action: np.ndarray, time: float) -> None:
        self._step(np.asarray(action, dtype=np.float64), "act")

    def stop(self) -> None:
        """Hold the safe command (:func:`safe_command`) for one control period."""
        if self._obs is None:
            raise RuntimeError("the robot has not been reset; call reset(seed) first")
        hold = safe_command(self.task.action_layout, self.task.action_padding, self._last_action, self._obs["state"],
                            self.task.state_layout)
        self._step(hold, "stop")

    @property
    def done(self) -> bool:
        return self._done

    @property
    def result(self) -> dict[str, Any]:
        success = self._ever_success if self.task.score_key == "max_score" else self._success
        return {"seed": self.seed, "score": self._score, "success": bool(success), "steps": self.steps}

    # ------------------------------------------------------------------ internals
    def _step(self, command: np.ndarray, kind: str) -> None:
        if self._done:
            return
        self.log.append((self.clock(), kind, command.copy()))
        obs, _, terminated, truncated, info = self.env.step(command)
        if kind == "act":
            self._last_action = command.copy()
        self.steps += 1
        self._record(obs, info)
        if terminated or truncated or self.steps >= self.task.max_episode_steps:
            self._done = True

    def _record(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
        key = self.task.score_key
        if key not in info:
            raise KeyError(f"the environment's info has no {key!r} entry (the task's score_key); it has {sorted(info)}")
        self._obs = {"pc": np.asarray(obs["pc"]), "state": np.asarray(obs["state"])}
        self._score = float(info[key])
        self._success = bool(info.get("success", False))
        self._ever_success |= self._success

    def close(self) -> None:
        self.env.close()
