"""Robomimic's Can and Square tasks (robosuite ``PickPlaceCan`` / ``NutAssemblySquare``), point-cloud observations.

One Panda arm, robosuite's default composite controller for the Panda (an OSC_POSE arm controller,
``input_type="delta"``, ``input_ref_frame="base"``, plus the simple grip controller), control at
robosuite's default ``control_freq = 20`` Hz (``CONTROL_DT = 0.05`` s per action). robosuite must
be installed (it is an optional dependency); importing this module does not import robosuite,
constructing :class:`RobomimicEnv` does. The cloud is rendered offscreen: on a machine without a
display, set ``MUJOCO_GL`` (e.g. ``egl``) or call :func:`equibot.runtime.use_offscreen_rendering`
before the first environment is built (the ``equibot`` command does); the constructor leaves the
process environment alone and raises a :class:`RuntimeError` saying so when neither was done.

Observation ``{"pc": float32 [M, 3], "state": float32 [13]}``, everything in the world frame
(metres):

- ``pc``: a segmented object point cloud. The scene is rendered from ``camera`` (default
  ``agentview``) with :class:`mujoco.Renderer` as a depth image and a per-geom segmentation image
  (both from one draw, :mod:`equibot.envs.mujoco_camera`);
  the pixels whose geom belongs to a target body (or one of its descendants) are unprojected to
  world coordinates with the camera's intrinsics (``model.cam_fovy``, the vertical field of view,
  square pixels) and extrinsics (``data.cam_xpos``, ``data.cam_xmat``; a MuJoCo camera looks along
  the -z axis of its frame with y up). The target bodies come in groups, each group one object:
  Can observes the can (``Can_main``) **and the goal bin** (``bin2``); Square observes the nut
  (``SquareNut_main``) and the square peg (``peg1``). The goal bin is in Can's cloud for the
  reason the goal is in Push T's: a policy that is equivariant to translation (EquiBot centres
  every input on the cloud's centroid) cannot know where to carry a can whose destination it
  does not see. With ``num_points=None`` all visible object pixels are returned (M varies); with
  ``num_points=N`` the cloud has exactly N points, split evenly between the groups (the first
  groups get the remainder), each group's share drawn with the env RNG from its visible pixels
  (without replacement when it has enough, with replacement otherwise). The even split keeps the
  small object dense: the can covers ~200 pixels at 240 x 320, the bin ~20x as many. Points
  below the table top (``TASKS[task]["table_z"]``; the goal bin's legs) are dropped. An object
  that no pixel sees (the arm over the can, the nut inside the gripper, an object knocked out of
  view) is observed where it was last seen (its last visible points) and ``info["occluded_objects"]``
  counts such objects; at reset every object must be visible, or :class:`RuntimeError` is raised.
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

Skipping the camera: with ``env.observe_clouds = False`` a :meth:`step` does not render; its
observation holds the last rendered ``pc`` again (the ``state`` is always current), draws nothing
from the env's RNG and leaves ``info["occluded_objects"]`` at the last render's count. :meth:`reset`
always renders. Evaluation (:func:`equibot.evaluation.rollout.evaluate`) turns it off for the steps
whose cloud no policy window will contain, as for the mobile tasks.

``info``: ``success`` from robosuite's ``_check_success()``, ``score`` = 1.0 if success else 0.0.
Episodes are truncated after ``horizon`` steps (default 400 for both tasks, robomimic's rollout
horizon for Can and Square at 20 Hz); ``terminated`` is set on success.

OOD scenes (``scene=``, the shared setups of :mod:`equibot.envs.ood`). Moving the *whole* scene
rigidly (table, bins, objects, robot base and camera together) by a yaw about the vertical axis
and a translation changes nothing in the physics (gravity is vertical) and nothing in the
rendered images; all it changes is the coordinates in which the observation is written. The env
therefore simulates the canonical scene and reports the observation in the moved frame: with the
episode's transform ``g`` (drawn at reset, :meth:`SceneRandomization.sample` with the scene
centre :data:`TASKS` ``[task]["center"]`` and a 1 m position unit), ``pc -> g·pc``,
``state -> g·state`` (through :data:`ROBOMIMIC_STATE_LAYOUT`) and each action is mapped back by
``g⁻¹`` before it reaches the controller. R and P are thus exactly the physical setups. A uniform
scale ``s`` (``S_uniform``, ``RSP_uniform``) is the whole scene, robot included, ``s`` times
larger with unchanged dynamics, i.e. a change of length unit (linear velocities scale by ``s``,
angular ones do not). Non-uniform scale (``S``, ``RSP``) has no such exact form: scaling the
objects alone would need new models, and above 1.2x the can no longer fits the Panda's 8 cm
gripper, so those setups are refused with an error that names the uniform variants.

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
import sys
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from equibot.envs.actions import check_action
from equibot.envs.mujoco_camera import render_depth_and_segmentation
from equibot.envs.ood import SceneRandomization, SceneTransform, resolve_scene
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

#: Scene size used as the position unit of the OOD offset (metres): the "P" setup moves the scene by
#: N(0, (0.5 m)^2) per horizontal axis, as the reference does on its 1 m scenes.
SCENE_SIZE = 1.0

#: task -> robosuite env name, the point-cloud body groups (one object each), the default horizon,
#: the paper's number of points, and the scene centre (world, m) about which OOD yaw/scale act.
TASKS: dict[str, dict[str, Any]] = {
    "can": {
        "env_name": "PickPlaceCan",
        "bodies": (("Can_main",), ("bin2",)),
        "horizon": 400,
        "paper_points": 256,
        "center": (0.1, 0.0, 0.8),  # between the two bins, on the table top
        "table_z": 0.8,  # the bins' floor
    },
    "square": {
        "env_name": "NutAssemblySquare",
        "bodies": (("SquareNut_main",), ("peg1",)),
        "horizon": 400,
        "paper_points": 512,
        "center": (0.0, 0.0, 0.82),  # the table centre
        "table_z": 0.82,
    },
}

_MJOBJ_GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM


def _headless() -> bool:
    """True on Linux without a display, where MuJoCo's default backend (GLFW) cannot open a context."""
    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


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

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "can",
        num_points: int | None = None,
        camera: str = "agentview",
        image_size: tuple[int, int] = (240, 320),
        horizon: int | None = None,
        scene: SceneRandomization | str | None = None,
        render_mode: str | None = None,
    ):
        """
        Args:
            task: ``"can"`` or ``"square"``.
            num_points: points per cloud (None: every visible object pixel).
            camera: the MuJoCo camera that observes the scene.
            image_size: (height, width) of the depth/segmentation render.
            horizon: episode length in steps (default: robomimic's 400).
            scene: OOD setup (a setup name, a :class:`SceneRandomization` or None for the canonical
                scene); only rigid motions and uniform scale (see the module docstring).
            render_mode: ``"rgb_array"`` for :meth:`render` (an RGB frame for videos) or None.
        """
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
        scene = resolve_scene(scene)
        if scene is not None and not scene.is_similarity:
            raise ValueError(
                f"the robomimic {task} task supports only rigid motions and uniform scale of the whole scene "
                "(setups original, R, P, S_uniform, RSP_uniform): a non-uniform scale of the objects has no exact "
                "form here (see equibot.envs.robomimic); use 'S_uniform' or 'RSP_uniform' instead"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.scene = scene
        self.render_mode = render_mode
        self.center = np.asarray(spec["center"], dtype=np.float64)
        self._transform = SceneTransform.identity(self.center)
        self._g = self._transform.as_sim3()
        self._g_inv = self._g.inverse()

        if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules and _headless():
            raise RuntimeError(
                "RobomimicEnv renders offscreen, and MuJoCo picks its GL backend from MUJOCO_GL when it is first "
                "imported: set MUJOCO_GL=egl (or osmesa) in the environment, or call "
                "equibot.runtime.use_offscreen_rendering() before building the environment (the equibot command does)"
            )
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
        self._last_seen: list = []
        self._occluded: list[int] = []
        self._last_pc: np.ndarray | None = None
        #: False: :meth:`step` skips the camera and repeats the last rendered cloud (module docstring).
        self.observe_clouds = True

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
        # one geom -> group table: group index of the geoms of each target body and its
        # descendants, -1 elsewhere
        parent = np.asarray(model.body_parentid)
        body_group = np.full(model.nbody, -1, dtype=np.int64)
        for gi, names in enumerate(TASKS[self.task]["bodies"]):
            for name in names:
                bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
                if bid < 0:
                    raise RuntimeError(f"body {name!r} not found in the {TASKS[self.task]['env_name']} model")
                for b in range(model.nbody):
                    a = b
                    while a != 0 and a != bid:
                        a = int(parent[a])
                    if a == bid:
                        body_group[b] = gi
        self._num_groups = len(TASKS[self.task]["bodies"])
        self._geom_group = body_group[np.asarray(model.geom_bodyid)]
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
        depth, seg = render_depth_and_segmentation(self._renderer, data, self._cam_id)
        obj_id, obj_type = seg[..., 0], seg[..., 1]
        is_geom = (obj_type == _MJOBJ_GEOM) & (obj_id >= 0)
        group = np.full(obj_id.shape, -1, dtype=np.int64)
        group[is_geom] = self._geom_group[obj_id[is_geom]]
        rows, cols = np.nonzero(group >= 0)
        pix_group = group[rows, cols]
        pts = unproject_depth(
            depth, float(model.cam_fovy[self._cam_id]), data.cam_xpos[self._cam_id], data.cam_xmat[self._cam_id], rows, cols
        )
        # the goal bin's legs reach the floor under the table: keep the table top and what is on it
        keep = pts[:, 2] >= TASKS[self.task]["table_z"] - 0.005
        pts, pix_group = pts[keep], pix_group[keep]
        groups = [pts[pix_group == g] for g in range(self._num_groups)]
        # An object can vanish from the camera's view mid-episode (the arm over the can, the nut
        # in the gripper): it is then observed where it was last seen, as a depth camera's tracker
        # would, rather than ending the episode. At reset every object must be visible.
        self._occluded = [g for g in range(self._num_groups) if len(groups[g]) == 0]
        for g in self._occluded:
            if self._last_seen[g] is None:
                raise RuntimeError(
                    f"the {self.task} object point cloud has no pixel of bodies {list(TASKS[self.task]['bodies'][g])}: "
                    f"they are out of view of camera {self.camera!r} or fully occluded"
                )
            groups[g] = self._last_seen[g]
        for g in range(self._num_groups):
            self._last_seen[g] = groups[g]
        if self.num_points is not None:
            share = np.full(self._num_groups, self.num_points // self._num_groups)
            share[: self.num_points % self._num_groups] += 1
            groups = [
                grp[self.np_random.choice(len(grp), size=int(k), replace=len(grp) < k)] for grp, k in zip(groups, share)
            ]
        return np.concatenate(groups)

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
        return np.concatenate([pos, rot[:, 0], rot[:, 2], [0.0, 0.0, -1.0], [gripper]])

    def _obs(self, render: bool = True) -> dict[str, np.ndarray]:
        """The observation in the episode's scene frame (float32; see the module docstring);
        ``render=False`` repeats the last rendered cloud (no camera, no draw from the env's RNG)."""
        state = self._state()
        if not self._transform.is_identity:
            state = self._g.apply(ROBOMIMIC_STATE_LAYOUT, state)
        if render or self._last_pc is None:
            pc = self._render_pc()
            if not self._transform.is_identity:
                pc = self._g.apply_points(pc)
            self._last_pc = pc.astype(np.float32)
        return {"pc": self._last_pc.copy(), "state": state.astype(np.float32)}

    @property
    def scene_transform(self) -> SceneTransform:
        """The current episode's scene transform (canonical simulation frame -> observed frame)."""
        return self._transform

    def _info(self) -> dict[str, Any]:
        success = bool(self._suite_env._check_success())
        return {"success": success, "score": 1.0 if success else 0.0, "occluded_objects": len(self._occluded)}

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # Exactly one draw for the scene, whatever the setup, so that the same seed gives the same
        # objects under every setup (and R, P and RSP_uniform share their yaw / offset).
        transform = (self.scene or SceneRandomization()).sample(self.np_random, SCENE_SIZE, self.center)
        if options and options.get("scene_transform") is not None:
            transform = options["scene_transform"]
            if not isinstance(transform, SceneTransform):
                raise TypeError("options['scene_transform'] must be a SceneTransform")
        self._transform = transform
        self._g = transform.as_sim3()
        self._g_inv = self._g.inverse()
        sub_seed = int(self.np_random.integers(0, 2**32 - 1))
        saved = np.random.get_state()
        try:
            np.random.seed(sub_seed)
            self._suite_env.rng = np.random.default_rng(sub_seed)
            self._suite_env.reset()
        finally:
            np.random.set_state(saved)
        self._setup_model()
        self._last_seen = [None] * self._num_groups
        self._last_pc = None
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
        """The robosuite OSC_POSE + gripper action [7] for a velocity action in the scene frame."""
        a = self._validate_action(action)
        if not self._transform.is_identity:
            a = self._g_inv.apply(ROBOMIMIC_ACTION_LAYOUT, a)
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
        obs = self._obs(render=self.observe_clouds)
        info = self._info()
        terminated = info["success"]
        truncated = self._steps >= self.horizon
        return obs, float(info["score"]), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """An RGB uint8 frame [H, W, 3] from the observation camera (``render_mode="rgb_array"``)."""
        if self.render_mode != "rgb_array":
            return None
        if not self._has_reset:
            raise RuntimeError("call reset() before render()")
        r = self._renderer
        r.update_scene(self._suite_env.sim.data._data, camera=self._cam_id)
        return r.render().copy()

    @property
    def suite_env(self):
        """The wrapped robosuite environment."""
        return self._suite_env

    @property
    def eef_site_id(self) -> int:
        """MuJoCo site id of the arm's end-effector (``suite_env.sim.data.site_xpos[eef_site_id]``)."""
        return self._eef_site

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._suite_env.close()
