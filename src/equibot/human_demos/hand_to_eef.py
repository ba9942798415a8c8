"""Hand keypoints -> a human "end-effector": position, orientation and gripper (paper appendix
"Human Demo Parsing Infrastructure": "we extract the thumb and index finger positions on the
transformed keypoint set to predict the human end-effector pose").

Conventions (one hand, 21 MANO keypoints [..., 21, 3] in the world frame):

* position: the midpoint of the thumb tip (4) and the index tip (8), the point between the
  fingertips, like a parallel gripper's grasp target;
* orientation: the columns (x, y, z) of a right-handed frame; ``y`` is the thumb -> index axis
  (a parallel gripper's finger axis), taken between the midpoints of the two distal segments
  (thumb IP + tip, index DIP + tip): at a pinch the fingertips are only 1.5 cm apart, so a
  fingertip-only axis would turn by ~15° with 3 mm of keypoint noise; ``z`` (the approach direction) is the
  direction from the wrist (0) to the fingertip midpoint with its ``y`` component removed (so it
  lies in the hand plane through wrist, thumb tip and index tip), and ``x = y × z`` is that plane's
  normal. The task's state keeps columns x and z (``eef_rot_x``, ``eef_rot_z``);
* gripper opening in [0, 1] (1 = open), ``(d - closed_distance) / (open_distance - closed_distance)``
  clipped, with ``d`` the fingertip distance: fingertip keypoints of a pinch are still about 1.5 cm
  apart (the finger pads), and a 9.5 cm spread counts as fully open (a Panda's 8 cm plus the pads);
* gripper command (1 = close, as the robot action): from the opening with hysteresis, closing when
  it falls below ``close_below`` and opening again only above ``open_above``, so a noisy fingertip
  distance near one threshold does not chatter.

For bimanual tasks each hand drives one end-effector (recording meta.json's ``hands`` order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .recording import INDEX_TIP, THUMB_TIP, WRIST

THUMB_IP, INDEX_DIP = 3, 7

__all__ = ["GripperConfig", "eef_frame", "gripper_opening", "gripper_command", "hand_keypoints_from_eef"]


@dataclass(frozen=True)
class GripperConfig:
    """Fingertip distance -> gripper (see the module docstring); distances in metres."""

    closed_distance: float = 0.015
    open_distance: float = 0.095
    close_below: float = 0.3
    open_above: float = 0.5

    def __post_init__(self) -> None:
        if not self.open_distance > self.closed_distance >= 0:
            raise ValueError("gripper open_distance must exceed closed_distance (>= 0)")
        if not 0 <= self.close_below < self.open_above <= 1:
            raise ValueError("gripper thresholds need 0 <= close_below < open_above <= 1 (hysteresis)")


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def eef_frame(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints [..., 21, 3] -> position [..., 3] and rotation matrix [..., 3, 3] (columns x, y, z)."""
    kp = np.asarray(keypoints, dtype=np.float64)
    thumb, index, wrist = kp[..., THUMB_TIP, :], kp[..., INDEX_TIP, :], kp[..., WRIST, :]
    pos = 0.5 * (thumb + index)
    y = _normalize(kp[..., INDEX_TIP, :] + kp[..., INDEX_DIP, :] - kp[..., THUMB_TIP, :] - kp[..., THUMB_IP, :])
    a = pos - wrist
    z = _normalize(a - (a * y).sum(-1, keepdims=True) * y)
    x = np.cross(y, z)
    return pos, np.stack([x, y, z], axis=-1)


def gripper_opening(keypoints: np.ndarray, config: GripperConfig = GripperConfig()) -> np.ndarray:
    """Keypoints [..., 21, 3] -> opening [...] in [0, 1] (1 = open)."""
    kp = np.asarray(keypoints, dtype=np.float64)
    d = np.linalg.norm(kp[..., INDEX_TIP, :] - kp[..., THUMB_TIP, :], axis=-1)
    return np.clip((d - config.closed_distance) / (config.open_distance - config.closed_distance), 0.0, 1.0)


def gripper_command(opening: np.ndarray, config: GripperConfig = GripperConfig()) -> np.ndarray:
    """Openings [T] (a time series) -> commands [T] in {0, 1} (1 = close), with hysteresis.

    The first frame is closed if its opening is below ``close_below``, open otherwise.
    """
    opening = np.asarray(opening, dtype=np.float64)
    out = np.zeros(len(opening))
    closed = False
    for i, o in enumerate(opening):
        if closed and o > config.open_above:
            closed = False
        elif not closed and o < config.close_below:
            closed = True
        out[i] = 1.0 if closed else 0.0
    return out


# A simple hand in the end-effector frame (x, y, z columns; z = approach, y = thumb -> index):
# the thumb and index tips on the y axis, the other fingers curled behind the index on the x side.
_HAND_BASE = {
    0: (0.0, 0.0, -0.10),  # wrist, on the approach axis
    1: (0.0, -0.025, -0.085), 2: (0.0, -0.035, -0.05), 3: (0.0, None, -0.02),  # thumb CMC, MCP, IP
    5: (0.0, 0.02, -0.07), 6: (0.0, None, -0.045), 7: (0.0, None, -0.02),  # index MCP, PIP, DIP
}


def hand_keypoints_from_eef(pos: np.ndarray, rot: np.ndarray, opening: np.ndarray,
                            config: GripperConfig = GripperConfig()) -> np.ndarray:
    """A kinematic hand whose thumb and index pinch like the gripper: [..., 21, 3] world keypoints.

    The inverse of :func:`eef_frame` / :func:`gripper_opening` on this hand model: fingertips at
    ``pos ± (d / 2) y`` with ``d`` the fingertip distance of ``opening``, the wrist 10 cm back along
    the approach axis, the thumb and index joints between, and the middle, ring and little fingers
    curled beside the index (used by the synthetic generator; shapes: pos [..., 3], rot [..., 3, 3],
    opening [...]).
    """
    pos = np.asarray(pos, dtype=np.float64)
    rot = np.asarray(rot, dtype=np.float64)
    d = config.closed_distance + np.asarray(opening, dtype=np.float64) * (config.open_distance - config.closed_distance)
    half = 0.5 * d
    local = np.zeros(pos.shape[:-1] + (21, 3))
    for k, (x, y, z) in _HAND_BASE.items():
        local[..., k, 0] = x
        local[..., k, 2] = z
        if y is not None:
            local[..., k, 1] = y
    local[..., 3, 1] = -(half + 0.006)
    local[..., 4, 1] = -half
    local[..., 6, 1] = half + 0.012
    local[..., 7, 1] = half + 0.006
    local[..., 8, 1] = half
    for f, base in enumerate((9, 13, 17)):  # curled fingers: a row behind the index, towards +x
        y = 0.02 - 0.018 * (f + 1)
        for j, (x, z) in enumerate(((0.01, -0.07), (0.03, -0.05), (0.035, -0.075), (0.025, -0.085))):
            local[..., base + j, :] = (x, y, z)
    return np.einsum("...ij,...kj->...ki", rot, local) + pos[..., None, :]
