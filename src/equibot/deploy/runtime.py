"""The deployment runtime: observation, inference and execution in separate processes.

::

    robot.observe() ──raw frame──▶ observation process ──frame──▶ inference process
         ▲           (executor)    segment hook, downsample        ObservationHistory (local policy)
         │                          to the policy's points          or a PolicyClient session
         │                                                          (equibot serve)
    robot.act() / robot.stop()  ◀──────────── chunk [Hp, A], observed_at ─────┘
    executor (this process): ChunkController at the control rate

* The **executor** (the process that calls :meth:`Runtime.run_episode`, where the robot object
  lives) reads ``robot.observe()`` every control period, forwards the frame, and executes one
  action per period from its :class:`~equibot.deploy.ChunkController`. It never waits on another
  stage in real time: frames and requests go out through :class:`multiprocessing.Queue` (whose
  ``put`` does not block) and chunks are taken when they are there. When no action is queued it
  calls ``robot.stop()`` — the safe hold (zero velocity, gripper unchanged) — and counts it in
  ``held``.
* The **observation process** applies the segmentation hook (``segment(frame) -> pc [M, 3]``, a
  picklable function; none keeps the whole cloud) and downsamples to the policy's ``num_points``
  with the episode's own generator (as evaluation does: :func:`~equibot.evaluation.rollout.
  subsample_cloud` with :func:`~equibot.evaluation.rollout.episode_streams`). In real time it
  processes only the newest frame it has; in lockstep every frame, in order.
* The **inference process** keeps the observation history — every frame it receives, padded with
  the first at an episode's start — and answers each request (which names the frame the executor
  has just sent) with a chunk ``[Hp, A]`` predicted from that frame's window (lockstep) or from the
  newest frame it has, at least that one (real time), and that frame's time (``observed_at``). It runs a local policy (a checkpoint directory or a
  policy object) or forwards to ``equibot serve`` through a
  :class:`~equibot.deploy.client.PolicyClient` (the frames in between predictions go as
  ``observe`` requests, so the server's window is the same). A local policy draws its diffusion
  noise exactly as evaluation does (per-episode generator, rotated with the scene when
  ``paired_noise``), so a lockstep run without latency reproduces :func:`~equibot.evaluation.
  rollout.evaluate`'s episode.
* **Failures**: if the inference or the observation process exits, or a request has no answer
  after ``inference_timeout_s``, the executor calls ``robot.stop()`` at once (it waits on the
  processes' sentinels between periods, so a death is seen within the period it happens in), ends
  the episode and reports the reason in the result's ``"error"``; the processes are restarted for
  the next episode.

Two clocks:

* **lockstep** (``latency_periods=k``, a simulated robot): step ``t`` is at ``t × dt``. The chunk
  predicted from the observation of step ``t`` becomes available at step ``t + k`` — the executor
  takes it from the inference process then (waiting for it if needed) and accepts it with
  ``ready_at = (t + k) × dt`` — and ``replan_at`` defaults to ``k``, so the robot executes the
  previous chunk's last ``k`` actions while the next one is "in flight". With the latency rule the
  new chunk is executed from action ``k``; without it from action 0 (each action ``k`` periods
  late). Deterministic given the seeds.
* **real time** (``latency_ms=X``): the executor ticks every ``dt`` on :func:`time.monotonic`, the
  robot's frames carry that clock, and the inference process releases each chunk no earlier than
  ``X`` ms after the observation it was predicted from (``X = 0``: as soon as it is computed). A
  chunk is accepted at the first tick after it arrives, ``ready_at`` that tick's scheduled time
  (the execution time of its first action, as the paper measures). ``replan_at`` follows the last measured latency
  (``ceil(latency / dt)``, at most ``Ha − 1``) unless given.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue as _queue
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import wait as _wait_any
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .controller import ChunkController, Frame, ObservationHistory

__all__ = ["Runtime", "InferenceFailure"]

_POLL_S = 0.02  # how often a lockstep wait looks at the processes


class InferenceFailure(RuntimeError):
    """The runtime could not start (the message says which process and why)."""


@dataclass
class _Request:
    episode: int
    rid: int
    sent_wall: float
    due_step: int


# --------------------------------------------------------------------------------------------
# The observation process
# --------------------------------------------------------------------------------------------


def _get(in_q: Any, parent: int) -> tuple:
    """The next message, or ("quit",) once the process that started this one is gone."""
    while True:
        try:
            return in_q.get(timeout=1.0)
        except _queue.Empty:
            if os.getppid() != parent:
                return ("quit",)


def _observation_main(in_q: Any, out_q: Any, segment: Callable[[Frame], np.ndarray] | None, realtime: bool) -> None:
    from ..evaluation.rollout import episode_streams, subsample_cloud

    parent = os.getppid()
    episode, rng, num_points = None, None, None
    while True:
        messages = [_get(in_q, parent)]
        if realtime:  # take everything waiting; of consecutive frames only the newest is processed
            while True:
                try:
                    messages.append(in_q.get_nowait())
                except _queue.Empty:
                    break
        for i, msg in enumerate(messages):
            if msg[0] == "quit":
                return
            if msg[0] == "episode":
                _, episode, spec = msg
                rng = episode_streams(spec["sample_seed"], spec["seed"])[0]
                num_points = spec["num_points"]
                out_q.put(msg)
            elif msg[0] == "frame" and msg[1] == episode:
                if realtime and any(m[0] == "frame" and m[1] == episode for m in messages[i + 1 :]):
                    continue
                frame = msg[2]
                pc = frame.pc if segment is None else np.asarray(segment(frame))
                pc = subsample_cloud(pc, num_points, rng)
                out_q.put(("frame", episode, Frame(frame.time, pc, np.array(frame.state, copy=True))))


# --------------------------------------------------------------------------------------------
# The inference process
# --------------------------------------------------------------------------------------------


class _LocalBackend:
    """A policy in this process; noise drawn per episode as :func:`evaluate` draws it."""

    def __init__(self, policy: Any, overrides: dict[str, Any], inference_backend: str = "eager"):
        import torch

        from ..evaluation.rollout import _call_style, _needs_step_noise, _policy_dtype_device

        if isinstance(policy, (str, Path)):
            from ..policies import load_policy

            policy = load_policy(policy, **overrides)
        if hasattr(policy, "eval"):
            policy.eval()
        if inference_backend != "eager":
            policy.optimize_for_inference(inference_backend)
        self.policy, self.torch = policy, torch
        cfg = policy.config
        self.style = _call_style(policy)
        self.step_noise = self.style == "noise" and _needs_step_noise(policy)
        self.dtype, self.device = _policy_dtype_device(policy)
        self.info = {"obs_horizon": int(cfg.obs_horizon), "pred_horizon": int(cfg.pred_horizon),
                     "action_horizon": int(cfg.action_horizon), "num_points": int(cfg.num_points),
                     "action_dim": int(cfg.action_layout.size),
                     "policy_type": getattr(policy, "policy_type", type(policy).__name__)}
        self.history = ObservationHistory(self.info["obs_horizon"])

    def episode(self, spec: dict[str, Any]) -> None:
        from ..evaluation.rollout import _noise_rotations, episode_streams

        torch = self.torch
        self.history.reset()
        self.noise_gen = episode_streams(spec["sample_seed"], spec["seed"])[1]
        seq = np.random.SeedSequence([int(spec["sample_seed"]), int(spec["seed"]), 1])
        self.chunk_gen = torch.Generator().manual_seed(int(seq.generate_state(1)[0]))
        rotation = spec.get("scene_rotation")
        layout = getattr(self.policy.config, "action_layout", None)
        self.rotate = None
        if spec.get("paired_noise") and rotation is not None:
            self.rotate = _noise_rotations(np.asarray(rotation, dtype=np.float64)[None], layout)

    def observe(self, frame: Frame) -> None:
        self.history.append(frame)

    def predict(self) -> np.ndarray:
        torch, hp, a = self.torch, self.info["pred_horizon"], self.info["action_dim"]
        window = self.history.window()
        obs = {"pc": torch.as_tensor(window["pc"][None], dtype=torch.float32),
               "state": torch.as_tensor(window["state"][None], dtype=torch.float32)}
        kwargs: dict[str, Any] = {}
        if self.style == "noise":
            noise = torch.randn((hp, a), generator=self.noise_gen, dtype=self.dtype)
            z = None
            if self.step_noise:
                self.policy.noise_scheduler.set_timesteps(self.policy.config.num_inference_steps)
                k = len(self.policy.noise_scheduler.timesteps)
                z = torch.randn((k, hp, a), generator=self.noise_gen, dtype=self.dtype)
            if self.rotate is not None:
                noise = self.rotate(0, noise)
                z = None if z is None else self.rotate(0, z)
            kwargs["initial_noise"] = noise[None].to(self.device)
            if z is not None:
                kwargs["step_noise"] = z[:, None].to(self.device)
        elif self.style == "generator":
            kwargs["generator"] = self.chunk_gen
        with torch.no_grad():
            pred = self.policy.predict_action_chunk(obs, **kwargs)
        pred = torch.as_tensor(pred).detach().cpu().double().numpy()
        if pred.shape != (1, hp, a):
            raise ValueError(f"predict_action_chunk returned shape {list(pred.shape)}, expected [1, {hp}, {a}]")
        return pred[0]


class _ServerBackend:
    """A session on ``equibot serve``: frames between predictions go as ``observe`` requests."""

    def __init__(self, address: str, token: str | None, timeout_s: float):
        from .client import PolicyClient

        self.client = PolicyClient(address, token=token, timeout_s=timeout_s)
        info = self.client.info()
        self.info = {"obs_horizon": int(info["obs_horizon"]), "pred_horizon": int(info["pred_horizon"]),
                     "action_horizon": int(info["action_horizon"]), "num_points": int(info["num_points"]),
                     "action_dim": int(sum(int(f["size"]) for f in info["action_layout"])),
                     "policy_type": info.get("policy_type"), "server": address}
        self.unsent: deque[Frame] = deque(maxlen=self.info["obs_horizon"])

    def episode(self, spec: dict[str, Any]) -> None:
        self.client.reset(seed=int(spec["seed"]))
        self.unsent.clear()
        self.seeds = np.random.default_rng(np.random.SeedSequence([int(spec["sample_seed"]), int(spec["seed"]), 2]))

    def observe(self, frame: Frame) -> None:
        self.unsent.append(frame)

    def predict(self) -> np.ndarray:
        frames = list(self.unsent)
        self.unsent.clear()
        for f in frames[:-1]:
            self.client.observe(f.pc, f.state, time=f.time)
        last = frames[-1]
        reply = self.client.predict(last.pc, last.state, time=last.time, seed=int(self.seeds.integers(2**62)))
        return np.asarray(reply["chunk"], dtype=np.float64)


def _inference_main(source: dict[str, Any], in_q: Any, out_q: Any, realtime: bool) -> None:
    try:
        if source.get("threads"):
            import torch

            torch.set_num_threads(int(source["threads"]))
        if source.get("server"):
            backend: Any = _ServerBackend(source["server"], source.get("token"), source.get("request_timeout_s", 5.0))
        else:
            backend = _LocalBackend(source["policy"], source.get("overrides") or {}, source.get("inference_backend", "eager"))
    except Exception as e:  # noqa: BLE001 - reported to the executor, which says what failed
        out_q.put(("fatal", f"{type(e).__name__}: {e}"))
        return
    out_q.put(("ready", backend.info))

    episode, newest = None, None
    held: deque[Frame] = deque()  # lockstep: frames after the requested one wait here
    pending: tuple | None = None  # ("predict", episode, rid, frame_time, latency_s)

    def handle(msg: tuple) -> bool:
        nonlocal episode, newest, pending
        kind = msg[0]
        if kind == "quit":
            return False
        if kind == "episode":
            episode, newest = msg[1], None
            held.clear()
            backend.episode(msg[2])
            if pending is not None and pending[1] < episode:
                pending = None
        elif kind == "frame" and msg[1] == episode:
            if realtime:
                backend.observe(msg[2])
            else:
                held.append(msg[2])
            newest = msg[2].time
        elif kind == "predict":
            pending = msg
        return True

    parent = os.getppid()
    while True:
        if not handle(_get(in_q, parent)):
            return
        if pending is None or pending[1] != episode or newest is None:
            continue
        _, ep, rid, frame_time, latency_s = pending
        if newest < frame_time:  # the requested frame (or a newer one) has not come through yet
            continue
        if not realtime:  # lockstep: predict from exactly the requested frame
            while held and held[0].time <= frame_time:
                backend.observe(held.popleft())
        else:  # real time: from the newest frame there is
            while True:
                try:
                    if not handle(in_q.get_nowait()):
                        return
                except _queue.Empty:
                    break
            if pending is None or pending[1] != episode:
                continue
        observed_at = frame_time if not realtime else newest
        start = time.perf_counter()
        try:
            chunk = backend.predict()
        except Exception as e:  # noqa: BLE001 - the executor stops the robot and reports it
            out_q.put(("error", ep, rid, f"{type(e).__name__}: {e}"))
            pending = None
            continue
        inference_s = time.perf_counter() - start
        if latency_s:  # injected latency (real time): release the chunk latency_s after its observation
            delay = observed_at + latency_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pending = None
        out_q.put(("chunk", ep, rid, chunk, observed_at, inference_s, time.monotonic()))


# --------------------------------------------------------------------------------------------
# The executor
# --------------------------------------------------------------------------------------------


class Runtime:
    """Observation and inference processes for a policy, and the executor that drives a robot.

    Args:
        policy: a checkpoint directory or a policy object (pickled to the inference process); or
        server: the address of ``equibot serve`` (``tcp://host:port``), with its ``token``.
        segment: ``segment(frame) -> pc [M, 3]``, run in the observation process (a module-level
            function, so that it can be sent there); None keeps the whole cloud.
        sample_seed: seeds the per-episode streams (downsampling, diffusion noise).
        paired_noise: rotate a local policy's noise with the scene (as evaluation does).
        overrides: policy config overrides when loading a directory (e.g. ``num_inference_steps``).
        threads: torch threads in the inference process.
        request_timeout_s: the client's timeout for one server request.
        startup_timeout_s: how long loading the policy (or reaching the server) may take.
        realtime: the clock of the runs (see the module docstring); :meth:`run_episode` needs
            ``latency_ms`` in real time and ``latency_periods`` in lockstep.
        inference_backend: a local policy's ``optimize_for_inference`` back-end (``"eager"``,
            ``"fewcol"``, ``"onnxruntime"``, ...), applied in the inference process.

    Use as a context manager; :meth:`run_episode` starts the processes if they are not running.
    """

    def __init__(self, policy: Any = None, server: str | None = None, token: str | None = None,
                 segment: Callable[[Frame], np.ndarray] | None = None, sample_seed: int = 0, paired_noise: bool = True,
                 overrides: dict[str, Any] | None = None, threads: int | None = None, request_timeout_s: float = 5.0,
                 startup_timeout_s: float = 300.0, realtime: bool = False, inference_backend: str = "eager"):
        if (policy is None) == (server is None):
            raise ValueError("give either a policy (a checkpoint directory or a policy object) or a server address")
        if server is not None and inference_backend != "eager":
            raise ValueError("inference_backend applies to a local policy; choose the server's with `equibot serve --backend`")
        self.source = {"policy": policy, "server": server, "token": token, "overrides": dict(overrides or {}),
                       "threads": threads, "request_timeout_s": float(request_timeout_s), "inference_backend": inference_backend}
        self.segment, self.sample_seed, self.paired_noise = segment, int(sample_seed), bool(paired_noise)
        self.startup_timeout_s, self.realtime = float(startup_timeout_s), bool(realtime)
        self.info: dict[str, Any] | None = None
        self._procs: dict[str, Any] = {}
        self._episodes = 0
        self._rids = 0

    # ------------------------------------------------------------------ processes
    @property
    def inference_process(self) -> Any:
        return self._procs.get("inference")

    @property
    def observation_process(self) -> Any:
        return self._procs.get("observation")

    def start(self) -> dict[str, Any]:
        """Start both processes (if not running) and return the policy's info (horizons, points)."""
        if self._procs and all(p.is_alive() for p in self._procs.values()):
            return self.info
        self._shutdown()
        ctx = mp.get_context("spawn")  # not fork: torch's and OpenMP's threads do not survive a fork
        self._obs_q, self._infer_q, self._result_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
        self._procs = {
            "inference": ctx.Process(target=_inference_main, args=(self.source, self._infer_q, self._result_q, self.realtime),
                                     name="equibot-inference", daemon=True),
            "observation": ctx.Process(target=_observation_main, args=(self._obs_q, self._infer_q, self.segment, self.realtime),
                                       name="equibot-observation", daemon=True),
        }
        for p in self._procs.values():
            p.start()
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            try:
                msg = self._result_q.get(timeout=_POLL_S * 5)
            except _queue.Empty:
                dead = self._dead()
                if dead or time.monotonic() > deadline:
                    self._shutdown()
                    raise InferenceFailure(dead or f"the inference process did not load the policy within {self.startup_timeout_s} s")
                continue
            if msg[0] == "fatal":
                self._shutdown()
                what = f"the policy server at {self.source['server']}" if self.source["server"] else "the policy"
                raise InferenceFailure(f"the inference process could not load {what}: {msg[1]}")
            if msg[0] == "ready":
                self.info = msg[1]
                return self.info

    def _dead(self) -> str | None:
        for name, p in self._procs.items():
            if not p.is_alive():
                return f"the {name} process exited (exit code {p.exitcode})"
        return None

    def _shutdown(self) -> None:
        for name, p in self._procs.items():
            q = self._obs_q if name == "observation" else self._infer_q
            if p.is_alive():
                try:
                    q.put(("quit",))
                except (OSError, ValueError):
                    pass
        for p in self._procs.values():
            p.join(timeout=1.0)
            if p.is_alive():
                p.kill()
                p.join(timeout=1.0)
        self._procs = {}

    def close(self) -> None:
        self._shutdown()

    def __enter__(self) -> "Runtime":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ episodes
    def run_episode(self, robot: Any, seed: int = 0, *, latency_periods: int | None = None, latency_ms: float | None = None,
                    latency_rule: bool = True, replan_at: int | None = None, inference_timeout_s: float = 5.0,
                    max_steps: int | None = None) -> dict[str, Any]:
        """Run one episode of ``robot`` (a :class:`~equibot.deploy.robot.Robot`) under the policy.

        Lockstep runs take ``latency_periods`` (k >= 0), real-time runs ``latency_ms`` (>= 0); see
        the module docstring. The episode ends when ``robot.done``, after ``max_steps`` commands,
        or at a failure. Returns ``{"seed", "steps", "chunks", "skipped": [per chunk], "late_chunks",
        "held": safe-hold commands, "latency_s": [per chunk, ready_at − observed_at],
        "first_action_latency_s": [per chunk, real time: observation to its first action],
        "computed_latency_s": [per chunk, real time: observation to the chunk leaving the inference
        process],
        "overruns": periods the loop ran late, "error": None or what stopped the robot, ...}`` plus
        ``robot.result`` when the robot has one (the simulated tasks: score, success).
        """
        if self.realtime:
            if latency_ms is None or latency_periods is not None:
                raise ValueError("a real-time runtime takes latency_ms (>= 0), not latency_periods")
            if latency_ms < 0:
                raise ValueError(f"latency_ms must be >= 0, got {latency_ms}")
        else:
            if latency_ms is not None:
                raise ValueError("a lockstep runtime takes latency_periods; make the Runtime with realtime=True for latency_ms")
            latency_periods = 0 if latency_periods is None else int(latency_periods)
            if latency_periods < 0:
                raise ValueError(f"latency_periods must be >= 0, got {latency_periods}")
        if inference_timeout_s <= 0:
            raise ValueError(f"inference_timeout_s must be > 0, got {inference_timeout_s}")
        if getattr(robot, "realtime", self.realtime) != self.realtime:
            raise ValueError(f"the robot's clock is {'real time' if robot.realtime else 'simulated'} but the runtime runs "
                             f"{'in real time' if self.realtime else 'in lockstep'}; make both the same (SimRobot(realtime=...))")
        info = self.start()
        ha = info["action_horizon"]
        if not self.realtime and replan_at is None and latency_periods >= ha:
            raise ValueError(f"latency_periods ({latency_periods}) must be below the action horizon Ha={ha}: the robot "
                             "would run out of actions before every chunk; pass replan_at (equibot deploy --replan-at) to hold instead")
        fixed_replan = replan_at is not None
        if replan_at is None:
            replan_at = 0 if self.realtime else latency_periods
        ctl = ChunkController(info["obs_horizon"], info["pred_horizon"], ha, control_period=robot.control_period,
                              latency_rule=latency_rule, replan_at=int(replan_at))
        robot.reset(seed)
        self._episodes += 1
        episode = self._episodes
        spec = {"seed": int(seed), "sample_seed": self.sample_seed, "num_points": info["num_points"],
                "paired_noise": self.paired_noise, "scene_rotation": getattr(robot, "scene_rotation", None)}
        self._obs_q.put(("episode", episode, spec))
        out: dict[str, Any] = {"seed": int(seed), "mode": "realtime" if self.realtime else "lockstep",
                               "latency_periods": latency_periods, "latency_ms": latency_ms, "latency_rule": bool(latency_rule),
                               "replan_at": int(replan_at), "steps": 0, "held": 0, "latency_s": [],
                               "first_action_latency_s": [], "computed_latency_s": [], "overruns": 0, "error": None}
        state = _EpisodeState(episode, ctl)
        try:
            if self.realtime:
                self._run_realtime(robot, state, out, float(latency_ms) / 1000.0, fixed_replan, inference_timeout_s, max_steps)
            else:
                self._run_lockstep(robot, state, out, latency_periods, inference_timeout_s, max_steps)
        except BaseException:
            robot.stop()  # an exception (or Ctrl-C) in the executor leaves the robot holding
            raise
        out.update(chunks=ctl.chunks, skipped=list(ctl.skipped), late_chunks=ctl.late_chunks)
        if hasattr(robot, "result"):
            out.update({k: v for k, v in robot.result.items() if k != "seed"})
        return out

    # ------------------------------------------------------------------ helpers
    def _send_frame(self, st: "_EpisodeState", frame: Frame) -> None:
        if st.last_sent is None or frame.time > st.last_sent:
            self._obs_q.put(("frame", st.episode, frame))
            st.last_sent = frame.time

    def _request(self, st: "_EpisodeState", frame_time: float | None, latency_s: float, due_step: int) -> None:
        self._rids += 1
        st.request = _Request(st.episode, self._rids, time.monotonic(), due_step)
        self._infer_q.put(("predict", st.episode, self._rids, frame_time, latency_s))

    def _failure(self, st: "_EpisodeState", timeout_s: float, since: float | None) -> str | None:
        """Why the robot must stop now: a process exited, or the outstanding request has waited
        more than ``timeout_s`` since ``since`` (None: no wait is running)."""
        dead = self._dead()
        if dead:
            return dead
        if st.request is not None and since is not None and time.monotonic() - since > timeout_s:
            return f"the inference process did not answer within {timeout_s} s"
        return None

    def _fail(self, robot: Any, out: dict[str, Any], reason: str, step: int) -> None:
        robot.stop()
        out["error"] = f"{reason}; the robot was stopped at step {step}"
        out["stopped_at_step"] = step
        self._shutdown()

    def _take(self, st: "_EpisodeState", block_s: float) -> tuple | None:
        """The reply to the outstanding request, if it arrives within ``block_s`` (replies to
        earlier requests are dropped); ("error", message) for an error reply."""
        deadline = time.monotonic() + block_s
        while True:
            try:
                msg = self._result_q.get(timeout=max(0.0, deadline - time.monotonic())) if block_s > 0 else self._result_q.get_nowait()
            except _queue.Empty:
                return None
            if st.request is not None and msg[0] in ("chunk", "error") and msg[1] == st.episode and msg[2] == st.request.rid:
                return msg
            if block_s > 0 and time.monotonic() >= deadline:
                return None

    def _accept(self, st: "_EpisodeState", msg: tuple, now: float, out: dict[str, Any]) -> str | None:
        st.request = None
        if msg[0] == "error":
            return f"the inference process could not predict: {msg[3]}"
        _, _, _, chunk, observed_at, _, sent_at = msg
        try:
            st.ctl.accept_chunk(chunk, observed_at=observed_at, ready_at=now)
        except ValueError as e:
            return f"refused the policy's chunk: {e}"
        out["latency_s"].append(now - observed_at)
        if self.realtime:
            out["computed_latency_s"].append(sent_at - observed_at)
        st.fresh_observed_at = observed_at
        return None

    def _execute(self, robot: Any, st: "_EpisodeState", out: dict[str, Any], now: float) -> None:
        action = st.ctl.next_action()
        if action is None:
            robot.stop()
            out["held"] += 1
        else:
            robot.act(action, now)
            if st.fresh_observed_at is not None and self.realtime:
                out["first_action_latency_s"].append(time.monotonic() - st.fresh_observed_at)
        st.fresh_observed_at = None
        out["steps"] += 1

    def _run_lockstep(self, robot: Any, st: "_EpisodeState", out: dict[str, Any], k: int, timeout_s: float,
                      max_steps: int | None) -> None:
        step = 0
        while not robot.done and (max_steps is None or step < max_steps):
            reason = self._failure(st, timeout_s, None)
            if reason:
                return self._fail(robot, out, reason, step)
            frame = robot.observe()
            self._send_frame(st, frame)
            now = frame.time
            if st.request is None and st.ctl.needs_chunk():
                self._request(st, frame.time, 0.0, step + k)
            if st.request is not None and step >= st.request.due_step:
                due_since = time.monotonic()
                while True:  # the chunk is due now: wait for it, watching the processes
                    msg = self._take(st, _POLL_S)
                    if msg is not None:
                        break
                    reason = self._failure(st, timeout_s, due_since)
                    if reason:
                        return self._fail(robot, out, reason, step)
                reason = self._accept(st, msg, now, out)
                if reason:
                    return self._fail(robot, out, reason, step)
            self._execute(robot, st, out, now)
            step += 1

    def _run_realtime(self, robot: Any, st: "_EpisodeState", out: dict[str, Any], latency_s: float, fixed_replan: bool,
                      timeout_s: float, max_steps: int | None) -> None:
        dt = robot.control_period
        ha = st.ctl.action_horizon
        sentinels = [p.sentinel for p in self._procs.values()]
        step, next_tick = 0, time.monotonic()
        while not robot.done and (max_steps is None or step < max_steps):
            reason = self._failure(st, timeout_s, None)
            if reason:
                return self._fail(robot, out, reason, step)
            if time.monotonic() < next_tick:
                _wait_any(sentinels, timeout=max(0.0, next_tick - time.monotonic()))  # returns early if a process dies
                continue
            now = next_tick  # the tick's scheduled time: a few ms of scheduling jitter must not skip an action
            frame = robot.observe()
            self._send_frame(st, frame)
            if st.request is not None:
                msg = self._take(st, 0.0)
                if msg is not None:
                    reason = self._accept(st, msg, now, out)
                    if reason:
                        return self._fail(robot, out, reason, step)
                    if not fixed_replan:  # predict ahead by the latency just measured
                        st.ctl.replan_at = min(ha - 1, max(0, math.ceil(out["latency_s"][-1] / dt - 1e-6)))
                else:
                    reason = self._failure(st, timeout_s, st.request.sent_wall)
                    if reason:
                        return self._fail(robot, out, reason, step)
            if st.request is None and st.ctl.needs_chunk():
                self._request(st, frame.time, latency_s, step)
            self._execute(robot, st, out, now)
            step += 1
            next_tick += dt
            if time.monotonic() > next_tick:  # the period was overrun: start the next one now
                out["overruns"] += 1
                next_tick = time.monotonic()


class _EpisodeState:
    def __init__(self, episode: int, ctl: ChunkController):
        self.episode, self.ctl = episode, ctl
        self.request: _Request | None = None
        self.last_sent: float | None = None
        self.fresh_observed_at: float | None = None
