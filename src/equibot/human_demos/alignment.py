"""Robust similarity fit of a hand detector's keypoints onto the depth camera's points.

The paper's alignment module (appendix "Human Demo Parsing Infrastructure"): a hand detector such
as HaMeR returns 3-D keypoints in its own frame, which does not line up with the depth cloud.
Matching points are the keypoints whose 2-D detection falls on a valid depth pixel: each gives a
pair (detector keypoint ``x_i``, back-projected depth point ``y_i``). We fit the similarity
``y ≈ s R x + t`` by Umeyama's closed form (S. Umeyama, "Least-squares estimation of transformation
parameters between two point patterns", IEEE TPAMI 13(4), 1991), made robust by RANSAC over
minimal 3-point samples followed by iterative trimming (refit on the inliers until they stop
changing). Outliers are real: a keypoint hidden behind the hand or an object reads the depth of
the occluder, and a 2-D detection can land off the hand.

Depth sees the skin, the keypoints are joints inside the finger: each depth target is pushed
``skin_depth`` metres further along its pixel ray before the fit (default 8 mm, a finger's radius).

Per frame or per episode. ``fit_frames(..., mode="frame")`` (the default) fits every frame on its
own: the detector's translation and scale (its depth is only known up to scale from a single
image) change from frame to frame, so one transform per episode leaves centimetres of error.
``mode="episode"`` pools all frames' pairs into one fit; use it when the detector frame is fixed
relative to the camera (e.g. a second calibrated sensor) and few keypoints are visible per frame.
Each fit reports its inlier RMS residual; :class:`FitResult.ok` flags fits with fewer than
``min_inliers`` inliers or an RMS above ``max_rms``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["umeyama", "SimilarityFit", "robust_similarity", "AlignmentConfig"]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` with ``dst ≈ s R src + t`` (Umeyama 1991).

    Args:
        src, dst: [n, 3] corresponding points (n >= 3, not collinear).
        with_scale: estimate s; otherwise s = 1 (a rigid Kabsch fit).
        weights: optional [n] non-negative weights.
    Returns:
        R [3, 3] (a proper rotation), t [3], s (float).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs  # [3, 3]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float(w @ (xs**2).sum(1))
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def _batched_umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Umeyama on a batch of samples: src, dst [B, m, 3] -> R [B, 3, 3], t [B, 3], s [B]."""
    mu_s, mu_d = src.mean(1), dst.mean(1)
    xs, xd = src - mu_s[:, None], dst - mu_d[:, None]
    cov = np.einsum("bni,bnj->bij", xd, xs) / src.shape[1]
    U, D, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sign[sign == 0] = 1.0
    S = np.tile(np.eye(3), (len(src), 1, 1))
    S[:, 2, 2] = sign
    R = U @ S @ Vt
    var_s = (xs**2).sum(-1).mean(1)
    if with_scale:
        s = (D * S.diagonal(axis1=1, axis2=2)).sum(1) / np.maximum(var_s, 1e-12)
    else:
        s = np.ones(len(src))
    t = mu_d - s[:, None] * np.einsum("bij,bj->bi", R, mu_s)
    return R, t, s


