"""The policy server: sessions and their histories, bad requests, concurrent clients on loopback."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
import torch

from equibot import EquiBotConfig, EquiBotPolicy
from equibot.deploy.client import PolicyClient, ServerError
from equibot.deploy.protocol import encode_array, pack, unpack
from equibot.deploy.server import PolicyServer, PolicyService, is_loopback
from equibot.geometry import Layout

HO, HP, HA, NPTS, S, A = 2, 4, 2, 5, 3, 2


class FailingPolicy:
    """Raises for a cloud whose first point is at the origin, as a policy refuses a degenerate input."""

    def __init__(self):
        self.inner = EchoPolicy()
        self.config = self.inner.config

    def parameters(self):
        return self.inner.parameters()

    def predict_action_chunk(self, obs, generator=None):
        if torch.all(obs["pc"][0, -1, 0] == 0):
            raise ValueError("degenerate cloud")
        if torch.all(obs["pc"][0, -1, 0] == 7):
            raise RuntimeError("a bug")
        return self.inner.predict_action_chunk(obs, generator)


def test_a_policy_failure_is_an_error_reply_that_leaves_the_history_unchanged():
    service = PolicyService(FailingPolicy())
    service.handle(req("reset"))
    good = {**frame(0.0, 1.0), "pc": encode_array(np.ones((NPTS, 3)))}
    assert service.handle(req("predict", frame=good))["ok"]
    r = service.handle(req("predict", frame={**frame(0.1, 2.0)}))  # zeros: refused by the policy
    assert not r["ok"] and "cannot act on this observation: degenerate cloud" in r["error"]
    r = service.handle(req("predict", frame={**frame(0.1, 3.0), "pc": encode_array(np.full((NPTS, 3), 7.0))}))
    assert not r["ok"] and r["error"].startswith("internal error (RuntimeError")
    assert service.sessions["a"].frames == 1 and service.sessions["a"].history.latest.time == 0.0
    r = service.handle(req("predict", frame={**good, "time": 0.2}))
    assert r["ok"] and r["history"] == 2


class EchoPolicy:
    """Returns a chunk that shows what it saw: action[:, 0] = newest state[0], action[:, 1] =
    oldest state[0] (so history padding and per-session histories are visible)."""

    def __init__(self):
        self.config = SimpleNamespace(obs_horizon=HO, pred_horizon=HP, action_horizon=HA, num_points=NPTS,
                                      state_layout=Layout([("s", "scalar", S)]), action_layout=Layout([("a", "scalar", A)]))
        self.calls = 0

    def parameters(self):
        return iter([torch.zeros(1)])

    def predict_action_chunk(self, obs, generator=None):
        assert obs["pc"].shape == (1, HO, NPTS, 3) and obs["state"].shape == (1, HO, S)
        self.calls += 1
        out = torch.zeros(1, HP, A)
        out[..., 0] = obs["state"][0, -1, 0]
        out[..., 1] = obs["state"][0, 0, 0]
        return out


def frame(t: float, value: float, n: int = NPTS) -> dict:
    return {"time": t, "pc": encode_array(np.zeros((n, 3))), "state": encode_array(np.full(S, value))}


def req(op: str, session: str = "a", rid: int = 1, **kw) -> dict:
    return {"v": 1, "id": rid, "op": op, "session": session, **kw}


@pytest.fixture()
def service():
    return PolicyService(EchoPolicy())


def test_each_session_has_its_own_history_padded_with_its_first_frame(service):
    for name in ("a", "b"):
        assert service.handle(req("reset", name))["ok"]
    r = service.handle(req("predict", "a", frame=frame(0.0, 1.0)))
    assert r["ok"] and r["id"] == 1 and r["history"] == 1 and r["observed_at"] == 0.0
    np.testing.assert_array_equal(r["chunk"][:, :], [[1.0, 1.0]] * HP)  # padded: oldest = first frame
    service.handle(req("predict", "b", frame=frame(0.0, 50.0)))
    r = service.handle(req("predict", "a", frame=frame(0.1, 2.0)))
    np.testing.assert_array_equal(r["chunk"][0], [2.0, 1.0])  # b's frame did not enter a's history
    r = service.handle(req("predict", "a", frame=frame(0.2, 3.0)))
    np.testing.assert_array_equal(r["chunk"][0], [3.0, 2.0])
    assert service.handle(req("reset", "a"))["ok"]  # a reset empties the history again
    r = service.handle(req("predict", "a", frame=frame(0.3, 4.0, n=9)))  # 9 points: subsampled to 5
    np.testing.assert_array_equal(r["chunk"][0], [4.0, 4.0])
    assert service.handle(req("close", "a"))["ok"] and "a" not in service.sessions


def test_observe_appends_a_frame_without_predicting(service):
    service.handle(req("reset"))
    assert service.handle(req("observe", frame=frame(0.0, 1.0)))["history"] == 1
    assert service.policy.calls == 0
    r = service.handle(req("predict", frame=frame(0.1, 2.0)))
    assert r["history"] == 2 and service.policy.calls == 1
    np.testing.assert_array_equal(r["chunk"][0], [2.0, 1.0])  # the observed frame is the window's oldest
    r = service.handle(req("observe", frame=frame(0.0, 3.0)))  # older than the last frame: refused
    assert not r["ok"] and "older" in r["error"] and service.sessions["a"].frames == 2


def nan_frame():
    f = frame(1.0, 0.0)
    f["state"] = encode_array(np.array([0.0, np.nan, 0.0]))
    return f


BAD_REQUESTS = {
    "wrong state shape": req("predict", frame={**frame(1.0, 0.0), "state": encode_array(np.zeros(4))}),
    "wrong cloud shape": req("predict", frame={**frame(1.0, 0.0), "pc": encode_array(np.zeros((5, 2)))}),
    "empty cloud": req("predict", frame={**frame(1.0, 0.0), "pc": encode_array(np.zeros((0, 3)))}),
    "NaN state": req("predict", frame=nan_frame()),
    "bytes that do not fit the shape": req("predict", frame={**frame(1.0, 0.0), "state": {"nd": ["<f8", [3], b"\0" * 5]}}),
    "integer dtype": req("predict", frame={**frame(1.0, 0.0), "state": {"nd": ["<i8", [3], b"\0" * 24]}}),
    "time going backwards": req("predict", frame=frame(-1.0, 0.0)),
    "no frame": req("predict"),
    "unknown session": req("predict", session="nobody", frame=frame(1.0, 0.0)),
    "unknown op": req("dance"),
    "wrong protocol version": {**req("predict", frame=frame(1.0, 0.0)), "v": 99},
    "session name too long": req("reset", session="x" * 500),
    "bad seed": req("predict", frame=frame(1.0, 0.0), seed=-3),
    "observe with a NaN state": req("observe", frame=nan_frame()),
    "observe an unknown session": req("observe", session="nobody", frame=frame(1.0, 0.0)),
}


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_a_bad_request_gets_an_error_and_changes_no_session(service, case):
    service.handle(req("reset", "a"))
    service.handle(req("reset", "b"))
    service.handle(req("predict", "a", frame=frame(0.0, 1.0)))
    before = {n: (s.frames, s.history.latest.time if len(s.history) else None) for n, s in service.sessions.items()}
    calls = service.policy.calls
    reply = service.handle(BAD_REQUESTS[case])
    assert reply["ok"] is False and reply["error"] and reply["id"] == 1
    after = {n: (s.frames, s.history.latest.time if len(s.history) else None) for n, s in service.sessions.items()}
    assert after == before and service.policy.calls == calls
    r = service.handle(req("predict", "a", frame=frame(0.5, 2.0)))  # and the server goes on serving
    assert r["ok"] and np.array_equal(r["chunk"][0], [2.0, 1.0])


def test_oversized_and_garbled_payloads_and_tokens():
    service = PolicyService(EchoPolicy(), token="s3cret")
    big = pack(req("reset", token="s3cret", pad=b"\0" * 2000))
    assert "exceeds the limit" in unpack(service.handle_bytes(big, max_bytes=1000))["error"]
    assert "not a msgpack" in unpack(service.handle_bytes(b"\xc1\xc1garbage"))["error"]
    assert "must be a msgpack map" in unpack(service.handle_bytes(msgpack.packb([1, 2])))["error"]
    assert "token" in service.handle(req("reset"))["error"]
    assert "token" in service.handle(req("reset", token="guess"))["error"]
    assert service.handle(req("reset", token="s3cret"))["ok"]


def test_session_limit_and_idle_expiry():
    now = [0.0]
    service = PolicyService(EchoPolicy(), max_sessions=2, session_timeout_s=10.0, clock=lambda: now[0])
    assert service.handle(req("reset", "a"))["ok"] and service.handle(req("reset", "b"))["ok"]
    assert "open sessions" in service.handle(req("reset", "c"))["error"]
    now[0] = 11.0
    assert service.handle(req("reset", "c"))["ok"] and set(service.sessions) == {"c"}  # a and b expired


def test_binding_beyond_loopback_needs_a_token():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and not is_loopback("0.0.0.0")
    with pytest.raises(ValueError, match="without a token"):
        PolicyServer(PolicyService(EchoPolicy()), host="0.0.0.0", port=0)


@pytest.fixture()
def running_server():
    """An EchoPolicy server on a free loopback port, serving in a thread for at most 60 s."""
    server = PolicyServer(PolicyService(EchoPolicy()), host="127.0.0.1", port=0)
    thread = threading.Thread(target=server.serve, kwargs={"duration_s": 60.0}, daemon=True)
    thread.start()
    yield server
    server.stop()
    thread.join(5)
    server.close()


def test_concurrent_clients_get_every_reply_in_order(running_server):
    """8 clients x 25 requests each: no reply lost, each client sees its own history in order."""
    clients, requests = 8, 25
    errors: list[str] = []

    def run(c: int) -> None:
        with PolicyClient(running_server.address, timeout_s=10.0, session=f"client-{c}") as client:
            client.reset()
            for i in range(requests):
                value = 1000.0 * c + i
                reply = client.predict(np.zeros((NPTS, 3)), np.full(S, value), time=float(i))
                previous = value - 1 if i else value
                if not (np.array_equal(reply["chunk"][0], [value, previous]) and reply["history"] == i + 1):
                    errors.append(f"client {c} request {i}: {reply['chunk'][0]}, history {reply['history']}")

    threads = [threading.Thread(target=run, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and not any(t.is_alive() for t in threads)
    assert running_server.requests == clients * (requests + 2)  # + reset and close


def test_client_errors_and_timeouts(running_server):
    with PolicyClient(running_server.address, timeout_s=5.0) as client:
        with pytest.raises(ServerError, match="unknown session"):
            client.predict(np.zeros((NPTS, 3)), np.zeros(S))
        client.reset()
        with pytest.raises(ServerError, match=r"must be \[3\]"):
            client.predict(np.zeros((NPTS, 3)), np.zeros(7))
        assert client.info()["obs_horizon"] == HO
    silent = PolicyClient("tcp://127.0.0.1:1", timeout_s=0.2)  # nobody listens there
    start = time.monotonic()
    with pytest.raises(TimeoutError, match="no reply"):
        silent.info()
    assert time.monotonic() - start < 2.0
    silent.close(end_session=False)


def test_a_served_equibot_returns_what_the_policy_returns(tmp_path):
    cfg = EquiBotConfig.preset("tiny", num_inference_steps=2, noise_scheduler="ddim")
    torch.manual_seed(0)
    policy = EquiBotPolicy(cfg).eval()
    server = PolicyServer(PolicyService(policy), port=0)
    thread = threading.Thread(target=server.serve, kwargs={"max_requests": 3, "duration_s": 60.0}, daemon=True)
    thread.start()
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(cfg.num_points, 3)).astype(np.float32)
    state = rng.normal(size=cfg.state_layout.size).astype(np.float32)
    try:
        with PolicyClient(server.address, timeout_s=30.0) as client:
            client.reset()
            reply = client.predict(pc, state, time=0.0, seed=7)
    finally:
        thread.join(30)
        server.close()
    obs = {"pc": torch.as_tensor(np.stack([pc, pc]))[None], "state": torch.as_tensor(np.stack([state, state]))[None]}
    expected = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(7))[0].numpy()
    np.testing.assert_allclose(reply["chunk"], expected, rtol=1e-6, atol=1e-6)


def test_equibot_serve_command_serves_a_saved_policy(tmp_path):
    """`equibot serve` end to end: it prints its address, answers a client and stops when asked."""
    import os
    import re
    import signal
    import subprocess
    import sys

    cfg = EquiBotConfig.preset("tiny", num_inference_steps=2, noise_scheduler="ddim")
    torch.manual_seed(0)
    EquiBotPolicy(cfg).save_pretrained(tmp_path / "policy")
    proc = subprocess.Popen([sys.executable, "-m", "equibot.cli", "serve", "--policy", str(tmp_path / "policy"), "--port", "0",
                             "--duration", "60", "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        line = proc.stdout.readline()
        address = re.search(r"on (tcp://127\.0\.0\.1:\d+)", line)
        assert address, line + proc.stderr.read() if proc.poll() is not None else line
        with PolicyClient(address.group(1), timeout_s=30.0) as client:
            assert client.info()["pred_horizon"] == cfg.pred_horizon
            client.reset(seed=0)
            with pytest.raises(ServerError, match="degenerate"):  # all points equal: refused, and the server goes on
                client.predict(np.zeros((cfg.num_points, 3)), np.zeros(cfg.state_layout.size), time=0.0)
            cloud = np.random.default_rng(0).normal(size=(cfg.num_points, 3))
            reply = client.predict(cloud, np.zeros(cfg.state_layout.size), time=0.0)
            assert reply["chunk"].shape == (cfg.pred_horizon, cfg.action_layout.size) and reply["history"] == 1
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopped after 5 requests" in out


@pytest.mark.parametrize("stop", ["SIGINT", "SIGTERM"])
def test_equibot_serve_stops_on_sigint_and_sigterm_even_when_started_in_the_background(tmp_path, stop):
    """A non-interactive shell starts background jobs with SIGINT ignored (`equibot serve &`);
    the server must still stop cleanly on Ctrl-C / `kill -INT`, and on SIGTERM (kill, systemd)."""
    import os
    import re
    import signal
    import subprocess
    import sys

    cfg = EquiBotConfig.preset("tiny", num_inference_steps=2, noise_scheduler="ddim")
    torch.manual_seed(0)
    EquiBotPolicy(cfg).save_pretrained(tmp_path / "policy")
    proc = subprocess.Popen([sys.executable, "-m", "equibot.cli", "serve", "--policy", str(tmp_path / "policy"), "--port", "0",
                             "--duration", "60", "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))  # as `cmd &` does
    try:
        line = proc.stdout.readline()
        assert re.search(r"on tcp://127\.0\.0\.1:\d+", line), line
    finally:
        proc.send_signal(getattr(signal, stop))
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopped after 0 requests" in out
