"""A scripted, multi-modal Push T demonstrator (sampling-based push planner on a twin simulation).

At each *decision* the expert samples ``n_samples`` short push primitives — a contact point on the
T's outline, a push direction within ``max_push_angle`` of the inward normal there, and a push
length (log-uniform) — and rolls each out in a twin pymunk simulation of the current episode (same
geometry, same PD law, agent teleported to the primitive's start at rest). Each outcome is scored
by the mean distance between the block's 8 outline corners and the goal's; the expert picks *at
random* among the near-best primitives (this randomness is what makes the demonstrations
multi-modal: the T gets pushed from either side), travels to the primitive's start around the T
(shortest path over a visibility graph of the T's inflated corners, so it never ploughs through
the block), waits until it is there at rest, and executes the push. Then it decides again.

All planning happens in the env's *sim* frame (see :mod:`equibot.envs.pusht`); actions are mapped
to the world frame with ``env.sim_to_world``, so the expert works in every scene setup, although
demonstrations are generated in canonical scenes. Lengths below are in canonical pixels and are
multiplied by the scene's length scale.
"""

from __future__ import annotations

import heapq
import math
import time
from collections import deque
from typing import Any

import numpy as np

from equibot.envs.ood import SceneRandomization
from equibot.experts.recording import record_episode
from equibot.envs.pusht import (
    PushTEnv,
    PushTGeometry,
    block_pose_of,
    build_space,
    control_step,
    pose_points,
    set_sim_state,
)

__all__ = ["PushTExpert", "generate_episode"]


def _rot(th: float) -> np.ndarray:
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s], [s, c]])


