"""Pose tracks at the camera's rate -> control-rate states and velocity actions.

Paper main text, "Data collection": recordings at 15 Hz are subsampled to 3 Hz (the real robot's
control rate); here the target rate is the task's control rate (5 Hz for the mobile tasks).

* :func:`smooth_track`: a Gaussian filter over time (``sigma`` in recording frames) on positions,
  and on rotation matrices followed by re-orthonormalisation (SVD), to remove detector jitter;
* :func:`resample_track`: positions and openings interpolated linearly, rotations by slerp, at
  ``t0, t0 + 1/hz, ...`` up to the last frame;
* :func:`velocities`: world-frame linear velocity ``(p[k+1] - p[k]) · hz`` and angular velocity
  ``log(R[k+1] R[k]^T) · hz`` (axis · rate, as the mobile envs integrate ``R <- exp(w dt) R``); the
  last sample's velocities are 0 (the demonstration ends at rest);
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp

__all__ = ["smooth_track", "resample_times", "resample_track", "velocities", "orthonormalize"]


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices [..., 3, 3] (SVD, determinant +1)."""
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def smooth_track(pos: np.ndarray, rot: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian-smooth positions [T, ..., 3] and rotations [T, ..., 3, 3] along axis 0."""
    if sigma <= 0:
        return pos.copy(), rot.copy()
    p = gaussian_filter1d(pos, sigma, axis=0, mode="nearest")
    r = gaussian_filter1d(rot, sigma, axis=0, mode="nearest")
    return p, orthonormalize(r)


def resample_times(times: np.ndarray, hz: float) -> np.ndarray:
    """Sample times ``t0, t0 + 1/hz, ...`` within ``[times[0], times[-1]]``."""
    n = int(np.floor((times[-1] - times[0]) * hz + 1e-6)) + 1
    return times[0] + np.arange(n) / hz


def resample_track(times: np.ndarray, pos: np.ndarray, rot: np.ndarray, opening: np.ndarray,
                   new_times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interpolate per-end-effector tracks at ``new_times``.

    Args:
        times [T]; pos [T, E, 3]; rot [T, E, 3, 3]; opening [T, E]; new_times [K].
    Returns:
        pos [K, E, 3], rot [K, E, 3, 3], opening [K, E].
    """
    E = pos.shape[1]
    new_times = np.clip(new_times, times[0], times[-1])
    p = np.stack([np.stack([np.interp(new_times, times, pos[:, e, j]) for j in range(3)], -1) for e in range(E)], 1)
    o = np.stack([np.interp(new_times, times, opening[:, e]) for e in range(E)], 1)
    r = np.stack([Slerp(times, Rotation.from_matrix(rot[:, e]))(new_times).as_matrix() for e in range(E)], 1)
    return p, r, o


def velocities(pos: np.ndarray, rot: np.ndarray, hz: float) -> tuple[np.ndarray, np.ndarray]:
    """pos [K, E, 3], rot [K, E, 3, 3] -> linear [K, E, 3] (m/s) and angular [K, E, 3] (rad/s) velocities."""
    lin = np.zeros_like(pos)
    ang = np.zeros_like(pos)
    lin[:-1] = (pos[1:] - pos[:-1]) * hz
    rel = rot[1:] @ np.swapaxes(rot[:-1], -1, -2)
    ang[:-1] = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(rel.shape[:-2] + (3,)) * hz
    return lin, ang
