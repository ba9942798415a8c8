"""Robomimic's Can and Square tasks (robosuite ``PickPlaceCan`` / ``NutAssemblySquare``), point-cloud observations.

First version: one Panda arm, robosuite's default composite controller for the Panda (an OSC_POSE
arm controller, ``input_type="delta"``, ``input_ref_frame="base"``, plus the simple grip
controller), control at robosuite's default ``control_freq = 20`` Hz (``CONTROL_DT = 0.05`` s per
action). robosuite must be installed (it is an optional dependency); importing this module does
not import robosuite, constructing :class:`RobomimicEnv` does.

Observation ``{"pc": float32 [M, 3], "state": float32 [13]}``, everything in the world frame
(metres):

- ``pc``: a segmented object point cloud. The scene is rendered from ``camera`` (default
  ``agentview``) with :class:`mujoco.Renderer` as a depth image and a per-geom segmentation image;
  the pixels whose geom belongs to a target body (or one of its descendants) are unprojected to
  world coordinates with the camera's intrinsics (``model.cam_fovy``, the vertical field of view,
  square pixels) and extrinsics (``data.cam_xpos``, ``data.cam_xmat``; a MuJoCo camera looks along
  the -z axis of its frame with y up). Target bodies: ``Can_main`` for ``task="can"``;
  ``SquareNut_main`` and the square peg ``peg1`` for ``task="square"``. With ``num_points=None``
  all visible object points are returned (M varies; the policy subsamples: 256 for Can, 512 for
  Square in the paper); with ``num_points=N`` the cloud is resampled to exactly N points with the
  env RNG (without replacement when at least N points are visible, with replacement otherwise).
  An empty cloud (object out of view or fully occluded) raises :class:`RuntimeError`.
- ``state``: laid out by :data:`ROBOMIMIC_STATE_LAYOUT` (``equibot.layouts.EEF_STATE``): the
  end-effector (grip site) position, the x and z columns of its rotation matrix, the gravity
  direction (0, 0, -1), and the gripper opening in [0, 1] (the two finger joints' separation,
  normalised by their joint ranges: 0 closed, 1 fully open).

Action: float [7] laid out by :data:`ROBOMIMIC_ACTION_LAYOUT` (``EEF_VELOCITY_ACTION``):
``(gripper, vx, vy, vz, wx, wy, wz)``:

- ``gripper`` in [0, 1]: >= 0.5 closes (robosuite gripper action +1), < 0.5 opens (-1);
- ``v``: end-effector linear velocity in the world frame, m/s;
- ``w``: end-effector angular velocity in the world frame (axis-angle rate), rad/s.

Mapping onto robosuite's OSC delta action (in [-1, 1], scaled by the controller's ``output_max``,
0.05 m and 0.5 rad per step for the default Panda config; the values are read from the controller):
the velocities are held for one control step, ``Δp = v · CONTROL_DT`` and the rotation vector
``Δr = w · CONTROL_DT`` (world frame), rotated into the controller's base frame (``R_baseᵀ Δp``,
``R_baseᵀ Δr``; the controller composes its delta rotation in the base frame) and divided by
``output_max``, then clipped to [-1, 1]. Hence the largest achievable speeds are 1 m/s and 10 rad/s;
larger commands saturate per component. The OSC sets its goal relative to the *achieved* pose each
step (robosuite's default ``goal_update_mode``), so the achieved motion lags the command (measured:
0.2 m/s up for 10 steps raises the EEF ~2.3 cm, not 10 cm; 1 rad/s about z for 10 steps turns it
~6°, not 29°); the commanded velocity is the policy's interface, as in the paper's demonstrations.

``info``: ``success`` from robosuite's ``_check_success()``, ``score`` = 1.0 if success else 0.0.
Episodes are truncated after ``horizon`` steps (default 400 for both tasks, robomimic's rollout
horizon for Can and Square at 20 Hz); ``terminated`` is set on success.

Reset determinism: ``reset(seed=s)`` seeds the env RNG (``self.np_random``, gymnasium's), draws a
32-bit seed from it, and seeds numpy's *global* RNG with that seed just before calling robosuite's
``reset()`` (robosuite's ``UniformRandomSampler`` draws object placements from ``np.random``;
its ``env.rng`` is reseeded too); the previous global numpy state is restored afterwards. The
robosuite env is created with ``hard_reset=False`` so the MuJoCo model (and the renderer) persist
across resets. The same seed therefore gives the same initial scene, and the same actions give
the same observations.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from equibot.envs.actions import check_action
from equibot.layouts import EEF_STATE, EEF_VELOCITY_ACTION

__all__ = [
    "RobomimicEnv",
    "ROBOMIMIC_STATE_LAYOUT",
    "ROBOMIMIC_ACTION_LAYOUT",
    "TASKS",
    "CONTROL_HZ",
    "CONTROL_DT",
    "unproject_depth",
]

ROBOMIMIC_STATE_LAYOUT = EEF_STATE
ROBOMIMIC_ACTION_LAYOUT = EEF_VELOCITY_ACTION

CONTROL_HZ = 20
CONTROL_DT = 1.0 / CONTROL_HZ

#: task -> (robosuite env name, target body names for the point cloud, default horizon, paper's N)
TASKS: dict[str, dict[str, Any]] = {
    "can": {"env_name": "PickPlaceCan", "bodies": ("Can_main",), "horizon": 400, "paper_points": 256},
    "square": {
        "env_name": "NutAssemblySquare",
        "bodies": ("SquareNut_main", "peg1"),
        "horizon": 400,
        "paper_points": 512,
    },
}

_MJOBJ_GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM


def unproject_depth(depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray,
                    rows: np.ndarray | None = None, cols: np.ndarray | None = None) -> np.ndarray:
    """World points [K, 3] of depth pixels (all pixels, or the given ``rows``/``cols``).

    ``depth`` [H, W] is MuJoCo's linear depth (distance along the camera's viewing axis, metres);
    ``fovy_deg`` the vertical field of view; ``cam_pos`` [3], ``cam_mat`` [3, 3] the camera frame in
    the world (MuJoCo convention: the camera looks along its -z axis, y up, x right).
    """
    h, w = depth.shape
    if rows is None or cols is None:
        rows, cols = np.indices((h, w)).reshape(2, -1)
    f = 0.5 * h / np.tan(np.deg2rad(fovy_deg) / 2.0)
    d = depth[rows, cols].astype(np.float64)
    x = (cols + 0.5 - 0.5 * w) / f * d
    y = -(rows + 0.5 - 0.5 * h) / f * d
    p_cam = np.stack([x, y, -d], axis=-1)
    return p_cam @ np.asarray(cam_mat, dtype=np.float64).reshape(3, 3).T + np.asarray(cam_pos, dtype=np.float64)


class RobomimicEnv(gym.Env):
    """Robomimic Can / Square with a segmented object point cloud and 13-d EEF state (see module doc)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str = "can",
        num_points: int | None = None,
        camera: str = "agentview",
        image_size: tuple[int, int] = (240, 320),
        horizon: int | None = None,
    ):
        if task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
        if num_points is not None and int(num_points) < 1:
            raise ValueError(f"num_points must be a positive integer or None, got {num_points}")
        if len(image_size) != 2 or min(int(s) for s in image_size) < 1:
            raise ValueError(f"image_size must be (height, width) with positive entries, got {image_size}")
        spec = TASKS[task]
        self.task = task
        self.num_points = None if num_points is None else int(num_points)
        self.camera = camera
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.horizon = int(spec["horizon"] if horizon is None else horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {horizon}")

        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco  # noqa: F401  (after MUJOCO_GL is set)
        import robosuite as suite

        self._mujoco = mujoco
        self._suite_env = suite.make(
            spec["env_name"],
            robots="Panda",
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            control_freq=CONTROL_HZ,
            ignore_done=True,  # the horizon is ours
            hard_reset=False,  # keep the MuJoCo model (and our renderer) across resets
        )
        env = self._suite_env
        self._robot = env.robots[0]
        self._arm_ctrl = self._robot.part_controllers["right"]
        out_max = np.asarray(self._arm_ctrl.output_max, dtype=np.float64)
        self._out_max_pos, self._out_max_rot = out_max[:3], out_max[3:6]
        self._renderer = None
        self._model_ptr = None
        self._setup_model()

        self.action_space = spaces.Box(-np.inf, np.inf, shape=(ROBOMIMIC_ACTION_LAYOUT.size,), dtype=np.float32)
        if self.num_points is None:
            pc_space = spaces.Sequence(spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32), stack=True)
        else:
            pc_space = spaces.Box(-np.inf, np.inf, shape=(self.num_points, 3), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "pc": pc_space,
                "state": spaces.Box(-np.inf, np.inf, shape=(ROBOMIMIC_STATE_LAYOUT.size,), dtype=np.float32),
            }
        )
        self._steps = 0
        self._has_reset = False

    # ------------------------------------------------------------------ model bookkeeping
    def _setup_model(self) -> None:
        mujoco = self._mujoco
        model = self._suite_env.sim.model._model
        if self._model_ptr is model:
            return
        self._model_ptr = model
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera)
        if cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"camera {self.camera!r} not in the model; available: {names}")
        self._cam_id = cam_id
        targets = []
        for name in TASKS[self.task]["bodies"]:
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if bid < 0:
                raise RuntimeError(f"body {name!r} not found in the {TASKS[self.task]['env_name']} model")
            targets.append(bid)
        # geoms of the target bodies and their descendants
        in_target = np.zeros(model.nbody, dtype=bool)
        for b in range(model.nbody):
            a = b
            while True:
                if a in targets:
                    in_target[b] = True
                    break
                if a == 0:
                    break
                a = int(model.body_parentid[a])
        self._target_body_ids = tuple(targets)
        self._target_geom = in_target[np.asarray(model.geom_bodyid)]
        if self._renderer is not None:
            self._renderer.close()
        h, w = self.image_size
        if h > model.vis.global_.offheight or w > model.vis.global_.offwidth:
            model.vis.global_.offheight = max(h, model.vis.global_.offheight)
            model.vis.global_.offwidth = max(w, model.vis.global_.offwidth)
        self._renderer = mujoco.Renderer(model, h, w)
        fingers = [model.joint(j).id for j in self._robot.gripper["right"].joints]
        self._finger_qadr = np.array([model.jnt_qposadr[j] for j in fingers])
        rng = np.array([model.jnt_range[j] for j in fingers], dtype=np.float64)
        self._finger_range = rng
        self._eef_site = int(self._robot.eef_site_id["right"])

    # ------------------------------------------------------------------ observations
    def _render_pc(self) -> np.ndarray:
        model = self._suite_env.sim.model._model
        data = self._suite_env.sim.data._data
        r = self._renderer
        r.enable_depth_rendering()
        r.update_scene(data, camera=self._cam_id)
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        r.update_scene(data, camera=self._cam_id)
        seg = r.render()
        r.disable_segmentation_rendering()
        obj_id, obj_type = seg[..., 0], seg[..., 1]
        is_geom = (obj_type == _MJOBJ_GEOM) & (obj_id >= 0)
        mask = np.zeros(obj_id.shape, dtype=bool)
        mask[is_geom] = self._target_geom[obj_id[is_geom]]
        rows, cols = np.nonzero(mask)
        if rows.size == 0:
            raise RuntimeError(
                f"the {self.task} object point cloud is empty: no pixel of bodies "
                f"{list(TASKS[self.task]['bodies'])} is visible from camera {self.camera!r}"
            )
        pts = unproject_depth(
            depth, float(model.cam_fovy[self._cam_id]), data.cam_xpos[self._cam_id], data.cam_xmat[self._cam_id], rows, cols
        )
        if self.num_points is not None:
            n = self.num_points
            idx = self.np_random.choice(len(pts), size=n, replace=len(pts) < n)
            pts = pts[idx]
        return pts.astype(np.float32)

    def _state(self) -> np.ndarray:
        data = self._suite_env.sim.data._data
        pos = np.array(data.site_xpos[self._eef_site], dtype=np.float64)
        rot = np.array(data.site_xmat[self._eef_site], dtype=np.float64).reshape(3, 3)
        q = np.array(data.qpos[self._finger_qadr], dtype=np.float64)
        lo, hi = self._finger_range[:, 0], self._finger_range[:, 1]
        # joint1 opens towards its upper limit, joint2 (mirrored) towards its lower limit
        span = hi - lo
        open1 = (q[0] - lo[0]) / span[0]
        open2 = (hi[1] - q[1]) / span[1]
        gripper = float(np.clip(0.5 * (open1 + open2), 0.0, 1.0))
        state = np.concatenate([pos, rot[:, 0], rot[:, 2], [0.0, 0.0, -1.0], [gripper]])
        return state.astype(np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        return {"pc": self._render_pc(), "state": self._state()}

    def _info(self) -> dict[str, Any]:
        success = bool(self._suite_env._check_success())
        return {"success": success, "score": 1.0 if success else 0.0}

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        sub_seed = int(self.np_random.integers(0, 2**32 - 1))
        saved = np.random.get_state()
        try:
            np.random.seed(sub_seed)
            self._suite_env.rng = np.random.default_rng(sub_seed)
            self._suite_env.reset()
        finally:
            np.random.set_state(saved)
        self._setup_model()
        self._steps = 0
        self._has_reset = True
        return self._obs(), self._info()

    def _validate_action(self, action: Any) -> np.ndarray:
        return check_action(
            action, 7,
            "(gripper in [0, 1] (>= 0.5 closes), linear velocity vx, vy, vz in m/s, angular velocity wx, wy, wz in rad/s, world frame)",
            f"Robomimic {self.task}",
        )

    def to_robosuite_action(self, action: Any) -> np.ndarray:
        """The robosuite OSC_POSE + gripper action [7] for a (validated) world-frame velocity action."""
        a = self._validate_action(action)
        _, base_ori = self._robot.composite_controller.get_controller_base_pose(controller_name="right")
        r_base = np.asarray(base_ori, dtype=np.float64).reshape(3, 3)
        dpos = r_base.T @ (a[1:4] * CONTROL_DT)
        drot = r_base.T @ (a[4:7] * CONTROL_DT)
        arm = np.concatenate([dpos / self._out_max_pos, drot / self._out_max_rot])
        grip = 1.0 if a[0] >= 0.5 else -1.0
        return np.concatenate([np.clip(arm, -1.0, 1.0), [grip]])

    def step(self, action: Any):
        a = self._validate_action(action)
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        rs_action = self.to_robosuite_action(a)
        self._suite_env.step(rs_action)
        self._steps += 1
        obs = self._obs()
        info = self._info()
        terminated = info["success"]
        truncated = self._steps >= self.horizon
        return obs, float(info["score"]), terminated, truncated, info

    @property
    def suite_env(self):
        """The wrapped robosuite environment."""
        return self._suite_env

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._suite_env.close()
