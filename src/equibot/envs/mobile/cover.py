"""Object Covering: two mobile arms pull a cloth over a rigid box (paper supplementary, "Object covering").

Scene (canonical frame, metres): a static rigid 10 × 7 × 5 cm box (:data:`BOX_SIZE`, length along
x, width along y, height along z; lateral friction 0.3 as the reference) stands on the floor at the
scene centre (xy jitter ±1 cm per episode). The cloth of Cloth Folding (the same generated
``CLOTH_GRID`` × ``CLOTH_GRID`` grid mesh, 27.5 × 27.5 cm as the paper) lies flat on the floor in
front of it (-y), its centre 0.75 cloth sides (20.6 cm, the reference's ``-0.3 · s_y`` offset) from
the box's centre (xy jitter ±2 cm), so its near (+y) edge is 3.4 cm from the box. Soft-body
parameters are fold's :data:`~equibot.envs.mobile.fold.CLOTH_PARAMS` with the reference covering
cloth's overrides (:data:`COVER_CLOTH_OVERRIDES`: mass 0.2 kg, elastic stiffness 100 — the values
its code actually runs, not its config's — and a 1 mm collision margin), at 360 Hz.
In an S scene the box's length, width and height are scaled by the scene's x, y, z scales and the
cloth's sides by its x and y scales (as Box Closing and Cloth Folding), so the world scene is the
canonical one mapped by the scene transform.

Robots: robot 0 on the -x side facing +x, robot 1 on the +x side facing -x, end-effectors starting
2 cm above the cloth's (-x, +y) and (+x, +y) corners (the edge nearest the box), so the arms stay
beside the box's path and never reach over it.

Reward: the fraction of the box's volume inside the convex hull of the cloth's nodes,
``V(box ∩ hull(cloth)) / V(box)`` (computed exactly, by half-space intersection, in the canonical
frame: the ratio is invariant under the scene's affine transform). This is the **reference's
normaliser** (the box's volume), not the paper's (the cloth hull's volume): the paper's ratio is
undefined at the start (a flat cloth's hull has no volume) and cannot come near 1 at the goal (a
27.5 cm cloth draped over a 10 × 7 × 5 cm box has a hull several times the box's volume), whereas
the box normaliser is 0 at the start and 1 exactly when the cloth surrounds the box. Cloth nodes
lying on the floor rest a collision margin above it; nodes lower than :data:`FLOOR_TOL` count as
on the floor (z = 0), otherwise the box's bottom slab could never be covered. Success at
>= :attr:`ObjectCoveringEnv.success_threshold` (0.9, the reference's demonstration filter). The
hull reward is generous: it asks only that the cloth's nodes surround the box, not that the cloth
touch it, so it already reaches 1 while the grasped edge is still held a few centimetres up beyond
the box (the demonstration's step ~22 of 29).

Camera: from the front (-y), 75° above the horizon, 1 m from a point 5 cm above the floor midway
between the cloth's start and the box (the same camera for demonstrations and evaluation), so the
cloud sees the cloth at the start and the cloth-covered box at the end.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

from equibot.envs.mobile.assets import cloth_grid_obj
from equibot.envs.mobile.base import (
    ACTION_LAYOUT,
    STATE_LAYOUT,
    WORKSPACE_CENTER,
    WORKSPACE_SIZE,
    CameraSpec,
    MobileBimanualEnv,
    Waypoint,
)
from equibot.envs.mobile.fold import CLOTH_GRID, CLOTH_PARAMS, CLOTH_SIZE

__all__ = [
    "ObjectCoveringEnv",
    "box_coverage",
    "BOX_SIZE",
    "CLOTH_SIZE",
    "CLOTH_GRID",
    "COVER_CLOTH_PARAMS",
    "STATE_LAYOUT",
    "ACTION_LAYOUT",
    "WORKSPACE_CENTER",
    "WORKSPACE_SIZE",
]

#: Canonical box size (length x, width y, height z), metres, as the paper.
BOX_SIZE = np.array([0.10, 0.07, 0.05])
#: The reference covering cloth's differences from the folding cloth.
COVER_CLOTH_OVERRIDES = dict(mass=0.2, springElasticStiffness=100.0, collisionMargin=0.001)
#: The covering cloth's ``p.loadSoftBody`` keywords.
COVER_CLOTH_PARAMS = {**CLOTH_PARAMS, **COVER_CLOTH_OVERRIDES}
#: Canonical distance (m) from the box's centre back (-y) to the cloth's centre.
CLOTH_OFFSET = 0.75 * CLOTH_SIZE
#: Canonical height of the flat cloth's nodes above the floor (m).
CLOTH_Z = 0.002
#: Cloth nodes below this canonical height (m) count as lying on the floor (z = 0) for the reward.
FLOOR_TOL = 0.004
#: The box's lateral friction (the reference's).
BOX_FRICTION = 0.3


def box_coverage(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """``V(box ∩ hull(points)) / V(box)`` for the axis-aligned box ``[lo, hi]`` and points [V, 3].

    Exact (half-space intersection of the hull's and the box's facets); 0 when the hull has no
    volume or misses the box.
    """
    pts = np.asarray(points, dtype=np.float64)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    box_volume = float(np.prod(hi - lo))
    if not np.all(np.isfinite(pts)):
        raise ValueError("box_coverage: the cloth's nodes are not finite (did the simulation blow up?)")
    if len(pts) < 4 or np.any(pts.max(0) <= lo) or np.any(pts.min(0) >= hi):
        return 0.0
    try:
        hull = ConvexHull(pts)
    except QhullError:  # flat or degenerate: no volume
        return 0.0
    eq = hull.equations  # n · x + d <= 0 inside
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    if np.all(corners @ eq[:, :3].T + eq[:, 3] <= 1e-12):
        return 1.0
    eye = np.eye(3)
    box_eq = np.vstack([np.hstack([-eye, lo[:, None]]), np.hstack([eye, -hi[:, None]])])
    hs = np.vstack([eq, box_eq])
    # An interior point: the centre of the largest ball inside both (Chebyshev centre, a small LP).
    norms = np.linalg.norm(hs[:, :3], axis=1)
    res = linprog(
        c=[0.0, 0.0, 0.0, -1.0],
        A_ub=np.hstack([hs[:, :3], norms[:, None]]),
        b_ub=-hs[:, 3],
        bounds=[(None, None)] * 3 + [(0.0, None)],
        method="highs",
    )
    if not res.success or res.x[3] < 1e-7:
        return 0.0
    try:
        inter = HalfspaceIntersection(hs, res.x[:3])
        volume = ConvexHull(inter.intersections).volume
    except QhullError:
        return 0.0
    return float(np.clip(volume / box_volume, 0.0, 1.0))


class ObjectCoveringEnv(MobileBimanualEnv):
    """Object Covering (see the module docstring); arguments as :class:`MobileBimanualEnv`."""

    task_name = "cover"
    default_horizon = 50
    sim_hz = 360
    deformable = True
    camera = CameraSpec(target=(0.0, -0.1, 0.05), azimuth_deg=-90.0, elevation_deg=75.0, distance=1.0)
    success_threshold = 0.9

    #: Node indices of the cloth's near-edge corners (see :func:`~equibot.envs.mobile.assets.cloth_grid_obj`).
    GRASP_CORNERS = (CLOTH_GRID * (CLOTH_GRID - 1), CLOTH_GRID * CLOTH_GRID - 1)  # (-x, +y), (+x, +y)

    # ---- scene ------------------------------------------------------------------------------
    def _sample_canonical(self, rng: np.random.Generator) -> dict[str, Any]:
        return {"box_xy": rng.uniform(-0.01, 0.01, size=2), "cloth_xy": rng.uniform(-0.02, 0.02, size=2)}

    @property
    def box_size(self) -> np.ndarray:
        """The episode's box size (length, width, height) in metres, float64 [3]."""
        return BOX_SIZE * self.scene_transform.scale

    @property
    def cloth_size(self) -> np.ndarray:
        """The episode's cloth sides (x, y) in metres, float64 [2]."""
        return CLOTH_SIZE * self.scene_transform.scale[:2]

    def _box_canonical(self) -> np.ndarray:
        """Canonical centre of the box's bottom face [3]."""
        x, y = self._params["box_xy"]
        return np.array([x, y, 0.0])

    def _cloth_canonical(self) -> np.ndarray:
        """Canonical centre of the flat cloth at the start [3]."""
        x, y = self._params["cloth_xy"]
        return np.array([x, y - CLOTH_OFFSET, CLOTH_Z])

    def _build_scene(self) -> None:
        c = self.sim
        half = self.box_size / 2
        shape = c.createCollisionShape(p.GEOM_BOX, halfExtents=half.tolist())
        visual = c.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=[0.72, 0.55, 0.36, 1.0])
        centre = self.to_world(self._box_canonical() + np.array([0.0, 0.0, BOX_SIZE[2] / 2]))
        self._box = c.createMultiBody(0.0, shape, visual, centre.tolist(), self.world_quat(0.0))
        c.changeDynamics(self._box, -1, lateralFriction=BOX_FRICTION)
        self._load_cloth(self._cloth_canonical())

    def _load_cloth(self, canonical_centre: np.ndarray) -> None:
        """(Re)load the flat cloth with its centre at ``canonical_centre``."""
        if self._cloth_id is not None:
            self.sim.removeBody(self._cloth_id)
        sx, sy = self.cloth_size
        pos = self.to_world(np.asarray(canonical_centre, dtype=np.float64))
        mesh = cloth_grid_obj(sx, sy, CLOTH_GRID)
        quat = self.world_quat(0.0)
        self._cloth_id = self.sim.loadSoftBody(mesh, basePosition=pos.tolist(), baseOrientation=quat, scale=1.0, **COVER_CLOTH_PARAMS)
        self._object_ids = [self._box, self._cloth_id]

    def _robot_starts(self) -> list[tuple[np.ndarray, float]]:
        c = self._cloth_canonical()
        h = CLOTH_SIZE / 2
        return [(c + np.array([-h, h, 0.02]), 0.0), (c + np.array([h, h, 0.02]), math.pi)]

    # ---- reward -----------------------------------------------------------------------------
    def box_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The box's canonical axis-aligned bounds (lo [3], hi [3])."""
        b = self._box_canonical()
        half = np.array([BOX_SIZE[0] / 2, BOX_SIZE[1] / 2, 0.0])
        return b - half, b + half + np.array([0.0, 0.0, BOX_SIZE[2]])

    def coverage(self, world_nodes: np.ndarray | None = None) -> float:
        """The reward for cloth nodes ``world_nodes`` [V, 3] (default: the current cloth)."""
        nodes = self.cloth_vertices() if world_nodes is None else np.asarray(world_nodes, dtype=np.float64)
        v = self.to_canonical(nodes)
        v[v[:, 2] < FLOOR_TOL, 2] = 0.0
        return box_coverage(v, *self.box_bounds())

    def _score(self) -> float:
        return self.coverage()

    def drop_cloth_on_box(self, height: float = 0.03, steps: int = 540) -> float:
        """Reload the cloth flat, centred ``height`` m (canonical) above the box's top, let it fall
        for ``steps`` physics steps with the robots holding still, and return the reward (tests
        and debugging: the goal configuration without the demonstrator)."""
        for r in self._robots:
            self._set_gripper(r, False)
        self._load_cloth(self._box_canonical() + np.array([0.0, 0.0, BOX_SIZE[2] + height]))
        for _ in range(steps):
            for r in self._robots:
                self._drive(r)
            self.sim.stepSimulation()
        self._score_now = self._score()
        return self._score_now

    # ---- expert -----------------------------------------------------------------------------
    def expert_sketch(self) -> list[Waypoint]:
        """Grasp the cloth's two near corners, lift them 6 cm above the box's top, carry them over
        the box to 0.85 cloth half sides beyond its centre (aligned with the box in x), lower them
        to 1.5 cm, release and rise (canonical, in units of the box's and the cloth's sizes).

        29 control steps at 0.08-0.1 m/s; the dragged cloth slides up the box's near face and over
        its top, and the released cloth lies draped with its far edge ~8 cm and its near edge ~15 cm
        beyond the box's faces: final reward 1.0 on seeds 0-3 of the canonical scene, seeds 0 and 4
        in RSP, 1 and 5 in S, 6 in R and 7 in P (``tests/test_mobile_cover.py`` checks canonical seeds 0
        and 1).
        """
        c = self._cloth_canonical()
        b = self._box_canonical()
        h = CLOTH_SIZE / 2
        H = BOX_SIZE[2]
        start = np.stack([s for s, _ in self._robot_starts()])
        dx = np.array([[-h, 0.0, 0.0], [h, 0.0, 0.0]])
        lift = np.stack([c + np.array([0.0, h, 0.0])] * 2) + dx
        lift[:, 2] = H + 0.06
        over = np.stack([b + np.array([0.0, 0.85 * h, H + 0.06])] * 2) + dx
        lay = over.copy()
        lay[:, 2] = 0.015
        grip, free = (1.0, 1.0), (0.0, 0.0)
        return [
            Waypoint(start, grip, 0.1),  # close on the corners
            Waypoint(lift, grip, 0.08),
            Waypoint(over, grip, 0.08),
            Waypoint(lay, grip, 0.08),
            Waypoint(lay, free, 0.1),  # release
            Waypoint(lay + np.array([0.0, 0.0, 0.06]), free, 0.1),
        ]
