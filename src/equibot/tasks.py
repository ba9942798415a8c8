"""The task side: what the rest of the code needs to know about a task, in one small record.

Diffusion Policy's lesson: N tasks and M methods should cost N + M pieces of code. A
:class:`TaskSpec` is the whole interface between a task (environment, scripted demonstrator,
layouts, OOD geometry) and the method side (policies, trainer, evaluation), so adding a task means
registering one spec; no policy, trainer or evaluation code changes.

Methods are presets too (:data:`METHODS`): ``equibot`` (EquiBotPolicy), ``dp`` (DiffusionPolicy),
``dp_aug`` (DiffusionPolicy trained with SIM(3) data augmentation through the layouts) and the
paper's comparisons (EquivAct with and without a diffusion head, the DP3 family, EquiBot's
equivariance ablations; docs/methods.md defines each). A new
method is one :class:`MethodSpec`: a registered policy type (:func:`equibot.policies.base.register_policy`),
its preset, config overrides and whether the data are augmented.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from .envs.ood import OOD_SETUPS, SIMILARITY_SETUPS
from .geometry import Layout


@dataclass(frozen=True)
class TaskSpec:
    """Everything the method side needs to know about a task.

    Attributes:
        name: registry key (``equibot demos --task NAME``).
        make_env: ``make_env(scene=None | SceneRandomization | setup name) -> gymnasium.Env`` whose
            observations are ``{"pc": [N, 3], "state": [S]}`` and whose ``info`` carries ``score``
            (in [0, 1]) and ``success``.
        generate_episode: ``generate_episode(seed) -> dict(pc [T,N,3], state [T,S], action [T,A],
            success: bool, ...)`` — one scripted demonstration in a canonical scene.
        state_layout / action_layout: the geometric layouts of state and action.
        num_points: points per cloud the policy sees (clouds are subsampled to it).
        max_episode_steps: evaluation horizon (environment steps).
        workspace_center / workspace_size: the scene's centre (world units) and extent, used by
            DP+Aug (rotation and scale about the centre, offset σ = 0.1 × size).
        action_padding: ``"repeat"`` for absolute targets, ``"zero"`` for velocities.
        score_key: the ``info`` entry reported as the episode score at its end.
        policy_overrides: CPU-sized policy settings per method (merged into the policy preset).
        train_overrides: CPU-sized training settings (merged into :class:`TrainConfig`).
        setups: the OOD setups (names in :data:`equibot.envs.ood.OOD_SETUPS`) the task's
            environment can build; evaluation refuses others with the list.
        demonstrator: what the scripted demonstrator records, when it changed in a way that makes
            old and new episodes differ (None: never changed). ``equibot demos`` writes it into
            the store's ``generator`` attributes and will not continue a store that says otherwise.
    """

    name: str
    make_env: Callable[..., Any]
    generate_episode: Callable[[int], dict]
    state_layout: Layout
    action_layout: Layout
    num_points: int
    max_episode_steps: int
    workspace_center: np.ndarray
    workspace_size: float
    action_padding: str = "repeat"
    score_key: str = "score"
    policy_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    train_overrides: dict[str, Any] = field(default_factory=dict)
    setups: tuple[str, ...] = tuple(OOD_SETUPS)
    demonstrator: str | None = None

    def check_setups(self, setups) -> None:
        """Raise a ValueError naming the supported setups if any of ``setups`` is not one of them."""
        bad = [s for s in setups if s not in self.setups]
        if bad:
            raise ValueError(f"task {self.name!r} has no OOD setup {bad}; its setups are {list(self.setups)}")


@dataclass(frozen=True)
class MethodSpec:
    """A method: which policy type, which preset, and whether to augment the data.

    Attributes:
        name: registry key (``equibot train --method NAME``).
        policy: a registered policy type (``equibot.policies.POLICY_TYPES``: "equibot", "dp", ...).
        preset: the policy config preset.
        augment: train on DP+Aug's SIM(3)-augmented windows.
        config: config fields fixed by the method (e.g. an ablation's switch), applied after the
            task's CPU settings.
        task_overrides: which entry of :attr:`TaskSpec.policy_overrides` the method takes the
            task's CPU settings from (default: its policy type's, else ``"dp"``'s for
            non-equivariant and ``"equibot"``'s for equivariant families, as the method states).
    """

    name: str
    policy: str
    preset: str = "cpu"
    augment: bool = False
    config: dict[str, Any] = field(default_factory=dict)
    task_overrides: str | None = None


METHODS: dict[str, MethodSpec] = {
    "equibot": MethodSpec("equibot", "equibot"),
    "dp": MethodSpec("dp", "dp"),
    "dp_aug": MethodSpec("dp_aug", "dp", augment=True),
    # EquivAct (deterministic, single step) and EquivAct with a diffusion head at action horizon 1 and at
    # EquiBot's horizons (the paper's architecture ablation); the task's EquiBot settings (encoder depth,
    # kNN, sampler) apply, and down_dims=() because these have no U-Net (docs/methods.md, "EquivAct").
    "equivact": MethodSpec("equivact", "equivact", config=dict(down_dims=()), task_overrides="equibot"),
    "equivact_diffusion": MethodSpec("equivact_diffusion", "equivact_diffusion", config=dict(down_dims=()),
                                     task_overrides="equibot"),
    "equivact_diffusion_h16": MethodSpec("equivact_diffusion_h16", "equivact_diffusion", task_overrides="equibot",
                                         config=dict(down_dims=(), obs_horizon=2, pred_horizon=16, action_horizon=8)),
    # The paper's comparisons (docs/methods.md defines each).
    "dp3": MethodSpec("dp3", "dp3", task_overrides="dp"),
    "dp3_aug": MethodSpec("dp3_aug", "dp3", augment=True, task_overrides="dp"),
    "equibot_dp3": MethodSpec("equibot_dp3", "equibot", config=dict(encoder="vn_dp3")),
    "equibot_no_rot": MethodSpec("equibot_no_rot", "equibot", config=dict(equivariance=("trans", "scale"))),
    "equibot_no_trans": MethodSpec("equibot_no_trans", "equibot", config=dict(equivariance=("rot", "scale"))),
    "equibot_no_scale": MethodSpec("equibot_no_scale", "equibot", config=dict(equivariance=("rot", "trans"))),
}

_TASKS: dict[str, Callable[[], TaskSpec]] = {}


def register_task(name: str):
    """Decorator: register a zero-argument factory returning the :class:`TaskSpec` (imported lazily)."""

    def deco(factory: Callable[[], TaskSpec]) -> Callable[[], TaskSpec]:
        _TASKS[name] = factory
        return factory

    return deco


def get_task(name: str) -> TaskSpec:
    if name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; available tasks: {sorted(_TASKS)}")
    return _TASKS[name]()


def get_method(name: str) -> MethodSpec:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; available methods: {sorted(METHODS)}")
    return METHODS[name]


def task_names() -> list[str]:
    return sorted(_TASKS)


def build_policy(task: TaskSpec, method: MethodSpec, **overrides: Any):
    """The policy for a task x method: the method's preset with the task's layouts and CPU settings."""
    from .policies import POLICY_TYPES

    if method.policy not in POLICY_TYPES:
        raise ValueError(f"method {method.name!r} names an unknown policy type {method.policy!r}; known: {sorted(POLICY_TYPES)}")
    policy_cls = POLICY_TYPES[method.policy]
    kw: dict[str, Any] = dict(state_layout=task.state_layout, action_layout=task.action_layout, num_points=task.num_points)
    kw.update(task.policy_overrides.get(method.task_overrides or method.policy, {}))
    kw.update(method.config)
    kw.update(overrides)
    return policy_cls(policy_cls.config_class.preset(method.preset, **kw))


# ---------------------------------------------------------------------------------------------
# Registered tasks
# ---------------------------------------------------------------------------------------------


@register_task("pusht")
def _pusht() -> TaskSpec:
    from .envs.pusht import PUSHT_ACTION_LAYOUT, PUSHT_STATE_LAYOUT, WORKSPACE_CENTER, WORKSPACE_SIZE, PushTEnv
    from .experts.pusht import generate_episode

    def make_env(scene=None, render_mode=None):
        return PushTEnv(scene=scene, horizon=300, render_mode=render_mode)

    # The paper uses 2 encoder layers for Push T (its cloud is the block's 8 corners; the goal is in the state).
    common = dict(encoder_layers=2, down_dims=(32, 64, 128), noise_scheduler="ddim", num_inference_steps=8)
    return TaskSpec(
        name="pusht",
        make_env=make_env,
        generate_episode=generate_episode,
        state_layout=PUSHT_STATE_LAYOUT,
        action_layout=PUSHT_ACTION_LAYOUT,
        num_points=8,
        max_episode_steps=300,
        workspace_center=np.asarray(WORKSPACE_CENTER, dtype=np.float64),
        workspace_size=float(WORKSPACE_SIZE),
        action_padding="repeat",
        score_key="max_score",
        policy_overrides={"equibot": dict(common, knn=8), "dp": dict(common)},
        # lr 1e-3: at 1e-4 nothing was learned in 12,000 steps; at 1e-3 DP reaches 0.59 in 16,000
        # (experiments/pusht/diagnostics/README.md, "How the setting was found").
        train_overrides=dict(batch_size=64, lr=1e-3, warmup_steps=200),
    )


def _robomimic_task(name: str) -> TaskSpec:
    """Robomimic Can / Square (needs the ``[robomimic]`` extra; robosuite is imported when an env is built)."""

    from .envs.robomimic import ROBOMIMIC_ACTION_LAYOUT, ROBOMIMIC_STATE_LAYOUT, SCENE_SIZE, TASKS

    spec = TASKS[name]
    num_points = int(spec["paper_points"])  # 256 for Can, 512 for Square (the paper's supplementary)

    def make_env(scene=None, render_mode=None):
        from .envs.robomimic import RobomimicEnv

        return RobomimicEnv(name, num_points=num_points, scene=scene, render_mode=render_mode)

    def generate_episode(seed: int) -> dict:
        from .experts.robomimic import generate_episode as expert_episode

        return expert_episode(task=name, seed=seed, num_points=num_points, max_steps=int(spec["horizon"]))

    # The CPU model preset with DDIM-8 sampling (the paper's real-robot setting; DDPM-100 costs 12x
    # more per chunk and the evaluation runs 50 chunks per 400-step episode).
    common = dict(noise_scheduler="ddim", num_inference_steps=8)
    return TaskSpec(
        name=name,
        make_env=make_env,
        generate_episode=generate_episode,
        state_layout=ROBOMIMIC_STATE_LAYOUT,
        action_layout=ROBOMIMIC_ACTION_LAYOUT,
        num_points=num_points,
        max_episode_steps=int(spec["horizon"]),
        workspace_center=np.asarray(spec["center"], dtype=np.float64),
        workspace_size=float(SCENE_SIZE),
        action_padding="zero",  # velocities: after the episode's end the arm stands still
        score_key="score",
        policy_overrides={"equibot": dict(common), "dp": dict(common)},
        train_overrides=dict(batch_size=32, lr=1e-4, warmup_steps=200),
        # rigid motions and uniform scale of the whole scene only (see equibot.envs.robomimic)
        setups=SIMILARITY_SETUPS,
    )


@register_task("can")
def _can() -> TaskSpec:
    return _robomimic_task("can")


@register_task("square")
def _square() -> TaskSpec:
    return _robomimic_task("square")


def _mobile_task(name: str, module: str, env_class: str, equibot: dict[str, Any] | None = None,
                 dp: dict[str, Any] | None = None) -> TaskSpec:
    """A mobile bimanual PyBullet task (``equibot.envs.mobile``): two arms, 1024-point object cloud.

    The environment and the waypoint-following demonstrator (``equibot.experts.mobile``) are
    independent modules; this registry entry is where they meet. ``equibot`` / ``dp``: the task's
    own policy settings beside the shared ones (merged last).
    """
    import importlib

    mod = importlib.import_module(f"equibot.envs.mobile.{module}")
    env_cls = getattr(mod, env_class)

    def make_env(scene=None, render_mode=None):
        return env_cls(scene=scene, num_points=1024, render_mode=render_mode)

    def generate_episode(seed: int) -> dict:
        from .experts.mobile import generate_episode as expert_episode

        return expert_episode(env_cls, seed, num_points=1024)

    common = dict(noise_scheduler="ddim", num_inference_steps=8)
    return TaskSpec(
        name=name,
        make_env=make_env,
        generate_episode=generate_episode,
        state_layout=mod.STATE_LAYOUT,
        action_layout=mod.ACTION_LAYOUT,
        num_points=1024,  # the paper's setting for the mobile tasks
        max_episode_steps=int(env_cls.default_horizon),
        workspace_center=np.asarray(mod.WORKSPACE_CENTER, dtype=np.float64),
        workspace_size=float(mod.WORKSPACE_SIZE),
        action_padding="zero",  # velocities
        score_key="score",  # the reward at the episode's end, as the paper reports
        policy_overrides={"equibot": {**common, "num_points": 1024, **(equibot or {})},
                          "dp": {**common, "num_points": 1024, **(dp or {})}},
        train_overrides=dict(batch_size=16, lr=1e-4, warmup_steps=200),
        demonstrator=importlib.import_module("equibot.experts.mobile").DEMONSTRATOR,
    )


@register_task("close")
def _close() -> TaskSpec:
    # Box Closing's pushes are small beside the box (mean action norm 1/8.6 of the largest): the joint
    # action scale from the mean norm, with the clip radius at the data's largest action, and a
    # 256-point cloud learn the task where the largest-norm scale moves timidly (validation pilot,
    # experiments/mobile/close/diagnostics/README.md, "Four times the steps"). DP takes the same cloud.
    return _mobile_task("close", "close", "BoxClosingEnv",
                        equibot=dict(action_scale_stat="mean", clip_sample_range_from_data=True, num_points=256),
                        dp=dict(num_points=256))


@register_task("fold")
def _fold() -> TaskSpec:
    return _mobile_task("fold", "fold", "ClothFoldingEnv")


@register_task("cover")
def _cover() -> TaskSpec:
    return _mobile_task("cover", "cover", "ObjectCoveringEnv")
