"""A recording's visual check: the object cloud, the aligned hand and the extracted gripper frame.

:func:`check_picture` draws one frame as a PNG with two panels: the colour image with the object
pixels kept for the cloud tinted blue, the aligned hand skeleton projected back (orange, a frame
whose fit was flagged is drawn red) and the gripper frame (x red, y green, z blue, 4 cm); and a 3-D
view of the world-frame object cloud with the aligned hands and gripper frames. :func:`check_video`
writes the image panel for every frame as an animated GIF (the recording's rate).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .alignment import AlignmentConfig
from .hand_to_eef import eef_frame
from .perception import HandDetector, PrecomputedKeypoints, make_segmenter
from .pipeline import ProcessConfig, align_hands, object_pixels
from .recording import BONES, Recording

__all__ = ["check_picture", "check_video"]

_AXIS_COLORS = ((230, 40, 40), (40, 200, 40), (40, 90, 240))


def _overlay(rec: Recording, i: int, al: dict, segmenter, config: ProcessConfig) -> tuple[np.ndarray, np.ndarray]:
    from PIL import Image, ImageDraw

    color, depth = rec.color(i), rec.depth(i)
    kp = al["keypoints"][i]
    mask, pts = object_pixels(rec, i, segmenter, kp, config.hand_radius, color, depth)
    img = color.astype(np.float64)
    img[mask] = 0.55 * img[mask] + 0.45 * np.array([255, 40, 160])
    im = Image.fromarray(img.astype(np.uint8))
    scale = max(1, int(round(480 / max(im.size))))
    im = im.resize((im.size[0] * scale, im.size[1] * scale), Image.NEAREST)
    draw = ImageDraw.Draw(im)

    def uv(p_world: np.ndarray) -> tuple[float, float]:
        q = rec.intrinsics.project(rec.world_to_camera(p_world))
        return (float(q[0] + 0.5) * scale, float(q[1] + 0.5) * scale)

    for k in range(kp.shape[0]):
        if not np.isfinite(kp[k]).all():
            continue
        col = (255, 150, 30) if al["ok"][i, k] else (230, 30, 30)
        for a, b in BONES:
            draw.line([uv(kp[k, a]), uv(kp[k, b])], fill=col, width=2)
        pos, R = eef_frame(kp[k])
        for j in range(3):
            draw.line([uv(pos), uv(pos + 0.04 * R[:, j])], fill=_AXIS_COLORS[j], width=3)
    return np.asarray(im), pts


def _setup(recording, segmenter, detector, config):
    rec = recording if isinstance(recording, Recording) else Recording.open(recording)
    seg = make_segmenter(segmenter) if isinstance(segmenter, str) else segmenter
    al = align_hands(rec, detector or PrecomputedKeypoints(), config.alignment)
    return rec, seg, al


def check_picture(recording: Recording | str | os.PathLike, out: str | os.PathLike, frame: int | None = None,
                  segmenter="masks", detector: HandDetector | None = None, config: ProcessConfig = ProcessConfig()) -> Path:
    """Write the check picture of one frame (default: the middle one) to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec, seg, al = _setup(recording, segmenter, detector, config)
    i = rec.num_frames // 2 if frame is None else int(frame)
    if not 0 <= i < rec.num_frames:
        raise ValueError(f"frame {i} is outside the recording's {rec.num_frames} frames")
    img, pts = _overlay(rec, i, al, seg, config)
    fig = plt.figure(figsize=(10, 4.6))
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(img)
    ax.set_axis_off()
    ok = ", ".join(f"hand {k}: {'fit ' + format(al['rms'][i, k] * 1000, '.1f') + ' mm' if al['ok'][i, k] else 'flagged'}"
                   for k in range(al["ok"].shape[1]))
    ax.set_title(f"{rec.name} frame {i}: {ok}", fontsize=9)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    if len(pts):
        sub = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), 3000), replace=False)]
        ax3.scatter(sub[:, 0], sub[:, 1], sub[:, 2], s=1, c="tab:blue", alpha=0.5)
    kp = al["keypoints"][i]
    for k in range(kp.shape[0]):
        if not np.isfinite(kp[k]).all():
            continue
        for a, b in BONES:
            ax3.plot(*kp[k, [a, b]].T, color="tab:orange", lw=1.5)
        pos, R = eef_frame(kp[k])
        for j, c in enumerate(("r", "g", "b")):
            ax3.plot(*np.stack([pos, pos + 0.05 * R[:, j]]).T, color=c, lw=2.5)
    allp = np.concatenate([pts.reshape(-1, 3)] + [k for k in kp if np.isfinite(k).all()]) if len(pts) or np.isfinite(kp).any() else np.zeros((1, 3))
    c, r = allp.mean(0), max(0.05, float(np.abs(allp - allp.mean(0)).max()))
    ax3.set_xlim(c[0] - r, c[0] + r)
    ax3.set_ylim(c[1] - r, c[1] + r)
    ax3.set_zlim(c[2] - r, c[2] + r)
    ax3.set_title("world frame: object cloud, aligned hands, gripper frames", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def check_video(recording: Recording | str | os.PathLike, out: str | os.PathLike, segmenter="masks",
                detector: HandDetector | None = None, config: ProcessConfig = ProcessConfig()) -> Path:
    """Write the image panel of every frame as an animated GIF at the recording's rate."""
    from PIL import Image

    rec, seg, al = _setup(recording, segmenter, detector, config)
    frames = [Image.fromarray(_overlay(rec, i, al, seg, config)[0]) for i in range(rec.num_frames)]
    ms = int(round(1000 * float(np.median(np.diff(rec.timestamps)))))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=ms, loop=0)
    return out
