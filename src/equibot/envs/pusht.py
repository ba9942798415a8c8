"""Push T (Diffusion Policy's planar pushing task), lifted to 3-D, with the paper's OOD scene setups.

Physics and score follow Diffusion Policy's ``PushTEnv`` (``diffusion_policy/env/pusht/pusht_env.py``):

- pymunk, a 512 × 512 workspace bounded by four wall segments (from (5, 5) to (506, 506), radius 2);
  no gravity and ``space.damping = 0``: every dynamic body loses all its velocity at each physics
  step, which emulates a high-friction floor (the block moves only while it is pushed,
  quasi-statically);
- the T block: two boxes in the block's own frame, exactly DP's vertices: the bar x ∈ [-60, 60],
  y ∈ [0, 30] (120 × 30) and the stem x ∈ [-15, 15], y ∈ [30, 120] (DP's nominal 30 × 120 stem,
  of which 30 × 90 lies beyond the bar; the T is 120 wide, 120 tall, area 6300 px²); mass 1, moment of inertia twice the bar's
  (DP's formula), centre of gravity (0, 45). DP writes ``body.friction = 1``, which pymunk ignores
  (friction belongs to shapes and defaults to 0), so DP's contacts are frictionless; we reproduce
  that behaviour (``contact_friction=0.0``, configurable);
- the agent: a kinematic disc of radius 15 driven by a PD controller towards the commanded target,
  ``v += (k_p (target - p) - k_v v) dt`` with k_p = 100, k_v = 20, at every 0.01 s physics step,
  10 physics steps per action (10 Hz control);
- the goal pose of the T is fixed at x = 256, y = 256, angle = π/4; a pose (x, y, θ) places the
  block's body origin at (x, y) and rotates its local frame by θ;
- score = area(block ∩ goal T) / area(goal T) (exact convex-polygon clipping, Sutherland–Hodgman,
  over the two boxes of each T); success and ``terminated`` at score >= 0.95; reward
  ``clip(score / 0.95, 0, 1)`` as in DP.
- random initial state as DP: agent position U(50, 450)², block position U(100, 400)², block angle
  ``N(0, 1) · 2π − π`` (DP draws integers for the positions; we draw continuous values).

Units and frames. Lengths are in workspace pixels (the workspace is 512 wide), time in seconds.
Everything lies on the ground plane z = 0 of 3-D space, as in the paper. Three frames exist:

- *canonical*: DP's frame, workspace [0, 512]², centre ``WORKSPACE_CENTER = (256, 256, 0)``;
- *world*: canonical transformed by the episode's :class:`~equibot.envs.ood.SceneTransform` ``g``
  (scale about the workspace centre, then yaw about the vertical axis through it, then offset,
  offset std in units of 512 px). Observations and actions are in the world frame;
- *sim*: pymunk's frame. For similarity transforms (R, P, uniform S) the simulation runs in the
  canonical frame and world = g · sim exactly (observations are mapped out through g, actions in
  through g⁻¹), so a policy that acts equivariantly sees exactly the transformed trajectory. For
  non-uniform scale ``diag(sx, sy, sz)`` the scaled scene is built physically: the workspace walls
  and all positions are scaled per axis about the centre in the canonical axes, the T's shape is
  scaled by (sx, sy) in the block's own frame (so the block and the goal are the same, stretched
  T), the agent's radius and the wall radius by √(sx·sy); mass 1 and the PD gains (which are
  scale-free) are kept. Then world = (yaw + offset) · sim. The score, an area fraction, is
  invariant to all of this.

Observation ``{"pc": float32 [8, 3], "state": float32 [9]}`` in the world frame: ``pc`` are the
8 outline corners of the block's T (in the order of ``T_OUTLINE``), as in the paper; ``state``,
laid out by :data:`PUSHT_STATE_LAYOUT`, is the agent's position (a point), the goal T's position
(a point: the origin of its pose) and the goal's axis (a direction: the unit vector along its stem,
the block frame's +y). The goal is observed on purpose: in a rotated, scaled or shifted scene it
moves with the scene, and no equivariant (or any) policy could find it otherwise. It is a pair of
state fields, not more points of the cloud, because the cloud is an unordered set: a
permutation-invariant encoder could not tell the goal T's corners from the block's, and an
equivariant policy (which cannot use the goal's fixed position in the original scene, as Diffusion
Policy can) would not know which T to push. Action: float [3], the absolute target position of
the agent in the world frame (z is ignored), laid out by :data:`PUSHT_ACTION_LAYOUT`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from equibot.envs.actions import check_action
from equibot.envs.ood import SceneRandomization, SceneTransform, resolve_scene
from equibot.geometry import SIM3, Layout

__all__ = [
    "PushTEnv",
    "PushTGeometry",
    "PUSHT_STATE_LAYOUT",
    "PUSHT_ACTION_LAYOUT",
    "WORKSPACE_SIZE",
    "WORKSPACE_CENTER",
    "GOAL_POSE",
    "T_OUTLINE",
    "T_BOXES",
    "t_coverage",
    "polygon_area",
    "convex_intersection_area",
    "pose_points",
    "build_space",
    "control_step",
]

PUSHT_STATE_LAYOUT = Layout([("agent_pos", "point"), ("goal_pos", "point"), ("goal_axis", "direction")])
PUSHT_ACTION_LAYOUT = Layout([("target_pos", "point")])

WORKSPACE_SIZE = 512.0
WORKSPACE_CENTER = np.array([256.0, 256.0, 0.0])
GOAL_POSE = np.array([256.0, 256.0, math.pi / 4])  # canonical (x, y, angle)
AGENT_RADIUS = 15.0
K_P, K_V = 100.0, 20.0
SIM_HZ, CONTROL_HZ = 100, 10
SUCCESS_THRESHOLD = 0.95
WALL_SEGMENTS = np.array(
    [[[5, 506], [5, 5]], [[5, 5], [506, 5]], [[506, 5], [506, 506]], [[5, 506], [506, 506]]], dtype=np.float64
)
WALL_RADIUS = 2.0

#: The T's two convex boxes in the block's own frame, counter-clockwise: bar, then stem. [2, 4, 2]
T_BOXES = np.array(
    [
        [[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [-60.0, 30.0]],
        [[-15.0, 30.0], [15.0, 30.0], [15.0, 120.0], [-15.0, 120.0]],
    ]
)
#: The T's 8 outline corners in the block's own frame, counter-clockwise. [8, 2]
T_OUTLINE = np.array(
    [[-60, 0], [60, 0], [60, 30], [15, 30], [15, 120], [-15, 120], [-15, 30], [-60, 30]], dtype=np.float64
)


# --------------------------------------------------------------------------------------------
# Polygon geometry (numpy, float64)
# --------------------------------------------------------------------------------------------


def polygon_area(poly: np.ndarray) -> float:
    """Signed shoelace area of a [n, 2] polygon (positive when counter-clockwise)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _clip(subject: list[tuple[float, float]], clip: np.ndarray) -> list[tuple[float, float]]:
    """Sutherland–Hodgman: the part of ``subject`` inside the convex CCW polygon ``clip`` [m, 2]."""
    out = subject
    m = len(clip)
    for i in range(m):
        if not out:
            break
        ax, ay = clip[i]
        bx, by = clip[(i + 1) % m]
        ex, ey = bx - ax, by - ay
        inp, out = out, []
        px, py = inp[-1]
        p_in = ex * (py - ay) - ey * (px - ax) >= 0.0
        for qx, qy in inp:
            q_in = ex * (qy - ay) - ey * (qx - ax) >= 0.0
            if q_in != p_in:
                # intersection of segment p-q with the clip line a-b
                dpx, dpy = qx - px, qy - py
                denom = ex * dpy - ey * dpx
                t = (ey * (px - ax) - ex * (py - ay)) / denom if denom != 0.0 else 0.0
                out.append((px + t * dpx, py + t * dpy))
            if q_in:
                out.append((qx, qy))
            px, py, p_in = qx, qy, q_in
    return out


