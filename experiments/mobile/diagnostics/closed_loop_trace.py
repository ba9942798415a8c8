r"""Closed loop: where a policy's end-effectors go, beside the demonstrator's on the same scenes.

A policy whose open-loop actions look right can still fail in the scene (Box Closing: pushing 2 cm
above the flaps' tips costs the demonstrator everything it scores, ``../close/diagnostics/``). This
plays the scripted demonstrator (``equibot.experts.mobile.MobileExpert``, noise seeded with the
episode seed + 1, as ``equibot demos`` records it) and each policy checkpoint on the same episodes
(validation seeds 200000, 200001, ... by default; one setup), the policies through the evaluation's
own rollout (``equibot.evaluation.rollout.evaluate``, in this process, its per-episode sampling seeds),
and records every control step's end-effector positions in the scene's canonical frame (metres;
``env.to_canonical``), and, on Box Closing, the three flap angles.

Written (JSON): per player (``"demonstrator"`` or the checkpoint path) and episode, the final score,
per arm the lowest end-effector height (canonical z) and the path length, per flap the final and
the largest angle (degrees), and the per-step trace; per player the means, and per policy its
differences from the demonstrator on the same episodes (lowest height, path length; a policy
whose lowest height lies centimetres above the demonstrator's never reaches where it pushes).
``--figure``: the first episodes' end-effector heights (and flap angles) against the step,
policy beside demonstrator.

    python experiments/mobile/diagnostics/closed_loop_trace.py --task close \
        --policy runs/close_pilot/equibot_{max,mean}/checkpoints/step_0002500 --episodes 5 \
        --out experiments/mobile/close/diagnostics/closed_loop_trace.json \
        --figure experiments/mobile/close/diagnostics/closed_loop_trace.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np


class TracedEnv(gym.Wrapper):
    """Appends ``{"eef": canonical end-effector positions [R][3], "flaps": degrees [3] (when the task
    has flaps), "score"}`` to ``traces[seed]`` after every reset and step (``traces`` shared)."""

    def __init__(self, env: gym.Env, traces: dict[int, list[dict]]):
        super().__init__(env)
        self._traces, self._seed = traces, None

    def _record(self, info: dict) -> None:
        base = self.env.unwrapped
        frame: dict[str, Any] = {"eef": np.round(base.to_canonical(base.eef_positions()), 5).tolist(),
                                 "score": round(float(info.get("score", float("nan"))), 5)}
        if hasattr(base, "flap_angles"):
            frame["flaps"] = np.round(np.degrees(base.flap_angles()), 2).tolist()
        self._traces[self._seed].append(frame)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._seed = int(seed)
        self._traces[self._seed] = []
        self._record(info)
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self._record(out[4])
        return out


def summarize_episode(trace: list[dict]) -> dict[str, Any]:
    """Per arm the lowest canonical end-effector height and the path length (m), per flap the final
    and the largest angle (degrees), and the final score, of one traced episode."""
    eef = np.asarray([f["eef"] for f in trace])  # [T, R, 3]
    out: dict[str, Any] = {
        "score": trace[-1]["score"],
        "steps": len(trace) - 1,
        "lowest_height_m": eef[..., 2].min(axis=0).round(4).tolist(),
        "path_length_m": np.linalg.norm(np.diff(eef, axis=0), axis=-1).sum(axis=0).round(4).tolist(),
    }
    if "flaps" in trace[0]:
        flaps = np.asarray([f["flaps"] for f in trace])  # [T, 3]
        out["final_flap_deg"] = flaps[-1].round(1).tolist()
        out["largest_flap_deg"] = flaps.max(axis=0).round(1).tolist()
    return out


def _mean(episodes: list[dict], key: str) -> list[float] | float:
    return np.round(np.mean([e[key] for e in episodes], axis=0), 4).tolist()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="close", choices=["fold", "cover", "close"])
    ap.add_argument("--policy", type=Path, nargs="*", default=[], help="checkpoint directories (none: the demonstrator only)")
    ap.add_argument("--setup", default="original")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed-start", default="validation", help="first episode seed, or 'validation' / 'test'")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the policies")
    ap.add_argument("--out", type=Path, required=True, help="JSON file")
    ap.add_argument("--figure", type=Path, help="also draw the first episodes' heights into this PNG")
    ap.add_argument("--figure-episodes", type=int, default=2)
    a = ap.parse_args()

    import torch

    from equibot.evaluation.rollout import evaluate
    from equibot.evaluation.seeds import episode_seeds, parse_seed_start
    from equibot.experts.mobile import MobileExpert
    from equibot.experts.recording import record_episode
    from equibot.io import atomic_write_text
    from equibot.policies import load_policy
    from equibot.tasks import get_task

    torch.set_num_threads(a.threads)
    task = get_task(a.task)
    seeds = episode_seeds(parse_seed_start(a.seed_start), a.episodes)
    scene = None if a.setup == "original" else a.setup
    players: dict[str, dict[int, list[dict]]] = {}

    t0 = time.perf_counter()
    traces: dict[int, list[dict]] = {}
    for seed in seeds:
        env = TracedEnv(task.make_env(scene=scene), traces)
        try:
            obs, _ = env.reset(seed=seed)
            record_episode(env, obs, MobileExpert(env.unwrapped, seed=seed + 1).act, seed, time.perf_counter())
        finally:
            env.close()
        print(f"demonstrator seed {seed}: score {traces[seed][-1]['score']:.3f}", flush=True)
    players["demonstrator"] = traces

    for ckpt in a.policy:
        traces = {}
        make_env = task.make_env
        traced_task = dataclasses.replace(task, make_env=lambda scene=None, render_mode=None: TracedEnv(
            make_env(scene=scene, render_mode=render_mode), traces))
        policy = load_policy(ckpt)
        results = evaluate(policy, traced_task, a.setup, seeds, num_workers=1, desc=f"trace {ckpt.name}")
        for r in results:
            print(f"{ckpt} seed {r['seed']}: score {r['score']:.3f}", flush=True)
        players[str(ckpt)] = traces

    out: dict[str, Any] = {
        "command": "python " + " ".join(sys.argv),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "task": a.task, "setup": a.setup, "seeds": seeds, "seconds": round(time.perf_counter() - t0, 1),
        "players": {},
    }
    demo = {s: summarize_episode(players["demonstrator"][s]) for s in seeds}
    for name, traces in players.items():
        eps = {s: summarize_episode(traces[s]) for s in seeds}
        entry: dict[str, Any] = {"mean": {k: _mean(list(eps.values()), k) for k in eps[seeds[0]] if k != "steps"},
                                 "episodes": {str(s): {**eps[s], "trace": traces[s]} for s in seeds}}
        if name != "demonstrator":
            entry["minus_demonstrator"] = {
                k: np.round(np.mean([np.subtract(eps[s][k], demo[s][k]) for s in seeds], axis=0), 4).tolist()
                for k in ("score", "lowest_height_m", "path_length_m")
            }
        out["players"][name] = entry
        print(name, json.dumps(entry["mean"]), json.dumps(entry.get("minus_demonstrator", {})))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out, json.dumps(out) + "\n")
    if a.figure:
        draw(out, a.figure, min(a.figure_episodes, len(seeds)))


def draw(record: dict, path: Path, episodes: int) -> None:
    """Heights of each arm's end-effector (and flap angles, where recorded) against the step, one
    column per episode, every player in one colour (the demonstrator dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = record["seeds"][:episodes]
    has_flaps = "final_flap_deg" in next(iter(record["players"].values()))["mean"]
    rows = 3 if has_flaps else 2
    fig, axes = plt.subplots(rows, episodes, figsize=(5 * episodes, 2.6 * rows), squeeze=False, sharex=True)
    for i, (name, entry) in enumerate(record["players"].items()):
        label = "demonstrator" if name == "demonstrator" else Path(name).parent.parent.name or name
        style = dict(ls="--", color="k") if name == "demonstrator" else dict(color=f"C{i}")
        for j, seed in enumerate(seeds):
            trace = entry["episodes"][str(seed)]["trace"]
            eef = np.asarray([f["eef"] for f in trace])
            for arm in range(min(2, eef.shape[1])):
                axes[arm, j].plot(eef[:, arm, 2], label=label, **style)
                axes[arm, j].set_ylabel(f"arm {arm} height (m)")
            if has_flaps:
                flaps = np.asarray([f["flaps"] for f in trace])
                for k, ls in enumerate(["-", ":", "-."]):
                    axes[2, j].plot(flaps[:, k], ls=ls, color=style["color"])
                axes[2, j].set_ylabel("flap angles (°; -, :, -. = left, right, back)")
            axes[0, j].set_title(f"{record['task']} {record['setup']}, seed {seed}")
    for ax in axes[-1]:
        ax.set_xlabel("control step")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
