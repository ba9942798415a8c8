"""Batched, parallel, reproducible policy rollouts: one episode per seed of a task's environment.

Protocol of :func:`evaluate` (one call = one policy × one OOD setup × a list of seeds):

* Episode ``i`` is ``env = task.make_env(scene=setup)`` reset with ``env.reset(seed=seeds[i])``, so
  equal seeds give equal scenes (initial state *and* scene transform) for every method and run.
* Environments live in worker processes (:class:`gymnasium.vector.AsyncVectorEnv`, started with
  ``spawn``; a :class:`~gymnasium.vector.SyncVectorEnv` in the main process when
  ``num_workers <= 1``). The
  episodes are processed in chunks of at most ``chunk_size`` (50) environments; within a chunk the
  environments are split evenly over ``num_workers`` worker processes, each worker stepping its
  share (a small group of environments, :class:`_EnvGroup`) sequentially. Autoreset is disabled:
  a finished environment is simply not stepped again.
* The policy runs in the main process under ``torch.no_grad``, batched over the chunk's unfinished
  episodes. Receding horizon as Diffusion Policy / EquiBot: keep the last ``Ho`` observations of
  each episode (at the start the history is ``Ho`` copies of the first observation), predict a
  chunk of ``Hp`` actions, execute its first ``Ha`` (an episode that finishes inside the chunk
  stops there), observe, predict again — one :class:`equibot.deploy.ChunkController` per episode,
  the controller deployment uses, with a clock of one unit per step and no inference latency.
* Each observed cloud ``[N, 3]`` is subsampled once, when it arrives, to
  ``policy.config.num_points`` points: without replacement when ``N`` is larger, with replacement
  when smaller, unchanged when equal.
* Unread clouds are not rendered (``skip_unread_clouds=True``, the default): of the ``Ha`` steps
  of a chunk only the last ``Ho`` observations reach the next window, so for the others an
  environment that can skip its camera (an ``observe_clouds`` attribute, as the mobile tasks'
  :class:`~equibot.envs.mobile.base.MobileBimanualEnv`) is told to, and the episode's history
  repeats its last cloud there (no subsampling, no draw from the stream). The windows the policy
  sees hold only clouds of their own steps, as with every cloud rendered, but the environment's
  and the episode's subsampling streams advance only at rendered clouds, so an episode's points
  (and, through them, its result) differ from those of ``skip_unread_clouds=False``. Environments
  without the attribute render every step either way.
* Reproducibility: every episode owns its random streams, derived from ``(sample_seed, seed)`` by
  :class:`numpy.random.SeedSequence`: a numpy Generator for the point subsampling and a
  ``torch.Generator`` for the diffusion noise (``x_T`` of every chunk and, for DDPM, the noise of
  every denoising step, passed to ``predict_action_chunk`` as ``initial_noise`` / ``step_noise``).
  An episode's result therefore does not depend on which other episodes share its batch, on the
  chunking or on ``num_workers`` (up to the float rounding of batched kernels). A policy whose
  ``predict_action_chunk`` takes only a ``generator`` gets one per chunk, seeded from
  ``sample_seed`` and the chunk's first seed (deterministic for a fixed seed list).
* Paired noise (``paired_noise=True``, the default): in a setup whose scene is rotated (R, R+S+P),
  each episode's diffusion noise is rotated with the scene, as the vectors it stands for (through
  the policy's action layout: points, vectors and directions rotate, scalars do not). The noise is
  an isotropic Gaussian, so this changes no method's score distribution; it pairs each rotated
  episode with the same seed's episode in the original scene, so that for an exactly equivariant
  policy under R (and uniform R+S+P) the two episodes are the same, and setup differences are not
  buried under the noise of sampling (Push T's episode scores vary by ±0.2 with the noise alone).
  Environments report their rotation as ``scene_transform.rotation`` (identity if they have none).
* An episode ends at ``terminated or truncated`` (the environment truncates at its horizon), or at
  the latest after ``task.max_episode_steps`` steps. Its result is
  ``{"seed", "score": final info[task.score_key], "success", "steps"}``. ``success`` is the final
  ``info["success"]``; when the score is a best-over-the-episode value (``score_key ==
  "max_score"``, Diffusion Policy's Push T convention) it is "``info["success"]`` was reached at
  some step", which for Push T equals ``max_score >= 0.95``.
* Interrupts: Ctrl-C or SIGTERM, whether it reaches this process, every process of the group
  (a terminal's Ctrl-C) or one worker alone, stops the evaluation the same way: each worker
  forwards the signal to this process and never prints a traceback, this process stops the
  workers and raises :class:`EvaluationInterrupted`. Every episode finished by then has already
  been passed to ``on_result``, so a caller that stores them (:func:`~equibot.evaluation.protocol.
  evaluate_run`) loses nothing and continues with ``done=``.
* Videos: the first ``num_videos`` seeds are built with ``render_mode="rgb_array"``; their frames
  (``env.render()`` after the reset and after every step) are written, inside the worker, to
  ``video_dir/<setup>_seed<seed>_score<score:.2f>.gif`` (Pillow, 100 ms per frame, looping).
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
import signal
import threading
import warnings
from functools import partial
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from ..deploy.controller import ChunkController, Frame
from ..tasks import TaskSpec

__all__ = ["evaluate", "write_gif", "episode_streams", "subsample_cloud", "EvaluationInterrupted", "MAX_ENVS_PER_CHUNK"]

#: At most this many environments (episodes) run at once; the policy batch is at most this large.
MAX_ENVS_PER_CHUNK = 50


# --------------------------------------------------------------------------------------------
# Interrupts
# --------------------------------------------------------------------------------------------

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class EvaluationInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped :func:`evaluate`; ``signum`` is the signal. Finished episodes
    were passed to ``on_result`` before it was raised."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Interrupts:
    """While active (main thread only), the first SIGINT / SIGTERM raises
    :class:`EvaluationInterrupted`; later ones (forwarded by workers while they are being stopped)
    are ignored, and so is every signal once :meth:`stopping` was called (workers being stopped
    after an error forward the SIGTERM that stops them). Inside :meth:`deferred` the first signal
    is only recorded in ``signum`` (the caller raises once what the block creates, e.g. worker
    processes, can be stopped)."""

    def __init__(self) -> None:
        self.enabled = threading.current_thread() is threading.main_thread()
        self.signum: int | None = None
        self._defer = self._stopping = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None and not self._stopping:
            self.signum = signum
            if not self._defer:
                raise EvaluationInterrupted(signum)

    @contextlib.contextmanager
    def deferred(self) -> Any:
        self._defer = True
        try:
            yield
        finally:
            self._defer = False

    def stopping(self) -> None:
        self._stopping = True

    def __enter__(self) -> "_Interrupts":
        if self.enabled:
            for sig in _STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def _signals_blocked() -> Any:
    """Block SIGINT / SIGTERM in this thread meanwhile: processes spawned inside start with them
    blocked (the mask is inherited), so a signal during a worker's start-up waits for
    :func:`_worker_group` to install its handlers instead of killing it with a traceback."""
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover (Windows)
        yield
        return
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()  # its first start would unblock SIGINT / SIGTERM again
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _worker_group(parent_pid: int, *args: Any) -> "_EnvGroup":
    """Build an :class:`_EnvGroup`; in a worker process (not ``parent_pid``) first make SIGINT and
    SIGTERM forward themselves to the parent (the one place that handles them), SIGTERM then ending
    the worker quietly."""
    if os.getpid() != parent_pid:

        def forward(signum: int, frame: Any) -> None:
            if os.getppid() == parent_pid:  # never signal whoever adopted an orphan
                os.kill(parent_pid, signum)
            if signum == signal.SIGTERM or os.getppid() != parent_pid:
                os._exit(128 + signum)

        for sig in _STOP_SIGNALS:
            signal.signal(sig, forward)
        if hasattr(signal, "pthread_sigmask"):
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    return _EnvGroup(*args)


# --------------------------------------------------------------------------------------------
# Per-episode randomness
# --------------------------------------------------------------------------------------------


def episode_streams(sample_seed: int, seed: int) -> tuple[np.random.Generator, torch.Generator]:
    """The two random streams of one episode: (numpy Generator for point subsampling, torch Generator
    for the diffusion noise), both derived from ``SeedSequence([sample_seed, seed])``."""
    ss = np.random.SeedSequence([int(sample_seed), int(seed)])
    np_ss, torch_ss = ss.spawn(2)
    gen = torch.Generator().manual_seed(int(torch_ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
    return np.random.default_rng(np_ss), gen


def cloud_schedule(task: TaskSpec, skip_unread_clouds: bool = True) -> str:
    """How :func:`evaluate` observes ``task``'s clouds: ``"read only"`` when it skips the unread
    ones (``skip_unread_clouds`` and the task's environment has an ``observe_clouds`` switch),
    ``"every step"`` otherwise (the value recorded in evaluation files; files without it are
    ``"every step"``)."""
    if not skip_unread_clouds:
        return "every step"
    env = task.make_env()
    try:
        return "read only" if hasattr(env.unwrapped, "observe_clouds") else "every step"
    finally:
        env.close()


def subsample_cloud(pc: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """``pc`` [N, 3] -> [num_points, 3]: without replacement if N > num_points, with replacement if
    N < num_points, unchanged if equal."""
    n = pc.shape[0]
    if n == num_points:
        return pc
    if n == 0:
        raise ValueError("cannot subsample an empty point cloud")
    idx = rng.choice(n, size=num_points, replace=n < num_points)
    return pc[idx]


def write_gif(frames: Sequence[np.ndarray], path: Path, duration_ms: int = 100) -> Path:
    """Write RGB uint8 frames [H, W, 3] as a looping animated GIF (Pillow)."""
    from PIL import Image

    if not frames:
        raise ValueError(f"no frames to write to {path}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    tmp = path.with_name(f".{path.name}.tmp")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=duration_ms, loop=0)
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------------------------
# A group of environments stepped by one worker
# --------------------------------------------------------------------------------------------


class _EnvGroup(gym.Env):
    """``k`` slots of episodes, stepped sequentially in one process (the unit a vector env holds).

    Slots beyond ``len(seeds)`` are padding (never stepped, reported done). Observation
    ``{"pc": [k, N, 3], "state": [k, S]}`` (float32, the members' own observations stacked; a
    finished member keeps its last observation); action ``[k, A]`` (rows of finished or padding
    slots are ignored). The group itself never terminates; per-slot progress is in ``info``:
    ``done`` [k] bool, ``score`` [k] float64 (``info[score_key]``), ``success`` [k] bool (see
    :func:`evaluate`), ``steps`` [k] int64, ``video`` [k] (path of the written GIF or "") and
    ``fresh_cloud`` [k] bool (the last observation's cloud was rendered for it; False only after
    :meth:`observe_clouds` turned a member's camera off).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        make_env: Callable[..., gym.Env],
        setup: str,
        seeds: Sequence[int],
        render: Sequence[bool],
        slots: int,
        score_key: str,
        max_steps: int,
        video_dir: str | None,
    ) -> None:
        super().__init__()
        if len(seeds) == 0 or len(seeds) > slots or len(render) != len(seeds):
            raise ValueError("an environment group needs 1..slots seeds and one render flag per seed")
        self.seeds = [int(s) for s in seeds]
        self.render_flags = [bool(r) for r in render]
        self.setup = setup
        self.k = int(slots)
        self.score_key = score_key
        self.max_steps = int(max_steps)
        self.video_dir = video_dir
        self.envs = [
            make_env(scene=setup, render_mode="rgb_array") if r else make_env(scene=setup) for r in self.render_flags
        ]
        space = self.envs[0].observation_space
        if not isinstance(space, spaces.Dict) or not {"pc", "state"} <= set(space.spaces):
            raise TypeError(f"the task's environment must observe a Dict with 'pc' and 'state', got {space}")
        self._obs_keys = ("pc", "state")
        self.observation_space = spaces.Dict(
            {
                key: spaces.Box(-np.inf, np.inf, shape=(self.k, *space[key].shape), dtype=np.float32)
                for key in self._obs_keys
            }
        )
        act = self.envs[0].action_space
        if not isinstance(act, spaces.Box):
            raise TypeError(f"the task's action space must be a Box, got {act}")
        self.action_space = spaces.Box(-np.inf, np.inf, shape=(self.k, *act.shape), dtype=np.float64)
        self._obs = {key: np.zeros(self.observation_space[key].shape, np.float32) for key in self._obs_keys}
        self._reset_progress()

    def _reset_progress(self) -> None:
        n = len(self.envs)
        self._done = np.ones(self.k, dtype=bool)
        self._done[:n] = False
        self._score = np.zeros(self.k, dtype=np.float64)
        self._success = np.zeros(self.k, dtype=bool)
        self._ever_success = np.zeros(self.k, dtype=bool)
        self._steps = np.zeros(self.k, dtype=np.int64)
        self._video = np.array([""] * self.k, dtype=object)
        self._fresh = np.ones(self.k, dtype=bool)
        self._rotation = np.tile(np.eye(3), (self.k, 1, 1))
        self._frames: list[list[np.ndarray]] = [[] for _ in range(n)]

    def _record(self, i: int, obs: dict[str, Any], info: dict[str, Any]) -> None:
        for key in self._obs_keys:
            self._obs[key][i] = obs[key]
        if self.score_key not in info:
            raise KeyError(f"the environment's info has no {self.score_key!r} entry (the task's score_key); it has {sorted(info)}")
        self._score[i] = float(info[self.score_key])
        self._success[i] = bool(info.get("success", False))
        self._ever_success[i] |= self._success[i]
        if self.render_flags[i]:
            self._frames[i].append(np.asarray(self.envs[i].render(), dtype=np.uint8))

    def _info(self) -> dict[str, Any]:
        success = self._ever_success if self.score_key == "max_score" else self._success
        return {
            "done": self._done.copy(),
            "score": self._score.copy(),
            "success": success.copy(),
            "steps": self._steps.copy(),
            "video": self._video.copy(),
            "fresh_cloud": self._fresh.copy(),
            "scene_rotation": self._rotation.copy(),
        }

    def observe_clouds(self, on: bool) -> None:
        """Turn the camera of every member that can skip it (``observe_clouds`` attribute) on or off
        for the following steps; members without it keep rendering."""
        for env in self.envs:
            if hasattr(env.unwrapped, "observe_clouds"):
                env.unwrapped.observe_clouds = bool(on)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._reset_progress()
        for i, env in enumerate(self.envs):
            obs, info = env.reset(seed=self.seeds[i])
            transform = getattr(env.unwrapped, "scene_transform", None)
            if transform is not None:
                self._rotation[i] = np.asarray(transform.rotation, dtype=np.float64)
            self._record(i, obs, info)
        return {key: v.copy() for key, v in self._obs.items()}, self._info()

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        for i, env in enumerate(self.envs):
            if self._done[i]:
                continue
            obs, _, terminated, truncated, info = env.step(action[i])
            self._fresh[i] = bool(getattr(env.unwrapped, "observe_clouds", True))
            self._steps[i] += 1
            self._record(i, obs, info)
            if terminated or truncated or self._steps[i] >= self.max_steps:
                self._done[i] = True
                self._finish(i)
        return {key: v.copy() for key, v in self._obs.items()}, 0.0, False, False, self._info()

    def _finish(self, i: int) -> None:
        if self.render_flags[i] and self.video_dir is not None:
            name = f"{self.setup}_seed{self.seeds[i]}_score{self._score[i]:.2f}.gif"
            self._video[i] = str(write_gif(self._frames[i], Path(self.video_dir) / name))
        self._frames[i] = []

    def close(self) -> None:
        for env in self.envs:
            env.close()


# --------------------------------------------------------------------------------------------
# The rollout loop
# --------------------------------------------------------------------------------------------


def _call_style(policy: Any) -> str:
    """How to pass randomness to ``policy.predict_action_chunk``: "noise", "generator" or "none"."""
    try:
        params = inspect.signature(policy.predict_action_chunk).parameters
    except (TypeError, ValueError):
        return "none"
    if "initial_noise" in params:
        return "noise"
    if "generator" in params or any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return "generator"
    return "none"


def _needs_step_noise(policy: Any) -> bool:
    """True for DDPM samplers, which add fresh noise at every denoising step."""
    from ..diffusion import DDPMScheduler

    return isinstance(getattr(policy, "noise_scheduler", None), DDPMScheduler)


def _policy_dtype_device(policy: Any) -> tuple[torch.dtype, torch.device]:
    try:
        p = next(policy.parameters())
        return p.dtype, p.device
    except (AttributeError, StopIteration, TypeError):
        return torch.float32, torch.device("cpu")


def evaluate(
    policy: Any,
    task: TaskSpec,
    setup: str,
    seeds: Sequence[int],
    num_workers: int = 2,
    video_dir: Path | None = None,
    num_videos: int = 0,
    sample_seed: int = 0,
    progress: bool = True,
    desc: str = "",
    *,
    chunk_size: int = MAX_ENVS_PER_CHUNK,
    paired_noise: bool = True,
    skip_unread_clouds: bool = True,
    done: dict[int, dict] | None = None,
    on_result: Callable[[dict], None] | None = None,
) -> list[dict]:
    """Roll ``policy`` out for one episode per seed of ``task.make_env(scene=setup)`` (see the module
    docstring for the protocol).

    Args:
        policy: has ``config.obs_horizon`` (Ho), ``config.pred_horizon`` (Hp),
            ``config.action_horizon`` (Ha), ``config.num_points`` and
            ``predict_action_chunk(obs) -> [B, Hp, A]`` with ``obs = {"pc": [B, Ho, num_points, 3],
            "state": [B, Ho, S]}`` (float32 tensors, world frame, oldest frame first). It may accept
            ``initial_noise`` [B, Hp, A] (and ``step_noise`` [K, B, Hp, A] for DDPM) or a
            ``generator``.
        task: the task (``make_env``, ``score_key``, ``max_episode_steps``).
        setup: the OOD setup name passed as ``scene`` (e.g. ``"original"``, ``"RSP"``).
        seeds: one episode per seed (``env.reset(seed=seed)``).
        num_workers: environment worker processes (``<= 1``: all environments in this process). They
            are spawned, so a script that calls this with ``num_workers > 1`` needs the usual
            ``if __name__ == "__main__":`` guard around its top-level code.
        video_dir / num_videos: GIFs of the first ``num_videos`` seeds are written to ``video_dir``.
        sample_seed: seeds the per-episode random streams (point subsampling, diffusion noise).
        paired_noise: rotate each episode's diffusion noise with its scene (see the module
            docstring); needs ``policy.config.action_layout``, otherwise the noise is left as drawn.
        skip_unread_clouds: do not render the clouds no policy window reads (module docstring);
            False renders and subsamples every step's cloud (as evaluation files without a
            ``"clouds"`` entry were made).
        progress / desc: a tqdm bar over finished episodes.
        chunk_size: at most this many episodes run at once.
        done: results of episodes already played (by seed), e.g. kept from an interrupted call:
            they are returned as they are and not played again.
        on_result: called with each episode's result as soon as it finishes (to store it).

    Raises:
        EvaluationInterrupted: SIGINT or SIGTERM reached this process or a worker (module docstring).

    Returns:
        One dict per seed, in the order of ``seeds``: ``{"seed": int, "score": float,
        "success": bool, "steps": int}`` (plus ``"video": path`` for recorded episodes).
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        return []
    if len(set(seeds)) != len(seeds):
        raise ValueError("seeds must be distinct (one episode per seed)")
    num_videos = max(0, min(int(num_videos), len(seeds)))
    if num_videos and video_dir is None:
        raise ValueError("num_videos > 0 needs a video_dir to write the GIFs to")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)

    from tqdm.auto import tqdm

    results: dict[int, dict] = {s: done[s] for s in seeds if done and s in done}
    todo = [s for s in seeds if s not in results]
    filmed = set(seeds[:num_videos])
    was_training = getattr(policy, "training", None)
    if hasattr(policy, "eval"):
        policy.eval()
    bar = tqdm(total=len(seeds), initial=len(results), desc=desc or f"eval {setup}", disable=not progress, leave=False,
               dynamic_ncols=True)

    def finished(res: dict) -> None:
        results[res["seed"]] = res
        if on_result is not None:
            on_result(res)

    try:
        with _Interrupts() as interrupts:
            for start in range(0, len(todo), chunk_size):
                chunk = todo[start : start + chunk_size]
                render = [s in filmed for s in chunk]
                _run_chunk(policy, task, setup, chunk, render, num_workers, video_dir, sample_seed, bar, paired_noise,
                           skip_unread_clouds, finished, interrupts)
    finally:
        bar.close()
        if was_training and hasattr(policy, "train"):
            policy.train()
    return [results[s] for s in seeds]


def _noise_rotations(rotations: np.ndarray, action_layout: Any) -> Callable[[int, torch.Tensor], torch.Tensor] | None:
    """``f(i, noise [..., A]) -> noise rotated by episode i's scene rotation`` through the action
    layout (None when no episode is rotated or the policy has no layout)."""
    if action_layout is None or np.allclose(rotations, np.eye(3)):
        return None
    from ..geometry import SIM3

    gs = [SIM3(rotation=r) for r in rotations]
    return lambda i, x: gs[i].apply(action_layout, x)


@torch.no_grad()
def _run_chunk(
    policy: Any,
    task: TaskSpec,
    setup: str,
    seeds: list[int],
    render: list[bool],
    num_workers: int,
    video_dir: Path | None,
    sample_seed: int,
    bar: Any,
    paired_noise: bool,
    skip_unread_clouds: bool,
    finished: Callable[[dict], None],
    interrupts: _Interrupts,
) -> None:
    """Play one chunk of episodes; ``finished(result)`` is called as each one ends."""
    cfg = policy.config
    ho, hp, ha, num_points = int(cfg.obs_horizon), int(cfg.pred_horizon), int(cfg.action_horizon), int(cfg.num_points)
    n = len(seeds)
    workers = max(1, min(int(num_workers), n))
    k = math.ceil(n / workers)
    workers = math.ceil(n / k)  # no empty group
    fns = [
        partial(
            _worker_group,
            os.getpid(),
            task.make_env,
            setup,
            seeds[g * k : (g + 1) * k],
            render[g * k : (g + 1) * k],
            k,
            task.score_key,
            task.max_episode_steps,
            None if video_dir is None else str(video_dir),
        )
        for g in range(workers)
    ]
    mode = gym.vector.AutoresetMode.DISABLED
    if workers == 1:
        vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
    else:
        # Spawned, not forked: a forked worker inherits the state of libraries that run threads of
        # their own but not the threads (Mesa's software rasteriser, behind MuJoCo's EGL/OSMesa
        # rendering, then waits forever on its first frame; OpenMP can do the same).
        vec = _start_workers(fns, mode, interrupts)
    stopped = False
    try:
        if interrupts.signum is not None:  # arrived while the workers were being started
            raise EvaluationInterrupted(interrupts.signum)
        # slot s = g * k + j  <->  episode index s (slots >= n are padding)
        obs, info = vec.reset()
        flat = lambda a: np.asarray(a).reshape(workers * k, *np.asarray(a).shape[2:])  # noqa: E731
        done = flat(info["done"]).copy()
        streams = [episode_streams(sample_seed, s) for s in seeds]
        pcs, states = flat(obs["pc"]), flat(obs["state"])
        rotate_noise = _noise_rotations(flat(info["scene_rotation"])[:n], getattr(cfg, "action_layout", None)) if paired_noise else None
        # One receding-horizon controller per episode; its clock counts the episode's steps and
        # prediction takes no time (every chunk is executed from its first action).
        ctls = [ChunkController(ho, hp, ha, control_period=1.0) for _ in range(n)]
        for i in range(n):
            ctls[i].observe(Frame(0.0, subsample_cloud(pcs[i], num_points, streams[i][0]), states[i].copy()))
        style = _call_style(policy)
        step_noise = style == "noise" and _needs_step_noise(policy)
        dtype, device = _policy_dtype_device(policy)
        chunk_gen = torch.Generator().manual_seed(int(np.random.SeedSequence([int(sample_seed), seeds[0], n]).generate_state(1)[0]))
        act_dim = vec.single_action_space.shape[-1]
        actions = np.zeros((workers * k, act_dim), dtype=np.float64)  # rows of finished/padding slots are ignored
        reported: set[int] = set()

        def collect(info: dict[str, Any]) -> None:
            d = flat(info["done"])
            score, success, steps, video = flat(info["score"]), flat(info["success"]), flat(info["steps"]), flat(info["video"])
            for i in range(n):
                if d[i] and i not in reported:
                    reported.add(i)
                    res = {"seed": seeds[i], "score": float(score[i]), "success": bool(success[i]), "steps": int(steps[i])}
                    if video[i]:
                        res["video"] = str(video[i])
                    finished(res)
                    bar.update(1)
            bar.set_postfix(steps=int(steps[:n].max()), refresh=False)

        collect(info)
        while not done[:n].all():
            active = [i for i in range(n) if not done[i]]
            windows = [ctls[i].window() for i in active]
            window = {
                "pc": torch.as_tensor(np.stack([w["pc"] for w in windows]), dtype=torch.float32),
                "state": torch.as_tensor(np.stack([w["state"] for w in windows]), dtype=torch.float32),
            }
            kwargs: dict[str, Any] = {}
            if style == "noise":
                noise = [torch.randn((hp, act_dim), generator=streams[i][1], dtype=dtype) for i in active]
                z = None
                if step_noise:
                    policy.noise_scheduler.set_timesteps(policy.config.num_inference_steps)
                    kk = len(policy.noise_scheduler.timesteps)
                    z = [torch.randn((kk, hp, act_dim), generator=streams[i][1], dtype=dtype) for i in active]
                if rotate_noise is not None:
                    noise = [rotate_noise(i, x) for i, x in zip(active, noise)]
                    z = None if z is None else [rotate_noise(i, x) for i, x in zip(active, z)]
                kwargs["initial_noise"] = torch.stack(noise).to(device)
                if z is not None:
                    kwargs["step_noise"] = torch.stack(z, 1).to(device)
            elif style == "generator":
                kwargs["generator"] = chunk_gen
            pred = policy.predict_action_chunk(window, **kwargs)
            pred = np.asarray(torch.as_tensor(pred).detach().cpu().double().numpy())
            if pred.shape[:2] != (len(active), hp) or pred.shape[-1] != act_dim:
                raise ValueError(
                    f"predict_action_chunk returned shape {list(pred.shape)}, expected [{len(active)}, {hp}, {act_dim}] "
                    "(batch, pred_horizon, the environment's action size)"
                )
            for b, i in enumerate(active):
                ctls[i].accept_chunk(pred[b], observed_at=ctls[i].observed_at, ready_at=ctls[i].observed_at)
            for j in range(ha):
                # The observation after action j reaches the next window iff j >= ha - ho.
                if skip_unread_clouds and ha > ho and j in (0, ha - ho):
                    vec.call("observe_clouds", j == ha - ho)
                for i in active:
                    actions[i] = ctls[i].next_action()
                obs, _, _, _, info = vec.step(actions.reshape(workers, k, act_dim))
                new_done = flat(info["done"])
                pcs, states, fresh = flat(obs["pc"]), flat(obs["state"]), flat(info["fresh_cloud"])
                for i in active:
                    if not done[i]:
                        t = ctls[i].observed_at + 1.0
                        pc = subsample_cloud(pcs[i], num_points, streams[i][0]) if fresh[i] else ctls[i].history.latest.pc
                        ctls[i].observe(Frame(t, pc, states[i].copy()))
                done = new_done.copy()
                collect(info)
                if done[active].all():
                    break
    except BaseException:
        stopped = True
        interrupts.stopping()
        if interrupts.signum is not None:  # a worker that a signal ended fails its call first, at times
            raise EvaluationInterrupted(interrupts.signum) from None
        raise
    finally:
        _close(vec, terminate=stopped)


def _start_workers(fns: list[Callable[[], gym.Env]], mode: Any, interrupts: _Interrupts) -> gym.vector.AsyncVectorEnv:
    """An :class:`~gymnasium.vector.AsyncVectorEnv` of spawned workers that handle signals as the
    module docstring says; if starting it fails, the workers already started are stopped."""
    import multiprocessing

    before = set(multiprocessing.active_children())
    try:
        with interrupts.deferred(), _signals_blocked():
            return gym.vector.AsyncVectorEnv(fns, shared_memory=True, autoreset_mode=mode, context="spawn")
    except BaseException:
        interrupts.stopping()
        for process in set(multiprocessing.active_children()) - before:
            process.terminate()
            process.join()
        if interrupts.signum is not None:  # a worker that a signal ended broke the start-up
            raise EvaluationInterrupted(interrupts.signum) from None
        raise


def _close(vec: gym.vector.VectorEnv, terminate: bool) -> None:
    """Close a vector env; after an error or a signal, stop its workers without waiting on them
    (and without gymnasium's warnings about the call they were in)."""
    if not terminate:
        vec.close()
        return
    processes = list(getattr(vec, "processes", []))  # none for a SyncVectorEnv
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=10)
        if process.is_alive():  # stuck outside Python, where SIGTERM's handler cannot run
            process.kill()
            process.join()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            vec.close(terminate=True)
        except Exception:  # noqa: BLE001  (a worker already gone: its pipe is broken)
            vec.closed = True  # nothing left to close; keeps its __del__ from trying again