def convex_intersection_area(a: np.ndarray, b: np.ndarray) -> float:
    """Area of the intersection of two convex counter-clockwise polygons [n, 2] and [m, 2]."""
    pts = _clip([(float(x), float(y)) for x, y in a], np.asarray(b, dtype=np.float64))
    if len(pts) < 3:
        return 0.0
    return max(polygon_area(np.asarray(pts)), 0.0)


def pose_points(pose: Sequence[float], local: np.ndarray) -> np.ndarray:
    """Place body-frame points [..., 2] at a planar pose (x, y, θ): ``R(θ) local + (x, y)``."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    local = np.asarray(local, dtype=np.float64)
    out = np.empty_like(local)
    out[..., 0] = c * local[..., 0] - s * local[..., 1] + x
    out[..., 1] = s * local[..., 0] + c * local[..., 1] + y
    return out


def t_coverage(block_pose: Sequence[float], goal_pose: Sequence[float], boxes_local: np.ndarray = T_BOXES) -> float:
    """Fraction of the goal T's area covered by the block T, both made of ``boxes_local`` [2, 4, 2].

    Poses are planar (x, y, θ) in the same frame. Returns a float in [0, 1].
    """
    blk = pose_points(block_pose, boxes_local)
    gol = pose_points(goal_pose, boxes_local)
    inter = sum(convex_intersection_area(b, g) for b in blk for g in gol)
    area = sum(polygon_area(g) for g in gol)
    return float(min(max(inter / area, 0.0), 1.0))


# --------------------------------------------------------------------------------------------
# Scene geometry and pymunk construction
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PushTGeometry:
    """Everything the physics of one episode needs, in the *sim* frame (see the module docstring).

    Attributes:
        transform: the episode's scene transform (canonical -> world).
        sim_to_world: the similarity mapping sim coordinates to world coordinates.
        layout_scale: [2] per-axis scale applied to canonical positions about the centre to get sim
            positions ((1, 1) when the transform is a similarity).
        length_scale: sqrt of the product of ``layout_scale``: how radii scale in the sim frame.
        boxes_local: [2, 4, 2] the T's boxes in the block frame (sim units).
        outline_local: [8, 2] the T's outline corners in the block frame (sim units).
        goal_pose: [3] the goal pose (x, y, θ) in the sim frame.
        walls: [4, 2, 2] wall segment end points in the sim frame; ``wall_radius`` their radius.
        agent_radius: the agent disc's radius in sim units.
        bounds: [2, 2] the inner workspace rectangle (min xy, max xy) in the sim frame.
    """

    transform: SceneTransform
    sim_to_world: SIM3
    layout_scale: np.ndarray
    length_scale: float
    boxes_local: np.ndarray
    outline_local: np.ndarray
    goal_pose: np.ndarray
    walls: np.ndarray
    wall_radius: float
    agent_radius: float
    bounds: np.ndarray

    @classmethod
    def from_transform(cls, transform: SceneTransform) -> "PushTGeometry":
        c = WORKSPACE_CENTER[:2]
        if transform.is_similarity:
            ls = np.ones(2)
            sim_to_world = transform.as_sim3()
        else:
            ls = transform.scale[:2].copy()
            sim_to_world = transform.rigid_part()
        lscale = float(math.sqrt(ls[0] * ls[1]))
        layout = lambda p: c + (np.asarray(p, dtype=np.float64) - c) * ls  # noqa: E731
        goal = np.array([*layout(GOAL_POSE[:2]), GOAL_POSE[2]])
        walls = layout(WALL_SEGMENTS)
        inner = layout(np.array([[5.0 + WALL_RADIUS, 5.0 + WALL_RADIUS], [506.0 - WALL_RADIUS, 506.0 - WALL_RADIUS]]))
        return cls(
            transform=transform,
            sim_to_world=sim_to_world,
            layout_scale=ls,
            length_scale=lscale,
            boxes_local=T_BOXES * ls,
            outline_local=T_OUTLINE * ls,
            goal_pose=goal,
            walls=walls,
            wall_radius=WALL_RADIUS * lscale,
            agent_radius=AGENT_RADIUS * lscale,
            bounds=inner,
        )

    def layout(self, p: np.ndarray) -> np.ndarray:
        """Canonical positions [..., 2] -> sim positions [..., 2]."""
        c = WORKSPACE_CENTER[:2]
        return c + (np.asarray(p, dtype=np.float64) - c) * self.layout_scale

    def sim_points_to_world(self, p: np.ndarray) -> np.ndarray:
        """Sim-frame planar points [..., 2] -> world points [..., 3] (float64, z = 0 before g)."""
        p = np.asarray(p, dtype=np.float64)
        p3 = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
        return self.sim_to_world.apply_points(p3)


def build_space(geom: PushTGeometry, contact_friction: float = 0.0) -> tuple[pymunk.Space, pymunk.Body, pymunk.Body]:
    """A fresh pymunk space for ``geom``: walls, agent (kinematic disc) and T block (dynamic).

    Returns ``(space, agent, block)``; the bodies sit at placeholder poses (use :func:`set_sim_state`).
    """
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    space.damping = 0.0
    for a, b in geom.walls:
        seg = pymunk.Segment(space.static_body, tuple(a), tuple(b), geom.wall_radius)
        seg.friction = contact_friction
        space.add(seg)

    agent = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
    agent.position = tuple(WORKSPACE_CENTER[:2] + (0.0, 144.0))
    circle = pymunk.Circle(agent, geom.agent_radius)
    circle.friction = contact_friction
    space.add(agent, circle)

    bar = [tuple(v) for v in geom.boxes_local[0]]
    stem = [tuple(v) for v in geom.boxes_local[1]]
    inertia = 2.0 * pymunk.moment_for_poly(1.0, bar)  # DP's formula (it uses the bar twice)
    block = pymunk.Body(1.0, inertia)
    shapes = [pymunk.Poly(block, bar), pymunk.Poly(block, stem)]
    for s in shapes:
        s.friction = contact_friction
    block.center_of_gravity = (shapes[0].center_of_gravity + shapes[1].center_of_gravity) / 2
    block.position = tuple(WORKSPACE_CENTER[:2] + (0.0, 44.0))
    space.add(block, *shapes)
    return space, agent, block


def set_sim_state(
    agent: pymunk.Body,
    block: pymunk.Body,
    agent_pos: Sequence[float],
    block_pose: Sequence[float],
    agent_vel: Sequence[float] = (0.0, 0.0),
) -> None:
    """Teleport agent and block (sim frame). Angle is set before position, as DP (non-legacy) does,
    so the block's body origin ends exactly at ``block_pose[:2]``."""
    agent.position = (float(agent_pos[0]), float(agent_pos[1]))
    agent.velocity = (float(agent_vel[0]), float(agent_vel[1]))
    block.angle = float(block_pose[2])
    block.position = (float(block_pose[0]), float(block_pose[1]))
    block.velocity = (0.0, 0.0)
    block.angular_velocity = 0.0


