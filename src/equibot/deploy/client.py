"""The robot side of the policy server: :class:`PolicyClient` (imports only numpy, pyzmq, msgpack).

Example::

    from equibot.deploy.client import PolicyClient

    with PolicyClient("tcp://127.0.0.1:5555", timeout_s=2.0) as client:
        client.reset(seed=0)                     # a new session: empty observation history
        reply = client.predict(pc, state, time=t)  # pc [N, 3], state [S], t seconds
        chunk = reply["chunk"]                    # [Hp, A] float32, world frame

Every request carries an id and the client accepts only the reply with that id, so a reply that
arrives after its request timed out is discarded, never taken for the next one's. A timeout
raises :class:`TimeoutError` and reconnects the socket; the session (kept by the server) survives.
"""

from __future__ import annotations

import itertools
import time
import uuid
from typing import Any

import numpy as np

from .protocol import PROTOCOL_VERSION, ProtocolError, decode_array, encode_array, pack, unpack


class ServerError(RuntimeError):
    """The server answered with an error (its message is the exception's)."""


class PolicyClient:
    """One session on a policy server (see :mod:`equibot.deploy.server`)."""

    def __init__(self, address: str = "tcp://127.0.0.1:5555", token: str | None = None, timeout_s: float = 5.0,
                 session: str | None = None):
        import zmq

        self._zmq = zmq
        self.address, self.token, self.timeout_s = address, token, float(timeout_s)
        self.session = session or uuid.uuid4().hex
        self._ids = itertools.count(1)
        self._context = zmq.Context.instance()
        self._socket = None
        self._connect()

    def _connect(self) -> None:
        if self._socket is not None:
            self._socket.close(0)
        self._socket = self._context.socket(self._zmq.DEALER)
        self._socket.setsockopt(self._zmq.LINGER, 0)
        self._socket.connect(self.address)

    def request(self, op: str, **fields: Any) -> dict[str, Any]:
        """Send one request and return its reply map; :class:`ServerError` if it failed."""
        rid = next(self._ids)
        message = {"v": PROTOCOL_VERSION, "id": rid, "op": op, **fields}
        if self.token is not None:
            message["token"] = self.token
        if op != "info":
            message.setdefault("session", self.session)
        self._socket.send_multipart([b"", pack(message)])
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._socket.poll(int(remaining * 1000) + 1):
                self._connect()  # drop whatever arrives late
                raise TimeoutError(f"no reply from {self.address} to {op!r} within {self.timeout_s} s")
            reply = unpack(self._socket.recv_multipart()[-1])
            if reply.get("id") == rid:
                break
            if reply.get("id") is None and not reply.get("ok", True):
                raise ServerError(reply.get("error", "the server could not read the request"))
            # a late reply to an earlier, timed-out request: discard it
        if not reply.get("ok"):
            raise ServerError(reply.get("error", "unknown error"))
        return reply

    def info(self) -> dict[str, Any]:
        return self.request("info")

    def reset(self, seed: int | None = None) -> None:
        """Open (or restart) this client's session: its observation history starts empty."""
        self.request("reset", seed=seed)

    def observe(self, pc: np.ndarray, state: np.ndarray, time: float | None = None) -> int:
        """Append a frame to the session's history without predicting (``pc`` [N, 3], ``state`` [S],
        ``time`` seconds, default now); returns the frames the session has received."""
        frame = {"time": float(time if time is not None else _now()), "pc": encode_array(np.asarray(pc)),
                 "state": encode_array(np.asarray(state))}
        return int(self.request("observe", frame=frame)["history"])

    def predict(self, pc: np.ndarray, state: np.ndarray, time: float | None = None, seed: int | None = None) -> dict[str, Any]:
        """Send the newest frame (``pc`` [N, 3], ``state`` [S], its ``time`` in seconds, default
        now) and get ``{"chunk": [Hp, A], "observed_at", "inference_s", "history"}``."""
        frame = {"time": float(time if time is not None else _now()), "pc": encode_array(np.asarray(pc)),
                 "state": encode_array(np.asarray(state))}
        reply = self.request("predict", frame=frame, seed=seed)
        try:
            reply["chunk"] = decode_array(reply["chunk"], "reply 'chunk'")
        except (KeyError, ProtocolError) as e:
            raise ServerError(f"malformed reply: {e}") from e
        return reply

    def close(self, end_session: bool = True) -> None:
        """End the session on the server (unless ``end_session=False``) and close the socket."""
        if self._socket is None:
            return
        if end_session:
            try:
                self.request("close")
            except (TimeoutError, ServerError):
                pass
        self._socket.close(0)
        self._socket = None

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _now() -> float:
    return time.time()


__all__ = ["PolicyClient", "ServerError"]
