"""The policy server's wire format: msgpack maps over ZeroMQ, arrays as typed byte strings.

Why ZeroMQ + msgpack: a robot computer needs a small client with no code generation (gRPC's
protobuf stubs) and no event loop (WebSocket servers); ZeroMQ's ROUTER/DEALER sockets give
concurrent clients, per-message framing and reconnects, and msgpack carries the arrays as raw
bytes without pickling (nothing received is ever executed).

Requests (version 1), one msgpack map each::

    {"v": 1, "id": int, "op": "info" | "reset" | "observe" | "predict" | "close",
     "token": str (required when the server has one), "session": str (reset/observe/predict/close),
     "frame": {"time": float seconds, "pc": array [N, 3], "state": array [S]} (observe/predict),
     "seed": int (predict, optional: the initial noise's generator seed)}

Replies: ``{"id": <the request's id>, "ok": true, ...}`` or ``{"id": ..., "ok": false, "error": str}``.
``predict`` appends the frame to the session's observation history (padded with its first frame at
a session's start) and replies ``{"chunk": array [Hp, A] float32, "observed_at": the frame's time,
"inference_s": float, "history": frames received}``. ``observe`` appends the frame without predicting
and replies ``{"history": frames received}``: a robot that observes every control period but
predicts only every few periods sends the frames in between with it, so that the window the policy
sees holds consecutive frames, as in training. An array is ``{"nd": [dtype str, shape,
bytes]}`` with dtype ``"<f4"`` or ``"<f8"``.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
OPS = ("info", "reset", "observe", "predict", "close")
ARRAY_DTYPES = ("<f4", "<f8")
MAX_SESSION_NAME = 128


class ProtocolError(ValueError):
    """A request or reply that does not follow the protocol (the message says what is wrong)."""


def encode_array(x: np.ndarray) -> dict[str, Any]:
    x = np.ascontiguousarray(x)
    if x.dtype == np.float64:
        dtype = "<f8"
    else:
        x, dtype = x.astype("<f4", copy=False), "<f4"
    return {"nd": [dtype, list(x.shape), x.tobytes()]}


def decode_array(obj: Any, what: str) -> np.ndarray:
    """The array in ``obj`` (see :func:`encode_array`), checked; ``what`` names it in errors."""
    if not isinstance(obj, dict) or set(obj) != {"nd"} or not isinstance(obj["nd"], (list, tuple)) or len(obj["nd"]) != 3:
        raise ProtocolError(f"{what} must be an array ({{'nd': [dtype, shape, bytes]}})")
    dtype, shape, data = obj["nd"]
    if dtype not in ARRAY_DTYPES:
        raise ProtocolError(f"{what} has dtype {dtype!r}; send one of {ARRAY_DTYPES}")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shape) or len(shape) > 8:
        raise ProtocolError(f"{what} has an invalid shape {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError(f"{what}'s data must be bytes")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise ProtocolError(f"{what} has {len(data)} bytes of data, its shape {list(shape)} and dtype {dtype} need {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def pack(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, default=_encode_default, use_bin_type=True)


def unpack(payload: bytes, max_bytes: int | None = None) -> dict[str, Any]:
    """One message; a :class:`ProtocolError` if it is too large, not msgpack or not a map."""
    if max_bytes is not None and len(payload) > max_bytes:
        raise ProtocolError(f"message of {len(payload)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        message = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, msgpack.UnpackException, TypeError) as e:
        raise ProtocolError(f"not a msgpack message ({e})") from e
    if not isinstance(message, dict):
        raise ProtocolError("a message must be a msgpack map")
    return message


__all__ = ["PROTOCOL_VERSION", "OPS", "ProtocolError", "encode_array", "decode_array", "pack", "unpack"]
