"""Serving ``predict_action_chunk`` to robots over the network (ZeroMQ; see :mod:`.protocol`).

:class:`PolicyService` is the logic — sessions, each with its own observation history, and the
checks every request passes before it may change anything — with no sockets, so that tests can
call it directly. :class:`PolicyServer` puts it behind a ZeroMQ ROUTER socket: any number of
clients connect at once and are answered one request at a time (the policy runs on one set of
cores; queuing requests is what a second inference thread would do too).

Security: the server binds to 127.0.0.1 unless told otherwise, refuses to bind to any other
address without a token, and compares tokens in constant time. Nothing received is unpickled.
A bad request gets ``{"ok": false, "error": ...}`` and changes no session.
"""

from __future__ import annotations

import hmac
import ipaddress
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from .controller import Frame, ObservationHistory
from .protocol import MAX_SESSION_NAME, OPS, PROTOCOL_VERSION, ProtocolError, decode_array, pack, unpack

DEFAULT_PORT = 5555
DEFAULT_MAX_REQUEST_BYTES = 16 * 2**20  # a 1024-point float64 cloud is 24 KiB; 16 MiB leaves room for big clouds
DEFAULT_MAX_SESSIONS = 64


@dataclass
class _Session:
    history: ObservationHistory
    rng: np.random.Generator
    last_used: float
    frames: int = 0


