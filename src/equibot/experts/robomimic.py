"""Scripted demonstrators for robomimic Can and Square (:class:`~equibot.envs.robomimic.RobomimicEnv`).

Square: see :class:`SquareExpert` (same PI law, without integral wind-up; privileged nut and peg
poses; fingers across the nut's handle, the nut's *centre* carried over the peg and its yaw
aligned to 0 mod 90° before it is lowered, its xy corrected continuously while lowering).
With ``generate_episode(task="square", seed=s, num_points=512, max_steps=400)`` it succeeded on
20/20 of seeds 100-119 (99-143 steps, mean 117) and 40/40 of seeds 0-39 (with a 48 x 64 render,
which changes nothing in the physics; mean 120 steps). The episode ends on success with the nut
still held (the grip site, at the handle, is far enough from the nut's centre for
``_check_success``). Time per demonstration: ``benchmarks/results-robomimic-envs.md``.

Can: the expert uses privileged simulator state: the can's position (``Can_main`` body) and its target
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
With 256 points it succeeded on 10/10 of seeds 100–109 (~155 steps per demonstration; the tests
run seeds 0–2). Angular velocity is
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
        return np.array(self._sim.data.site_xmat[env.eef_site_id], dtype=np.float64).reshape(3, 3)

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


_Q7_LIMIT = 2.5  # rad: planned joint-7 angles stay inside the Panda's ±2.8973 range
_NUT_HALF_H = 0.01  # the square nut is 2 cm thick
_HANDLE_R = 0.054  # the handle site's distance from the nut's centre (the hole)
_TABLE_Z = 0.82  # NutAssembly's table top


class SquareExpert:
    """Phase-machine expert for Square (square nut onto the square peg ``peg1``), privileged poses.

    Uses the nut's pose (``SquareNut_main`` body, the hole's centre; ``SquareNut_handle_site``) and
    the peg's (``peg1`` body, its top from the peg geom's half-height). Phases:

    1. ``approach`` the handle, 0.3–1.0 cm beyond the handle site (the fingers stay clear of the
       nut's wall), gripper open, its yaw turning to the grasp yaw: fingers *across* the handle
       (gripper yaw = nut yaw + 90° mod 180°). The height goal is a funnel: 4–7 cm above the grasp
       point while the xy / yaw errors are large, shrinking to the grasp height as they vanish;
    2. ``close`` until the finger opening stops changing (the fingers take ~10 steps);
    3. ``lift`` the nut off the table (a missed grasp, nut still on the table, opens and restarts);
    4. ``carry`` the *nut's centre* (measured every step; the goal for the grip site is the grip site
       plus the nut-to-peg offset) over the peg, rising first when near the peg, and turn the gripper
       to the placement yaw: handle pointing -x, +y or -y (never +x: the arm cannot reach that far
       over the peg), the candidate with the least total rotation that keeps joint 7 (which turns
       against the gripper yaw and with the arm's azimuth) inside its range. Within 3 cm of the peg
       the yaw target is the nut's measured yaw to 0 mod 90° and the height goal falls to 0.8–1.4 cm
       between the nut's bottom and the peg top; the phase ends once the nut's xy error is below
       2–3 mm and its yaw error below 3°;
    5. ``lower`` the nut, still correcting its xy towards the peg, slowly until its bottom is 1 cm
       below the peg top, then fast. The episode ends on success (robosuite's ``_check_success``:
       nut centre within 3 cm of the peg and below the table + 5 cm, the grip site, at the handle,
       is > 4.2 cm from the nut centre) while the nut is still held. If the arm stalls with the nut
       resting on top of the peg, it goes back to ``carry`` (re-lift to the alignment height and
       re-centre; at most 4 times); a stall lower down (nut around the peg) goes on to
    6. ``release`` (open, holding position) and ``retreat`` straight up.

    The same PI law on the measured grip-site position as :class:`CanExpert`, except that the
    integral only accumulates within 2 cm of the goal (no wind-up: with the OSC's lag a wound-up
    integral overshot the handle and the peg by 2–4 cm); speed limit 1.1–1.4 m/s (the env clips each
    component to 1 m/s), 0.3–0.4 m/s within 3 cm of the peg, 0.3–0.5 m/s while the nut enters the
    peg. The angular velocity is a proportional law on the rotation to the target orientation (the
    initial pointing-down orientation turned about world z), clipped to the OSC's 10 rad/s (the OSC
    realises a fraction of it, so the grasp turn spans most of the approach: over the first 25
    demonstrations, |ω_z| > 0.3 rad/s in a median of 32 of the 44 steps before the grasp). A gentler
    law (gain 2.5–3.5 /s, at most 1.5–2.5 rad/s) made the demonstrations ~50 % longer and did not
    improve the policies' grasps at equal training steps (``experiments/robomimic/diagnostics/README.md``). Gains,
    speeds, the grasp point, heights, tolerances and waiting times are drawn per episode from the
    expert's RNG (all within the ranges measured to succeed). Success rates: the module docstring.
    """

    PHASES = ("approach", "close", "lift", "carry", "lower", "release", "retreat", "regrasp")

    def __init__(self, env: RobomimicEnv, seed: int | None = None):
        if env.task != "square":
            raise ValueError(f"SquareExpert needs a task='square' env, got {env.task!r}")
        self.env = env
        self.rng = np.random.default_rng(seed)
        r = self.rng
        self.kp = r.uniform(10.0, 14.0)
        self.ki = r.uniform(12.0, 18.0)
        self.kr = r.uniform(7.0, 9.0)
        self.v_fast = r.uniform(1.1, 1.4)
        self.v_slow = r.uniform(0.3, 0.4)
        self.v_enter = r.uniform(0.3, 0.5)
        self.hover_h = r.uniform(0.04, 0.07)  # top of the approach funnel above the grasp point
        self.grasp_dx = r.uniform(0.003, 0.010)  # along the handle, beyond the handle site
        self.grasp_dz = r.uniform(-0.006, -0.002)  # grip site below the handle site
        self.carry_dz = r.uniform(0.02, 0.04)  # extra nut height while away from the peg
        self.align_dz = r.uniform(0.008, 0.014)  # nut bottom above the peg top while aligning
        self.xy_tol = r.uniform(0.002, 0.003)
        self.close_extra = int(r.integers(0, 3))
        self.phase = 0
        self.ps = 0
        self.integral = np.zeros(3)
        self.goal: np.ndarray | None = None
        self.grip = 0.0
        self.hist: list[np.ndarray] = []
        self.retries = 0
        self.close_wait = 0
        self.psi_grasp: float | None = None
        self.psi_place: float | None = None
        se = env.suite_env
        sim = se.sim
        self._nut = sim.model.body_name2id("SquareNut_main")
        self._handle = sim.model.site_name2id("SquareNut_handle_site")
        self._peg = se.peg1_body_id
        gid = int(np.flatnonzero(np.asarray(sim.model.geom_bodyid) == self._peg)[0])
        self.peg_top = float(sim.data.body_xpos[self._peg][2] + sim.model.geom_size[gid][2])
        robot = se.robots[0].robot_model
        self._q7 = sim.model.get_joint_qpos_addr(robot.joints[6])
        self._base = np.array(sim.data.body_xpos[sim.model.body_name2id(robot.root_body)], dtype=np.float64)
        self.rot0 = np.array(sim.data.site_xmat[env.eef_site_id], dtype=np.float64).reshape(3, 3)
        self.psi0 = _yaw(self.rot0)

    def _plan_yaws(self, p, psi, q7, nut_yaw, handle, peg) -> tuple[float, float]:
        """(grasp, placement) gripper yaws with the least total rotation within joint 7's range."""

        def az(xy):
            return float(np.arctan2(xy[1] - self._base[1], xy[0] - self._base[0]))

        best = None
        for kg in range(-3, 4):
            dg = _wrap(nut_yaw + np.pi / 2 - psi, np.pi) + kg * np.pi
            q7g = q7 - dg + az(handle) - az(p)
            if abs(q7g) > _Q7_LIMIT:
                continue
            for theta in (np.pi, np.pi / 2, -np.pi / 2):
                place = peg[:2] + _HANDLE_R * np.array([np.cos(theta), np.sin(theta)])
                for kp in (-1, 0, 1):
                    dp = _wrap(theta - nut_yaw) + 2 * np.pi * kp
                    if abs(q7g - dp + az(place) - az(handle)) > _Q7_LIMIT:
                        continue
                    cost = abs(dg) + abs(dp)
                    if best is None or cost < best[0]:
                        best = (cost, dg, dp)
        if best is None:  # cannot happen for the Panda's range; fall back to the nearest yaws
            best = (0.0, _wrap(nut_yaw + np.pi / 2 - psi, np.pi), _wrap(np.pi - nut_yaw, np.pi / 2))
        _, dg, dp = best
        return psi + dg, psi + dg + dp

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """World-frame action [7] = (gripper, v [3], w [3]) for the current observation."""
        env, sim = self.env, self.env.suite_env.sim
        state = np.asarray(obs["state"], dtype=np.float64)
        p = state[:3]
        opening = float(state[12])
        self.hist.append(np.r_[p, opening])
        rot = np.array(sim.data.site_xmat[env.eef_site_id], dtype=np.float64).reshape(3, 3)
        psi = _yaw(rot)
        q7 = float(sim.data.qpos[self._q7])
        nut = np.array(sim.data.body_xpos[self._nut], dtype=np.float64)
        nut_yaw = _yaw(np.array(sim.data.body_xmat[self._nut], dtype=np.float64).reshape(3, 3))
        handle = np.array(sim.data.site_xpos[self._handle], dtype=np.float64)
        peg = np.array(sim.data.body_xpos[self._peg], dtype=np.float64)
        nut_bottom = nut[2] - _NUT_HALF_H
        nut_to_peg = peg[:2] - nut[:2]
        dxy_peg = float(np.linalg.norm(nut_to_peg))
        align_z = self.peg_top + self.align_dz + _NUT_HALF_H  # nut-centre height over the peg
        if self.psi_grasp is None:
            self.psi_grasp, self.psi_place = self._plan_yaws(p, psi, q7, nut_yaw, handle, peg)
        while True:
            name = self.PHASES[self.phase]
            stalled = self.ps >= 6 and float(np.linalg.norm(p - self.hist[-4][:3])) < 0.002
            if name == "approach":
                psi_t = self.psi_grasp
                ang = abs(_wrap(self.psi_grasp - psi))
            elif name == "close":
                psi_t = psi + _wrap(nut_yaw + np.pi / 2 - psi, np.pi)  # follow the handle
                ang = 0.0
            else:
                ang = abs(_wrap(nut_yaw, np.pi / 2))  # the nut's yaw error to the peg
                if name in ("lift", "carry") and dxy_peg > 0.03:
                    psi_t = self.psi_place
                else:
                    psi_t = psi + _wrap(-nut_yaw, np.pi / 2)
            if name == "approach":
                gxy = handle[:2] + self.grasp_dx * np.array([np.cos(nut_yaw), np.sin(nut_yaw)])
                exy = float(np.linalg.norm(gxy - p[:2]))
                f = min(self.hover_h, 3.0 * max(exy - 0.004, 0.0) + 0.15 * max(ang - 0.05, 0.0))
                self.goal = np.r_[gxy, handle[2] + self.grasp_dz + f]
            elif name == "lift":
                if self.goal is None:
                    self.goal = p.copy()
                self.goal = np.r_[self.goal[:2], p[2] + align_z + self.carry_dz - nut[2]]
            elif name == "carry":
                zg = p[2] + align_z + min(self.carry_dz, max(dxy_peg - 0.005, 0.0)) - nut[2]
                if nut_bottom < self.peg_top + 0.005 and dxy_peg < 0.12:
                    xy = self.goal[:2] if self.goal is not None else p[:2]  # rise first
                else:
                    xy = p[:2] + nut_to_peg
                self.goal = np.r_[xy, zg]
            elif name == "lower":
                self.goal = np.r_[p[:2] + nut_to_peg, p[2] + _TABLE_Z - 0.01 - nut[2]]
            elif name in ("retreat", "regrasp") and self.goal is None:
                self.goal = np.r_[p[:2], p[2] + 0.1]
            elif self.goal is None:
                self.goal = p.copy()
            err = self.goal - p
            dist = float(np.linalg.norm(err))
            exy = float(np.linalg.norm(err[:2]))
            if name == "approach":
                done = (abs(err[2]) < 0.012 and exy < 0.005 and ang < 0.08) or (stalled and exy < 0.006 and ang < 0.1)
            elif name == "close":
                settled = len(self.hist) >= 3 and abs(self.hist[-1][3] - self.hist[-2][3]) < 0.004
                if settled and self.ps >= 3:
                    self.close_wait += 1
                done = self.close_wait > self.close_extra or self.ps >= 25
            elif name == "lift":
                done = nut[2] > _TABLE_Z + _NUT_HALF_H + 0.03
                if not done and self.ps > 12 and nut[2] < _TABLE_Z + _NUT_HALF_H + 0.01:
                    self.phase = self.PHASES.index("regrasp") - 1  # missed: open, start again
                    done = True
            elif name == "carry":
                done = dxy_peg < self.xy_tol and ang < 0.05 and nut_bottom < self.peg_top + self.align_dz + 0.006
            elif name == "lower":
                done = nut[2] < _TABLE_Z + _NUT_HALF_H + 0.03 or (stalled and nut_bottom < self.peg_top - 0.01)
                if not done and stalled and self.retries < 4:
                    self.retries += 1  # resting on top of the peg: re-lift and re-centre
                    self.phase = self.PHASES.index("carry") - 1
                    done = True
            elif name == "release":
                done = opening > 0.9 or self.ps >= 20
            elif name == "regrasp":
                done = opening > 0.9 or self.ps >= 15
                if done:
                    self.phase = -1
                    self.psi_grasp = None
                    self.close_wait = 0
                    self.retries += 1
            else:
                done = False
            if not done:
                break
            self.phase += 1
            self.ps = 0
            self.integral[:] = 0.0
            self.goal = None
            self.hist = self.hist[-1:]
            if self.psi_grasp is None:
                self.psi_grasp, self.psi_place = self._plan_yaws(p, psi, q7, nut_yaw, handle, peg)
        if name == "close":
            self.grip = 1.0
        elif name in ("release", "regrasp"):
            self.grip = 0.0
        if dist < 0.02:  # conditional integration: no wind-up over long motions
            self.integral = np.clip(self.integral + err * CONTROL_DT, -0.01, 0.01)
        v = self.kp * err + self.ki * self.integral
        if name == "lower":
            vmax = self.v_enter if nut_bottom > self.peg_top - 0.01 else self.v_fast
        elif name == "carry" and dxy_peg < 0.03:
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
