"""robomimic HDF5 datasets -> this project's episode store for ``can`` or ``square``.

Source layout (robomimic's ``dataset_states_to_obs.py`` output)::

    data.attrs["env_args"]            JSON: env_name, env_kwargs (controller_configs, control_freq)
    data/demo_<k>/actions             [T, 7]  OSC_POSE delta in [-1, 1]: dpos (3), drot (3), gripper (-1 open, +1 close)
    data/demo_<k>/obs/robot0_eef_pos  [T, 3]  grip-site position (m, world)
    data/demo_<k>/obs/robot0_eef_quat [T, 4]  hand *body* orientation, (x, y, z, w)
    data/demo_<k>/obs/robot0_eef_quat_site [T, 4]  grip-site orientation, (x, y, z, w) (robosuite >= 1.5)
    data/demo_<k>/obs/robot0_gripper_qpos  [T, 2]  finger joint positions (m)
    data/demo_<k>/obs/<cam>_depth     [T, H, W, 1] metric depth (m), image rows top to bottom
    data/demo_<k>/obs/<cam>_segmentation_<kind> [T, H, W, 1] per-pixel ids, kind instance | element | class
    data/demo_<k>.attrs["camera_info"] JSON {cam: {intrinsics 3x3, extrinsics 4x4 camera pose in world}}
    mask/<filter_key>                 demo names of a split (optional, ``--filter-key``)

Mapping onto the task's layouts (:mod:`equibot.envs.robomimic`, :data:`ROBOMIMIC_STATE_LAYOUT`,
:data:`ROBOMIMIC_ACTION_LAYOUT`):

- ``state`` [13]: ``robot0_eef_pos``; the x and z columns of the grip site's rotation matrix, from
  ``robot0_eef_quat_site`` when present, else from the hand body's ``robot0_eef_quat`` composed with
  the Panda's fixed hand -> grip-site rotation :data:`PANDA_HAND_TO_SITE` (measured in robosuite
  1.5.1: a -90° turn about the hand's z axis); gravity (0, 0, -1); the gripper opening
  ``clip((q1 / 0.04 + (-q2) / 0.04) / 2, 0, 1)`` from the two finger joints and the Panda
  gripper's joint ranges ([0, 0.04] and [-0.04, 0] m), as the env computes it.
- ``action`` [7]: ``(gripper, v, w)`` with gripper 1 (close) where robomimic's is > 0, else 0;
  ``v = dpos · output_max_pos / dt`` and ``w = drot · output_max_rot / dt`` (the inverse of
  :meth:`RobomimicEnv.to_robosuite_action`), ``output_max`` and ``dt = 1 / control_freq`` read
  from ``env_args``. The Panda's base frame is taken as the world frame (the base is not rotated
  in PickPlaceCan or NutAssemblySquare). Only ``OSC_POSE`` delta controllers at 20 Hz convert.
- ``pc`` [N, 3] (N: the task's points, 256 for can, 512 for square): depth pixels of the objects,
  unprojected with the camera's intrinsics and extrinsics (OpenCV convention: x right, y down,
  z forward, as robosuite's ``get_camera_extrinsic_matrix`` writes them), points below the task's
  table top dropped, as the env does. Which pixels are objects: the ids given with ``segment_ids``
  in ``obs/<cam>_segmentation_<segmentation>``, one group per entry (an id or a list of ids; the N
  points are split evenly between the groups, the env's rule), or every pixel of a boolean
  ``obs/<cam>_mask``. Each frame's points are resampled to N with a seeded RNG (without
  replacement when there are enough). The env observes Can's can *and its goal bin* (Square's
  nut and peg); robosuite's ``instance`` segmentation has the can but counts the bins as arena
  (id 0), so a cloud like the env's needs ``element`` segmentation (MuJoCo geom ids; -1 is
  background) with the can's geoms as one group and ``bin2``'s as the other.

What the file lacks is not invented: a dataset without depth images, camera parameters or a
segmentation (robomimic's ``low_dim`` files have none) is refused with the command that
regenerates its observations. Not converted: images, ``states`` (MuJoCo states), rewards, dones,
``next_obs``, the object pose vector ``obs/object``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from equibot.data.convert._common import ConversionError, require, resample_points, staged_store

__all__ = ["convert_robomimic_hdf5", "robomimic_state", "robomimic_action", "depth_to_points", "PANDA_HAND_TO_SITE",
           "ENV_TASKS"]

#: robosuite env name -> our task
ENV_TASKS = {"PickPlaceCan": "can", "NutAssemblySquare": "square"}
#: grip-site orientation = hand-body orientation @ PANDA_HAND_TO_SITE (robosuite 1.5.1, Panda gripper)
PANDA_HAND_TO_SITE = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
#: the Panda gripper's finger joint ranges (m): joint 1 opens towards its upper limit, joint 2 its lower
PANDA_FINGER_RANGE = np.array([[0.0, 0.04], [-0.04, 0.0]])
REGENERATE = (
    "regenerate its observations with robomimic's dataset_states_to_obs.py --camera_names agentview "
    "--camera_height 240 --camera_width 320 --depth (with robosuite camera segmentations, 'instance'), "
    "which writes <cam>_depth, <cam>_segmentation_instance and the camera_info attribute"
)


def robomimic_state(eef_pos: np.ndarray, quat: np.ndarray, gripper_qpos: np.ndarray, quat_is_site: bool) -> np.ndarray:
    """The 13-d EEF state [T, 13] from robomimic's low-dim observations (see the module docstring).

    Args:
        eef_pos: [T, 3]; quat: [T, 4] (x, y, z, w); gripper_qpos: [T, 2];
        quat_is_site: the quaternion is the grip site's (``robot0_eef_quat_site``), not the hand's.
    """
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(np.asarray(quat, dtype=np.float64)).as_matrix()
    if not quat_is_site:
        rot = rot @ PANDA_HAND_TO_SITE
    q = np.asarray(gripper_qpos, dtype=np.float64)
    (lo1, hi1), (lo2, hi2) = PANDA_FINGER_RANGE
    grip = np.clip(0.5 * ((q[:, 0] - lo1) / (hi1 - lo1) + (hi2 - q[:, 1]) / (hi2 - lo2)), 0.0, 1.0)
    t = len(rot)
    return np.concatenate([np.asarray(eef_pos, dtype=np.float64), rot[:, :, 0], rot[:, :, 2],
                           np.tile([0.0, 0.0, -1.0], (t, 1)), grip[:, None]], axis=1)


def robomimic_action(actions: np.ndarray, output_max: Sequence[float], control_freq: float) -> np.ndarray:
    """Robomimic's OSC delta actions [T, 7] -> ``(gripper, v, w)`` [T, 7] (see the module docstring)."""
    a = np.asarray(actions, dtype=np.float64)
    out_max = np.asarray(output_max, dtype=np.float64)
    v = a[:, 0:3] * out_max[:3] * control_freq
    w = a[:, 3:6] * out_max[3:6] * control_freq
    grip = (a[:, 6:7] > 0).astype(np.float64)
    return np.concatenate([grip, v, w], axis=1)


