"""The shared PyBullet base of the mobile bimanual tasks (Cloth Folding, Object Covering, Box Closing).

Simulation. PyBullet in DIRECT mode (one private physics client per environment), deformable world
(``RESET_USE_DEFORMABLE_WORLD``) for tasks with cloth, gravity -9.8 m/s², a plane floor at z = 0.
Two Franka Panda arms (``franka_panda/panda.urdf`` from ``pybullet_data``) stand on holonomic mobile
bases. A base is modelled kinematically: the arm's root link is a fixed-base pose that translates
in x, y (z = 0, heading fixed per episode) and is moved every physics sub-step so that the
end-effector target stays ``REACH`` metres ahead of it along its heading, as the reference's
omnidirectional base does; the arm (joint position control through ``calculateInverseKinematics``)
takes care of the height and orientation. Robots do not appear in the point cloud.

Frames. *Canonical* is the task's own frame: the object at the scene centre ``WORKSPACE_CENTER``
(0, 0, 0) on the floor, sizes as in the paper. *World* is canonical transformed by the episode's
:class:`~equibot.envs.ood.SceneTransform` ``g`` (per-axis scale about the centre, yaw about the
vertical axis through it, xy offset with ``position_unit = WORKSPACE_SIZE`` = 1 m). Objects are
built physically at their world pose and scaled size; robot start poses, base headings and the
camera move with the scene (the camera's distance grows with the largest scale), so the cloud is
never cropped. Observations and actions are in the world frame.

Action, float [14] (:data:`ACTION_LAYOUT`, the project's ``eef_velocity_action_layout(2)``), per
robot ``i`` in order 0, 1: ``(gripper, vx, vy, vz, wx, wy, wz)``:

- ``gripper`` in [0, 1]: >= 0.5 closes the gripper (and grasps a cloth vertex within
  ``GRASP_RADIUS`` of the end-effector, through a soft-body anchor, if the task has a cloth),
  < 0.5 opens it (and releases the anchor);
- ``v``: end-effector linear velocity in m/s, world frame;
- ``w``: end-effector angular velocity in rad/s, world frame (axis · rate).

Each action is held for one control period (5 Hz, 0.2 s): the end-effector target moves at
constant velocity over the physics sub-steps (``sim_hz / 5`` of them) and rotates by ``exp(w·t)``;
its height is kept above ``MIN_EEF_HEIGHT``. Targets integrate the commands (so a free arm does not
drift or sag), but never lead the measured end-effector by more than ``MAX_LEAD``, so an obstructed
arm does not wind up and lunge when it comes free.

Observation ``{"pc": float32 [num_points, 3], "state": float32 [26]}``: ``pc`` is the segmented
object cloud (objects only) of one depth camera (TinyRenderer, 240 × 240, depth unprojected to
world coordinates), randomly subsampled with the env's RNG to ``num_points`` (with replacement
only when fewer pixels see the objects); ``state`` (:data:`STATE_LAYOUT`) is per robot the 13-d
proprioception: end-effector position, x and z columns of its rotation matrix, gravity direction
(0, 0, -1), gripper opening in [0, 1] (1 fully open).

Skipping the camera: with ``env.observe_clouds = False`` a :meth:`step` does not render; its
observation holds the last rendered ``pc`` again (the ``state`` is always current) and draws nothing
from the env's RNG. :meth:`reset` always renders. The camera is about 60 % of a Box Closing step and
a policy that executes 8 actions per chunk from 2 observations reads only 2 of every 8 clouds, so
evaluation (:func:`equibot.evaluation.rollout.evaluate`) turns it off for the steps whose cloud no
policy window will contain.

``info``: ``score`` (the task's reward in [0, 1], also the step reward), ``max_score``,
``success`` (score >= ``success_threshold``) and ``cloud_points`` (pixels that saw an object, in
the last rendered image).
Episodes have a fixed length (``truncated`` at ``horizon``; never ``terminated``), as in the
paper, whose evaluation uses the final reward.

Subclasses define the scene (:meth:`_sample_canonical`, :meth:`_build_scene`), the robots' start
poses (:meth:`_robot_starts`), the reward (:meth:`_score`), the camera (``camera``) and the expert's
waypoint sketch (:meth:`expert_sketch`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import pybullet as p
import pybullet_data
from gymnasium import spaces
from pybullet_utils.bullet_client import BulletClient

from equibot.envs.actions import check_action
from equibot.envs.ood import SceneRandomization, SceneTransform, resolve_scene
from equibot.layouts import eef_state_layout, eef_velocity_action_layout

__all__ = [
    "MobileBimanualEnv",
    "CameraSpec",
    "Waypoint",
    "STATE_LAYOUT",
    "ACTION_LAYOUT",
    "WORKSPACE_CENTER",
    "WORKSPACE_SIZE",
    "CONTROL_HZ",
    "NUM_ROBOTS",
]

NUM_ROBOTS = 2
STATE_LAYOUT = eef_state_layout(NUM_ROBOTS)  # 26-d
ACTION_LAYOUT = eef_velocity_action_layout(NUM_ROBOTS)  # 14-d
#: Scene centre (canonical and, before the P offset, world), on the floor: scale and yaw act about it.
WORKSPACE_CENTER = np.zeros(3)
#: Scene size in metres: the unit of the P offset (std 0.5 · 1 m, as the reference).
WORKSPACE_SIZE = 1.0
CONTROL_HZ = 5

PANDA_URDF = "franka_panda/panda.urdf"
ARM_JOINTS = list(range(7))
FINGER_JOINTS = [9, 10]
HAND_LINK = 8  # panda_hand: has a collision shape, so soft-body anchors attach to it
EEF_LINK = 11  # panda_grasptarget: between the fingertips
ARM_FORCES = [87.0] * 4 + [12.0] * 3
ARM_POSITION_GAINS = [0.5] * 7
FINGER_OPEN = 0.04  # per finger, metres
ARM_LOWER = [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671]
ARM_UPPER = [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671]
# A comfortable elbow-up posture with the hand pointing down about half a metre ahead; IK's null
# space pulls towards it, which keeps the solutions continuous from step to step.
ARM_REST = [0.0, 0.35, 0.0, -2.1, 0.0, 2.45, math.pi / 4]

#: Distance (m) from the mobile base's root to the end-effector target, along the base heading.
REACH = 0.5
#: Largest distance (m) by which the end-effector target may lead the measured end-effector.
MAX_LEAD = 0.05
#: Lowest end-effector target height (m above the floor).
MIN_EEF_HEIGHT = 0.005
#: A closing gripper grasps the nearest cloth vertex if it lies within this distance (m) of the EEF.
GRASP_RADIUS = 0.05
#: The canonical end-effector orientation: z axis pointing down, x axis along the base heading.
_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class CameraSpec:
    """The task's observation camera in the canonical scene.

    The eye sits ``distance`` metres from ``target`` (canonical, [3]) in the direction of azimuth
    ``azimuth_deg`` (from the +x axis, counter-clockwise) and elevation ``elevation_deg`` above the
    horizon. In a transformed scene the target is mapped by ``g``, the azimuth turns with the yaw
    and the distance grows with the largest scale.
    """

    target: tuple[float, float, float]
    azimuth_deg: float
    elevation_deg: float
    distance: float
    fov_deg: float = 40.0
    resolution: int = 240
    near: float = 0.05
    far: float = 20.0


@dataclass
class Waypoint:
    """One point of an expert's sketch: both robots' canonical end-effector positions [2, 3], the
    gripper commands [2] held while moving there, and the travel speed (canonical m/s)."""

    pos: np.ndarray
    grip: tuple[float, float] = (0.0, 0.0)
    speed: float = 0.1


@dataclass
class _Robot:
    uid: int
    heading: float  # world yaw of the base (rad): the direction from base to end-effector target
    target_pos: np.ndarray  # world [3]
    target_quat: tuple  # world (x, y, z, w)
    grip_closed: bool = False
    anchor: int | None = None
    base_z: float = 0.0
    joint_targets: list = field(default_factory=lambda: list(ARM_REST))


def _quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a proper rotation matrix [3, 3] (Shepperd's method, numerically stable)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return (x, y, z, w)


def _quat_rotvec(w: np.ndarray) -> tuple[float, float, float, float]:
    """The quaternion (x, y, z, w) of the rotation vector ``w`` (axis · angle in rad)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return (0.0, 0.0, 0.0, 1.0)
    axis = w / angle
    s = math.sin(angle / 2)
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2))


