"""Recording -> training episode -> episode store (paper appendix "Human Demo Parsing
Infrastructure" and main text "Data collection").

Per recording (:func:`process_recording`):

1. hand detection per frame (a :class:`~equibot.human_demos.perception.HandDetector`);
2. alignment (:mod:`~equibot.human_demos.alignment`): for each hand, the keypoints whose 2-D
   detection lands on valid depth give pairs (detector keypoint, back-projected depth point, the
   median depth of a 3 x 3 patch, pushed ``skin_depth`` along the ray); a robust similarity fit maps
   all 21 keypoints into the camera frame, the extrinsics into the world frame;
3. bad frames (hand missing, too few inliers, residual too large): leading and trailing ones are
   trimmed; interior ones are interpolated from the good frames around them (``bad_frames=
   "interpolate"``, gaps up to ``max_gap_s``; a longer gap refuses the recording with the frames
   named), or the control steps inside them are dropped and the longest run of good steps is kept
   (``bad_frames="drop"``);
4. hand -> end-effector (:mod:`~equibot.human_demos.hand_to_eef`) per hand: position, rotation,
   opening, then Gaussian smoothing over time;
5. resampling to the task's control rate (:mod:`~equibot.human_demos.resample`), velocity actions
   from the smoothed track; the action's gripper command at step k is the hysteresis command at
   step k + 1 (the command that produces the next state, as the velocities are forward differences);
6. the object cloud of the frame nearest to each control step (the nearest good frame): segmented
   pixels, back-projected to the world, minus every point within ``hand_radius`` of the aligned
   hand's bones (the hand is not an object: a segmenter that sees it, like the depth one, must
   not put it in the cloud), downsampled to the task's point count;
7. state and action filled through the task's layouts (``eef_state_layout(E)`` /
   ``eef_velocity_action_layout(E)``: position, rotation columns x and z, gravity from the
   recording's extrinsics, opening; gripper command, linear and angular velocity).

:func:`process_recordings` writes the episodes into an :class:`~equibot.data.store.EpisodeStore`,
one atomic append per recording (a recording is processed wholly in memory before anything is
written, so a malformed one leaves the store as it was), resumable: recordings already in the
store (the ``recording_key`` extra, a hash of the directory name) are skipped.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..geometry import Layout
from ..layouts import eef_state_layout, eef_velocity_action_layout
from .alignment import AlignmentConfig, SimilarityFit, robust_similarity
from .hand_to_eef import GripperConfig, eef_frame, gripper_command, gripper_opening
from .perception import HandDetector, ObjectSegmenter, PrecomputedKeypoints, make_segmenter
from .recording import BONES, Recording, RecordingError, is_recording
from ..evaluation.rollout import subsample_cloud
from .resample import resample_times, resample_track, smooth_track, velocities

__all__ = [
    "TASK_CONTROL_HZ",
    "ProcessConfig",
    "ProcessedEpisode",
    "align_hands",
    "object_pixels",
    "process_recording",
    "process_recordings",
    "recording_key",
    "num_end_effectors",
]

#: Control rates (Hz) of the registered tasks whose layouts are end-effector poses.
TASK_CONTROL_HZ = {"fold": 5.0, "close": 5.0, "cover": 5.0, "can": 20.0, "square": 20.0}


@dataclass(frozen=True)
class ProcessConfig:
    """Settings of the pipeline (module docstring); distances in metres, times in seconds.

    ``control_hz`` None takes the task's rate (:data:`TASK_CONTROL_HZ`); ``smoothing_sigma`` is in
    recording frames; ``hand_radius`` is the distance from the aligned hand's bones within which
    cloud points are removed.
    """

    control_hz: float | None = None
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    smoothing_sigma: float = 1.0
    hand_radius: float = 0.03
    bad_frames: str = "interpolate"
    max_gap_s: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.bad_frames not in ("interpolate", "drop"):
            raise ValueError(f"bad_frames is {self.bad_frames!r}; use 'interpolate' or 'drop'")


@dataclass
class ProcessedEpisode:
    """One processed recording: ``pc`` [K, N, 3], ``state`` [K, S], ``action`` [K, A] (world frame,
    the task's layouts), ``source_frame`` [K] (recording frame of each step) and ``report``."""

    pc: np.ndarray
    state: np.ndarray
    action: np.ndarray
    source_frame: np.ndarray
    report: dict[str, Any]


def num_end_effectors(state_layout: Layout, action_layout: Layout, task_name: str = "the task") -> int:
    """E if the layouts are ``eef_state_layout(E)`` / ``eef_velocity_action_layout(E)``, else a ValueError."""
    for E in (1, 2, 3, 4):
        if state_layout == eef_state_layout(E) and action_layout == eef_velocity_action_layout(E):
            return E
    raise ValueError(f"{task_name}'s layouts are not end-effector poses with velocity actions "
                     f"(state {state_layout.names()}); human demonstrations map onto eef_state_layout / "
                     "eef_velocity_action_layout tasks (fold, close, cover, can, square)")


def recording_key(name: str) -> int:
    """A stable positive int64 key of a recording's directory name (stored per frame)."""
    return int.from_bytes(hashlib.sha1(name.encode()).digest()[:8], "little") >> 1


def _patch_depth(depth: np.ndarray, u: int, v: int) -> float:
    h, w = depth.shape
    patch = depth[max(0, v - 1):min(h, v + 2), max(0, u - 1):min(w, u + 2)]
    valid = patch[patch > 0]
    return float(np.median(valid)) if len(valid) else 0.0


def depth_targets(rec: Recording, depth: np.ndarray, keypoints_2d: np.ndarray, skin_depth: float) -> np.ndarray:
    """Camera-frame depth points [21, 3] under the keypoints' pixels (NaN where off-image or no depth)."""
    h, w = depth.shape
    out = np.full((len(keypoints_2d), 3), np.nan)
    for k, (uf, vf) in enumerate(keypoints_2d):
        if not (np.isfinite(uf) and np.isfinite(vf)):
            continue
        u, v = int(round(uf)), int(round(vf))
        if not (0 <= u < w and 0 <= v < h):
            continue
        z = _patch_depth(depth, u, v)
        if z <= 0:
            continue
        p = rec.intrinsics.backproject(np.array([uf]), np.array([vf]), np.array([z]))[0]
        out[k] = p + skin_depth * p / np.linalg.norm(p)
    return out


def _rays(points: np.ndarray) -> np.ndarray:
    """Unit viewing rays (camera -> point) of camera-frame points [n, 3] (NaN rows stay NaN)."""
    return points / np.linalg.norm(points, axis=-1, keepdims=True)


def align_hands(rec: Recording, detector: HandDetector, config: AlignmentConfig = AlignmentConfig(),
                num_hands: int | None = None) -> dict[str, np.ndarray]:
    """Detect and align every frame's hands.

    Returns ``keypoints`` [T, K, 21, 3] world frame (NaN where the fit failed), ``ok`` [T, K] bool,
    ``rms`` [T, K] inlier RMS residual (m; inf where no fit), ``inliers`` [T, K] counts, ``scale``
    [T, K] the fitted scales.
    """
    T = rec.num_frames
    dets, targets = [], []
    for i in range(T):
        color = rec.color(i)
        det = detector.detect(rec, i, color)
        depth = rec.depth(i)
        dets.append(det)
        targets.append(np.stack([depth_targets(rec, depth, det.keypoints_2d[k], config.skin_depth)
                                 for k in range(len(det.confidence))]))
    K = len(dets[0].confidence)
    if num_hands is not None and K != num_hands:
        raise RecordingError(f"{rec.path}: the hand detector gives {K} hand(s) per frame but the task has "
                             f"{num_hands} end-effector(s); record (or detect) one hand per end-effector, "
                             "in meta.json's 'hands' order")
    kp = np.full((T, K, 21, 3), np.nan)
    ok = np.zeros((T, K), bool)
    rms = np.full((T, K), np.inf)
    inl = np.zeros((T, K), np.int64)
    scale = np.full((T, K), np.nan)
    rng = np.random.default_rng(config.seed)
    for k in range(K):
        fits: list[SimilarityFit | None] = [None] * T
        if config.mode == "episode":
            frames = [i for i in range(T) if dets[i].detected[k]]
            if frames:
                src = np.concatenate([dets[i].keypoints_3d[k] for i in frames])
                dst = np.concatenate([targets[i][k] for i in frames])
                fit = robust_similarity(src, dst, config, rng, rays=_rays(dst))
                for j, i in enumerate(frames):
                    sl = slice(21 * j, 21 * (j + 1))
                    r, m = fit.residuals[sl], fit.inliers[sl]
                    frms = float(np.sqrt(np.mean(r[m] ** 2))) if m.any() else float("inf")
                    fits[i] = SimilarityFit(fit.rotation, fit.translation, fit.scale, m, r, frms,
                                            bool(fit.ok and m.sum() >= config.min_inliers and frms <= config.max_rms))
        else:
            for i in range(T):
                if dets[i].detected[k]:
                    fits[i] = robust_similarity(dets[i].keypoints_3d[k], targets[i][k], config, rng, rays=_rays(targets[i][k]))
        for i, fit in enumerate(fits):
            if fit is None:
                continue
            rms[i, k], inl[i, k], scale[i, k], ok[i, k] = fit.rms, int(fit.inliers.sum()), fit.scale, fit.ok
            if fit.ok:
                kp[i, k] = rec.camera_to_world(fit.apply(dets[i].keypoints_3d[k]))
    return {"keypoints": kp, "ok": ok, "rms": rms, "inliers": inl, "scale": scale}


def _distance_to_bones(points: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Distance [M] from each point [M, 3] to the nearest bone segment of one hand [21, 3]."""
    a = keypoints[[b[0] for b in BONES]]  # [B, 3]
    b = keypoints[[b[1] for b in BONES]]
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(1)


def object_pixels(rec: Recording, i: int, segmenter: ObjectSegmenter, hands_world: np.ndarray | None,
                  hand_radius: float, color: np.ndarray | None = None, depth: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``'s object pixels and points.

    Returns the kept-pixel mask [H, W] bool and the world points [M, 3] of those pixels: the
    segmenter's pixels with valid depth, minus those within ``hand_radius`` of a bone of any hand in
    ``hands_world`` [K, 21, 3] (world keypoints; NaN hands are ignored).
    """
    color = rec.color(i) if color is None else color
    depth = rec.depth(i) if depth is None else depth
    mask = np.asarray(segmenter.segment(rec, i, color, depth), bool) & (depth > 0)
    v, u = np.nonzero(mask)
    pts = rec.camera_to_world(rec.intrinsics.backproject(u, v, depth[v, u]))
    if hands_world is not None and len(pts):
        keep = np.ones(len(pts), bool)
        for hk in hands_world:
            if np.isfinite(hk).all():
                keep &= _distance_to_bones(pts, hk) > hand_radius
        mask[v[~keep], u[~keep]] = False
        pts = pts[keep]
    return mask, pts


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """[(start, stop)] of the runs of True in a bool array."""
    d = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def process_recording(rec: Recording | str | os.PathLike, state_layout: Layout, action_layout: Layout, num_points: int,
                      control_hz: float, segmenter: ObjectSegmenter, detector: HandDetector | None = None,
                      config: ProcessConfig = ProcessConfig()) -> ProcessedEpisode:
    """One recording -> one episode in the given layouts (steps 1-7 of the module docstring).

    Raises:
        RecordingError: the recording is malformed, or too little of it can be used (the message
            says which frames and why).
    """
    rec = rec if isinstance(rec, Recording) else Recording.open(rec)
    detector = detector or PrecomputedKeypoints()
    E = num_end_effectors(state_layout, action_layout)
    times = rec.timestamps
    al = align_hands(rec, detector, config.alignment, num_hands=E)
    frame_ok = al["ok"].all(1)
    T = rec.num_frames
    if frame_ok.sum() < 2:
        raise RecordingError(f"{rec.path}: the hand fit is good in {int(frame_ok.sum())} of {T} frames (median "
                             f"inlier RMS {np.median(al['rms']):.4f} m); check hands.npz's keypoints_2d against the "
                             "colour images and the depth registration")
    good = np.flatnonzero(frame_ok)
    first, last = int(good[0]), int(good[-1])
    gaps = [(a, b) for a, b in _runs(~frame_ok) if a > first and b <= last]
    long_gaps = [(a, b) for a, b in gaps if times[b] - times[a - 1] > config.max_gap_s]
    if long_gaps and config.bad_frames == "interpolate":
        a, b = long_gaps[0]
        raise RecordingError(f"{rec.path}: frames {a}-{b - 1} ({times[b] - times[a - 1]:.2f} s) have no good hand fit, "
                             f"longer than max_gap_s={config.max_gap_s}; raise it, or use bad_frames='drop' to keep "
                             "the longest stretch without such gaps")
    # Hand -> end-effector on the good frames, interpolated over the trimmed range, smoothed.
    kp = al["keypoints"][good]  # [G, E, 21, 3]
    pos_g, rot_g = eef_frame(kp)
    open_g = gripper_opening(kp, config.gripper)
    span = np.arange(first, last + 1)
    pos, rot, opening = resample_track(times[good], pos_g, rot_g, open_g, times[span])
    pos, rot = smooth_track(pos, rot, config.smoothing_sigma)
    command = np.stack([gripper_command(opening[:, e], config.gripper) for e in range(E)], 1)
    # Control-rate samples.
    ts = resample_times(times[span], control_hz)
    p_k, r_k, o_k = resample_track(times[span], pos, rot, opening, ts)
    nearest = np.abs(times[span][None, :] - ts[:, None]).argmin(1)  # index into span
    cmd_k = command[nearest]
    valid = np.ones(len(ts), bool)
    samples_dropped = 0
    if config.bad_frames == "drop":
        frame_period = float(np.median(np.diff(times)))
        gt = times[good]
        dist = np.abs(gt[None, :] - ts[:, None]).min(1)
        valid = dist <= frame_period * 0.5 + 1e-9
        runs = _runs(valid)
        a, b = max(runs, key=lambda r: r[1] - r[0])
        samples_dropped = len(ts) - (b - a)
        ts, p_k, r_k, o_k, cmd_k, nearest = ts[a:b], p_k[a:b], r_k[a:b], o_k[a:b], cmd_k[a:b], nearest[a:b]
    K = len(ts)
    if K < 2:
        raise RecordingError(f"{rec.path}: only {K} control step(s) at {control_hz:g} Hz remain; the recording is too short")
    lin, ang = velocities(p_k, r_k, control_hz)
    cmd_next = np.concatenate([cmd_k[1:], cmd_k[-1:]], 0)
    # Object clouds: the nearest good frame of each step, hand points removed.
    rng = np.random.default_rng(config.seed)
    pcs, src_frames, borrowed, hand_removed = [], [], 0, 0
    for k in range(K):
        f = int(good[np.abs(times[good] - ts[k]).argmin()])
        depth, color = rec.depth(f), rec.color(f)
        seg = np.asarray(segmenter.segment(rec, f, color, depth), bool) & (depth > 0)
        mask, pts = object_pixels(rec, f, segmenter, al["keypoints"][f], config.hand_radius, color, depth)
        hand_removed += int(seg.sum() - mask.sum())
        pcs.append(pts)
        src_frames.append(f)
    have = [k for k in range(K) if len(pcs[k])]
    if not have:
        raise RecordingError(f"{rec.path}: no object pixel in any used frame; check the masks (or the depth "
                             "segmenter's min_height / box)")
    out_pc = np.zeros((K, num_points, 3), np.float32)
    for k in range(K):
        src = k if len(pcs[k]) else min(have, key=lambda j: abs(j - k))
        borrowed += int(src != k)
        out_pc[k] = subsample_cloud(pcs[src], num_points, rng)
    # Layouts.
    g = rec.gravity
    state = np.concatenate([np.concatenate([p_k[:, e], r_k[:, e, :, 0], r_k[:, e, :, 2], np.broadcast_to(g, (K, 3)),
                                            o_k[:, e:e + 1]], 1) for e in range(E)], 1)
    action = np.concatenate([np.concatenate([cmd_next[:, e:e + 1], lin[:, e], ang[:, e]], 1) for e in range(E)], 1)
    state_layout.check(state, "the processed state")
    action_layout.check(action, "the processed action")
    okr = al["rms"][np.isfinite(al["rms"])]
    report = {
        "recording": rec.name,
        "frames": T,
        "frames_fit_ok": int(frame_ok.sum()),
        "frames_flagged": int(T - frame_ok.sum()),
        "frames_trimmed": int(first + (T - 1 - last)),
        "frames_interpolated": int(sum(b - a for a, b in gaps)) if config.bad_frames == "interpolate" else 0,
        "steps": int(K),
        "steps_dropped": int(samples_dropped),
        "control_hz": float(control_hz),
        "residual_rms_median": float(np.median(okr)) if len(okr) else None,
        "residual_rms_max_kept": float(al["rms"][frame_ok].max()),
        "scale_median": float(np.nanmedian(al["scale"])),
        "clouds_borrowed": int(borrowed),
        "hand_pixels_removed": int(hand_removed),
        "flagged_frames": [int(i) for i in np.flatnonzero(~frame_ok)],
        # per frame and hand: inlier RMS of the fit in mm (None: no detection or no fit), and whether it was kept
        "residual_mm_per_frame": [[None if not np.isfinite(r) else round(1000 * float(r), 2) for r in row] for row in al["rms"]],
        "fit_ok_per_frame": al["ok"].tolist(),
    }
    return ProcessedEpisode(out_pc, state.astype(np.float32), action.astype(np.float32),
                            np.asarray(src_frames, np.int64), report)


def find_recordings(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Recording directories among ``paths``: each path is a recording or a folder of recordings (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if is_recording(p):
            out.append(p)
        elif p.is_dir():
            # hidden folders and *.tmp are recordings being written (write_recording, synthesize): not yet recordings
            found = sorted(c for c in p.iterdir() if is_recording(c) and not c.name.startswith(".") and not c.name.endswith(".tmp"))
            if not found:
                raise FileNotFoundError(f"{p} holds no recording (no meta.json in it or its sub-directories)")
            out.extend(found)
        else:
            raise FileNotFoundError(f"{p} does not exist or is not a recording directory")
    names = [p.name for p in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"recordings {dup} share a directory name; names identify recordings in the store, rename them")
    return out


def process_recordings(paths: Sequence[str | os.PathLike], task_name: str, out: str | os.PathLike,
                       segmenter: str | ObjectSegmenter = "masks", detector: HandDetector | None = None,
                       config: ProcessConfig = ProcessConfig(), progress: bool = True,
                       log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Process recordings into an episode store for ``task_name`` (resumable, one atomic append each).

    Returns a summary: ``episodes`` (in the store), ``processed`` / ``skipped`` / ``failed`` lists
    (failed: ``{"recording", "error"}``), per-recording ``reports`` and totals.
    """
    from tqdm.auto import tqdm

    from ..data.store import EpisodeStore
    from ..tasks import get_task

    task = get_task(task_name)
    E = num_end_effectors(task.state_layout, task.action_layout, task_name)
    hz = config.control_hz or TASK_CONTROL_HZ.get(task_name)
    if hz is None:
        raise ValueError(f"no control rate known for task {task_name!r}; pass control_hz (--control-hz)")
    seg = make_segmenter(segmenter) if isinstance(segmenter, str) else segmenter
    recs = find_recordings(paths)
    out = Path(out)
    if out.exists():
        store = EpisodeStore.open_to_continue(out, task.state_layout, task.action_layout, "recording_key",
                                              "equibot human-demos process")
        done = set(store.load(["recording_key"])["recording_key"].tolist()) if store.num_episodes else set()
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        settings = {k: v for k, v in asdict(config).items()}
        store = EpisodeStore.create(
            out, task.state_layout, task.action_layout, num_points=task.num_points,
            generator={"task": task_name, "generator": "human demonstrations (equibot.human_demos)",
                       "segmenter": type(seg).__name__, "control_hz": hz, "settings": settings},
            extra_keys={"recording_key": ((), np.int64), "source_frame": ((), np.int64)},
        )
        done = set()
    summary: dict[str, Any] = {"processed": [], "skipped": [], "failed": [], "reports": []}
    t0 = time.perf_counter()
    bar = tqdm(recs, desc=f"human demos {task_name}", disable=not progress, dynamic_ncols=True)
    try:
        for path in bar:
            key = recording_key(path.name)
            if key in done:
                summary["skipped"].append(path.name)
                continue
            try:
                ep = process_recording(path, task.state_layout, task.action_layout, task.num_points, hz, seg, detector, config)
            except RecordingError as exc:
                summary["failed"].append({"recording": path.name, "error": str(exc)})
                if log:
                    log(f"{path.name}: skipped: {exc}")
                continue
            K = len(ep.state)
            store.append_episode(ep.pc, ep.state, ep.action, recording_key=np.full(K, key, np.int64),
                                 source_frame=ep.source_frame)
            done.add(key)
            summary["processed"].append(path.name)
            summary["reports"].append(ep.report)
            if log:
                r = ep.report
                log(f"{path.name}: {r['steps']} steps, {r['frames_fit_ok']}/{r['frames']} frames fitted "
                    f"(median residual {1000 * (r['residual_rms_median'] or 0):.1f} mm), {r['frames_interpolated']} "
                    f"interpolated, {r['frames_trimmed']} trimmed")
        summary["episodes"] = store.num_episodes
    finally:
        bar.close()
        store.close()
    reps = summary["reports"]
    summary["totals"] = {
        "frames": sum(r["frames"] for r in reps),
        "frames_kept": sum(r["frames_fit_ok"] for r in reps),
        "frames_interpolated": sum(r["frames_interpolated"] for r in reps),
        "steps": sum(r["steps"] for r in reps),
        "residual_rms_median": float(np.median([r["residual_rms_median"] for r in reps])) if reps else None,
    }
    summary["seconds"] = time.perf_counter() - t0
    return summary