def depth_to_points(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, rows: np.ndarray,
                    cols: np.ndarray) -> np.ndarray:
    """World points [K, 3] of the depth pixels at ``rows``, ``cols``.

    ``depth`` [H, W] metric depth along the optical axis; ``intrinsics`` [3, 3] pixel-space K;
    ``extrinsics`` [4, 4] the camera's pose in the world (OpenCV axes: x right, y down, z forward).
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    pose = np.asarray(extrinsics, dtype=np.float64)
    d = depth[rows, cols].astype(np.float64)
    x = (cols - k[0, 2]) / k[0, 0] * d
    y = (rows - k[1, 2]) / k[1, 1] * d
    p_cam = np.stack([x, y, d], axis=-1)
    return p_cam @ pose[:3, :3].T + pose[:3, 3]


def _controller(env_args: dict, src: Path) -> tuple[np.ndarray, float]:
    kwargs = env_args.get("env_kwargs", {})
    cfg = kwargs.get("controller_configs", {})
    if "body_parts" in cfg:  # robosuite >= 1.5 composite controllers
        cfg = cfg["body_parts"].get("right", {})
    ctype = cfg.get("type")
    if ctype != "OSC_POSE" or cfg.get("input_type", "delta") != "delta":
        raise ConversionError(
            f"{src}: the demonstrations were recorded with controller {ctype!r} (input {cfg.get('input_type', 'delta')!r}); "
            "only OSC_POSE delta actions map onto the task's velocity actions (robomimic's standard datasets use them)"
        )
    out_max = cfg.get("output_max")
    if out_max is None or np.size(out_max) != 6:
        raise ConversionError(f"{src}: env_args has no 6-entry controller output_max; the actions cannot be scaled to m/s and rad/s")
    freq = float(kwargs.get("control_freq", 20))
    if freq != 20:
        raise ConversionError(f"{src}: the demonstrations run at {freq:g} Hz; the robomimic tasks here run at 20 Hz")
    return np.asarray(out_max, dtype=np.float64), freq


def _demo_names(f, src: Path, filter_key: str | None) -> list[str]:
    names = [k for k in f["data"].keys() if re.fullmatch(r"demo_\d+", k)]
    if filter_key is not None:
        if "mask" not in f or filter_key not in f["mask"]:
            have = sorted(f["mask"].keys()) if "mask" in f else []
            raise ConversionError(f"{src} has no filter key {filter_key!r}; its filter keys are {have}")
        wanted = {n.decode() if isinstance(n, bytes) else str(n) for n in f["mask"][filter_key][()]}
        names = [n for n in names if n in wanted]
    if not names:
        raise ConversionError(f"{src} holds no demonstrations (data/demo_<k> groups)")
    return sorted(names, key=lambda n: int(n[5:]))


def _groups(segment_ids: Sequence[int | Sequence[int]] | None) -> list[list[int]]:
    return [[int(i)] if np.isscalar(i) else [int(j) for j in i] for i in (segment_ids or [])]


def _cloud(demo, name: str, camera: str, segment_ids: list[list[int]], segmentation: str, num_points: int,
           table_z: float, rng: np.random.Generator, src: Path) -> np.ndarray:
    obs = demo["obs"]
    dkey = f"{camera}_depth"
    if dkey not in obs:
        have = sorted(k for k in obs.keys() if k.endswith("_depth"))
        raise ConversionError(
            f"{src}: {name} has no depth images obs/{dkey} (depth keys: {have or 'none'}), so there is no point cloud; "
            + REGENERATE
        )
    if "camera_info" not in demo.attrs:
        raise ConversionError(f"{src}: {name} has no camera_info attribute (intrinsics, extrinsics); " + REGENERATE)
    info = json.loads(demo.attrs["camera_info"])
    if camera not in info:
        raise ConversionError(f"{src}: {name}'s camera_info has no camera {camera!r} (it has {sorted(info)})")
    k, pose = np.asarray(info[camera]["intrinsics"]), np.asarray(info[camera]["extrinsics"])
    depth = np.asarray(obs[dkey][()])
    if depth.ndim == 4:
        depth = depth[..., 0]
    if depth.dtype.kind == "f" and depth.size and float(np.nanmax(depth)) <= 1.0 and float(np.nanmin(depth)) >= 0.9:
        raise ConversionError(
            f"{src}: obs/{dkey} looks like MuJoCo's normalised depth buffer (all values in [0.9, 1]), not metres; "
            "convert it with robosuite's camera_utils.get_real_depth_map first (robomimic's own extraction does)"
        )
    skey, mkey = f"{camera}_segmentation_{segmentation}", f"{camera}_mask"
    if segment_ids:
        if skey not in obs:
            raise ConversionError(f"{src}: {name} has no obs/{skey}, which --segment-ids selects from; " + REGENERATE)
        seg = np.asarray(obs[skey][()])
        seg = seg[..., 0] if seg.ndim == 4 else seg
        groups = [np.isin(seg, ids) for ids in segment_ids]
    elif mkey in obs:
        m = np.asarray(obs[mkey][()])
        groups = [(m[..., 0] if m.ndim == 4 else m) != 0]
    else:
        raise ConversionError(
            f"{src}: which depth pixels are objects is unknown: give --segment-ids with the objects' ids in "
            f"obs/{skey} (see --segmentation), or store a boolean obs/{mkey}"
        )
    clouds = np.empty((len(depth), num_points, 3))
    share = np.full(len(groups), num_points // len(groups))
    share[: num_points % len(groups)] += 1
    for t in range(len(depth)):
        parts = []
        for g, n in zip(groups, share):
            rows, cols = np.nonzero(g[t])
            pts = depth_to_points(depth[t], k, pose, rows, cols)
            pts = pts[pts[:, 2] >= table_z - 0.005]
            if len(pts) == 0:
                raise ConversionError(
                    f"{src}: {name} frame {t}: an object has no depth pixel above the table; check --camera and --segment-ids"
                )
            parts.append(resample_points(pts, int(n), rng))
        clouds[t] = np.concatenate(parts)
    return clouds


def convert_robomimic_hdf5(src: str | os.PathLike, out: str | os.PathLike, task: str | None = None,
                           camera: str = "agentview", segment_ids: Sequence[int | Sequence[int]] | None = None,
                           segmentation: str = "instance",
                           filter_key: str | None = None, seed: int = 0, overwrite: bool = False,
                           progress: bool = True, max_episodes: int | None = None) -> dict[str, Any]:
    """Convert a robomimic HDF5 file into an episode store for ``task`` (default: from ``env_args``).

    Nothing is written at ``out`` unless every demonstration converts. Returns
    ``{"episodes", "frames", "out", "task"}``.

    Raises:
        ConversionError: the file, its environment, controller or observations do not fit (named, with the fix).
    """
    h5py = require("h5py", "robomimic-data", "reading robomimic HDF5 files")
    from tqdm.auto import tqdm

    from equibot.envs.robomimic import TASKS
    from equibot.tasks import get_task

    src = Path(src)
    if not src.is_file():
        raise ConversionError(f"{src} does not exist or is not a file; give a robomimic .hdf5 dataset")
    try:
        f = h5py.File(src, "r")
    except OSError as exc:
        raise ConversionError(f"{src} is not a readable HDF5 file ({exc})") from None
    with f:
        if "data" not in f or "env_args" not in f["data"].attrs:
            raise ConversionError(f"{src} is not a robomimic dataset: it has no data group with an env_args attribute")
        try:
            env_args = json.loads(f["data"].attrs["env_args"])
        except (TypeError, ValueError) as exc:
            raise ConversionError(f"{src}: data.attrs['env_args'] is not valid JSON ({exc})") from None
        env_name = env_args.get("env_name")
        inferred = ENV_TASKS.get(env_name)
        if inferred is None:
            raise ConversionError(f"{src} holds {env_name!r} demonstrations; convertible environments: {ENV_TASKS}")
        if task is not None and task != inferred:
            raise ConversionError(f"{src} holds {env_name} demonstrations, which are task {inferred!r}, not {task!r}; "
                                  f"use --task {inferred} or leave --task out")
        task = inferred
        out_max, freq = _controller(env_args, src)
        spec = get_task(task)
        names = _demo_names(f, src, filter_key)[: max_episodes or None]
        rng = np.random.default_rng(seed)
        groups = _groups(segment_ids)
        generator = {"converted_from": "robomimic.hdf5", "source": str(src.resolve()), "task": task, "env_name": env_name,
                     "camera": camera, "segment_ids": groups, "segmentation": segmentation, "filter_key": filter_key, "seed": seed,
                     "controller_output_max": out_max.tolist(), "control_freq": freq}
        with staged_store(out, spec.state_layout, spec.action_layout, spec.num_points, generator,
                          extra_keys={"source_episode": ((), np.int64)}, overwrite=overwrite) as store:
            for name in tqdm(names, desc="robomimic -> store", unit="demo", disable=not progress, dynamic_ncols=True):
                demo = f["data"][name]
                obs = demo["obs"] if "obs" in demo else {}
                need = ["robot0_eef_pos", "robot0_gripper_qpos"]
                missing = [k for k in need if k not in obs] + ([] if "actions" in demo else ["actions"])
                qkey = "robot0_eef_quat_site" if "robot0_eef_quat_site" in obs else "robot0_eef_quat"
                if qkey not in obs:
                    missing.append("robot0_eef_quat")
                if missing:
                    raise ConversionError(f"{src}: {name} lacks {missing}; " + REGENERATE)
                actions = np.asarray(demo["actions"][()])
                t = len(actions)
                if actions.shape != (t, 7):
                    raise ConversionError(f"{src}: {name}/actions has shape {list(actions.shape)}, expected [T, 7] (one arm)")
                state = robomimic_state(obs["robot0_eef_pos"][()], obs[qkey][()], obs["robot0_gripper_qpos"][()],
                                        quat_is_site=qkey.endswith("_site"))
                if len(state) != t:
                    raise ConversionError(f"{src}: {name} has {len(state)} observations but {t} actions")
                pc = _cloud(demo, name, camera, groups, segmentation, spec.num_points, TASKS[task]["table_z"], rng, src)
                store.append_episode(pc, state, robomimic_action(actions, out_max, freq),
                                     source_episode=np.full(t, int(name[5:]), dtype=np.int64))
            frames = store.num_frames
    return {"episodes": len(names), "frames": int(frames), "out": str(out), "task": task}
