"""Scripted demonstrators for robomimic Can and Square (:class:`~equibot.envs.robomimic.RobomimicEnv`).

Square: see :class:`SquareExpert` (same control law; the gripper yaw is aligned with the nut's
handle for the grasp and turned so that the nut is square to the peg for the placement).
EXPERIMENTAL, not yet reliable: 6/10 successes on seeds 100-109 (~17 s per demonstration with 512
points; failures run to the 400-step horizon, the nut typically left resting on top of the peg
or dragged off it when the fingers open). Can is the tested demonstrator.

The expert uses privileged simulator state: the can's position (``Can_main`` body) and its target
placement in the goal bin (robosuite's ``PickPlaceCan.target_bin_placements[object_id]``, the
centre of the bin quarter that ``_check_success`` tests). It walks through a fixed sequence of
phases, each a Cartesian waypoint for the grip site:

1. ``hover``   above the can (random height and small xy offset), gripper open;
2. ``descend`` to the grasp height (random offset around the can's centre);
3. ``close``   the gripper, holding position, for a few steps (until the opening settles);
4. ``lift``    straight up to a random carry height (clearing the bin walls);
5. ``carry``   over the target placement (random xy offset within the bin quarter);
6. ``lower``   a little, to a random release height (the can must end below ``bin2_pos.z + 0.1``);
7. ``release`` open the gripper, holding position, for a few steps;
8. ``retreat`` straight up, so that the grip site leaves the can (success requires it).

Control: robosuite's OSC lags the commanded velocity (the achieved motion per step is well below
``v · dt`` and a pure proportional law leaves a ~2 cm steady-state error against gravity), so the
commanded linear velocity is a PI law on the *measured* grip-site position, recomputed every step,
``v = kp · e + ki · Σ e·dt`` (kp 10–15 /s, ki 10–20 /s², integral clipped to ±1 cm·s), with its
norm clipped to a speed limit: 0.8–1.0 m/s for free motion (the OSC's saturation is 1 m/s per
component; because of the lag the achieved speed is only ~0.2 m/s), 0.3–0.45 m/s within 5 cm of
the grasp and release points. The grasp is ~1–2.5 cm above the can's body origin (lower, the
fingertips touch the bin floor); the descent and the lowering also end when the arm stalls.
Measured (2 shared CPU cores, 256 points): 10/10 successes on seeds 100–109, ~155 steps and ~10 s
per demonstration (most of it is the point-cloud rendering). Angular velocity is
a small proportional correction towards the initial (pointing-down) orientation, which otherwise
drifts slowly in yaw; it is zero when the orientation is held. Gains, speeds, waypoint offsets and
waiting times are drawn per episode from a numpy RNG seeded by the expert seed, so the
demonstrations differ from one another.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from equibot.envs.robomimic import CONTROL_DT, RobomimicEnv
from equibot.experts.recording import record_episode

__all__ = ["CanExpert", "SquareExpert", "generate_episode"]


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis · angle) of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if ang < 1e-6:
        return 0.5 * w
    return w * (ang / (2.0 * np.sin(ang)))


class CanExpert:
    """Phase-machine pick-and-place expert for Can (see the module docstring).

    Args:
        env: the :class:`RobomimicEnv` (``task="can"``) it acts in; reset it before :meth:`reset`.
        seed: seed of the expert's RNG (gains, speeds, waypoint offsets, waiting times).
    """

    PHASES = ("hover", "descend", "close", "lift", "carry", "lower", "release", "retreat", "done")

    def __init__(self, env: RobomimicEnv, seed: int | None = None):
        if env.task != "can":
            raise ValueError(f"CanExpert needs a task='can' env, got {env.task!r}")
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.reset()

    # ------------------------------------------------------------------ privileged state
    @property
    def _sim(self):
        return self.env.suite_env.sim

    def can_pos(self) -> np.ndarray:
        sim = self._sim
        return np.array(sim.data.body_xpos[sim.model.body_name2id("Can_main")], dtype=np.float64)

    def target_pos(self) -> np.ndarray:
        se = self.env.suite_env
        return np.array(se.target_bin_placements[se.object_id], dtype=np.float64)

    def eef_rot(self) -> np.ndarray:
        env = self.env
        return np.array(self._sim.data.site_xmat[env._eef_site], dtype=np.float64).reshape(3, 3)

    # ------------------------------------------------------------------ episode parameters
    def reset(self) -> None:
        r = self.rng
        self.kp = r.uniform(10.0, 15.0)
        self.ki = r.uniform(10.0, 20.0)
        self.kr = 2.0
        self.v_fast = r.uniform(0.8, 1.0)
        self.v_slow = r.uniform(0.3, 0.45)
        self.hover_h = r.uniform(0.07, 0.12)
        self.grasp_dz = r.uniform(0.012, 0.025)  # the fingertips touch the bin floor below ~+0.007
        self.grasp_dxy = r.uniform(-0.004, 0.004, size=2)
        self.hover_dxy = r.uniform(-0.02, 0.02, size=2)
        self.carry_z = r.uniform(1.02, 1.1)
        self.place_dxy = r.uniform(-0.03, 0.03, size=2)
        # grip-site height above the bin floor at release (the can's body origin, ~2.5 cm below the
        # grip site, must end below bin2_pos.z + 0.1)
        self.release_dz = r.uniform(0.09, 0.115)
        self.close_steps = int(r.integers(6, 10))
        self.release_steps = int(r.integers(4, 8))
        self.retreat_h = r.uniform(0.08, 0.14)
        self.phase = 0
        self.phase_steps = 0
        self.integral = np.zeros(3)
        self.goal: np.ndarray | None = None
        self.rot0: np.ndarray | None = None
        self.grip = 0.0
        self.p_hist: list[np.ndarray] = []

    # ------------------------------------------------------------------ control
    def _goal_for(self, phase: str, p: np.ndarray) -> np.ndarray:
        can = self.can_pos()
        tgt = self.target_pos()
        if phase == "hover":
            return np.r_[can[:2] + self.hover_dxy, can[2] + self.hover_h]
        if phase == "descend":
            return np.r_[can[:2] + self.grasp_dxy, can[2] + self.grasp_dz]
        if phase in ("close", "release"):
            return self.goal if self.goal is not None else p
        if phase == "lift":
            return np.r_[p[:2], self.carry_z] if self.goal is None else self.goal
        if phase == "carry":
            return np.r_[tgt[:2] + self.place_dxy, self.carry_z]
        if phase == "lower":
            return np.r_[tgt[:2] + self.place_dxy, tgt[2] + self.release_dz]
        if phase == "retreat":
            return self.goal if self.goal is not None else np.r_[p[:2], p[2] + self.retreat_h]
        return p

    def _advance(self) -> None:
        self.phase += 1
        self.phase_steps = 0
        self.integral[:] = 0.0
        self.goal = None
        self.p_hist = self.p_hist[-1:]

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """World-frame action [7] = (gripper, v [3], w [3]) for the current observation."""
        state = np.asarray(obs["state"], dtype=np.float64)
        p = state[:3]
        if self.rot0 is None:
            self.rot0 = self.eef_rot()
        self.p_hist.append(p.copy())
        # phase transitions
        while True:
            name = self.PHASES[self.phase]
            if self.goal is None:
                self.goal = self._goal_for(name, p)
            elif name in ("hover", "descend", "carry", "lower"):
                self.goal = self._goal_for(name, p)  # track the (possibly moving) object / target
            err = self.goal - p
            dist = float(np.linalg.norm(err))
            done = False
            stalled = self.phase_steps >= 6 and float(np.linalg.norm(p - self.p_hist[-4])) < 0.002
            if name == "hover":
                done = dist < 0.02 and float(np.linalg.norm(err[:2])) < 0.008
            elif name == "descend":
                done = dist < 0.006 or (stalled and float(np.linalg.norm(err[:2])) < 0.008)
            elif name == "close":
                done = self.phase_steps >= self.close_steps
            elif name == "lift":
                done = dist < 0.03
            elif name == "carry":
                done = float(np.linalg.norm(err[:2])) < 0.025 and abs(err[2]) < 0.03
            elif name == "lower":
                done = dist < 0.012 or (stalled and float(np.linalg.norm(err[:2])) < 0.02) or self.phase_steps >= 60
            elif name == "release":
                done = self.phase_steps >= self.release_steps
            elif name == "retreat":
                done = dist < 0.02
            if done and name != "done":
                self._advance()
                continue
            break
        name = self.PHASES[self.phase]
        if name == "close":
            self.grip = 1.0
        elif name in ("release", "hover"):
            self.grip = 0.0
        # slow down over the last few centimetres of the approach to the grasp / release point
        vmax = self.v_slow if name in ("descend", "lower") and dist < 0.05 else self.v_fast
        if name == "done":
            v = np.zeros(3)
        else:
            self.integral = np.clip(self.integral + err * CONTROL_DT, -0.01, 0.01)
            v = self.kp * err + self.ki * self.integral
            n = float(np.linalg.norm(v))
            if n > vmax:
                v *= vmax / n
        rv = _rotvec(self.rot0 @ self.eef_rot().T)  # world-frame rotation from current to initial
        w = np.clip(self.kr * rv, -0.5, 0.5) if np.linalg.norm(rv) > np.deg2rad(1.0) else np.zeros(3)
        self.phase_steps += 1
        return np.r_[self.grip, v, w].astype(np.float64)


def _yaw(m: np.ndarray) -> float:
    return float(np.arctan2(m[1, 0], m[0, 0]))


def _wrap(a: float, period: float = 2 * np.pi) -> float:
    return (a + period / 2) % period - period / 2


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class SquareExpert:
    """Phase-machine expert for Square (square nut onto the square peg ``peg1``), privileged poses.

    Phases: hover above the nut's handle with the gripper yaw aligned to the nut's (mod 180°),
    descend, close, lift, carry so that the *nut centre* is above the peg while turning the gripper
    so that the nut's yaw is 0 mod 90° (the peg is axis-aligned), lower until the nut is around the
    peg (or stalls on it), open (until the fingers are open), retreat upwards. The same PI law on
    the measured grip-site position as :class:`CanExpert`; the angular velocity is a proportional law
    on the rotation to the target orientation (the initial pointing-down orientation turned about
    world z), clipped to the OSC's 10 rad/s. Waypoint heights, gains and speeds are randomised.
    """

    PHASES = ("hover", "descend", "close", "lift", "carry", "lower", "release", "retreat")

    def __init__(self, env: RobomimicEnv, seed: int | None = None):
        if env.task != "square":
            raise ValueError(f"SquareExpert needs a task='square' env, got {env.task!r}")
        self.env = env
        self.rng = np.random.default_rng(seed)
        r = self.rng
        self.kp = r.uniform(10.0, 14.0)
        self.ki = r.uniform(12.0, 18.0)
        self.kr = r.uniform(7.0, 9.0)
        self.v_fast = r.uniform(0.8, 1.0)
        self.v_slow = r.uniform(0.3, 0.4)
        self.hover_h = r.uniform(0.08, 0.12)
        self.carry_z = r.uniform(1.03, 1.08)
        self.close_steps = int(r.integers(7, 10))
        self.phase = 0
        self.ps = 0
        self.integral = np.zeros(3)
        self.goal: np.ndarray | None = None
        self.grip = 0.0
        self.hist: list[np.ndarray] = []
        sim = env.suite_env.sim
        self._nut = sim.model.body_name2id("SquareNut_main")
        self._handle = sim.model.site_name2id("SquareNut_handle_site")
        self._peg = env.suite_env.peg1_body_id
        self.rot0 = np.array(sim.data.site_xmat[env._eef_site], dtype=np.float64).reshape(3, 3)
        self.psi0 = _yaw(self.rot0)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env, sim = self.env, self.env.suite_env.sim
        state = np.asarray(obs["state"], dtype=np.float64)
        p = state[:3]
        self.hist.append(p.copy())
        rot = np.array(sim.data.site_xmat[env._eef_site], dtype=np.float64).reshape(3, 3)
        psi = _yaw(rot)
        nut = np.array(sim.data.body_xpos[self._nut], dtype=np.float64)
        nut_yaw = _yaw(np.array(sim.data.body_xmat[self._nut]).reshape(3, 3))
        handle = np.array(sim.data.site_xpos[self._handle], dtype=np.float64)
        peg = np.array(sim.data.body_xpos[self._peg], dtype=np.float64)
        while True:
            name = self.PHASES[self.phase]
            stalled = self.ps >= 6 and float(np.linalg.norm(p - self.hist[-4])) < 0.002
            if name in ("hover", "descend", "close"):
                psi_t = psi + _wrap(nut_yaw - psi, np.pi)  # fingers across the handle
            else:
                psi_t = psi + _wrap(-nut_yaw, np.pi / 2)  # nut square to the peg
            if name == "hover":
                self.goal = np.r_[handle[:2], handle[2] + self.hover_h]
            elif name == "descend":
                self.goal = np.r_[handle[:2], handle[2] - 0.005]
            elif name == "lift" and self.goal is None:
                self.goal = np.r_[p[:2], self.carry_z]
            elif name == "carry":
                self.goal = np.r_[p[:2] + peg[:2] - nut[:2], self.carry_z]
            elif name == "lower":
                self.goal = np.r_[p[:2] + peg[:2] - nut[:2], p[2] - (nut[2] - 0.86)]
            elif name == "retreat" and self.goal is None:
                self.goal = np.r_[p[:2], 1.0]
            elif self.goal is None:
                self.goal = p.copy()
            err = self.goal - p
            dist = float(np.linalg.norm(err))
            exy = float(np.linalg.norm(err[:2]))
            ang = abs(_wrap(psi_t - psi))
            done = {
                "hover": dist < 0.02 and exy < 0.006 and ang < 0.05,
                "descend": dist < 0.006 or stalled,
                "close": self.ps >= self.close_steps,
                "lift": dist < 0.03,
                "carry": exy < 0.006 and ang < 0.03,
                "lower": nut[2] < 0.88 or (stalled and self.ps > 10) or self.ps > 60,
                "release": state[12] > 0.95 or self.ps >= 20,
                "retreat": False,
            }[name]
            if not done:
                break
            self.phase += 1
            self.ps = 0
            self.integral[:] = 0.0
            self.goal = None
            self.hist = self.hist[-1:]
        if name == "close":
            self.grip = 1.0
        elif name == "release":
            self.grip = 0.0
        self.integral = np.clip(self.integral + err * CONTROL_DT, -0.01, 0.01)
        v = self.kp * err + self.ki * self.integral
        if name == "lower":
            vmax = 0.25
        elif (name == "descend" and dist < 0.05) or (name == "carry" and exy < 0.03):
            vmax = self.v_slow
        else:
            vmax = self.v_fast
        n = float(np.linalg.norm(v))
        if n > vmax:
            v *= vmax / n
        target = _rz(psi_t - self.psi0) @ self.rot0
        w = np.clip(self.kr * _rotvec(target @ rot.T), -10.0, 10.0)
        self.ps += 1
        return np.r_[self.grip, v, w].astype(np.float64)


def generate_episode(
    task: str = "can",
    seed: int = 0,
    num_points: int = 256,
    max_steps: int = 400,
) -> dict[str, Any]:
    """Roll out the scripted expert for one episode of robomimic ``task`` (``"can"`` or ``"square"``).

    Returns a dict with ``pc`` float32 [T, num_points, 3], ``state`` float32 [T, 13] (observations
    before each action), ``action`` float32 [T, 7] (gripper, world-frame linear and angular
    velocity), ``success`` (robosuite's ``_check_success`` at the end), ``score``, ``seed``,
    ``n_steps`` and ``seconds`` (wall time). The env is seeded with ``seed``, the expert with
    ``seed + 1``. The episode ends on success or after ``max_steps`` steps.
    """
    experts = {"can": CanExpert, "square": SquareExpert}
    if task not in experts:
        raise ValueError(f"task must be one of {sorted(experts)}, got {task!r}")
    t0 = time.perf_counter()
    env = RobomimicEnv(task, num_points=num_points, horizon=max_steps)
    try:
        obs, info = env.reset(seed=seed)
        expert = experts[task](env, seed=seed + 1)
        return record_episode(env, obs, expert.act, seed, t0)
    finally:
        env.close()