@dataclass
class PolicyService:
    """Sessions and inference for one policy; :meth:`handle` answers one request map.

    ``policy`` needs ``config`` (``obs_horizon``, ``pred_horizon``, ``action_horizon``,
    ``num_points``, ``state_layout``, ``action_layout``) and ``predict_action_chunk(obs,
    generator=...)`` — any :class:`~equibot.policies.DiffusionPolicyBase`. Clouds with more or fewer
    than ``num_points`` points are subsampled (or resampled) with the session's own generator.
    Sessions idle for ``session_timeout_s`` are dropped; at most ``max_sessions`` are open.
    """

    policy: Any
    token: str | None = None
    max_sessions: int = DEFAULT_MAX_SESSIONS
    session_timeout_s: float = 600.0
    clock: Callable[[], float] = time.monotonic
    sessions: "OrderedDict[str, _Session]" = field(default_factory=OrderedDict)

    def __post_init__(self) -> None:
        cfg = self.policy.config
        self.obs_horizon, self.pred_horizon = int(cfg.obs_horizon), int(cfg.pred_horizon)
        self.num_points, self.state_dim = int(cfg.num_points), int(cfg.state_layout.size)
        self.action_dim = int(cfg.action_layout.size)
        p = next(self.policy.parameters(), None) if hasattr(self.policy, "parameters") else None
        self._dtype = p.dtype if p is not None else torch.float32

    # ------------------------------------------------------------------ requests
    def handle_bytes(self, payload: bytes, max_bytes: int | None = DEFAULT_MAX_REQUEST_BYTES) -> bytes:
        """One encoded request -> one encoded reply (never raises for a bad request)."""
        try:
            request = unpack(payload, max_bytes)
        except ProtocolError as e:
            return pack({"id": None, "ok": False, "error": str(e)})
        return pack(self.handle(request))

    def handle(self, request: dict[str, Any]) -> dict[str, Any]:
        rid = request.get("id")
        try:
            return {"id": rid, "ok": True, **self._dispatch(request)}
        except ProtocolError as e:
            return {"id": rid, "ok": False, "error": str(e)}
        except Exception as e:  # a fault of the server's own must not stop it serving the other sessions
            return {"id": rid, "ok": False, "error": f"internal error ({type(e).__name__}: {e})"}

    def _dispatch(self, request: dict[str, Any]) -> dict[str, Any]:
        if request.get("v") != PROTOCOL_VERSION:
            raise ProtocolError(f"protocol version {request.get('v')!r} is not supported; this server speaks {PROTOCOL_VERSION}")
        if self.token is not None:
            given = request.get("token")
            if not isinstance(given, str) or not hmac.compare_digest(given.encode(), self.token.encode()):
                raise ProtocolError("missing or wrong token")
        op = request.get("op")
        if op not in OPS:
            raise ProtocolError(f"unknown op {op!r}; one of {OPS}")
        self._expire()
        if op == "info":
            return self.info()
        name = request.get("session")
        if not isinstance(name, str) or not 0 < len(name) <= MAX_SESSION_NAME:
            raise ProtocolError(f"'session' must be a string of 1 to {MAX_SESSION_NAME} characters")
        if op == "reset":
            self._open(name, request.get("seed"))
            return {"session": name}
        if op == "close":
            if self.sessions.pop(name, None) is None:
                raise ProtocolError(f"unknown session {name!r}")
            return {"session": name}
        if op == "observe":
            return self._observe(name, request)
        return self._predict(name, request)

    def info(self) -> dict[str, Any]:
        cfg = self.policy.config
        return {
            "policy_type": getattr(self.policy, "policy_type", type(self.policy).__name__),
            "obs_horizon": self.obs_horizon,
            "pred_horizon": self.pred_horizon,
            "action_horizon": int(cfg.action_horizon),
            "num_points": self.num_points,
            "state_layout": cfg.state_layout.to_dict(),
            "action_layout": cfg.action_layout.to_dict(),
            "sessions": len(self.sessions),
        }

    # ------------------------------------------------------------------ sessions
    def _expire(self) -> None:
        now = self.clock()
        for name in [n for n, s in self.sessions.items() if now - s.last_used > self.session_timeout_s]:
            del self.sessions[name]

    def _open(self, name: str, seed: Any) -> _Session:
        if seed is not None and not (isinstance(seed, int) and 0 <= seed < 2**63):
            raise ProtocolError("'seed' must be a non-negative integer")
        if name not in self.sessions and len(self.sessions) >= self.max_sessions:
            raise ProtocolError(f"the server has {self.max_sessions} open sessions; close one ('close') or wait for idle ones to expire")
        session = _Session(ObservationHistory(self.obs_horizon), np.random.default_rng(seed), self.clock())
        self.sessions[name] = session
        return session

    def _frame(self, request: dict[str, Any], session: _Session | None) -> Frame:
        """The request's frame, fully checked (nothing is changed before this returns)."""
        frame = request.get("frame")
        if not isinstance(frame, dict):
            raise ProtocolError("'predict' needs a 'frame' map with 'time', 'pc' and 'state'")
        t = frame.get("time")
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            raise ProtocolError("frame 'time' must be a finite number of seconds")
        pc = decode_array(frame.get("pc"), "frame 'pc'")
        state = decode_array(frame.get("state"), "frame 'state'")
        if pc.ndim != 2 or pc.shape[1] != 3 or pc.shape[0] == 0:
            raise ProtocolError(f"frame 'pc' must be [N, 3] with N >= 1, got {list(pc.shape)}")
        if state.shape != (self.state_dim,):
            raise ProtocolError(f"frame 'state' must be [{self.state_dim}] (the policy's state layout), got {list(state.shape)}")
        if not (np.isfinite(pc).all() and np.isfinite(state).all()):
            raise ProtocolError("frame 'pc' or 'state' holds NaN or infinite values")
        if session is not None and len(session.history) and float(t) < session.history.latest.time:
            raise ProtocolError(f"frame time {t} is older than the session's last frame ({session.history.latest.time})")
        return Frame(float(t), pc, state)

    def _session(self, name: str) -> _Session:
        session = self.sessions.get(name)
        if session is None:
            raise ProtocolError(f"unknown session {name!r}: open it with 'reset' first")
        return session

    def _sampled_frame(self, request: dict[str, Any], session: _Session) -> Frame:
        """The request's checked frame with ``num_points`` points (the session's generator picks them)."""
        from ..evaluation.rollout import subsample_cloud

        frame = self._frame(request, session)
        return Frame(frame.time, subsample_cloud(frame.pc, self.num_points, session.rng), frame.state)

    def _observe(self, name: str, request: dict[str, Any]) -> dict[str, Any]:
        session = self._session(name)
        frame = self._sampled_frame(request, session)
        session.history.append(frame)
        session.frames += 1
        session.last_used = self.clock()
        self.sessions.move_to_end(name)
        return {"session": name, "history": session.frames}

    def _predict(self, name: str, request: dict[str, Any]) -> dict[str, Any]:
        session = self._session(name)
        seed = request.get("seed")
        if seed is not None and not (isinstance(seed, int) and 0 <= seed < 2**63):
            raise ProtocolError("'seed' must be a non-negative integer")
        frame = self._sampled_frame(request, session)
        history = session.history.copy()  # the session's own history changes only if the policy can act
        history.append(frame)
        window = history.window()
        obs = {
            "pc": torch.as_tensor(window["pc"][None], dtype=self._dtype),
            "state": torch.as_tensor(window["state"][None], dtype=self._dtype),
        }
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        start = time.perf_counter()
        try:
            with torch.no_grad():
                chunk = self.policy.predict_action_chunk(obs, generator=generator)
        except ValueError as e:  # e.g. a degenerate cloud: the policy says what is wrong with the input
            raise ProtocolError(f"the policy cannot act on this observation: {e}") from e
        elapsed = time.perf_counter() - start
        chunk = chunk[0].detach().to(torch.float32).cpu().numpy()
        if not np.isfinite(chunk).all():
            raise ProtocolError("the policy returned non-finite actions for this observation; nothing to execute")
        session.history = history
        session.frames += 1
        session.last_used = self.clock()
        self.sessions.move_to_end(name)
        return {"session": name, "chunk": chunk, "observed_at": frame.time, "inference_s": elapsed, "history": session.frames}


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class PolicyServer:
    """A :class:`PolicyService` on a ZeroMQ ROUTER socket at ``tcp://host:port``.

    ``port=0`` picks a free port (:attr:`address` says which). A host other than a loopback address
    needs a ``token``. :meth:`serve` answers requests until :meth:`stop` is called, ``max_requests``
    have been answered, or ``duration_s`` has passed.
    """

    def __init__(self, service: PolicyService, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES):
        import zmq

        if not is_loopback(host) and service.token is None:
            raise ValueError(
                f"refusing to serve on {host} without a token: anyone who can reach it could drive the robot; "
                "pass a token (equibot serve --token ..., or EQUIBOT_SERVE_TOKEN) or bind to 127.0.0.1"
            )
        self.service, self.max_request_bytes = service, int(max_request_bytes)
        self._zmq = zmq
        self._context = zmq.Context.instance()
        self._socket = self._context.socket(zmq.ROUTER)
        self._socket.setsockopt(zmq.LINGER, 0)
        # Larger messages are dropped by ZeroMQ itself (the peer is disconnected): a memory guard.
        # Between max_request_bytes and it, the request is received and answered with an error.
        self._socket.setsockopt(zmq.MAXMSGSIZE, 4 * self.max_request_bytes)
        bind_host = f"[{host}]" if ":" in host and not host.startswith("[") else host
        if port == 0:
            port = self._socket.bind_to_random_port(f"tcp://{bind_host}")
        else:
            self._socket.bind(f"tcp://{bind_host}:{port}")
        self.host, self.port = host, int(port)
        self.address = f"tcp://{bind_host}:{self.port}"
        self._stopping = False
        self.requests = 0

    def stop(self) -> None:
        """Ask :meth:`serve` to return after the request it is answering (thread-safe)."""
        self._stopping = True

    def serve(self, max_requests: int | None = None, duration_s: float | None = None, poll_ms: int = 100) -> int:
        """Answer requests; returns how many were answered."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        poller = self._zmq.Poller()
        poller.register(self._socket, self._zmq.POLLIN)
        answered = 0
        while not self._stopping and (max_requests is None or answered < max_requests):
            if deadline is not None and time.monotonic() >= deadline:
                break
            if not dict(poller.poll(poll_ms)):
                continue
            frames = self._socket.recv_multipart()
            identity, payload = frames[0], frames[-1]
            envelope = frames[1:-1]  # [b""] from REQ-style clients, [] from DEALER clients
            reply = self.service.handle_bytes(payload, self.max_request_bytes)
            answered += 1
            self.requests += 1  # counted before the reply leaves, so a client that has it sees the count
            self._socket.send_multipart([identity, *envelope, reply])
        return answered

    def close(self) -> None:
        self._socket.close(0)

    def __enter__(self) -> "PolicyServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["PolicyService", "PolicyServer", "is_loopback", "DEFAULT_PORT"]
