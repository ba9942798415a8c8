"""The on-disk RGB-D recording format, its writer and its validating reader.

A *recording* is one human demonstration filmed by one RGB-D camera (the paper's "Data
collection": a ZED 2 at 15 Hz; any RGB-D camera works). It is a directory::

    <recording>/
      meta.json              format, camera intrinsics, world <- camera extrinsics, depth scale
      timestamps.txt         one time per frame in seconds, strictly increasing (e.g. 15 Hz)
      color/000000.png ...   8-bit RGB, H x W, one file per frame (.png or .jpg)
      depth/000000.png ...   16-bit depth, metres = value * depth_scale (0 = no measurement);
                             or depth/000000.npy, float32 metres (0 = no measurement, NaN refused)
      masks/000000.png ...   optional: object label image, H x W, 0 = background, k > 0 = object k
                             (what SAM / DEVA tracking gives, one id per tracked object)
      hands.npz              optional: hand detector output (what HaMeR gives), see below

``meta.json``::

    {"format": "equibot.rgbd_recording", "format_version": 1,
     "width": W, "height": H,
     "intrinsics": {"fx": ..., "fy": ..., "cx": ..., "cy": ...},   # pinhole, pixels, OpenCV convention
     "world_from_camera": [[4 x 4]],     # camera (x right, y down, z forward) -> world, metres
     "depth_scale": 0.001,               # metres per unit of a 16-bit depth PNG (ignored for .npy)
     "gravity": [0, 0, -1],              # optional: gravity direction in the world frame (default -z)
     "hands": ["robot0", "robot1"]}      # optional: which end-effector each detected hand drives

Pixel ``(u, v)`` (column, row, integer pixel centres) with depth ``z`` back-projects to the camera
point ``((u - cx) z / fx, (v - cy) z / fy, z)``; ``world_from_camera`` maps it into the world, whose
``gravity`` direction (default (0, 0, -1)) becomes the state's gravity field, so the camera may be
held at any angle as long as its extrinsics are known (e.g. from a calibration board on the floor).

``hands.npz`` (arrays; T frames, K hands, 21 keypoints in MANO order: 0 wrist, 1-4 thumb CMC, MCP,
IP, tip, 5-8 index MCP, PIP, DIP, tip, 9-12 middle, 13-16 ring, 17-20 little finger):

* ``keypoints_3d`` float [T, K, 21, 3]: 3-D keypoints in the detector's own frame (any rotation,
  offset and scale relative to the camera; alignment fits it per frame), NaN where not detected;
* ``keypoints_2d`` float [T, K, 21, 2]: the keypoints' pixel positions (u, v) in the colour image;
* ``confidence`` float [T, K] (optional): detection confidence in [0, 1] (0 = not detected).

Every malformation raises a :class:`RecordingError` subclass whose message names the file or frame
and the fix. :func:`write_recording` writes into a temporary sibling directory and renames it into
place, so a recording is either complete or absent.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "NUM_KEYPOINTS",
    "KEYPOINT_NAMES",
    "THUMB_TIP",
    "INDEX_TIP",
    "WRIST",
    "RecordingError",
    "MetadataError",
    "MissingFramesError",
    "FrameSizeError",
    "TimestampError",
    "InvalidDepthError",
    "MaskError",
    "HandKeypointsError",
    "Intrinsics",
    "Recording",
    "write_recording",
    "is_recording",
]

FORMAT = "equibot.rgbd_recording"
FORMAT_VERSION = 1
NUM_KEYPOINTS = 21
WRIST, THUMB_TIP, INDEX_TIP = 0, 4, 8
KEYPOINT_NAMES = (
    ["wrist"]
    + [f"thumb_{j}" for j in ("cmc", "mcp", "ip", "tip")]
    + [f"{f}_{j}" for f in ("index", "middle", "ring", "little") for j in ("mcp", "pip", "dip", "tip")]
)
#: Bones of the MANO skeleton as (parent, child) keypoint pairs (drawing, hand-point removal).
BONES = [(0, 1), (1, 2), (2, 3), (3, 4)] + [
    (a, b) for base in (5, 9, 13, 17) for a, b in ((0, base), (base, base + 1), (base + 1, base + 2), (base + 2, base + 3))
]
_COLOR_EXT = (".png", ".jpg", ".jpeg")
_DEPTH_EXT = (".png", ".npy")


class RecordingError(ValueError):
    """A malformed recording; the message names the file or frame and how to fix it."""


class MetadataError(RecordingError):
    """meta.json is missing, unreadable, or lacks / mis-states a field."""


class MissingFramesError(RecordingError):
    """Colour, depth, mask files or timestamps do not cover the same frames 0..T-1."""


class FrameSizeError(RecordingError):
    """A colour, depth or mask image does not have the size stated in meta.json."""


class TimestampError(RecordingError):
    """timestamps.txt is unreadable, not finite or not strictly increasing."""


class InvalidDepthError(RecordingError):
    """A depth image holds NaN, infinite or negative values (use 0 for 'no measurement')."""


class MaskError(RecordingError):
    """An object mask image is unreadable or has no object pixel anywhere in the recording."""


class HandKeypointsError(RecordingError):
    """hands.npz is missing an array or its shapes do not match the recording."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention, integer pixel centres)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def backproject(self, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Pixels (u, v) [n] with depth z [n] (metres) -> camera-frame points [n, 3]."""
        u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
        return np.stack([(u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z], axis=-1)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points [..., 3] -> pixel positions (u, v) [..., 2] (z must be > 0)."""
        p = np.asarray(points, dtype=np.float64)
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], axis=-1)


def _frame_files(directory: Path, exts: Sequence[str]) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if not directory.is_dir():
        return out
    for f in directory.iterdir():
        if f.suffix.lower() in exts and f.stem.isdigit():
            out[int(f.stem)] = f
    return out


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im)
    except Exception as exc:  # noqa: BLE001
        raise RecordingError(f"{path} cannot be read as an image ({exc}); re-export that frame") from exc


def is_recording(path: str | os.PathLike) -> bool:
    """True if ``path`` is a directory with a ``meta.json`` (a recording, valid or not)."""
    return (Path(path) / "meta.json").is_file()


@dataclass
class Recording:
    """A validated recording (see the module docstring); frames are read on demand.

    ``Recording.open(path)`` checks the metadata, the frame files and the timestamps; each frame's
    images are checked when read (:meth:`depth`, :meth:`color`, :meth:`mask`); :meth:`validate`
    reads them all.
    """

    path: Path
    meta: dict[str, Any]
    timestamps: np.ndarray
    intrinsics: Intrinsics
    world_from_camera: np.ndarray
    _color: dict[int, Path] = field(repr=False, default_factory=dict)
    _depth: dict[int, Path] = field(repr=False, default_factory=dict)
    _masks: dict[int, Path] = field(repr=False, default_factory=dict)
    _hands: dict[str, np.ndarray] | None = field(repr=False, default=None)

    # ---- opening ----------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike) -> "Recording":
        path = Path(path)
        if not path.is_dir():
            raise RecordingError(f"{path} is not a directory; a recording is a directory with meta.json, "
                                 "timestamps.txt, color/ and depth/ (see docs/human-demos.md)")
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            raise MetadataError(f"{meta_path} is missing; write it with the camera intrinsics and extrinsics "
                                "(see docs/human-demos.md, 'Recording format')")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise MetadataError(f"{meta_path} is not valid JSON ({exc}); fix or rewrite it") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise MetadataError(f"{meta_path} does not declare \"format\": \"{FORMAT}\"; add it (and format_version 1)")
        if meta.get("format_version") != FORMAT_VERSION:
            raise MetadataError(f"{meta_path} has format_version {meta.get('format_version')!r}; this reader "
                                f"knows version {FORMAT_VERSION}")
        for key in ("width", "height", "intrinsics", "world_from_camera"):
            if key not in meta:
                raise MetadataError(f"{meta_path} lacks {key!r}; add it (see docs/human-demos.md)")
        try:
            k = meta["intrinsics"]
            intr = Intrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]))
            w, h = int(meta["width"]), int(meta["height"])
            T_wc = np.asarray(meta["world_from_camera"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise MetadataError(f"{meta_path}: intrinsics need fx, fy, cx, cy, width/height integers and "
                                f"world_from_camera a 4 x 4 matrix ({exc})") from exc
        if T_wc.shape != (4, 4) or not np.all(np.isfinite(T_wc)):
            raise MetadataError(f"{meta_path}: world_from_camera must be a finite 4 x 4 matrix, got shape {T_wc.shape}")
        R = T_wc[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or not np.allclose(T_wc[3], [0, 0, 0, 1]):
            raise MetadataError(f"{meta_path}: world_from_camera must be a rigid transform (orthonormal rotation, "
                                "determinant +1, last row 0 0 0 1), in metres")
        if w < 1 or h < 1 or intr.fx <= 0 or intr.fy <= 0:
            raise MetadataError(f"{meta_path}: width, height, fx and fy must be positive")
        gravity = np.asarray(meta.get("gravity", [0.0, 0.0, -1.0]), dtype=np.float64)
        if gravity.shape != (3,) or not np.isfinite(gravity).all() or np.linalg.norm(gravity) < 1e-9:
            raise MetadataError(f"{meta_path}: gravity must be a non-zero 3-vector in the world frame")
        ts_path = path / "timestamps.txt"
        if not ts_path.is_file():
            raise TimestampError(f"{ts_path} is missing; write one time in seconds per frame")
        try:
            ts = np.loadtxt(ts_path, dtype=np.float64, ndmin=1)
        except ValueError as exc:
            raise TimestampError(f"{ts_path} is not one number per line ({exc})") from exc
        if len(ts) < 2:
            raise TimestampError(f"{ts_path} has {len(ts)} time(s); a recording needs at least 2 frames")
        if not np.isfinite(ts).all():
            raise TimestampError(f"{ts_path} holds a non-finite time at frame {int(np.flatnonzero(~np.isfinite(ts))[0])}")
        bad = np.flatnonzero(np.diff(ts) <= 0)
        if len(bad):
            i = int(bad[0]) + 1
            raise TimestampError(f"{ts_path}: time of frame {i} ({ts[i]:.6f} s) is not after frame {i - 1}'s "
                                 f"({ts[i - 1]:.6f} s); timestamps must increase strictly (re-export them)")
        T = len(ts)
        color = _frame_files(path / "color", _COLOR_EXT)
        depth = _frame_files(path / "depth", _DEPTH_EXT)
        masks = _frame_files(path / "masks", (".png",))
        for name, files, required in (("color", color, True), ("depth", depth, True), ("masks", masks, False)):
            if not files and not required:
                continue
            missing = sorted(set(range(T)) - set(files))
            extra = sorted(set(files) - set(range(T)))
            if missing:
                raise MissingFramesError(f"{path / name} lacks frame(s) {missing[:5]}{' ...' if len(missing) > 5 else ''} "
                                         f"of the {T} in timestamps.txt (files are named 000000.png ...); "
                                         "re-export them or cut timestamps.txt to the frames present")
            if extra:
                raise MissingFramesError(f"{path / name} has frame(s) {extra[:5]} beyond the {T} times in timestamps.txt; "
                                         "add their times or remove the files")
        rec = cls(path, meta, ts, intr, T_wc, color, depth, masks)
        rec._load_hands()
        return rec

    def _load_hands(self) -> None:
        f = self.path / "hands.npz"
        if not f.is_file():
            return
        try:
            with np.load(f) as z:
                data = {k: np.asarray(z[k]) for k in z.files}
        except Exception as exc:  # noqa: BLE001
            raise HandKeypointsError(f"{f} cannot be read ({exc}); rewrite it with numpy.savez") from exc
        T = self.num_frames
        for key in ("keypoints_3d", "keypoints_2d"):
            if key not in data:
                raise HandKeypointsError(f"{f} lacks {key!r}; it needs keypoints_3d [T, K, 21, 3] and keypoints_2d [T, K, 21, 2]")
        k3, k2 = data["keypoints_3d"].astype(np.float64), data["keypoints_2d"].astype(np.float64)
        if k3.ndim != 4 or k3.shape[0] != T or k3.shape[2:] != (NUM_KEYPOINTS, 3):
            raise HandKeypointsError(f"{f}: keypoints_3d has shape {k3.shape}; expected [T={T}, K, 21, 3]")
        if k2.shape != k3.shape[:3] + (2,):
            raise HandKeypointsError(f"{f}: keypoints_2d has shape {k2.shape}; expected {k3.shape[:3] + (2,)}")
        conf = data.get("confidence")
        conf = np.ones(k3.shape[:2]) if conf is None else conf.astype(np.float64)
        if conf.shape != k3.shape[:2]:
            raise HandKeypointsError(f"{f}: confidence has shape {conf.shape}; expected {k3.shape[:2]}")
        hands = self.meta.get("hands")
        if hands is not None and len(hands) != k3.shape[1]:
            raise HandKeypointsError(f"{f} holds {k3.shape[1]} hands but meta.json names {len(hands)} ({hands})")
        self._hands = {"keypoints_3d": k3, "keypoints_2d": k2, "confidence": conf}

    # ---- properties ---------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.path.name

    @property
    def num_frames(self) -> int:
        return len(self.timestamps)

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of every image."""
        return int(self.meta["height"]), int(self.meta["width"])

    @property
    def gravity(self) -> np.ndarray:
        g = np.asarray(self.meta.get("gravity", [0.0, 0.0, -1.0]), dtype=np.float64)
        return g / np.linalg.norm(g)

    @property
    def has_masks(self) -> bool:
        return bool(self._masks)

    @property
    def hands(self) -> dict[str, np.ndarray] | None:
        """The hand detector output of hands.npz (``keypoints_3d``, ``keypoints_2d``, ``confidence``), or None."""
        return self._hands

    # ---- frames -------------------------------------------------------------------------------
    def _check_size(self, img: np.ndarray, path: Path, what: str) -> None:
        if img.shape[:2] != self.size:
            raise FrameSizeError(f"{path}: {what} is {img.shape[1]} x {img.shape[0]} pixels but meta.json says "
                                 f"{self.size[1]} x {self.size[0]}; colour and depth must be registered to the same "
                                 "size (export depth aligned to the colour image)")

    def color(self, i: int) -> np.ndarray:
        """Frame ``i``'s colour image, uint8 [H, W, 3]."""
        f = self._color[i]
        img = _read_image(f)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        self._check_size(img, f, "the colour image")
        return np.ascontiguousarray(img[..., :3]).astype(np.uint8, copy=False)

    def depth(self, i: int) -> np.ndarray:
        """Frame ``i``'s depth in metres, float32 [H, W] (0 = no measurement)."""
        f = self._depth[i]
        if f.suffix.lower() == ".npy":
            try:
                d = np.load(f).astype(np.float32)
            except Exception as exc:  # noqa: BLE001
                raise RecordingError(f"{f} cannot be read ({exc}); re-export that frame") from exc
        else:
            raw = _read_image(f)
            if raw.ndim != 2 or raw.dtype.kind not in "ui":
                raise InvalidDepthError(f"{f} is not a single-channel integer image; depth PNGs hold 16-bit "
                                        "values in units of meta.json's depth_scale (default 1 mm)")
            d = raw.astype(np.float32) * float(self.meta.get("depth_scale", 0.001))
        if d.ndim != 2:
            raise InvalidDepthError(f"{f} has shape {d.shape}; depth must be [H, W]")
        self._check_size(d, f, "the depth image")
        bad = ~np.isfinite(d) | (d < 0)
        if bad.any():
            v, u = np.argwhere(bad)[0]
            raise InvalidDepthError(f"{f} (frame {i}): {int(bad.sum())} pixel(s) are NaN, infinite or negative "
                                    f"(first at u={u}, v={v}); write 0 where the camera has no measurement")
        return d

    def mask(self, i: int) -> np.ndarray | None:
        """Frame ``i``'s object label image, int [H, W] (0 = background), or None without masks/."""
        if not self._masks:
            return None
        f = self._masks[i]
        m = _read_image(f)
        if m.ndim == 3:
            m = m[..., 0]
        self._check_size(m, f, "the mask")
        return m.astype(np.int64)

    def validate(self) -> None:
        """Read every frame once (raises the first :class:`RecordingError` found)."""
        any_object = not self.has_masks
        for i in range(self.num_frames):
            self.color(i)
            self.depth(i)
            m = self.mask(i)
            if m is not None and (m > 0).any():
                any_object = True
        if not any_object:
            raise MaskError(f"{self.path / 'masks'}: no frame has an object pixel (all labels are 0); "
                            "re-run the segmentation or process with the depth segmenter")

    # ---- geometry -----------------------------------------------------------------------------
    def camera_to_world(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points [..., 3] -> world [..., 3]."""
        R, t = self.world_from_camera[:3, :3], self.world_from_camera[:3, 3]
        return np.asarray(points, dtype=np.float64) @ R.T + t

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        R, t = self.world_from_camera[:3, :3], self.world_from_camera[:3, 3]
        return (np.asarray(points, dtype=np.float64) - t) @ R


def write_recording(
    path: str | os.PathLike,
    color: Sequence[np.ndarray] | np.ndarray,
    depth: Sequence[np.ndarray] | np.ndarray,
    timestamps: Sequence[float] | np.ndarray,
    intrinsics: Intrinsics,
    world_from_camera: np.ndarray,
    masks: Sequence[np.ndarray] | np.ndarray | None = None,
    hands: dict[str, np.ndarray] | None = None,
    extra_meta: dict[str, Any] | None = None,
    depth_scale: float = 0.001,
    extra_files: dict[str, dict[str, np.ndarray]] | None = None,
) -> Path:
    """Write a recording directory atomically (temporary sibling directory, then rename).

    Args:
        color: T uint8 [H, W, 3] images; depth: T float [H, W] metres (0 = none), stored as 16-bit
            PNGs with ``depth_scale`` metres per unit; timestamps: [T] seconds.
        masks: optional T int [H, W] label images (0 background); hands: optional ``keypoints_3d``,
            ``keypoints_2d`` (and ``confidence``) arrays for hands.npz.
        extra_meta: more meta.json entries (e.g. ``"hands"``, ``"gravity"``, a ``"source"`` note).
        extra_files: more ``.npz`` files, ``{name: arrays}`` (e.g. a synthetic recording's truth).
    """
    from PIL import Image

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} already exists; remove it or choose another path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        T = len(timestamps)
        h, w = np.asarray(depth[0]).shape[:2]
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "width": int(w),
            "height": int(h),
            "intrinsics": {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx, "cy": intrinsics.cy},
            "world_from_camera": np.asarray(world_from_camera, dtype=np.float64).tolist(),
            "depth_scale": float(depth_scale),
            **(extra_meta or {}),
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
        np.savetxt(tmp / "timestamps.txt", np.asarray(timestamps, dtype=np.float64), fmt="%.6f")
        for sub in ("color", "depth") + (("masks",) if masks is not None else ()):
            (tmp / sub).mkdir()
        for i in range(T):
            Image.fromarray(np.asarray(color[i], dtype=np.uint8)).save(tmp / "color" / f"{i:06d}.png")
            units = np.clip(np.round(np.asarray(depth[i], dtype=np.float64) / depth_scale), 0, 65535).astype(np.uint16)
            Image.fromarray(units).save(tmp / "depth" / f"{i:06d}.png")
            if masks is not None:
                Image.fromarray(np.asarray(masks[i]).astype(np.uint8)).save(tmp / "masks" / f"{i:06d}.png")
        if hands is not None:
            np.savez_compressed(tmp / "hands.npz", **hands)
        for name, arrays in (extra_files or {}).items():
            np.savez_compressed(tmp / f"{name}.npz", **arrays)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path
