r"""How well the scripted demonstrator itself does each mobile task in each OOD setup.

Policies are trained on the demonstrator's successful episodes in the Original scene; a task is only
learnable as far as the demonstrator covers it, and a setup only testable as far as the
demonstrator can solve it there. For each task and setup this plays the demonstrator
(``equibot.experts.mobile.MobileExpert``, the one ``equibot demos`` records; its noise seeded with
the episode seed + 1, as there) on ``--episodes`` validation seeds (200000, 200001, ...; no policy
is scored on them) and writes every episode's final score and success, and per cell their summary
(``equibot.evaluation.stats.summarize``), as JSON.

    python experiments/mobile/diagnostics/demonstrator.py --tasks cover --setups original R S P RSP \
        --episodes 10 --workers 2 --out experiments/mobile/cover/diagnostics/demonstrator.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path


def play(job: tuple[str, str, int]) -> dict:
    """One demonstrator episode: ``(task, setup, seed)`` -> ``{"task", "setup", "seed", "score", "success", "steps", "seconds"}``."""
    from equibot.experts.mobile import MobileExpert
    from equibot.experts.recording import record_episode
    from equibot.tasks import get_task

    task_name, setup, seed = job
    t0 = time.perf_counter()
    env = get_task(task_name).make_env(scene=None if setup == "original" else setup)
    try:
        obs, _ = env.reset(seed=seed)
        # The demonstrator reads the state, never the cloud: without the camera the episode is the
        # same (tests/test_mobile_envs.py) and about twice as fast.
        env.unwrapped.observe_clouds = False
        ep = record_episode(env, obs, MobileExpert(env, seed=seed + 1).act, seed, t0)
    finally:
        env.close()
    return {"task": task_name, "setup": setup, "seed": seed, "score": float(ep["score"]), "success": bool(ep["success"]),
            "steps": int(ep["n_steps"]), "seconds": round(time.perf_counter() - t0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["cover"], choices=["fold", "cover", "close"])
    ap.add_argument("--setups", nargs="+", default=["original", "R", "S", "P", "RSP"])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=200_000, help="validation seeds by default (equibot.evaluation.seeds)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", required=True, help="JSON file (read first: finished episodes are kept)")
    a = ap.parse_args()

    import multiprocessing as mp

    from equibot.evaluation.stats import summarize
    from equibot.io import atomic_write_text

    out = Path(a.out)
    record = json.loads(out.read_text()) if out.exists() else {"episodes": []}
    done = {(e["task"], e["setup"], e["seed"]) for e in record["episodes"]}
    jobs = [(t, s, seed) for t in a.tasks for s in a.setups for seed in range(a.first_seed, a.first_seed + a.episodes)
            if (t, s, seed) not in done]

    def save() -> None:
        cells: dict = {}
        for e in record["episodes"]:
            cells.setdefault(e["task"], {}).setdefault(e["setup"], []).append(e)
        record["cells"] = {t: {s: summarize(eps) for s, eps in by.items()} for t, by in cells.items()}
        record.update(command="python " + " ".join(sys.argv), date=datetime.now(timezone.utc).strftime("%Y-%m-%d"))
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, json.dumps(record, indent=1) + "\n")

    with mp.get_context("spawn").Pool(max(1, a.workers)) as pool:
        for ep in pool.imap_unordered(play, jobs):
            record["episodes"].append(ep)
            save()
            print(f"{ep['task']} {ep['setup']} seed {ep['seed']}: score {ep['score']:.3f} "
                  f"({'success' if ep['success'] else 'failure'}, {ep['seconds']:.0f} s)", flush=True)
    if record["episodes"]:
        save()
        for t, by in record["cells"].items():
            for s, c in by.items():
                print(f"{t} {s}: {c['mean']:.3f} ± {c['std']:.3f}, success {100 * c['success_rate']:.0f} % (n={c['n']})")


if __name__ == "__main__":
    main()