@dataclass
class SimilarityFit:
    """A robust fit ``dst ≈ scale · R src + t``.

    ``inliers`` [n] bool, ``rms`` the inlier RMS residual (m), ``ok`` whether the fit is trusted
    (enough inliers, RMS below the limit), ``residuals`` [n] per-pair distances (m).
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    inliers: np.ndarray
    residuals: np.ndarray
    rms: float
    ok: bool

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map detector-frame points [..., 3] into the target frame."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    @classmethod
    def failed(cls, n: int) -> "SimilarityFit":
        return cls(np.eye(3), np.zeros(3), 1.0, np.zeros(n, bool), np.full(n, np.inf), float("inf"), False)


@dataclass(frozen=True)
class AlignmentConfig:
    """Settings of the robust fit (see the module docstring).

    Attributes:
        mode: ``"frame"`` (one fit per frame and hand) or ``"episode"`` (one per hand per recording).
        with_scale: estimate the scale (the detector's depth is only known up to scale).
        inlier_threshold: a pair is an inlier if its residual is below this (m).
        occluder_margin: ... and if its depth target is not in front of the prediction by more
            than this (m) along the viewing ray (occluded keypoints read the occluder's depth).
        ransac_iterations: minimal 3-point samples tried.
        min_inliers: fewer inliers flag the fit as bad.
        max_rms: an inlier RMS above this (m) flags the fit as bad.
        skin_depth: depth targets are pushed this far (m) along their rays (skin -> joint).
        scale_range: fits whose scale falls outside (lo, hi) are flagged as bad.
        seed: seed of the RANSAC sampler (fits are deterministic).
    """

    mode: str = "frame"
    with_scale: bool = True
    inlier_threshold: float = 0.02
    occluder_margin: float = 0.004
    ransac_iterations: int = 64
    min_inliers: int = 6
    max_rms: float = 0.01
    skin_depth: float = 0.008
    scale_range: tuple[float, float] = (0.05, 20.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in ("frame", "episode"):
            raise ValueError(f"alignment mode is {self.mode!r}; use 'frame' or 'episode'")


def _inlier_test(pred: np.ndarray, dst: np.ndarray, rays: np.ndarray | None, thr: float, front: float) -> tuple[np.ndarray, np.ndarray]:
    """Residual distances and inlier flags of predictions [..., n, 3] against targets [n, 3].

    With viewing ``rays`` [n, 3] (unit, camera -> target), a target in front of its prediction by
    more than ``front`` along the ray is an occluder (a finger or object between camera and
    keypoint), not an inlier, even if it is within ``thr``.
    """
    d = dst - pred
    res = np.linalg.norm(d, axis=-1)
    inl = res < thr
    if rays is not None:
        along = (d * rays).sum(-1)
        inl &= along > -front
    return res, inl


def robust_similarity(src: np.ndarray, dst: np.ndarray, config: AlignmentConfig = AlignmentConfig(),
                      rng: np.random.Generator | None = None, rays: np.ndarray | None = None) -> SimilarityFit:
    """RANSAC + iterative trimming Umeyama fit of ``dst ≈ s R src + t`` (pairs with NaN are ignored).

    Args:
        src, dst: [n, 3] candidate pairs (NaN rows are skipped).
        rays: optional [n, 3] unit viewing directions of the targets (depth pairs): targets in front
            of their prediction by more than ``config.occluder_margin`` are rejected (occluders).
    Returns:
        a :class:`SimilarityFit` (``ok`` False and identity when fewer than 3 usable pairs).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src)
    usable = np.isfinite(src).all(1) & np.isfinite(dst).all(1)
    idx = np.flatnonzero(usable)
    if len(idx) < 3:
        return SimilarityFit.failed(n)
    rng = np.random.default_rng(config.seed) if rng is None else rng
    S, D = src[idx], dst[idx]
    Y = None if rays is None else np.asarray(rays, dtype=np.float64)[idx]
    thr, front = config.inlier_threshold, config.occluder_margin
    # RANSAC over minimal samples (batched), then score by inlier count, tie-broken by residual.
    B = config.ransac_iterations
    samples = np.stack([rng.choice(len(idx), 3, replace=False) for _ in range(B)])
    R, t, s = _batched_umeyama(S[samples], D[samples], config.with_scale)
    pred = s[:, None, None] * np.einsum("bij,nj->bni", R, S) + t[:, None]
    res, inl = _inlier_test(pred, D[None], None if Y is None else Y[None], thr, front)  # [B, m]
    counts = inl.sum(1)
    score = counts - np.where(inl, res, 0).sum(1) / (thr * len(idx) + 1e-12)
    best = int(np.argmax(score))
    inliers = inl[best]
    if inliers.sum() < 3:
        inliers = np.ones(len(idx), bool)
    for _ in range(10):  # iterative trimming: refit on the inliers until they stop changing
        Rb, tb, sb = umeyama(S[inliers], D[inliers], config.with_scale)
        r, new = _inlier_test(sb * S @ Rb.T + tb, D, Y, thr, front)
        if new.sum() < 3 or np.array_equal(new, inliers):
            break
        inliers = new
    r = np.linalg.norm(sb * S @ Rb.T + tb - D, axis=1)
    rms = float(np.sqrt(np.mean(r[inliers] ** 2))) if inliers.any() else float("inf")
    ok = bool(inliers.sum() >= config.min_inliers and rms <= config.max_rms
              and config.scale_range[0] < sb < config.scale_range[1])
    full_inl = np.zeros(n, bool)
    full_inl[idx] = inliers
    full_res = np.full(n, np.inf)
    full_res[idx] = r
    return SimilarityFit(Rb, tb, float(sb), full_inl, full_res, rms, ok)
