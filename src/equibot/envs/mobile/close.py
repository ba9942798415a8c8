"""Box Closing: two mobile arms close a box's three flaps by pushing (paper supplementary, "Box closing").

Scene (canonical frame, metres): a 14.5 × 12 × 11.5 cm box (length along x, width along y, height
along z; walls 5 mm) stands fixed on the floor at the scene centre (xy jitter ±1 cm per episode),
with three flaps hinged on its top edges (:func:`~equibot.envs.mobile.assets.flap_box_urdf`): left
(-x edge, L/2 long), right (+x edge, L/2 long) and back (+y edge, W long). A flap's angle ``q`` is 0
fully open (lying outward), π/2 upright, π closed. Each episode starts with every flap at
``q ~ U(0.25π, 0.45π)`` (45° to 81° above the open position). Real cardboard flaps keep the angle they are pushed to, so every hinge has a
Coulomb friction torque (a velocity motor with target 0 and ``FLAP_FRICTION`` N·m), larger than
the flap's gravity torque (the reference's frictionless flaps fall open under gravity).
In an S scene the box's length, width and height are scaled by the scene's x, y, z scales.

Robots: robot 0 on the -x side facing +x, robot 1 on the +x side facing -x, end-effectors starting
12 cm outside the box's side walls, 10 cm above its rim. The gripper is only used closed, as a pusher.

Reward: ``(a1 + a2 + a3) / (3 · 180°)`` with ``a_j`` the flap angles (the paper's formula);
success at >= 0.9. Episodes last 140 control steps (28 s at 5 Hz). The paper's episodes are 100
steps, but this demonstrator's plan takes 93–94, which leaves a policy no room to be slower: at
80 % of its pace the demonstrator itself never succeeds within 100 steps
(``experiments/mobile/close/diagnostics/README.md``). Camera: from the front (-y), 45° above the
horizon, 0.9 m from a point 10 cm above the box's centre (the same camera for demonstrations and
evaluation).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p

from equibot.envs.mobile.assets import FLAP_NAMES, flap_box_urdf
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
    "BoxClosingEnv",
    "BOX_SIZE",
    "FLAP_FRICTION",
    "STATE_LAYOUT",
    "ACTION_LAYOUT",
    "WORKSPACE_CENTER",
    "WORKSPACE_SIZE",
]

#: Canonical box size (length x, width y, height z), metres.
BOX_SIZE = np.array([0.145, 0.12, 0.115])
#: Hinge friction torque (N·m): holds a flap at any angle (its gravity torque is at most ~0.012 N·m).
FLAP_FRICTION = 0.03


class BoxClosingEnv(MobileBimanualEnv):
    """Box Closing (see the module docstring); arguments as :class:`MobileBimanualEnv`."""

    task_name = "close"
    default_horizon = 140  # see the module docstring
    sim_hz = 240  # rigid pushing is stable at 240 Hz (48 sub-steps per action)
    deformable = False
    camera = CameraSpec(target=(0.0, 0.0, 0.1), azimuth_deg=-90.0, elevation_deg=45.0, distance=0.9)

    # ---- scene ------------------------------------------------------------------------------
    def _sample_canonical(self, rng: np.random.Generator) -> dict[str, Any]:
        return {
            "box_xy": rng.uniform(-0.01, 0.01, size=2),
            "flap_angles": rng.uniform(0.25 * math.pi, 0.45 * math.pi, size=3),
        }

    @property
    def box_size(self) -> np.ndarray:
        """The episode's box size (length, width, height) in metres, float64 [3]."""
        return BOX_SIZE * self.scene_transform.scale

    def _box_canonical(self) -> np.ndarray:
        x, y = self._params["box_xy"]
        return np.array([x, y, 0.0])

    def _build_scene(self) -> None:
        c = self.sim
        L, W, H = self.box_size
        urdf = flap_box_urdf(L, W, H)
        pos = self.to_world(self._box_canonical())
        self._box = c.loadURDF(urdf, pos.tolist(), self.world_quat(0.0), useFixedBase=True)
        for j, q in enumerate(self._params["flap_angles"]):
            c.resetJointState(self._box, j, float(q))
            c.setJointMotorControl2(self._box, j, p.VELOCITY_CONTROL, targetVelocity=0.0, force=FLAP_FRICTION)
        self._object_ids = [self._box]

    def _robot_starts(self) -> list[tuple[np.ndarray, float]]:
        L, W, H = BOX_SIZE
        b = self._box_canonical()
        return [
            (b + np.array([-(L / 2 + 0.12), 0.0, H + 0.10]), 0.0),
            (b + np.array([L / 2 + 0.12, 0.0, H + 0.10]), math.pi),
        ]

    # ---- reward -----------------------------------------------------------------------------
    def flap_angles(self) -> np.ndarray:
        """Current flap angles (rad, 0 open .. π closed) in the order of :data:`FLAP_NAMES`, [3]."""
        return np.array([s[0] for s in self.sim.getJointStates(self._box, range(len(FLAP_NAMES)))])

    def set_flap_angles(self, angles: np.ndarray) -> None:
        """Teleport the flaps to ``angles`` (rad, [3]) at rest (tests and debugging)."""
        for j, q in enumerate(np.asarray(angles, dtype=np.float64)):
            self.sim.resetJointState(self._box, j, float(q), 0.0)
        self._score_now = self._score()

    def _score(self) -> float:
        return float(np.clip(np.mean(self.flap_angles()) / math.pi, 0.0, 1.0))

    # ---- expert -----------------------------------------------------------------------------
    def expert_sketch(self) -> list[Waypoint]:
        """Push the left flap (robot 0), the right flap (robot 1), then the back flap (robot 0).

        Each flap: come down beyond its tip (fingertips 2.5 cm below the tip), push horizontally towards the
        hinge (the flap swings up to about 78° against the fingers), rise along its outer face, then
        sweep the fingertips along an arc about the hinge (radius 0.7 flap lengths) from 100° to
        172°, pressing the flap down onto the box, and retreat up and out. Positions are canonical
        end-effector points (1.1 cm above the closed fingertips), in units of the box's size; the
        pusher's half-thickness along the push is 1.5 cm for the side flaps (the fingers' depth)
        and 3.5 cm for the back flap (the closed fingers' width).
        """
        L, W, H = BOX_SIZE
        b = self._box_canonical()
        up = np.array([0.0, 0.0, 1.0])
        tip_to_eef = 0.011

        def flap_path(hinge: np.ndarray, out: np.ndarray, length: float, half: float, q0: float) -> list[tuple[np.ndarray, float]]:
            """(canonical EEF point, speed) pairs for one flap; ``out``: the outward direction at q = 0."""
            beyond = hinge + out * (length + half + 0.03)
            side = hinge + out * (half + 0.015)
            # Fingertips 2.5 cm below the flap's tip: the fingers meet the tip while the hand (4.7 cm
            # above the fingertips, reaching further forward) passes above it instead of pressing it down.
            push_z = max(length * math.sin(q0) - 0.025, 0.004) + tip_to_eef
            pts = [
                (beyond + up * 0.12, 0.3),  # high above the approach point
                (beyond + up * push_z, 0.2),  # down, beyond the tip
                (side + up * push_z, 0.08),  # push horizontally: the flap swings up
                (side + up * max(0.45 * length + tip_to_eef, push_z), 0.08),  # rise along its outer face (never down)
            ]
            r = 0.7 * length
            for deg in (100.0, 120.0, 140.0, 160.0, 172.0):
                a = math.radians(deg)
                pts.append((hinge + r * (out * math.cos(a) + up * math.sin(a)) + up * (tip_to_eef + 0.006), 0.08))
            top = pts[-1][0] + up * 0.10
            pts += [(top, 0.2), (hinge + out * (length + 0.1) + up * (top[2] - hinge[2]), 0.3)]  # retreat up, then out
            return pts

        q0 = self._params["flap_angles"]
        left = flap_path(b + np.array([-L / 2, 0.0, H]), np.array([-1.0, 0.0, 0.0]), L / 2, 0.015, q0[0])
        right = flap_path(b + np.array([L / 2, 0.0, H]), np.array([1.0, 0.0, 0.0]), L / 2, 0.015, q0[1])
        back = flap_path(b + np.array([0.0, W / 2, H]), np.array([0.0, 1.0, 0.0]), W, 0.035, q0[2])
        closed = (1.0, 1.0)  # the gripper is only a pusher; closed fingers make a solid block
        sketch: list[Waypoint] = []
        hold1 = self._robot_starts()[1][0]
        for pt, v in left:
            sketch.append(Waypoint(np.stack([pt, hold1]), closed, v))
        hold0 = left[-1][0]
        for pt, v in right:
            sketch.append(Waypoint(np.stack([hold0, pt]), closed, v))
        hold1 = right[-1][0]
        for pt, v in back:
            sketch.append(Waypoint(np.stack([pt, hold1]), closed, v))
        return sketch
