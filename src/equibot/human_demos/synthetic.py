"""Synthetic human demonstrations: a kinematic hand performs a scripted demonstration in
simulation, filmed by the task's RGB-D camera at 15 Hz (tests, and the human-demo experiment).

Task: **Cloth Folding** (``fold``), the simulated cousin of the paper's bimanual folding task with
human demonstrations: two hands, grasps and releases (so the gripper extraction is exercised), a
deformable object, and state / action layouts that are end-effector poses
(``eef_state_layout(2)``, ``eef_velocity_action_layout(2)``). Box Closing steps faster (0.14 s
against 0.66 s per 5 Hz step, ``benchmarks/results-mobile-envs.md``) but its demonstrator never
closes a gripper, and Object Covering is slower still; a 15 Hz TinyRenderer image adds about
0.1 s per frame to all three.

How a recording is made (:func:`synthesize_recording`):

* the task's scripted demonstrator (:class:`~equibot.experts.mobile.MobileExpert`) drives the
  robots, which move the cloth; every 1/15 s of simulated time (every 24th physics step of the 360
  Hz simulation) a frame is captured;
* for a frame, both robots are moved out of the camera's view, the camera renders colour, depth
  and segmentation, and the robots are put back before the next physics step (nothing else
  changes): **the robot is never in the images**;
* the hand: per robot, a 21-keypoint kinematic hand (:func:`~equibot.human_demos.hand_to_eef.
  hand_keypoints_from_eef`) whose fingertip midpoint is the robot's end-effector, whose thumb ->
  index axis is the gripper's finger axis and whose fingertip distance follows the gripper's
  opening; it is drawn into the images as capsules of radius 8 mm (points splatted into a
  z-buffer), so it occludes the cloth and shows in the depth, like a real hand;
* depth noise: Gaussian with standard deviation ``depth_noise · z²`` (stereo-like) plus 1 % of
  pixels without a measurement (0); the depth is stored as 16-bit millimetres;
* masks: the segmentation buffer's cloth pixels (the hand's pixels are not object pixels);
* the "detector output": each hand's true keypoints mapped into a random frame per hand (uniform
  rotation, offset of 0.5 m, scale in [0.5, 2]) with per-frame jitter of translation (2 cm) and
  scale (3 %), as a monocular detector's depth is only known up to scale, plus keypoint noise
  ``keypoint_noise`` (m, before scaling); 2-D keypoints are the true projections with 1 px noise,
  ``outlier_rate`` of them moved by up to 20 px; ``drop_rate`` of the frames per hand have no
  detection (NaN, confidence 0).

The ground truth (robot end-effector poses, openings, gripper commands, true world keypoints,
the hand's pixels, the detector transforms) goes to ``synthetic_truth.npz`` in the recording, a file
the reader and the pipeline never open.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import random_rotation
from .hand_to_eef import GripperConfig, hand_keypoints_from_eef
from .recording import BONES, Intrinsics, write_recording

__all__ = ["synthesize_recording", "synthesize_worker", "SYNTHETIC_TASKS", "FPS"]

FPS = 15
SYNTHETIC_TASKS = ("fold",)
HAND_RADIUS = 0.008
SKIN_RGB = np.array([224, 172, 140], dtype=np.uint8)
_HIDDEN = [0.0, 0.0, -100.0]


class _FrameClock:
    """Wraps a PyBullet client: calls ``callback`` after every ``every``-th stepSimulation."""

    def __init__(self, client, every: int, callback):
        self._c, self._every, self._cb, self._n = client, every, callback, 0

    def stepSimulation(self, *a, **k):
        r = self._c.stepSimulation(*a, **k)
        self._n += 1
        if self._n % self._every == 0:
            self._cb()
        return r

    def __getattr__(self, name):
        return getattr(self._c, name)


def _capsule_points(keypoints: np.ndarray, radius: float, per_bone: int = 16, around: int = 28) -> np.ndarray:
    """Surface samples [P, 3] of the hand's bone capsules (cylinders + joint spheres)."""
    out = []
    ang = np.linspace(0, 2 * np.pi, around, endpoint=False)
    for a, b in BONES:
        pa, pb = keypoints[a], keypoints[b]
        axis = pb - pa
        L = np.linalg.norm(axis)
        if L < 1e-9:
            continue
        d = axis / L
        ref = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
        e1 = np.cross(d, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        t = np.linspace(0, 1, per_bone)
        ring = radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)  # [A, 3]
        out.append((pa + t[:, None, None] * axis + ring[None]).reshape(-1, 3))
    # joint spheres (fingertips, joints)
    u = np.random.default_rng(0).standard_normal((200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    out.append((keypoints[:, None] + radius * u[None]).reshape(-1, 3))
    return np.concatenate(out)


def synthesize_recording(
    out: str | os.PathLike,
    seed: int = 0,
    task: str = "fold",
    scene: Any = None,
    horizon: int | None = None,
    depth_noise: float = 0.002,
    keypoint_noise: float = 0.003,
    outlier_rate: float = 0.05,
    drop_rate: float = 0.05,
    gripper: GripperConfig = GripperConfig(),
) -> dict[str, Any]:
    """Film one scripted demonstration performed by a kinematic hand (module docstring).

    Args:
        out: the recording directory to create.
        seed: environment seed (the expert's noise uses ``seed + 1``, the camera / detector noise ``seed + 2``).
        scene: an OOD setup or SceneRandomization for the demonstration's scene (default canonical).
        horizon: control steps to run (default: the task's; a short one makes a short recording).
    Returns:
        ``{"path", "frames", "success", "score", "seconds"}``.
    """
    if task not in SYNTHETIC_TASKS:
        raise ValueError(f"synthetic human demonstrations exist for {list(SYNTHETIC_TASKS)}, not {task!r}")
    import pybullet

    from ..envs.mobile.base import CONTROL_HZ, FINGER_JOINTS, FINGER_OPEN
    from ..envs.mobile.fold import ClothFoldingEnv
    from ..experts.mobile import MobileExpert

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed + 2)
    env = ClothFoldingEnv(scene=scene, num_points=64, horizon=horizon)
    frames: dict[str, list] = {k: [] for k in ("color", "depth", "mask", "eef_pos", "eef_rot", "opening", "command",
                                               "keypoints", "hand_mask")}
    try:
        obs, _ = env.reset(seed=seed)
        expert = MobileExpert(env, seed=seed + 1)
        res = env.camera.resolution
        cam = env.camera
        near, far = cam.near, cam.far
        f = (res / 2) / math.tan(math.radians(cam.fov_deg) / 2)
        intr = Intrinsics(f, f, (res - 1) / 2, (res - 1) / 2)
        view = np.asarray(env._view, dtype=np.float64).reshape(4, 4).T  # world -> OpenGL camera
        cv_from_world = np.diag([1.0, -1.0, -1.0, 1.0]) @ view
        world_from_cv = np.linalg.inv(cv_from_world)
        client = env._client

        def capture() -> None:
            robots = env._robots
            poses = [env.eef_pose(r) for r in robots]
            opening = [float(np.clip(sum(s[0] for s in client.getJointStates(r.uid, FINGER_JOINTS)) / (2 * FINGER_OPEN), 0, 1))
                       for r in robots]
            for r in robots:
                client.resetBasePositionAndOrientation(r.uid, _HIDDEN, [0, 0, 0, 1])
            _, _, rgb, dbuf, seg = client.getCameraImage(res, res, env._view, env._proj, renderer=pybullet.ER_TINY_RENDERER)
            for r in robots:
                env._place_base(r)
            rgb = np.asarray(rgb, np.uint8).reshape(res, res, 4)[..., :3].copy()
            dbuf = np.asarray(dbuf, np.float64).reshape(res, res)
            depth = far * near / (far - (far - near) * dbuf)
            seg = np.asarray(seg).reshape(res, res)
            mask = np.isin(seg, env._object_ids)
            kps = np.stack([hand_keypoints_from_eef(p, R, o, gripper) for (p, R), o in zip(poses, opening)])
            # Draw the hands: surface points into a z-buffer.
            pts = np.concatenate([_capsule_points(k, HAND_RADIUS) for k in kps])
            pc = pts @ cv_from_world[:3, :3].T + cv_from_world[:3, 3]
            pc = pc[pc[:, 2] > near]
            uv = intr.project(pc)
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            inside = (u >= 0) & (u < res) & (v >= 0) & (v < res)
            u, v, z = u[inside], v[inside], pc[inside, 2]
            hz = np.full((res, res), np.inf)
            np.minimum.at(hz, (v, u), z)
            hand = hz < depth
            depth[hand] = hz[hand]
            mask &= ~hand
            shade = np.clip(1.0 - 2.0 * (hz[hand] - hz[hand].min()) if hand.any() else 1.0, 0.6, 1.0)
            rgb[hand] = (SKIN_RGB[None].astype(float) * np.atleast_1d(shade)[:, None]).astype(np.uint8)
            frames["color"].append(rgb)
            frames["depth"].append(depth)
            frames["mask"].append(mask.astype(np.uint8))
            frames["hand_mask"].append(hand)
            frames["eef_pos"].append(np.stack([p for p, _ in poses]))
            frames["eef_rot"].append(np.stack([R for _, R in poses]))
            frames["opening"].append(np.asarray(opening))
            frames["command"].append(np.asarray([1.0 if r.grip_closed else 0.0 for r in robots]))
            frames["keypoints"].append(kps)

        every = env.substeps // (FPS // CONTROL_HZ)
        env._client = _FrameClock(client, every, capture)
        capture()
        terminated = truncated = False
        info: dict = {}
        while not (terminated or truncated):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
        env._client = client
    finally:
        env.close()

    T = len(frames["depth"])
    times = np.arange(T) / FPS
    depth = np.stack(frames["depth"])
    noisy = depth + rng.standard_normal(depth.shape) * depth_noise * depth**2
    noisy[rng.random(depth.shape) < 0.01] = 0.0
    noisy[depth >= far * 0.99] = 0.0  # nothing seen (sky): no measurement
    kp_world = np.stack(frames["keypoints"])  # [T, E, 21, 3]
    E = kp_world.shape[1]
    kp_cam = kp_world @ cv_from_world[:3, :3].T + cv_from_world[:3, 3]
    # The detector's frame: per hand a random similarity, per frame jittered (camera <- detector).
    k3 = np.full_like(kp_cam, np.nan)
    k2 = np.full(kp_cam.shape[:-1] + (2,), np.nan)
    conf = np.ones((T, E))
    det_R = np.zeros((T, E, 3, 3))
    det_t = np.zeros((T, E, 3))
    det_s = np.zeros((T, E))
    for e in range(E):
        R0, t0_, s0 = random_rotation(rng), rng.normal(0, 0.5, 3), rng.uniform(0.5, 2.0)
        for i in range(T):
            R, t, s = R0, t0_ + rng.normal(0, 0.02, 3), s0 * (1 + rng.normal(0, 0.03))
            det_R[i, e], det_t[i, e], det_s[i, e] = R, t, s
            if rng.random() < drop_rate:
                conf[i, e] = 0.0
                continue
            noisy_cam = kp_cam[i, e] + rng.normal(0, keypoint_noise, (21, 3))
            k3[i, e] = ((noisy_cam - t) @ R) / s  # camera = s R det + t
            uv = intr.project(kp_cam[i, e]) + rng.normal(0, 1.0, (21, 2))
            jump = rng.random(21) < outlier_rate
            uv[jump] += rng.uniform(-20, 20, (int(jump.sum()), 2))
            k2[i, e] = uv
    truth = {
        "times": times,
        "eef_pos": np.stack(frames["eef_pos"]),
        "eef_rot": np.stack(frames["eef_rot"]),
        "opening": np.stack(frames["opening"]),
        "command": np.stack(frames["command"]),
        "keypoints_world": kp_world,
        "hand_mask": np.stack(frames["hand_mask"]),
        "detector_rotation": det_R,
        "detector_translation": det_t,
        "detector_scale": det_s,
        "success": np.array(bool(info.get("success", False))),
        "score": np.array(float(info.get("score", 0.0))),
    }
    path = write_recording(
        out, frames["color"], noisy, times, intr, world_from_cv, masks=frames["mask"],
        hands={"keypoints_3d": k3, "keypoints_2d": k2, "confidence": conf},
        extra_meta={"hands": [f"robot{e}" for e in range(E)],
                    "source": f"equibot.human_demos.synthetic: task {task}, seed {seed}, kinematic hand, "
                              f"depth noise {depth_noise}·z², detector in a random frame per hand"},
        extra_files={"synthetic_truth": truth},
    )
    return {"path": Path(path), "frames": T, "success": bool(truth["success"]), "score": float(truth["score"]),
            "seconds": time.perf_counter() - t0}


def synthesize_worker(args: tuple[str, str, int, str | None, int | None, bool]) -> dict:
    """One job of ``equibot human-demos synthesize`` (a pool worker): film ``(out, task, seed, setup,
    horizon, keep_failed)`` into ``out + ".tmp"`` and rename it to ``out`` if the demonstration
    succeeded (or ``keep_failed``); otherwise remove it. Returns the info of :func:`synthesize_recording`
    with ``seed``, ``path`` and ``kept``."""
    import shutil

    out, task, seed, setup, horizon, keep_failed = args
    tmp = Path(out).with_name(Path(out).name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    info = synthesize_recording(tmp, seed=seed, task=task, scene=None if setup in (None, "original") else setup, horizon=horizon)
    info["kept"] = bool(info["success"] or keep_failed)
    if info["kept"]:
        os.replace(tmp, out)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    info["seed"], info["path"] = seed, str(out)
    return info
