"""Cloth Folding: two mobile arms fold a square cloth in half (paper supplementary, "Cloth folding").

Scene (canonical frame, metres): a 27.5 × 27.5 cm cloth lies flat on the floor at the scene centre
(xy jitter ±2 cm per episode), a mass-spring soft body built from a generated ``CLOTH_GRID`` ×
``CLOTH_GRID`` grid mesh with the reference's parameters (mass 0.5 kg, elastic stiffness 150,
damping 1.0, bending springs 0.01, friction 1.0, collision margin 5 mm, no self-collision),
simulated at 360 Hz (72 sub-steps per 5 Hz action; the reference finds lower rates unstable).
In an S scene the cloth's sides are scaled by the scene's x and y scales.

Robots: robot 0 grasps the (-x, +y) corner, robot 1 the (+x, +y) corner; their end-effectors start
2 cm above those corners, bases diagonally outside the cloth facing it. The fold brings these two
corners onto the (-x, -y) and (+x, -y) corners.

Reward: ``1 - (d1 + d2) / (2 · side)``, with ``d1``, ``d2`` the distances between each grasped
corner and its target corner (current positions) and ``side`` the cloth's side length along the
fold (0.275 m canonical, as the paper's normaliser; scaled with the cloth in S scenes), clipped to
[0, 1]; success at >= 0.9. Camera: from the front (-y), 75° above the horizon, 1 m from a point 5
cm above the cloth's centre (the same camera for demonstrations and evaluation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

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

__all__ = [
    "ClothFoldingEnv",
    "CLOTH_SIZE",
    "CLOTH_GRID",
    "CLOTH_PARAMS",
    "STATE_LAYOUT",
    "ACTION_LAYOUT",
    "WORKSPACE_CENTER",
    "WORKSPACE_SIZE",
]

#: Canonical cloth side (m), as the paper.
CLOTH_SIZE = 0.275
#: Vertices per cloth side (225 nodes; step times: ``benchmarks/results-mobile-envs.md``).
CLOTH_GRID = 15
#: The reference's soft-body parameters for the folding cloth (``p.loadSoftBody`` keywords).
CLOTH_PARAMS = dict(
    mass=0.5,
    useNeoHookean=0,
    useMassSpring=1,
    useBendingSprings=1,
    springElasticStiffness=150.0,
    springDampingStiffness=1.0,
    springBendingStiffness=0.01,
    useSelfCollision=0,
    frictionCoeff=1.0,
    collisionMargin=0.005,
    useFaceContact=1,
)
#: Canonical height of the flat cloth's nodes above the floor (m).
CLOTH_Z = 0.005


class ClothFoldingEnv(MobileBimanualEnv):
    """Cloth Folding (see the module docstring); arguments as :class:`MobileBimanualEnv`."""

    task_name = "fold"
    default_horizon = 50
    sim_hz = 360
    deformable = True
    camera = CameraSpec(target=(0.0, 0.0, 0.05), azimuth_deg=-90.0, elevation_deg=75.0, distance=1.0)

    # ---- scene ------------------------------------------------------------------------------
    def _sample_canonical(self, rng: np.random.Generator) -> dict[str, Any]:
        return {"cloth_xy": rng.uniform(-0.02, 0.02, size=2)}

    @property
    def cloth_size(self) -> np.ndarray:
        """The episode's cloth sides (x, y) in metres, float64 [2]."""
        return CLOTH_SIZE * self.scene_transform.scale[:2]

    def _cloth_canonical(self) -> np.ndarray:
        x, y = self._params["cloth_xy"]
        return np.array([x, y, CLOTH_Z])

    def _build_scene(self) -> None:
        sx, sy = self.cloth_size
        mesh = cloth_grid_obj(sx, sy, CLOTH_GRID)
        pos = self.to_world(self._cloth_canonical())
        self._cloth_id = self.sim.loadSoftBody(mesh, basePosition=pos.tolist(), baseOrientation=self.world_quat(0.0), scale=1.0, **CLOTH_PARAMS)
        self._object_ids = [self._cloth_id]

    #: Node indices of the cloth's corners (see :func:`~equibot.envs.mobile.assets.cloth_grid_obj`).
    n = CLOTH_GRID
    CORNERS = {"-x-y": 0, "+x-y": n - 1, "-x+y": n * (n - 1), "+x+y": n * n - 1}
    del n
    #: (grasped corner, its target corner) per robot.
    FOLD_PAIRS = (("-x+y", "-x-y"), ("+x+y", "+x-y"))

    def _robot_starts(self) -> list[tuple[np.ndarray, float]]:
        c = self._cloth_canonical()
        h = CLOTH_SIZE / 2
        return [
            (c + np.array([-h, h, 0.02]), -math.pi / 4),
            (c + np.array([h, h, 0.02]), -3 * math.pi / 4),
        ]

    # ---- reward -----------------------------------------------------------------------------
    def corner_positions(self) -> dict[str, np.ndarray]:
        """World positions [3] of the cloth's four corners, keyed as :attr:`CORNERS`."""
        v = self.cloth_vertices()
        return {k: v[i] for k, i in self.CORNERS.items()}

    def corner_distances(self) -> np.ndarray:
        """Distances (m) between each grasped corner and its target corner, [2]."""
        c = self.corner_positions()
        return np.array([np.linalg.norm(c[a] - c[b]) for a, b in self.FOLD_PAIRS])

    def set_cloth_folded(self) -> None:
        """Teleport the cloth into the folded configuration (each grasped corner on its target,
        the +y half mirrored onto the -y half, 1 cm above it), at rest (tests and debugging)."""
        v = self.to_canonical(self.cloth_vertices())
        c = self._cloth_canonical()
        top = v[:, 1] > c[1]
        v[top, 1] = 2 * c[1] - v[top, 1]
        v[top, 2] += 0.01
        # PyBullet has no per-node setter: rebuild the soft body from the folded nodes' mesh.
        self._reload_cloth(self.to_world(v))
        self._score_now = self._score()

    def _reload_cloth(self, world_nodes: np.ndarray) -> None:
        import os
        import tempfile

        from equibot.envs.mobile.assets import cache_dir

        n = CLOTH_GRID
        lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in world_nodes]
        for j in range(n - 1):
            for i in range(n - 1):
                a = j * n + i + 1
                b, cc, d = a + 1, a + n, a + n + 1
                lines += [f"f {a} {b} {d}", f"f {a} {d} {cc}"]
        fd, path = tempfile.mkstemp(dir=cache_dir(), suffix=".obj")
        with os.fdopen(fd, "w") as f:
            f.write("\n".join(lines) + "\n")
        try:
            self.sim.removeBody(self._cloth_id)
            self._cloth_id = self.sim.loadSoftBody(path, basePosition=[0, 0, 0], scale=1.0, **CLOTH_PARAMS)
        finally:
            os.unlink(path)
        self._object_ids = [self._cloth_id]

    def _score(self) -> float:
        side = float(self.cloth_size[1])
        return float(np.clip(1.0 - self.corner_distances().sum() / (2 * side), 0.0, 1.0))

    # ---- expert -----------------------------------------------------------------------------
    def expert_sketch(self) -> list[Waypoint]:
        """Grasp both +y corners, lift them to half a side above the cloth's middle line, lay them
        just beyond the -y corners, release, and rise (canonical, in units of the cloth's half side)."""
        c = self._cloth_canonical()
        h = CLOTH_SIZE / 2
        start = np.stack([s for s, _ in self._robot_starts()])
        lift = c + np.array([[-h, 0.0, h], [h, 0.0, h]])
        # Lay the corners 2 cm beyond their targets and low: released, the cloth springs back onto them.
        lay = c + np.array([[-h, -h - 0.02, 0.015], [h, -h - 0.02, 0.015]])
        grip, free = (1.0, 1.0), (0.0, 0.0)
        return [
            Waypoint(start, grip, 0.1),  # close on the corners
            Waypoint(lift, grip, 0.08),
            Waypoint(lay, grip, 0.08),
            Waypoint(lay, free, 0.1),  # release
            Waypoint(lay + np.array([0.0, 0.0, 0.06]), free, 0.1),
        ]
