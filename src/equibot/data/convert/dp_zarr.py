"""Diffusion Policy's Push T replay buffers (zarr v2) -> this project's episode store for ``pusht``.

Source layout (Diffusion Policy's ``ReplayBuffer``, e.g. ``pusht_cchi_v7_replay.zarr``, a
directory or a ``.zarr.zip``)::

    data/state        float32 [F, 5]      agent x, y, block x, y, block angle (rad)
    data/action       float32 [F, 2]      the agent's target position
    data/keypoint     float32 [F, 9, 2]   optional, not used (see below)
    data/img          uint8   [F, 96, 96, 3] optional, not used (this project observes clouds)
    meta/episode_ends int64   [E]         cumulative episode ends (exclusive)

Units are pixels of the 512 px workspace, in Diffusion Policy's frame, which is this project's
canonical Push T frame (:mod:`equibot.envs.pusht` follows Diffusion Policy's ``PushTEnv``); frame
``t``'s state is the observation before action ``t``, as :func:`equibot.experts.recording.record_episode`
records them. The block position is the body origin (Diffusion Policy sets the angle, then the
position), exactly what ``PushTEnv(reset_to_state=...)`` takes.

Each frame becomes exactly the observation :class:`~equibot.envs.pusht.PushTEnv` gives in the
canonical scene (``scene=None``):

- ``pc`` [8, 3]: the T's 8 outline corners (:data:`~equibot.envs.pusht.T_OUTLINE`) placed at the
  block pose by the env's own :func:`~equibot.envs.pusht.pose_points` and
  :meth:`~equibot.envs.pusht.PushTGeometry.sim_points_to_world`, z = 0. Diffusion Policy's 9
  ``keypoint`` rows are *not* used: they are other points of the block (its keypoint manager's),
  which our policies never see; the outline computed from the pose is what the env observes.
- ``state`` [9] (:data:`~equibot.envs.pusht.PUSHT_STATE_LAYOUT`): the agent position (x, y, 0),
  the goal position and the goal's stem axis. Diffusion Policy's goal is fixed at
  ``(256, 256, π/4)``, the same as :data:`~equibot.envs.pusht.GOAL_POSE`, so every frame gets
  ``(256, 256, 0)`` and ``(-sin π/4, cos π/4, 0)``, computed as the env computes them.
- ``action`` [3] (:data:`~equibot.envs.pusht.PUSHT_ACTION_LAYOUT`): the target (x, y, 0).

Extra keys of the output store: ``dp_state`` float32 [5] (the source row, for provenance) and
``source_episode`` int64 (the source episode index). Images and keypoints are dropped.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from equibot.data.convert._common import ConversionError, staged_store

__all__ = ["read_dp_replay", "pusht_from_dp_state", "convert_dp_zarr"]

# Positions outside this range (pixels) are not Push T's 512 px workspace: the data were normalised
# or come from another task.
_PIXEL_RANGE = (-64.0, 576.0)


def _open_zarr(src: Path):
    import zarr

    if not src.exists():
        raise ConversionError(f"{src} does not exist; give the path of a Diffusion Policy replay buffer (a .zarr directory or .zarr.zip)")
    try:
        if src.is_file():
            if not src.name.endswith(".zip"):
                raise ConversionError(f"{src} is a file but not a .zarr.zip; give a .zarr directory or a .zarr.zip")
            return zarr.open_group(zarr.storage.ZipStore(str(src), mode="r"), mode="r")
        return zarr.open_group(str(src), mode="r")
    except ConversionError:
        raise
    except Exception as exc:  # noqa: BLE001  (zarr raises several types for "not a zarr group")
        raise ConversionError(
            f"{src} is not a readable zarr store ({type(exc).__name__}: {exc}); give a Diffusion Policy replay "
            "buffer (a directory with data/ and meta/episode_ends)"
        ) from None


def read_dp_replay(src: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read and validate a Push T replay buffer.

    Returns:
        ``(state float64 [F, 5], action float64 [F, 2], episode_ends int64 [E])``.

    Raises:
        ConversionError: the store is missing, lacks a key, has wrong shapes, non-finite values,
            inconsistent episode ends, or values that are not pixels of the 512 px workspace.
    """
    src = Path(src)
    root = _open_zarr(src)
    missing = [k for k in ("data/state", "data/action", "meta/episode_ends") if k not in root]
    if missing:
        raise ConversionError(
            f"{src} lacks {missing}; a Diffusion Policy Push T replay buffer has data/state [F, 5], data/action [F, 2] "
            "and meta/episode_ends (other replay buffers, e.g. DP's robomimic ones, are not Push T)"
        )
    state = np.asarray(root["data/state"][...], dtype=np.float64)
    action = np.asarray(root["data/action"][...], dtype=np.float64)
    ends = np.asarray(root["meta/episode_ends"][...])
    if state.ndim != 2 or state.shape[1] != 5:
        raise ConversionError(
            f"{src}: data/state has shape {list(state.shape)}, expected [F, 5] (agent x, y, block x, y, angle); "
            "is this Push T's replay buffer?"
        )
    if action.shape != (len(state), 2):
        raise ConversionError(f"{src}: data/action has shape {list(action.shape)}, expected [{len(state)}, 2] (one target per state)")
    if ends.ndim != 1 or ends.dtype.kind not in "iu" or len(ends) == 0:
        raise ConversionError(f"{src}: meta/episode_ends must be a non-empty 1-D integer array, got {ends.dtype} {list(ends.shape)}")
    ends = ends.astype(np.int64)
    if ends[0] <= 0 or np.any(np.diff(ends) <= 0):
        raise ConversionError(f"{src}: meta/episode_ends must be strictly increasing from a positive first end; the buffer is damaged")
    if ends[-1] != len(state):
        raise ConversionError(
            f"{src}: meta/episode_ends ends at frame {ends[-1]} but data/state has {len(state)} frames; the buffer is "
            "incomplete or damaged (re-download or re-export it)"
        )
    for name, arr in (("data/state", state), ("data/action", action)):
        if not np.isfinite(arr).all():
            frame = int((~np.isfinite(arr)).any(-1).argmax())
            raise ConversionError(f"{src}: {name} has NaN or inf values (first at frame {frame})")
    pos = np.concatenate([state[:, :4].reshape(-1), action.reshape(-1)])
    lo, hi = float(pos.min()), float(pos.max())
    if lo < _PIXEL_RANGE[0] or hi > _PIXEL_RANGE[1] or hi - lo < 4.0:
        raise ConversionError(
            f"{src}: positions span [{lo:.3g}, {hi:.3g}], which is not pixels of Push T's 512 px workspace; "
            "the converter expects Diffusion Policy's raw replay buffer (undo any normalisation first)"
        )
    return state, action, ends