def _quat_mul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product a ⊗ b of (x, y, z, w) quaternions (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


class MobileBimanualEnv(gym.Env):
    """Two mobile Franka arms and a task's objects in PyBullet (see the module docstring).

    Args:
        scene: the OOD randomisation (a :class:`SceneRandomization`, a setup name of
            :data:`~equibot.envs.ood.OOD_SETUPS`, or None for the canonical scene), drawn from the
            env's RNG at every reset (``position_unit = 1 m``, centre (0, 0, 0)).
        num_points: points of the observed cloud.
        horizon: episode length in control steps (None: the task's default).
        render_mode: ``"rgb_array"`` or None; :meth:`render` returns the observation camera's RGB.
        seed: seeds the env's RNG now (``reset(seed=...)`` reseeds it).

    ``reset(options={"scene_transform": SceneTransform})`` forces the episode's transform.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    # ---- task configuration (subclasses override) -----------------------------------------
    task_name: str = "mobile"
    default_horizon: int = 50
    sim_hz: int = 360
    deformable: bool = True
    camera: CameraSpec = CameraSpec(target=(0.0, 0.0, 0.05), azimuth_deg=-90.0, elevation_deg=75.0, distance=1.0)
    success_threshold: float = 0.9

    def __init__(
        self,
        scene: SceneRandomization | str | None = None,
        num_points: int = 1024,
        horizon: int | None = None,
        render_mode: str | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        scene = resolve_scene(scene)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        horizon = self.default_horizon if horizon is None else int(horizon)
        if horizon < 1:
            raise ValueError(f"horizon must be a positive number of steps, got {horizon}")
        if int(num_points) < 1:
            raise ValueError(f"num_points must be positive, got {num_points}")
        if self.sim_hz % CONTROL_HZ:
            raise ValueError(f"sim_hz ({self.sim_hz}) must be a multiple of the control rate {CONTROL_HZ} Hz")
        self.scene = scene
        self.num_points = int(num_points)
        self.horizon = horizon
        self.render_mode = render_mode
        self.substeps = self.sim_hz // CONTROL_HZ

        self.observation_space = spaces.Dict(
            {
                "pc": spaces.Box(-np.inf, np.inf, shape=(self.num_points, 3), dtype=np.float32),
                "state": spaces.Box(-np.inf, np.inf, shape=(STATE_LAYOUT.size,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-np.inf, np.inf, shape=(ACTION_LAYOUT.size,), dtype=np.float64)

        self._client = BulletClient(connection_mode=p.DIRECT)
        self._client.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._transform: SceneTransform | None = None
        self._params: dict[str, Any] = {}
        self._robots: list[_Robot] = []
        self._object_ids: list[int] = []
        self._cloth_id: int | None = None
        self._steps = 0
        self._score_now = 0.0
        self._max_score = 0.0
        self._cloud_points = 0
        self._last_pc: np.ndarray | None = None
        #: False: :meth:`step` skips the camera and repeats the last rendered cloud (module docstring).
        self.observe_clouds = True
        self._view: list | None = None
        self._proj: list | None = None
        if seed is not None:
            super().reset(seed=seed)

    # ---- frames -------------------------------------------------------------------------------
    @property
    def sim(self) -> BulletClient:
        """The env's own PyBullet client (use it, never the global ``pybullet`` module)."""
        return self._client

    @property
    def scene_transform(self) -> SceneTransform:
        """The episode's SceneTransform (canonical -> world)."""
        if self._transform is None:
            raise RuntimeError("the environment has not been reset; call env.reset() first")
        return self._transform

    @property
    def params(self) -> dict[str, Any]:
        """The episode's canonical parameters (drawn at reset, before the scene transform)."""
        return self._params

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Canonical positions [..., 3] -> world positions [..., 3] (float64)."""
        return self.scene_transform.apply_points(points)

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """World positions [..., 3] -> canonical positions [..., 3] (float64)."""
        return self.scene_transform.inverse_apply_points(points)

    def world_quat(self, canonical_yaw: float = 0.0) -> tuple:
        """The world orientation quaternion of an object with canonical yaw ``canonical_yaw``."""
        return self._client.getQuaternionFromEuler([0.0, 0.0, canonical_yaw + self.scene_transform.yaw])

    # ---- task hooks -----------------------------------------------------------------------------
    def _sample_canonical(self, rng: np.random.Generator) -> dict[str, Any]:
        """The episode's random canonical parameters (drawn before the scene transform)."""
        return {}

    def _build_scene(self) -> None:
        """Load the task's objects at their world pose; set ``_object_ids`` (and ``_cloth_id``)."""
        raise NotImplementedError

    def _robot_starts(self) -> list[tuple[np.ndarray, float]]:
        """Per robot: canonical end-effector start position [3] and canonical base heading (rad)."""
        raise NotImplementedError

    def _score(self) -> float:
        """The task's reward in [0, 1] for the current simulation state."""
        raise NotImplementedError

    def expert_sketch(self) -> list[Waypoint]:
        """The scripted demonstrator's waypoints for this episode (canonical coordinates)."""
        raise NotImplementedError

    # ---- gym API --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        rng = self.np_random
        # Canonical parameters first, then exactly one scene draw: the same seed gives the same
        # canonical episode under every scene setup.
        self._params = self._sample_canonical(rng)
        transform = (self.scene or SceneRandomization()).sample(rng, WORKSPACE_SIZE, WORKSPACE_CENTER)
        if options.get("scene_transform") is not None:
            transform = options["scene_transform"]
            if not isinstance(transform, SceneTransform):
                raise TypeError("options['scene_transform'] must be a SceneTransform")
        self._transform = transform

        c = self._client
        c.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD if self.deformable else 0)
        c.setGravity(0, 0, -9.8)
        c.setTimeStep(1.0 / self.sim_hz)
        c.loadURDF("plane.urdf")
        self._object_ids, self._cloth_id = [], None
        self._build_scene()
        self._robots = [self._load_robot(pos, heading) for pos, heading in self._robot_starts()]
        self._setup_camera()
        # One physics step lets the state take effect (PyBullet updates a soft body's render mesh
        # only when stepping, so the camera would not see the cloth before).
        c.stepSimulation()
        self._steps = 0
        self._score_now = self._score()
        self._max_score = self._score_now
        return self._obs(), self._info()

    def step(self, action: Any):
        a = check_action(
            action,
            ACTION_LAYOUT.size,
            "per robot 0, 1: (gripper in [0, 1] (>= 0.5 closes), linear velocity vx, vy, vz in m/s, "
            "angular velocity wx, wy, wz in rad/s, world frame)",
            f"{type(self).__name__}",
        )
        if self._transform is None:
            raise RuntimeError("the environment has not been reset; call env.reset() first")
        a = a.reshape(NUM_ROBOTS, 7)
        dt = 1.0 / CONTROL_HZ
        plans = []
        for robot, (g, vx, vy, vz, wx, wy, wz) in zip(self._robots, a):
            start = robot.target_pos.copy()
            end = start + np.array([vx, vy, vz]) * dt
            # An obstructed arm must not wind up: the target leads the measured EEF by at most MAX_LEAD.
            eef = self.eef_pose(robot)[0]
            lead = end - eef
            n = float(np.linalg.norm(lead))
            if n > MAX_LEAD:
                end = eef + lead * (MAX_LEAD / n)
            end[2] = max(end[2], MIN_EEF_HEIGHT)
            plans.append((start, end, robot.target_quat, np.array([wx, wy, wz]) * dt))
            self._set_gripper(robot, g >= 0.5)
        for k in range(1, self.substeps + 1):
            alpha = k / self.substeps
            for robot, (start, end, q0, rotvec) in zip(self._robots, plans):
                robot.target_pos = start + alpha * (end - start)
                robot.target_quat = _quat_mul(_quat_rotvec(alpha * rotvec), q0)
                self._drive(robot)
            self._client.stepSimulation()
        self._steps += 1
        self._score_now = self._score()
        self._max_score = max(self._max_score, self._score_now)
        truncated = self._steps >= self.horizon
        obs = self._obs() if self.observe_clouds else {"pc": self._last_pc.copy(), "state": self._state().astype(np.float32)}
        return obs, float(self._score_now), False, bool(truncated), self._info()

    def render(self) -> np.ndarray:
        """The observation camera's RGB image, uint8 [H, W, 3] (one extra TinyRenderer call)."""
        if self._view is None:
            raise RuntimeError("the environment has not been reset; call env.reset() first")
        res = self.camera.resolution
        _, _, rgb, _, _ = self._client.getCameraImage(res, res, self._view, self._proj, renderer=p.ER_TINY_RENDERER)
        return np.asarray(rgb, dtype=np.uint8).reshape(res, res, 4)[..., :3]

    def close(self) -> None:
        if getattr(self, "_client", None) is not None:
            try:
                self._client.disconnect()
            except p.error:  # already disconnected
                pass
            self._client = None

    # ---- robots ------------------------------------------------------------------------------
    def _load_robot(self, canonical_pos: np.ndarray, canonical_heading: float) -> _Robot:
        c = self._client
        heading = canonical_heading + self.scene_transform.yaw
        target = self.to_world(np.asarray(canonical_pos, dtype=np.float64))
        rot = np.array([[math.cos(heading), -math.sin(heading), 0], [math.sin(heading), math.cos(heading), 0], [0, 0, 1]])
        quat = _quat_from_matrix(rot @ _DOWN)
        uid = c.loadURDF(PANDA_URDF, [0, 0, 0], useFixedBase=True)
        robot = _Robot(uid=uid, heading=heading, target_pos=target, target_quat=quat)
        self._place_base(robot)
        # Converge the arm onto the start pose kinematically (IK is iterative from the current state).
        for j, q in zip(ARM_JOINTS, ARM_REST):
            c.resetJointState(uid, j, q)
        for _ in range(8):
            q = self._ik(robot)
            for j, qj in zip(ARM_JOINTS, q):
                c.resetJointState(uid, j, qj)
        for j in FINGER_JOINTS:
            c.resetJointState(uid, j, FINGER_OPEN)
        robot.joint_targets = list(q)
        self._drive(robot, ik=False)
        self._set_gripper(robot, False)
        return robot

    def _place_base(self, robot: _Robot) -> None:
        h = robot.heading
        base = robot.target_pos[:2] - REACH * np.array([math.cos(h), math.sin(h)])
        self._client.resetBasePositionAndOrientation(
            robot.uid, [base[0], base[1], robot.base_z], self._client.getQuaternionFromEuler([0, 0, h])
        )

    def _ik(self, robot: _Robot) -> list[float]:
        lower = ARM_LOWER + [0.0, 0.0]
        upper = ARM_UPPER + [FINGER_OPEN, FINGER_OPEN]
        ranges = [u - l for l, u in zip(lower, upper)]
        rest = ARM_REST + [FINGER_OPEN, FINGER_OPEN]
        q = self._client.calculateInverseKinematics(
            robot.uid,
            EEF_LINK,
            robot.target_pos.tolist(),
            robot.target_quat,
            lowerLimits=lower,
            upperLimits=upper,
            jointRanges=ranges,
            restPoses=rest,
            maxNumIterations=50,
            residualThreshold=1e-5,
        )
        return list(q[:7])

    def _drive(self, robot: _Robot, ik: bool = True) -> None:
        """Move the base under the current target and command the arm joints towards it."""
        self._place_base(robot)
        if ik:
            robot.joint_targets = self._ik(robot)
        self._client.setJointMotorControlArray(
            robot.uid,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=robot.joint_targets,
            forces=ARM_FORCES,
            positionGains=ARM_POSITION_GAINS,  # PyBullet's default 0.1 lags ~20 % behind a moving target
        )

    def _set_gripper(self, robot: _Robot, closed: bool) -> None:
        c = self._client
        target = 0.0 if closed else FINGER_OPEN
        c.setJointMotorControlArray(robot.uid, FINGER_JOINTS, p.POSITION_CONTROL, targetPositions=[target] * 2, forces=[20.0] * 2)
        if closed and robot.anchor is None and self._cloth_id is not None and not robot.grip_closed:
            # Grasp on the closing edge only: the nearest cloth vertex within reach is pinned to the hand.
            verts = self.cloth_vertices()
            d = np.linalg.norm(verts - self.eef_pose(robot)[0], axis=1)
            i = int(np.argmin(d))
            if d[i] <= GRASP_RADIUS:
                robot.anchor = c.createSoftBodyAnchor(self._cloth_id, i, robot.uid, HAND_LINK)
        if not closed and robot.anchor is not None:
            c.removeConstraint(robot.anchor)
            robot.anchor = None
        robot.grip_closed = closed

    def eef_pose(self, robot: _Robot | int) -> tuple[np.ndarray, np.ndarray]:
        """World end-effector position [3] and rotation matrix [3, 3] of a robot (or its index)."""
        if isinstance(robot, int):
            robot = self._robots[robot]
        st = self._client.getLinkState(robot.uid, EEF_LINK, computeForwardKinematics=True)
        pos = np.array(st[4], dtype=np.float64)
        rot = np.array(self._client.getMatrixFromQuaternion(st[5]), dtype=np.float64).reshape(3, 3)
        return pos, rot

    def eef_positions(self) -> np.ndarray:
        """World end-effector positions of both robots, float64 [2, 3]."""
        return np.stack([self.eef_pose(r)[0] for r in self._robots])

    def cloth_vertices(self) -> np.ndarray:
        """World positions of the cloth's simulation nodes, float64 [V, 3] (tasks with a cloth)."""
        if self._cloth_id is None:
            raise RuntimeError(f"{type(self).__name__} has no cloth")
        _, verts = self._client.getMeshData(self._cloth_id, -1, flags=p.MESH_DATA_SIMULATION_MESH)
        return np.asarray(verts, dtype=np.float64)

    # ---- observation ---------------------------------------------------------------------------
    def _setup_camera(self) -> None:
        cam, g = self.camera, self.scene_transform
        target = self.to_world(np.asarray(cam.target, dtype=np.float64))
        az = math.radians(cam.azimuth_deg) + g.yaw
        el = math.radians(cam.elevation_deg)
        dist = cam.distance * float(np.max(g.scale))
        eye = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        # The "up" hint points away from the eye horizontally, so the image turns with the scene.
        up = [-math.cos(az), -math.sin(az), 0.0] if cam.elevation_deg > 89 else [0.0, 0.0, 1.0]
        self._view = self._client.computeViewMatrix(eye.tolist(), target.tolist(), up)
        self._proj = self._client.computeProjectionMatrixFOV(cam.fov_deg, 1.0, cam.near, cam.far)
        view = np.asarray(self._view, dtype=np.float64).reshape(4, 4).T  # pybullet: column-major
        proj = np.asarray(self._proj, dtype=np.float64).reshape(4, 4).T
        self._inv_pv = np.linalg.inv(proj @ view)

    def camera_cloud(self) -> np.ndarray:
        """All object points seen by the camera, world frame, float64 [M, 3] (M may be 0)."""
        res = self.camera.resolution
        _, _, _, depth, seg = self._client.getCameraImage(res, res, self._view, self._proj, renderer=p.ER_TINY_RENDERER)
        depth = np.asarray(depth, dtype=np.float64).reshape(res, res)
        seg = np.asarray(seg).reshape(res, res)
        mask = np.isin(seg, self._object_ids)
        v, u = np.nonzero(mask)
        # Pixel centres to normalised device coordinates, then through the inverse projection·view.
        ndc = np.stack(
            [(2.0 * u + 1.0) / res - 1.0, 1.0 - (2.0 * v + 1.0) / res, 2.0 * depth[v, u] - 1.0, np.ones(len(u))], axis=1
        )
        hom = ndc @ self._inv_pv.T
        return hom[:, :3] / hom[:, 3:4]

    def _obs(self) -> dict[str, np.ndarray]:
        cloud = self.camera_cloud()
        self._cloud_points = len(cloud)
        if len(cloud) == 0:  # nothing visible: a degenerate cloud at the camera target, flagged in info
            pc = np.repeat(self.to_world(np.asarray(self.camera.target))[None], self.num_points, axis=0)
        else:
            idx = self.np_random.choice(len(cloud), self.num_points, replace=len(cloud) < self.num_points)
            pc = cloud[idx]
        self._last_pc = pc.astype(np.float32)
        return {"pc": self._last_pc.copy(), "state": self._state().astype(np.float32)}

    def _state(self) -> np.ndarray:
        parts = []
        for robot in self._robots:
            pos, rot = self.eef_pose(robot)
            fingers = [s[0] for s in self._client.getJointStates(robot.uid, FINGER_JOINTS)]
            opening = float(np.clip(sum(fingers) / (2 * FINGER_OPEN), 0.0, 1.0))
            parts.append(np.concatenate([pos, rot[:, 0], rot[:, 2], [0.0, 0.0, -1.0], [opening]]))
        return np.concatenate(parts)

    def _info(self) -> dict[str, Any]:
        return {
            "score": float(self._score_now),
            "max_score": float(self._max_score),
            "success": bool(self._score_now >= self.success_threshold),
            "cloud_points": int(self._cloud_points),
        }

    # ---- snapshots (tests, debugging) ----------------------------------------------------------
    def sim_snapshot(self) -> dict[str, np.ndarray]:
        """A copy of the dynamic simulation state (bodies' poses and joint positions, cloth nodes,
        targets, step counter), for checking that something left the simulation untouched."""
        c = self._client
        out: dict[str, np.ndarray] = {"steps": np.array(self._steps)}
        for uid in range(c.getNumBodies()):
            bid = c.getBodyUniqueId(uid)
            if bid == self._cloth_id:
                out[f"cloth{bid}"] = self.cloth_vertices()
                continue
            pos, orn = c.getBasePositionAndOrientation(bid)
            nj = c.getNumJoints(bid)
            joints = [s[0] for s in c.getJointStates(bid, range(nj))] if nj else []
            out[f"body{bid}"] = np.array([*pos, *orn, *joints])
        for i, r in enumerate(self._robots):
            out[f"target{i}"] = np.array([*r.target_pos, *r.target_quat])
        return out
