"""Fakes for the deployment runtime's tests, importable by its spawned processes."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import torch

from equibot.deploy import Frame
from equibot.geometry import Layout

HO, HP, HA, NPTS = 2, 8, 4, 8


def step_config(ha: int = HA) -> SimpleNamespace:
    return SimpleNamespace(obs_horizon=HO, pred_horizon=HP, action_horizon=ha, num_points=NPTS,
                           state_layout=Layout([("step", "scalar", 1)]), action_layout=Layout([("a", "scalar", 1)]))


class StepPolicy:
    """chunk[i] = newest state + i: with the state being the robot's step counter, action i of a
    chunk names the step it is meant for. Optionally sleeps ``sleep_s`` per chunk, or hangs (sleeps
    ``hang_s``) from call ``hang_on_call`` on."""

    def __init__(self, ha: int = HA, sleep_s: float = 0.0, hang_on_call: int | None = None, hang_s: float = 60.0):
        self.config = step_config(ha)
        self.sleep_s, self.hang_on_call, self.hang_s = sleep_s, hang_on_call, hang_s
        self.calls = 0

    def predict_action_chunk(self, obs, generator=None):
        self.calls += 1
        assert obs["pc"].shape == (1, HO, NPTS, 3) and obs["state"].shape == (1, HO, 1)
        if self.hang_on_call is not None and self.calls >= self.hang_on_call:
            time.sleep(self.hang_s)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        newest = obs["state"][0, -1, 0]
        return (newest + torch.arange(HP, dtype=torch.float32)).reshape(1, HP, 1)


class StepRobot:
    """A robot whose state is its step counter; logs (step, time, "act" | "stop", command).

    ``realtime``: frames stamped with time.monotonic(); otherwise step × control_period.
    ``on_act(robot)`` runs after each command (a test kills a process there)."""

    def __init__(self, steps: int = 20, control_period: float = 0.1, realtime: bool = False, on_act=None):
        self.control_period, self.realtime, self.steps, self.on_act = control_period, realtime, steps, on_act
        self.rng = np.random.default_rng(0)
        self.pc = self.rng.normal(size=(16, 3)).astype(np.float32)

    def clock(self) -> float:
        return time.monotonic() if self.realtime else self.step * self.control_period

    def reset(self, seed=None) -> Frame:
        self.step, self.log = 0, []
        return self.observe()

    def observe(self) -> Frame:
        return Frame(self.clock(), self.pc, np.array([self.step], dtype=np.float32))

    def _command(self, kind, action):
        self.log.append((self.step, time.monotonic(), kind, None if action is None else float(np.asarray(action)[0])))
        self.step += 1
        if self.on_act is not None:
            self.on_act(self)

    def act(self, action, time_):
        self._command("act", action)

    def stop(self):
        self._command("stop", None)

    @property
    def done(self) -> bool:
        return self.step >= self.steps


class NoisyPushTPolicy:
    """Push T: targets the block (nudged towards the goal and the window's oldest agent position)
    plus 40 px of the given noise, so it pushes the block about; it uses ``initial_noise``, so the
    runtime must draw the noise exactly as evaluation does."""

    def __init__(self):
        from equibot.envs.pusht import PUSHT_ACTION_LAYOUT, PUSHT_STATE_LAYOUT

        self.config = SimpleNamespace(obs_horizon=2, pred_horizon=8, action_horizon=4, num_points=8,
                                      state_layout=PUSHT_STATE_LAYOUT, action_layout=PUSHT_ACTION_LAYOUT)

    def predict_action_chunk(self, obs, initial_noise=None):
        block = obs["pc"][:, -1].double().mean(1, keepdim=True)  # [B, 1, 3]
        goal = obs["state"][:, -1:, 3:6].double()
        old = obs["state"][:, :1, 0:3].double()  # the window's oldest agent position: history matters
        return block + 0.1 * (goal - block) + 0.05 * (old - block) + 40.0 * initial_noise.double()
