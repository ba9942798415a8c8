r"""How much slower, or how far off its path, can the scripted demonstrator move and still solve a task?

A policy that moves like the demonstrator but a little too slowly, or a little off its path, is
only as good as the task's tolerance for that. This plays the demonstrator
(``equibot.experts.mobile.MobileExpert``, the one ``equibot demos`` records, its noise seeded with
the episode seed + 1) with one perturbation at a time on validation seeds (200000, 200001, ...; no
policy is scored on them):

* ``speed=F``: every commanded linear velocity multiplied by ``F`` (the demonstrator is closed
  loop on its plan, so a slow arm falls behind the plan and catches up only where the plan pauses);
* ``tempo=F``: the demonstrator's plan replayed at ``F`` times its pace (the plan's points
  resampled in time, so it takes ``1 / F`` times as many steps, at ``F`` times the speed), as a
  policy that moves the demonstrator's way but more slowly does; the episode's horizon is
  unchanged, so a plan stretched past it is cut short;
* ``offset=D``: every plan point of each arm shifted by ``D`` metres in a random horizontal
  direction, drawn per arm and episode (a constant position error, e.g. from reading the object's
  position off the cloud);
* ``lift=D``: every plan point shifted by ``D`` metres vertically (up for ``D > 0``), both arms;
* ``noise=S``: the demonstrator's action noise at standard deviation ``S`` m/s for the whole
  episode (it is ``0.02 · U(0, 1)`` in the recorded demonstrations).

and writes every episode's final score and success, and per condition their summary, as JSON (read
first: finished episodes are kept; every invocation's command is appended to ``commands``).

    python experiments/mobile/diagnostics/expert_sensitivity.py --task close --episodes 10 --horizon 100 \
        --conditions speed=1 speed=0.8 speed=0.6 offset=0.01 offset=0.02 noise=0.05 \
                     tempo=0.9 tempo=0.8 tempo=0.7 lift=0.01 lift=0.02 lift=-0.01 \
        --out experiments/mobile/close/diagnostics/expert_sensitivity.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

KINDS = ("speed", "tempo", "offset", "lift", "noise")


def parse_condition(text: str) -> tuple[str, float]:
    kind, sep, value = text.partition("=")
    if not sep or kind not in KINDS:
        raise argparse.ArgumentTypeError(f"a condition is KIND=VALUE with KIND one of {', '.join(KINDS)}; got {text!r}")
    try:
        return kind, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a number") from None


def stretch_plan(plan: list[tuple[np.ndarray, np.ndarray]], tempo: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """``plan`` (per step: arm points [2, 3], gripper commands [2]) replayed at ``tempo`` times its pace.

    Step ``j`` of the result is the plan at time ``j · tempo`` (points interpolated linearly, the
    gripper command of the step before); the last plan step is always included.
    """
    if tempo <= 0:
        raise ValueError(f"tempo must be positive, got {tempo}")
    points = np.stack([p for p, _ in plan])  # [L, 2, 3]
    grips = np.stack([g for _, g in plan])
    n = int(np.ceil((len(plan) - 1) / tempo)) + 1
    out = []
    for j in range(n):
        t = min(j * tempo, len(plan) - 1)
        i = int(np.floor(t))
        f = t - i
        nxt = min(i + 1, len(plan) - 1)
        out.append((points[i] * (1 - f) + points[nxt] * f, grips[i]))
    return out


def play(task_name: str, setup: str, condition: tuple[str, float], seed: int, horizon: int | None = None) -> dict:
    """One perturbed demonstrator episode -> ``{"condition", "setup", "seed", "horizon", "plan_steps", "score",
    "success", "seconds"}`` (``horizon``: control steps, None for the task's)."""
    from equibot.experts.mobile import MobileExpert
    from equibot.tasks import get_task

    kind, value = condition
    t0 = time.perf_counter()
    env = get_task(task_name).make_env(scene=None if setup == "original" else setup)
    try:
        if horizon is not None:
            env.horizon = int(horizon)
        obs, _ = env.reset(seed=seed)
        expert = MobileExpert(env, seed=seed + 1, **({"noise": value} if kind == "noise" else {}))
        if kind == "noise":
            expert.std = value  # the whole scale, not value · U(0, 1)
        if kind == "tempo":
            expert.replace_plan(stretch_plan(expert.plan, value))
        if kind == "lift":
            expert.replace_plan([(point + np.array([0.0, 0.0, value]), grip) for point, grip in expert.plan])
        if kind == "offset":
            rng = np.random.default_rng(seed + 2)
            angle = rng.uniform(0, 2 * np.pi, size=2)
            shift = value * np.stack([np.cos(angle), np.sin(angle), np.zeros(2)], axis=1)  # [2 arms, 3]
            expert.replace_plan([(point + shift, grip) for point, grip in expert.plan])
        info = {}
        for _ in range(env.horizon):
            action = expert.act(obs).reshape(2, 7)
            if kind == "speed":
                action[:, 1:4] *= value
            obs, _, terminated, truncated, info = env.step(action.reshape(-1))
            if terminated or truncated:
                break
        score = float(info.get("score", 0.0))
        return {"condition": f"{kind}={value:g}", "setup": setup, "seed": seed, "horizon": env.horizon,
                "plan_steps": expert.plan_length, "score": score,
                "success": bool(info.get("success", False)), "seconds": round(time.perf_counter() - t0, 1)}
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="close", choices=["fold", "cover", "close"])
    ap.add_argument("--setups", nargs="+", default=["original"])
    ap.add_argument("--conditions", nargs="+", type=parse_condition, default=[("speed", 1.0)], metavar="KIND=VALUE")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=200_000, help="validation seeds by default (equibot.evaluation.seeds)")
    ap.add_argument("--horizon", type=int, default=None,
                    help="episode length in control steps (default the task's); conditions are named with it when set")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()

    from equibot.evaluation.stats import summarize
    from equibot.io import atomic_write_text

    record = json.loads(a.out.read_text()) if a.out.exists() else {"episodes": []}
    record["task"] = a.task
    record.setdefault("commands", []).append("python " + " ".join(sys.argv))
    done = {(e["condition"], e["setup"], e["seed"]) for e in record["episodes"]}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    for condition in a.conditions:
        name = f"{condition[0]}={condition[1]:g}" + ("" if a.horizon is None else f",horizon={a.horizon}")
        for setup in a.setups:
            for seed in range(a.first_seed, a.first_seed + a.episodes):
                if (name, setup, seed) in done:
                    continue
                episode = play(a.task, setup, condition, seed, a.horizon)
                episode["condition"] = name
                record["episodes"].append(episode)
                record["summary"] = {
                    f"{c}/{s}": summarize([e for e in record["episodes"] if e["condition"] == c and e["setup"] == s])
                    for c, s in sorted({(e["condition"], e["setup"]) for e in record["episodes"]})
                }
                atomic_write_text(a.out, json.dumps(record, indent=2) + "\n")
            c = record["summary"][f"{name}/{setup}"]
            print(f"{a.task} {setup} {name}: {c['mean']:.3f} ± {c['std']:.3f} (success {c['success_rate']:.2f}, n={c['n']})", flush=True)


if __name__ == "__main__":
    main()