def pusht_from_dp_state(dp_state: np.ndarray, dp_action: np.ndarray) -> dict[str, np.ndarray]:
    """The env's canonical-scene observation and action for Diffusion Policy's state/action rows.

    Args:
        dp_state: [T, 5] agent x, y, block x, y, block angle (pixels, radians).
        dp_action: [T, 2] agent target x, y (pixels).

    Returns:
        ``pc`` float32 [T, 8, 3], ``state`` float32 [T, 9], ``action`` float32 [T, 3], as
        :class:`~equibot.envs.pusht.PushTEnv` (``scene=None``) observes them.
    """
    from equibot.envs.ood import SceneTransform
    from equibot.envs.pusht import WORKSPACE_CENTER, PushTGeometry, pose_points

    geom = PushTGeometry.from_transform(SceneTransform.identity(WORKSPACE_CENTER))
    dp_state = np.asarray(dp_state, dtype=np.float64)
    pc = np.stack([geom.sim_points_to_world(pose_points(s[2:5], geom.outline_local)) for s in dp_state])
    agent = geom.sim_points_to_world(geom.layout(dp_state[:, :2]))
    # the goal as PushTEnv.reset computes it
    x, y, theta = geom.goal_pose
    goal_pos = geom.sim_points_to_world(np.array([x, y]))
    goal_axis = geom.sim_to_world.rotation @ np.array([-math.sin(theta), math.cos(theta), 0.0])
    goal = np.broadcast_to(np.concatenate([goal_pos, goal_axis]), (len(dp_state), 6))
    action = np.concatenate([np.asarray(dp_action, dtype=np.float64), np.zeros((len(dp_action), 1))], axis=1)
    return {
        "pc": pc.astype(np.float32),
        "state": np.concatenate([agent, goal], axis=1).astype(np.float32),
        "action": action.astype(np.float32),
    }


def convert_dp_zarr(src: str | os.PathLike, out: str | os.PathLike, task: str = "pusht", overwrite: bool = False,
                    progress: bool = True, max_episodes: int | None = None,
                    _after_episode: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Convert a Diffusion Policy Push T replay buffer into an episode store for ``task`` (``"pusht"``).

    Nothing is written at ``out`` unless every episode converts (see :mod:`._common`).
    Returns ``{"episodes", "frames", "out"}``.

    Raises:
        ConversionError: any problem with the source, the task or the target (named, with the fix).
    """
    from tqdm.auto import tqdm

    from equibot.tasks import get_task

    if task != "pusht":
        raise ConversionError(
            f"--from dp-zarr converts Diffusion Policy's Push T replay buffers only, so --task must be pusht (got {task!r}); "
            "for robomimic tasks convert robomimic's HDF5 with --from robomimic-hdf5"
        )
    spec = get_task(task)
    state, action, ends = read_dp_replay(src)
    if max_episodes is not None:
        ends = ends[: max(1, int(max_episodes))]
    starts = np.concatenate([[0], ends[:-1]])
    generator = {"converted_from": "diffusion_policy.zarr", "source": str(Path(src).resolve()), "task": task,
                 "source_episodes": int(len(ends)), "goal_pose": [256.0, 256.0, math.pi / 4],
                 "dropped": ["data/img", "data/keypoint"]}
    with staged_store(out, spec.state_layout, spec.action_layout, spec.num_points, generator,
                      extra_keys={"dp_state": ((5,), np.float32), "source_episode": ((), np.int64)},
                      overwrite=overwrite) as store:
        for i, (a, b) in enumerate(tqdm(list(zip(starts, ends)), desc="dp-zarr -> store", unit="episode",
                                        disable=not progress, dynamic_ncols=True)):
            ep = pusht_from_dp_state(state[a:b], action[a:b])
            store.append_episode(**ep, dp_state=state[a:b].astype(np.float32),
                                 source_episode=np.full(b - a, i, dtype=np.int64))
            if _after_episode is not None:
                _after_episode(i)
        frames = store.num_frames
    return {"episodes": int(len(ends)), "frames": int(frames), "out": str(out)}
