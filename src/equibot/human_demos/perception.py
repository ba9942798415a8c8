"""Pluggable perception: an object segmenter (frame -> object mask) and a hand detector (frame ->
hand keypoints), the two off-the-shelf models of the paper's appendix "Human Demo Parsing
Infrastructure" (Grounded-SAM with DEVA tracking; HaMeR).

Interfaces (duck-typed; any object with the method works):

* ``ObjectSegmenter.segment(recording, i, color, depth) -> bool [H, W]``: the pixels of frame ``i``
  that belong to the objects of interest (not the hand, not the background);
* ``HandDetector.detect(recording, i, color) -> HandDetection``: per hand, 21 MANO keypoints in the
  detector's own 3-D frame and their pixel positions.

Built in, needing no model weights:

* :class:`PrecomputedMasks`: the recording's ``masks/`` label images (what a user gets by running
  SAM / DEVA offline), optionally only some labels;
* :class:`DepthSegmenter`: every valid depth pixel whose world point lies higher than
  ``min_height`` above the floor (along the recording's gravity), optionally inside a world box and
  near a colour; the hand is *also* above the floor, so the pipeline removes points near the
  aligned hand afterwards (:func:`equibot.human_demos.pipeline.object_pixels`);
* :class:`PrecomputedKeypoints`: the recording's ``hands.npz`` (what a user gets by running HaMeR
  offline and saving its 3-D keypoints and their 2-D projections).

No hand detector with bundled weights is installable from PyPI without pulling a second deep
learning framework, so learned detection stays offline (run HaMeR, save ``hands.npz``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from .recording import HandKeypointsError, MaskError, Recording

__all__ = [
    "HandDetection",
    "HandDetector",
    "ObjectSegmenter",
    "PrecomputedKeypoints",
    "PrecomputedMasks",
    "DepthSegmenter",
    "make_segmenter",
]


@dataclass
class HandDetection:
    """One frame's hands: ``keypoints_3d`` [K, 21, 3] (detector frame; NaN if a hand is missing),
    ``keypoints_2d`` [K, 21, 2] pixels (u, v), ``confidence`` [K] (0 = not detected)."""

    keypoints_3d: np.ndarray
    keypoints_2d: np.ndarray
    confidence: np.ndarray

    @property
    def detected(self) -> np.ndarray:
        """[K] bool: hands with a confident, finite detection."""
        return (self.confidence > 0) & np.isfinite(self.keypoints_3d).all((1, 2)) & np.isfinite(self.keypoints_2d).all((1, 2))


class HandDetector(Protocol):
    def detect(self, recording: Recording, i: int, color: np.ndarray) -> HandDetection: ...


class ObjectSegmenter(Protocol):
    def segment(self, recording: Recording, i: int, color: np.ndarray, depth: np.ndarray) -> np.ndarray: ...


class PrecomputedKeypoints:
    """Reads the recording's ``hands.npz`` (see :mod:`equibot.human_demos.recording`)."""

    def detect(self, recording: Recording, i: int, color: np.ndarray | None = None) -> HandDetection:
        h = recording.hands
        if h is None:
            raise HandKeypointsError(f"{recording.path / 'hands.npz'} is missing; run a hand detector (e.g. HaMeR) "
                                     "over the colour frames and save keypoints_3d / keypoints_2d (docs/human-demos.md)")
        return HandDetection(h["keypoints_3d"][i], h["keypoints_2d"][i], h["confidence"][i])


class PrecomputedMasks:
    """The recording's ``masks/`` label images; ``labels`` keeps only those object ids (default: all > 0)."""

    def __init__(self, labels: Sequence[int] | None = None):
        self.labels = None if labels is None else [int(x) for x in labels]

    def segment(self, recording: Recording, i: int, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        m = recording.mask(i)
        if m is None:
            raise MaskError(f"{recording.path / 'masks'} is missing; run a segmenter (e.g. SAM + DEVA) and save "
                            "label PNGs, or process with --segmenter depth")
        return m > 0 if self.labels is None else np.isin(m, self.labels)


class DepthSegmenter:
    """Objects = valid depth pixels higher than ``min_height`` (m) above the floor.

    Args:
        min_height: height above the floor plane (m) below which a point is floor.
        floor_height: the floor's height along -gravity in the world frame (m; 0 when the world
            origin is on the floor).
        box: optional world box ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` that must contain the point.
        color / color_tolerance: optional RGB colour (0-255) the pixel must be within this distance of.
    """

    def __init__(self, min_height: float = 0.012, floor_height: float = 0.0,
                 box: tuple[Sequence[float], Sequence[float]] | None = None,
                 color: Sequence[float] | None = None, color_tolerance: float = 60.0):
        self.min_height = float(min_height)
        self.floor_height = float(floor_height)
        self.box = None if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
        self.color = None if color is None else np.asarray(color, float)
        self.color_tolerance = float(color_tolerance)

    def segment(self, recording: Recording, i: int, color: np.ndarray, depth: np.ndarray) -> np.ndarray:
        v, u = np.nonzero(depth > 0)
        pts = recording.camera_to_world(recording.intrinsics.backproject(u, v, depth[v, u]))
        keep = (-pts @ recording.gravity) - self.floor_height > self.min_height
        if self.box is not None:
            keep &= np.all((pts >= self.box[0]) & (pts <= self.box[1]), axis=1)
        if self.color is not None:
            keep &= np.linalg.norm(color[v, u].astype(float) - self.color, axis=1) <= self.color_tolerance
        out = np.zeros(depth.shape, bool)
        out[v[keep], u[keep]] = True
        return out


def make_segmenter(name: str, **kwargs) -> ObjectSegmenter:
    """``"masks"`` -> :class:`PrecomputedMasks`, ``"depth"`` -> :class:`DepthSegmenter`."""
    if name == "masks":
        return PrecomputedMasks(**kwargs)
    if name == "depth":
        return DepthSegmenter(**kwargs)
    raise ValueError(f"unknown segmenter {name!r}; use 'masks' (the recording's masks/) or 'depth' (height above the floor)")