def control_step(space: pymunk.Space, agent: pymunk.Body, tx: float, ty: float, n_substeps: int = SIM_HZ // CONTROL_HZ) -> None:
    """One control step: ``n_substeps`` physics steps of 1/SIM_HZ s under DP's PD law towards (tx, ty).

    Floating-point operations are the same as DP's Vec2d expression.
    """
    dt = 1.0 / SIM_HZ
    for _ in range(n_substeps):
        px, py = agent.position
        vx, vy = agent.velocity
        ax = K_P * (tx - px) + K_V * (0.0 - vx)
        ay = K_P * (ty - py) + K_V * (0.0 - vy)
        agent.velocity = (vx + ax * dt, vy + ay * dt)
        space.step(dt)


def block_pose_of(block: pymunk.Body) -> np.ndarray:
    """The block's planar pose (x, y, θ) of its body origin, sim frame, float64 [3]."""
    x, y = block.position
    return np.array([x, y, block.angle])


# --------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------


class PushTEnv(gym.Env):
    """Push T with point-cloud observations in 3-D and OOD scene transforms (see the module docstring).

    Args:
        scene: the OOD randomisation (a :class:`SceneRandomization`, a setup name of
            :data:`~equibot.envs.ood.OOD_SETUPS`, or None for the canonical scene). A transform is
            drawn from the env's RNG at every reset (``position_unit = 512``, centre (256, 256, 0)).
        horizon: episode length in control steps (``truncated`` when reached).
        render_mode: ``"rgb_array"`` or None; ``render()`` always returns an RGB image.
        render_size: side of the rendered square image in pixels.
        contact_friction: friction coefficient of every shape (0 reproduces DP's behaviour).
        success_threshold: coverage at which the episode succeeds and terminates.

    ``reset(seed, options)`` accepts ``options={"reset_to_state": [agent_x, agent_y, block_x,
    block_y, block_angle]}`` (DP's state vector, canonical frame) and/or
    ``options={"scene_transform": SceneTransform}`` to force the episode's transform.
    ``info`` holds ``score`` (current coverage in [0, 1]), ``max_score`` (its maximum so far in the
    episode) and ``success`` (score >= success_threshold).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        scene: SceneRandomization | str | None = None,
        horizon: int = 300,
        render_mode: str | None = None,
        render_size: int = 256,
        contact_friction: float = 0.0,
        success_threshold: float = SUCCESS_THRESHOLD,
    ) -> None:
        super().__init__()
        scene = resolve_scene(scene)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if int(horizon) < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {horizon}")
        self.scene = scene
        self.horizon = int(horizon)
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.contact_friction = float(contact_friction)
        self.success_threshold = float(success_threshold)

        self.observation_space = spaces.Dict(
            {
                "pc": spaces.Box(-np.inf, np.inf, shape=(8, 3), dtype=np.float32),
                "state": spaces.Box(-np.inf, np.inf, shape=(PUSHT_STATE_LAYOUT.size,), dtype=np.float32),
            }
        )
        if scene is None or scene == SceneRandomization():
            self.action_space = spaces.Box(
                low=np.array([0.0, 0.0, -1.0]), high=np.array([WORKSPACE_SIZE, WORKSPACE_SIZE, 1.0]), dtype=np.float64
            )
        else:  # the world-frame workspace moves from episode to episode
            self.action_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)

        self._geom: PushTGeometry | None = None
        self._space: pymunk.Space | None = None
        self._agent: pymunk.Body | None = None
        self._block: pymunk.Body | None = None
        self._goal_state: np.ndarray | None = None  # [6] goal position and axis, world frame
        self._steps = 0
        self._score = 0.0
        self._max_score = 0.0
        self._last_action: np.ndarray | None = None

    # ---- frames ---------------------------------------------------------------------------
    def _require_reset(self) -> PushTGeometry:
        if self._geom is None:
            raise RuntimeError("the environment has not been reset; call env.reset() first")
        return self._geom

    @property
    def scene_transform(self) -> SceneTransform:
        """The episode's SceneTransform (canonical -> world)."""
        return self._require_reset().transform

    @property
    def sim_geometry(self) -> PushTGeometry:
        """The episode's geometry in the sim frame (used by the expert's twin simulation)."""
        return self._require_reset()

    @property
    def sim_to_world(self) -> SIM3:
        """The similarity mapping the physics (sim) frame to the world frame."""
        return self._require_reset().sim_to_world

    def canonical_to_world(self, points: np.ndarray) -> np.ndarray:
        """Canonical positions [..., 2] or [..., 3] -> world positions [..., 3] (float64).

        For non-uniform scale this maps *positions* of the scene layout (e.g. the goal position,
        the workspace corners); object shapes are scaled in their own frame instead.
        """
        return self.scene_transform.apply_points(_as_points3(points))

    def world_to_canonical(self, points: np.ndarray) -> np.ndarray:
        """World positions [..., 2] or [..., 3] -> canonical positions [..., 3] (float64)."""
        return self.scene_transform.inverse_apply_points(_as_points3(points))

    def world_to_sim(self, points: np.ndarray) -> np.ndarray:
        """World positions [..., 3] -> sim-frame planar positions [..., 2]."""
        return self.sim_to_world.inverse().apply_points(_as_points3(points))[..., :2]

    # ---- state ----------------------------------------------------------------------------
    def sim_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(agent position [2], agent velocity [2], block pose (x, y, θ) [3]) in the sim frame."""
        self._require_reset()
        return np.array(self._agent.position), np.array(self._agent.velocity), block_pose_of(self._block)

    @property
    def block_pose_world(self) -> np.ndarray:
        """Block pose (x, y, θ) in the world frame: body-origin position and heading (yaw added)."""
        g = self._require_reset()
        pose = block_pose_of(self._block)
        xy = g.sim_points_to_world(pose[:2])[:2]
        return np.array([xy[0], xy[1], pose[2] + g.transform.yaw])

    @property
    def agent_radius_world(self) -> float:
        g = self._require_reset()
        return g.agent_radius * g.sim_to_world.scale

    @property
    def workspace_corners_world(self) -> np.ndarray:
        """The inner workspace rectangle's 4 corners in the world frame, [4, 3] (CCW in canonical)."""
        g = self._require_reset()
        (x0, y0), (x1, y1) = g.bounds
        return g.sim_points_to_world(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))

    def coverage(self) -> float:
        """Current fraction of the goal T covered by the block."""
        g = self._require_reset()
        return t_coverage(block_pose_of(self._block), g.goal_pose, g.boxes_local)

    # ---- gym API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        rng = self.np_random
        # Canonical initial state first (DP's ranges), so that the same seed gives the same canonical
        # episode under every scene setup; the scene draw always takes one draw from the RNG.
        state = np.concatenate(
            [rng.uniform(50, 450, size=2), rng.uniform(100, 400, size=2), [rng.standard_normal() * 2 * np.pi - np.pi]]
        )
        transform = (self.scene or SceneRandomization()).sample(rng, WORKSPACE_SIZE, WORKSPACE_CENTER)
        if options.get("reset_to_state") is not None:
            state = np.asarray(options["reset_to_state"], dtype=np.float64).reshape(-1)
            if state.shape != (5,) or not np.all(np.isfinite(state)):
                raise ValueError(
                    "options['reset_to_state'] must be 5 finite numbers [agent_x, agent_y, block_x, block_y, "
                    f"block_angle] in the canonical frame, got {options['reset_to_state']!r}"
                )
        if options.get("scene_transform") is not None:
            transform = options["scene_transform"]
            if not isinstance(transform, SceneTransform):
                raise TypeError("options['scene_transform'] must be a SceneTransform")

        geom = PushTGeometry.from_transform(transform)
        self._geom = geom
        self._space, self._agent, self._block = build_space(geom, self.contact_friction)
        set_sim_state(self._agent, self._block, geom.layout(state[:2]), [*geom.layout(state[2:4]), state[4]])
        self._space.step(1.0 / SIM_HZ)  # as DP: one physics step to let the state take effect
        x, y, theta = geom.goal_pose
        goal_pos = geom.sim_points_to_world(np.array([x, y]))
        goal_axis = geom.sim_to_world.rotation @ np.array([-math.sin(theta), math.cos(theta), 0.0])  # block frame +y
        self._goal_state = np.concatenate([goal_pos, goal_axis]).astype(np.float32)
        self._steps = 0
        self._last_action = None
        self._score = self.coverage()
        self._max_score = self._score
        return self._obs(), self._info()

    def _validate_action(self, action: Any) -> np.ndarray:
        return check_action(action, 3, "the absolute target position (x, y, z) of the agent in world units (z is ignored)", "Push T")

    def step(self, action: Any):
        a = self._validate_action(action)
        self._require_reset()
        tx, ty = self.world_to_sim(a)
        control_step(self._space, self._agent, float(tx), float(ty))
        self._steps += 1
        self._last_action = a.copy()
        self._score = self.coverage()
        self._max_score = max(self._max_score, self._score)
        terminated = self._score >= self.success_threshold
        truncated = self._steps >= self.horizon
        reward = float(np.clip(self._score / self.success_threshold, 0.0, 1.0))
        return self._obs(), reward, bool(terminated), bool(truncated), self._info()

    def _obs(self) -> dict[str, np.ndarray]:
        g = self._geom
        pc = g.sim_points_to_world(pose_points(block_pose_of(self._block), g.outline_local)).astype(np.float32)
        agent = g.sim_points_to_world(np.array(self._agent.position)).astype(np.float32)
        return {"pc": pc, "state": np.concatenate([agent, self._goal_state])}

    def _info(self) -> dict[str, Any]:
        return {
            "score": float(self._score),
            "max_score": float(self._max_score),
            "success": bool(self._score >= self.success_threshold),
        }

    # ---- rendering ------------------------------------------------------------------------
    def render(self) -> np.ndarray:
        """An RGB uint8 image [render_size, render_size, 3] of the world-frame scene.

        The view is the square around the (transformed) workspace; image rows grow with world y
        (as DP's pygame rendering). Goal T light green, block slate grey, agent blue, walls grey,
        last action a red cross.
        """
        from PIL import Image, ImageDraw

        g = self._require_reset()
        W = self.render_size
        corners = self.workspace_corners_world[:, :2]
        lo, hi = corners.min(0), corners.max(0)
        mid, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.04
        px_per = W / (2 * half)

        def to_px(p: np.ndarray) -> list[tuple[float, float]]:
            q = (np.asarray(p)[..., :2] - (mid - half)) * px_per
            return [tuple(v) for v in q.reshape(-1, 2)]

        img = Image.new("RGB", (W, W), (255, 255, 255))
        draw = ImageDraw.Draw(img)
        draw.polygon(to_px(corners), outline=(190, 190, 190), width=max(1, W // 128))
        for box in g.boxes_local:
            draw.polygon(to_px(g.sim_points_to_world(pose_points(g.goal_pose, box))), fill=(144, 238, 144))
        pose = block_pose_of(self._block)
        for box in g.boxes_local:
            draw.polygon(to_px(g.sim_points_to_world(pose_points(pose, box))), fill=(119, 136, 153))
        (cx, cy), = to_px(g.sim_points_to_world(np.array(self._agent.position)))
        r = self.agent_radius_world * px_per
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=(65, 105, 225))
        if self._last_action is not None:
            (ax, ay), = to_px(self._last_action)
            m = max(2.0, W / 48)
            draw.line([ax - m, ay, ax + m, ay], fill=(255, 0, 0), width=max(1, W // 256))
            draw.line([ax, ay - m, ax, ay + m], fill=(255, 0, 0), width=max(1, W // 256))
        return np.asarray(img, dtype=np.uint8).copy()

    def close(self) -> None:
        self._space = self._agent = self._block = None


def _as_points3(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] == 2:
        p = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], axis=-1)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape [..., 2] or [..., 3], got {p.shape}")
    return p


ENV_ID = "equibot/PushT-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="equibot.envs.pusht:PushTEnv")