class PushTExpert:
    """Scripted demonstrator for :class:`~equibot.envs.pusht.PushTEnv`.

    Args:
        env: the environment it acts in (it reads the privileged sim state of ``env.unwrapped``).
        seed: seed of the expert's own RNG (primitive sampling and the random near-best choice).
        n_samples: push primitives sampled per decision.
        max_push_angle: largest angle (rad) between a push direction and the inward edge normal.
        push_length: (min, max) push length in canonical px, sampled log-uniformly.
        push_speed: speed of the commanded target along a push, canonical px per control step.
        near_best: a primitive is "near-best" when its cost is within
            ``max(near_best_abs, near_best_rel · improvement of the best)`` of the best cost.
        max_choices: the random choice is among at most this many near-best primitives.
        travel_lead: while travelling, the commanded target leads the agent by at most this many
            canonical px (the PD law then moves the agent at about 5 · travel_lead px/s).
        good_fraction: each episode draws a preferred side of the T (its local -x or +x half); a push
            from that side is chosen whenever one gains at least this fraction of the best gain.
        route_noise: travel paths minimise length weighted by random per-node factors in
            [1, 1 + route_noise], so that near-equal ways around the T are taken either way.

    :meth:`act` returns world-frame actions [3]. The plan is dropped automatically when the env is
    reset (a new episode geometry); :meth:`reset` drops it explicitly. ``chosen_sides`` records the
    side (-1/+1) of every push of the episode.
    """

    def __init__(
        self,
        env: PushTEnv,
        seed: int | None = None,
        n_samples: int = 200,
        max_push_angle: float = math.radians(40),
        push_length: tuple[float, float] = (3.0, 90.0),
        push_speed: float = 18.0,
        near_best: tuple[float, float] = (0.3, 0.15),
        max_choices: int = 6,
        travel_lead: float = 60.0,
        good_fraction: float = 0.6,
        route_noise: float = 0.4,
    ) -> None:
        self.env: PushTEnv = env.unwrapped  # type: ignore[assignment]
        self.rng = np.random.default_rng(seed)
        self.n_samples = int(n_samples)
        self.max_push_angle = float(max_push_angle)
        self.push_length = push_length
        self.push_speed = float(push_speed)
        self.near_best = near_best
        self.max_choices = int(max_choices)
        self.travel_lead = float(travel_lead)
        self.good_fraction = float(good_fraction)
        self.route_noise = float(route_noise)
        self._geom: PushTGeometry | None = None
        self.reset()

    # ---- episode state ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the current plan (call after ``env.reset``)."""
        self._phase = "decide"
        self._waypoints: deque[np.ndarray] = deque()
        self._push: deque[np.ndarray] = deque()
        self._travel_steps = 0
        self.n_decisions = 0
        self.chosen_sides: list[int] = []
        # The episode's preferred side of the T (-1: local -x, +1: local +x): the expert pushes from
        # that side whenever a push from there gains at least `good_fraction` of the best gain.
        self._side = int(self.rng.choice([-1, 1]))

    def _sync_twin(self) -> PushTGeometry:
        geom = self.env.sim_geometry
        if geom is not self._geom:
            if self._geom is not None:  # the env was reset: drop the old episode's plan
                self.reset()
            self._geom = geom
            self._twin, self._twin_agent, self._twin_block = build_space(geom, self.env.contact_friction)
            s = geom.length_scale
            self._r = geom.agent_radius
            self._gap = 8.0 * s  # clearance between the agent and the T at a push start
            self._test_margin = 1.0 * s  # inflation (beyond r) of the boxes for collision tests
            self._node_margin = 9.0 * s  # inflation (beyond r) of the boxes for path nodes
            self._goal_corners = pose_points(geom.goal_pose, geom.outline_local)
            # box extents in the block frame: [2, 2, 2] = box, (min, max), xy
            self._box_ext = np.stack([geom.boxes_local.min(1), geom.boxes_local.max(1)], 1)
            out = geom.outline_local
            edges = np.roll(out, -1, axis=0) - out
            self._edge_len = np.linalg.norm(edges, axis=1)
            self._edge_p = self._edge_len / self._edge_len.sum()
            self._inward = np.stack([-edges[:, 1], edges[:, 0]], 1) / self._edge_len[:, None]
        return geom

    # ---- geometry helpers (block frame) -------------------------------------------------------
    def _kp_cost(self, pose: np.ndarray) -> float:
        """Mean distance (sim px) between the block's outline corners and the goal's."""
        pts = pose_points(pose, self._geom.outline_local)
        return float(np.linalg.norm(pts - self._goal_corners, axis=1).mean())

    def _inside_boxes(self, p_local: np.ndarray, margin: float) -> np.ndarray:
        """[n] bool: points (block frame, [n, 2]) inside any T box inflated by ``margin``."""
        lo = self._box_ext[:, 0] - margin  # [2, 2]
        hi = self._box_ext[:, 1] + margin
        p = p_local[:, None, :]
        return np.any(np.all((p > lo) & (p < hi), axis=-1), axis=-1)

    def _segment_hits(self, a: np.ndarray, b: np.ndarray, margin: float) -> bool:
        """Does the segment a-b (block frame) cross the interior of a T box inflated by ``margin``?"""
        d = b - a
        for lo, hi in self._box_ext:
            lo, hi = lo - margin, hi + margin
            t0, t1 = 0.0, 1.0
            ok = True
            for k in range(2):
                if abs(d[k]) < 1e-12:
                    if a[k] <= lo[k] or a[k] >= hi[k]:
                        ok = False
                        break
                else:
                    u0, u1 = (lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]
                    if u0 > u1:
                        u0, u1 = u1, u0
                    t0, t1 = max(t0, u0), min(t1, u1)
                    if t0 >= t1:
                        ok = False
                        break
            if ok and (t1 - t0) * math.hypot(d[0], d[1]) > 1e-6:
                return True
        return False

    def _in_bounds(self, p: np.ndarray, margin: float) -> np.ndarray:
        lo, hi = self._geom.bounds
        return np.all((p > lo + margin) & (p < hi - margin), axis=-1)

    def _path(self, start: np.ndarray, goal: np.ndarray, pose: np.ndarray) -> list[np.ndarray]:
        """Waypoints (sim frame) from ``start`` to ``goal`` around the block at ``pose``."""
        R = _rot(pose[2])
        to_local = lambda p: (np.asarray(p) - pose[:2]) @ R  # noqa: E731
        to_sim = lambda q: q @ R.T + pose[:2]  # noqa: E731
        r, mt, mn = self._r, self._test_margin, self._node_margin
        s_loc, g_loc = to_local(start), to_local(goal)
        prefix: list[np.ndarray] = []
        if self._inside_boxes(s_loc[None], r + mt)[0]:
            # escape along the shortest way out of the inflated box that contains the agent
            best = None
            for lo, hi in self._box_ext:
                for k in range(2):
                    for side, val in ((0, lo[k] - r - mn), (1, hi[k] + r + mn)):
                        q = s_loc.copy()
                        q[k] = val
                        if not self._inside_boxes(q[None], r + mt)[0]:
                            dist = abs(val - s_loc[k])
                            if best is None or dist < best[0]:
                                best = (dist, q)
            if best is not None:
                s_loc = best[1]
                prefix = [to_sim(s_loc)]
        if not self._segment_hits(s_loc, g_loc, r + mt):
            return prefix + [goal]
        d = r + mn
        (bx0, by0), (bx1, by1) = self._box_ext[0]
        (sx0, sy0), (sx1, sy1) = self._box_ext[1]
        nodes = [
            (bx0 - d, by0 - d), (bx1 + d, by0 - d), (bx1 + d, by1 + d), (bx0 - d, by1 + d),
            (sx0 - d, sy1 + d), (sx1 + d, sy1 + d), (sx0 - d, by1 + d), (sx1 + d, by1 + d),
            (sx0 - d, sy0 - d), (sx1 + d, sy0 - d),
        ]
        nodes_l = np.array(nodes)
        keep = ~self._inside_boxes(nodes_l, r + mt) & self._in_bounds(to_sim(nodes_l), r * 0.5)
        pts = [s_loc] + [n for n, k in zip(nodes_l, keep) if k] + [g_loc]
        n = len(pts)
        # random per-node weights: when the ways around the T left and right are about as long,
        # either may be taken (the other source of multi-modality)
        wn = 1.0 + self.route_noise * self.rng.uniform(0.0, 1.0, size=n)
        dist = [math.inf] * n
        prev = [-1] * n
        dist[0] = 0.0
        heap = [(0.0, 0)]
        while heap:
            du, u = heapq.heappop(heap)
            if du > dist[u]:
                continue
            if u == n - 1:
                break
            for v in range(1, n):
                if v == u:
                    continue
                w = float(np.hypot(*(pts[v] - pts[u]))) * 0.5 * (wn[u] + wn[v])
                if du + w < dist[v] and not self._segment_hits(pts[u], pts[v], r + mt):
                    dist[v] = du + w
                    prev[v] = u
                    heapq.heappush(heap, (dist[v], v))
        if prev[n - 1] < 0:
            return prefix + [goal]  # no collision-free path found: go straight
        chain = []
        v = n - 1
        while v > 0:
            chain.append(v)
            v = prev[v]
        return prefix + [to_sim(pts[v]) if v != n - 1 else goal for v in reversed(chain)]

    # ---- planning ---------------------------------------------------------------------------
    def _sample_primitives(self, pose: np.ndarray) -> list[tuple[np.ndarray, list[np.ndarray]]]:
        g = self._geom
        rng = self.rng
        n = self.n_samples
        s = g.length_scale
        idx = rng.choice(len(self._edge_len), size=n, p=self._edge_p)
        u = rng.uniform(0.03, 0.97, size=n)
        out = g.outline_local
        contact = out[idx] + u[:, None] * (np.roll(out, -1, axis=0)[idx] - out[idx])
        alpha = rng.uniform(-self.max_push_angle, self.max_push_angle, size=n)
        ca, sa = np.cos(alpha), np.sin(alpha)
        nin = self._inward[idx]
        dir_l = np.stack([ca * nin[:, 0] - sa * nin[:, 1], sa * nin[:, 0] + ca * nin[:, 1]], 1)
        start_l = contact - dir_l * (self._r + self._gap)
        lo, hi = self.push_length
        length = np.exp(rng.uniform(math.log(lo), math.log(hi), size=n)) * s
        R = _rot(pose[2])
        start = start_l @ R.T + pose[:2]
        dirs = dir_l @ R.T
        ok = ~self._inside_boxes(start_l, self._r + self._test_margin) & self._in_bounds(start, self._r)
        prims = []
        v = self.push_speed * s
        for i in np.flatnonzero(ok):
            total = self._gap + length[i]
            k = max(1, int(math.ceil(total / v)))
            targets = [start[i] + dirs[i] * min(total, v * (j + 1)) for j in range(k)]
            targets += [targets[-1]] * 2  # settle: the agent stops, the block stops with it
            prims.append((start[i], targets))
        return prims

    def _rollout(self, pose: np.ndarray, start: np.ndarray, targets: list[np.ndarray]) -> np.ndarray:
        set_sim_state(self._twin_agent, self._twin_block, start, pose)
        for t in targets:
            control_step(self._twin, self._twin_agent, float(t[0]), float(t[1]))
        return block_pose_of(self._twin_block)

    def _decide(self, agent_pos: np.ndarray, pose: np.ndarray) -> None:
        self.n_decisions += 1
        prims = self._sample_primitives(pose)
        if not prims:
            self._waypoints = deque([agent_pos])
            self._push = deque([agent_pos])
            return
        costs = np.array([self._kp_cost(self._rollout(pose, st, tg)) for st, tg in prims])
        current = self._kp_cost(pose)
        gain = current - costs
        # Which side of the T (its local x axis is the symmetry axis) each push starts from.
        R = _rot(pose[2])
        side = np.array([1 if ((st - pose[:2]) @ R)[0] >= 0 else -1 for st, _ in prims])
        pool = np.arange(len(prims))
        if gain.max() > 0:
            good = gain >= self.good_fraction * gain.max()
            pref = good & (side == self._side)
            pool = np.flatnonzero(pref if pref.any() else good)
        best = float(costs[pool].min())
        tol = max(self.near_best[0] * self._geom.length_scale, self.near_best[1] * max(current - best, 0.0))
        near = pool[costs[pool] <= best + tol]
        near = near[np.argsort(costs[near])][: self.max_choices]
        choice = int(self.rng.choice(near))
        start, targets = prims[choice]
        self.chosen_sides.append(int(side[choice]))
        self._waypoints = deque(self._path(agent_pos, start, pose))
        self._push = deque(targets)
        self._travel_steps = 0

    # ---- acting -------------------------------------------------------------------------------
    def act_sim(self) -> np.ndarray:
        """The next target in the sim frame, [2]."""
        self._sync_twin()
        agent_pos, agent_vel, pose = self.env.sim_state()
        s = self._geom.length_scale
        for _ in range(3):
            if self._phase == "decide":
                self._decide(agent_pos, pose)
                self._phase = "travel"
            if self._phase == "travel":
                while len(self._waypoints) > 1 and np.linalg.norm(self._waypoints[0] - agent_pos) < 12.0 * s:
                    self._waypoints.popleft()
                w = self._waypoints[0]
                err = w - agent_pos
                dist = float(np.linalg.norm(err))
                arrived = len(self._waypoints) == 1 and dist < 2.5 * s and np.linalg.norm(agent_vel) < 60.0 * s
                if arrived or self._travel_steps >= 40:
                    self._phase = "push"
                else:
                    self._travel_steps += 1
                    if dist > self.travel_lead * s:
                        return agent_pos + err * (self.travel_lead * s / dist)
                    return w.copy()
            if self._phase == "push":
                if self._push:
                    return self._push.popleft()
                self._phase = "decide"
        return agent_pos.copy()

    def act(self, obs: Any = None) -> np.ndarray:
        """The next action: the agent's absolute target position in the world frame, float64 [3].

        ``obs`` is accepted for API symmetry; the expert reads the privileged sim state.
        """
        t = self.act_sim()
        return self.env.sim_to_world.apply_points(np.array([t[0], t[1], 0.0]))


def generate_episode(
    seed: int,
    scene: SceneRandomization | str | None = None,
    max_steps: int = 300,
    expert_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Roll out the expert for one episode of Push T.

    Returns a dict with ``pc`` float32 [T, 8, 3], ``state`` float32 [T, 9] (the observations
    before each action), ``action`` float32 [T, 3] (world-frame absolute targets), ``success``
    (final coverage >= 0.95), ``score`` (final coverage), ``max_score``, ``seed``, ``n_steps`` and
    ``seconds`` (wall time). The env is seeded with ``seed`` and the expert with ``seed + 1``.
    """
    t0 = time.perf_counter()
    env = PushTEnv(scene=scene, horizon=max_steps)
    obs, info = env.reset(seed=seed)
    expert = PushTExpert(env, seed=seed + 1, **(expert_kwargs or {}))
    try:
        return record_episode(env, obs, expert.act, seed, t0)
    finally:
        env.close()
