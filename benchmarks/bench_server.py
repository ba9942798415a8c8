"""Load test of the policy server on loopback: N concurrent clients, a fixed number of requests each.

Starts ``equibot.deploy.server.PolicyServer`` in this process (a thread) on a free 127.0.0.1 port
with a policy (the ``tiny`` EquiBot preset by default, or ``--policy DIR``), runs ``--clients``
client threads that each open a session and send ``--requests`` predict requests, then sends the
malformed requests of the protocol tests from one more client while the others run, and reports:
per-request latency (p50, p99, max) seen by the clients, throughput, replies lost or out of order
(each reply must carry its request's id and the session's frame count), and whether every
malformed request got an error. Everything is bounded: the loops stop after their requests, the
server after the test.

    python benchmarks/bench_server.py --clients 1 4 16 --requests 50 --out benchmarks/results-server.md
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _common import cpu_description  # noqa: E402

from equibot import EquiBotConfig, EquiBotPolicy  # noqa: E402
from equibot.deploy.client import PolicyClient, ServerError  # noqa: E402
from equibot.deploy.server import PolicyServer, PolicyService  # noqa: E402
from equibot.policies import load_policy  # noqa: E402

MALFORMED = {
    "wrong state shape": lambda c, pc, s: c.predict(pc, np.zeros(s.size + 1)),
    "wrong cloud shape": lambda c, pc, s: c.predict(pc[:, :2], s),
    "NaN in the cloud": lambda c, pc, s: c.predict(np.where(np.arange(pc.size).reshape(pc.shape) == 0, np.nan, pc), s),
    "unknown session": lambda c, pc, s: c.request("predict", session="no-such-session", frame={}),
    "oversized payload": lambda c, pc, s: c.request("reset", pad=b"\0" * (3 * 2**20)),
    "wrong token": lambda c, pc, s: _with_wrong_token(c.address),
}


def _with_wrong_token(address: str) -> None:
    with PolicyClient(address, token="wrong", timeout_s=60.0) as other:
        other.request("reset")


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def run_load(policy, clients: int, requests: int, num_points: int, state_dim: int, max_request_bytes: int) -> dict:
    service = PolicyService(policy, token="bench-token")
    server = PolicyServer(service, port=0, max_request_bytes=max_request_bytes)
    thread = threading.Thread(target=server.serve, kwargs={"duration_s": 600.0}, daemon=True)
    thread.start()
    latencies: list[float] = []
    problems: list[str] = []
    lock = threading.Lock()
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(num_points, 3))

    def client_loop(c: int) -> None:
        with PolicyClient(server.address, token="bench-token", timeout_s=120.0, session=f"load-{c}") as client:
            client.reset(seed=c)
            for i in range(requests):
                start = time.perf_counter()
                reply = client.predict(cloud, np.full(state_dim, 0.01 * i), time=float(i))
                elapsed = time.perf_counter() - start
                with lock:
                    latencies.append(elapsed)
                    if reply["history"] != i + 1:
                        problems.append(f"client {c}: reply {i} has history {reply['history']}")

    malformed: dict[str, str] = {}

    def malformed_loop() -> None:
        with PolicyClient(server.address, token="bench-token", timeout_s=120.0, session="malformed") as client:
            client.reset()
            for name, send in MALFORMED.items():
                try:
                    send(client, cloud, np.zeros(state_dim))
                    malformed[name] = "NO ERROR"
                except ServerError as e:
                    malformed[name] = f"error: {str(e)[:60]}"

    threads = [threading.Thread(target=client_loop, args=(c,)) for c in range(clients)]
    start = time.perf_counter()
    for t in threads:
        t.start()
    bad = threading.Thread(target=malformed_loop)
    bad.start()
    for t in threads + [bad]:
        t.join()
    wall = time.perf_counter() - start
    server.stop()
    thread.join(10)
    server.close()
    n = len(latencies)
    return {
        "clients": clients, "requests_per_client": requests, "replies": n, "lost": clients * requests - n,
        "out_of_order": len(problems), "p50_ms": 1e3 * percentile(latencies, 50), "p99_ms": 1e3 * percentile(latencies, 99),
        "max_ms": 1e3 * max(latencies), "throughput_per_s": n / wall, "wall_s": wall, "malformed": malformed,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default=None, help="checkpoint directory (default: a fresh tiny EquiBot)")
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--requests", type=int, default=50, help="predict requests per client")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the server's inference")
    ap.add_argument("--out", default=None, help="markdown file for the table (and .json beside it)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.policy:
        policy, name = load_policy(a.policy).eval(), a.policy
    else:
        torch.manual_seed(0)
        policy = EquiBotPolicy(EquiBotConfig.preset("tiny", noise_scheduler="ddim", num_inference_steps=8)).eval()
        name = "EquiBot, tiny preset, DDIM-8"
    cfg = policy.config
    rows = [run_load(policy, c, a.requests, cfg.num_points, cfg.state_layout.size, 2 * 2**20) for c in a.clients]
    lines = [
        "# Policy server load test (loopback)",
        "",
        f"`python {' '.join(sys.argv)}` — {time.strftime('%Y-%m-%d')}, {cpu_description()}, torch {torch.__version__}, "
        f"{a.threads} inference thread(s); policy: {name} ({cfg.num_points} points). Latency is per predict request as "
        "the client sees it (encode, loopback, queueing behind other clients, inference, reply).",
        "",
        "| clients | replies | lost | out of order | p50 | p99 | max | throughput |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['clients']} | {r['replies']} | {r['lost']} | {r['out_of_order']} | {r['p50_ms']:.1f} ms | "
                     f"{r['p99_ms']:.1f} ms | {r['max_ms']:.1f} ms | {r['throughput_per_s']:.1f} /s |")
    lines += ["", "Malformed requests sent while the load ran (each must get an error):", ""]
    for k, v in rows[-1]["malformed"].items():
        lines.append(f"- {k}: {v}")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
        Path(a.out).with_suffix(".json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
