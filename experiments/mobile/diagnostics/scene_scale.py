r"""Episode scores against their scene's scale: does a scaled setup's loss grow with the scale?

Each input is ``LABEL=FILE``: an ``equibot eval`` result (``<run>/eval/<setup>.json``, its last
checkpoint's episodes; the setup from the file), a ``demonstrator.py`` output (its episodes of
one ``--setup``) or an experiment's ``records.jsonl`` (the episodes of run LABEL in ``--setup``). For every episode the scene transform is drawn again exactly as the evaluation
drew it (``task.make_env(scene=setup).reset(seed=seed)``, no stepping), and the output holds per
episode the seed, score and per-axis scale, and per label the Pearson correlation of the score
with the largest and smallest axis scale, the volume factor and the aspect ratio (largest /
smallest scale), with the mean score of the episodes below and above the median of each.

    python experiments/mobile/diagnostics/scene_scale.py --task close --setup S \
        demonstrator=experiments/mobile/close/diagnostics/scale/demonstrator.json \
        equibot_s0=experiments/mobile/close/comparison/records.jsonl \
        equibot_s1=runs/exp_close_v3/equibot_s1/eval/S.json --out scale_S.json
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from equibot.io import atomic_write_text


def episodes(path: Path, setup: str, label: str) -> list[dict]:
    """``[{"seed", "score"}]`` of ``setup`` in one evaluation or demonstrator file, or of run
    ``label`` in a records file."""
    if Path(path).suffix == ".jsonl":
        rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
        eps = [r for r in rows if r.get("run") == label and r["cell"][-1] == setup]
        if not eps:
            raise SystemExit(f"{path} has no episodes of run {label!r} in setup {setup!r}")
        return [{"seed": int(e["seed"]), "score": float(e["score"])} for e in eps]
    data = json.loads(Path(path).read_text())
    eps = data.get("episodes") or []
    if data.get("format") == "equibot-eval":
        if data.get("setup") != setup:
            raise SystemExit(f"{path} evaluates setup {data.get('setup')!r}, not {setup!r}")
        last = data["checkpoints"][-1]
        eps = [e for e in eps if e.get("checkpoint", last) == last]
    else:
        eps = [e for e in eps if e.get("setup") == setup]
    if not eps:
        raise SystemExit(f"{path} has no episodes of setup {setup!r}")
    return [{"seed": int(e["seed"]), "score": float(e["score"])} for e in eps]


def features(scale: np.ndarray) -> dict[str, np.ndarray]:
    """Per episode (rows of ``scale`` [n, 3]): the scale statistics the correlations are taken with."""
    return {"largest scale": scale.max(1), "smallest scale": scale.min(1), "volume factor": scale.prod(1),
            "aspect ratio": scale.max(1) / scale.min(1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="close", choices=["fold", "cover", "close"])
    ap.add_argument("--setup", required=True, help="the scaled setup the files hold (e.g. S, S_uniform, RSP)")
    ap.add_argument("inputs", nargs="+", metavar="LABEL=FILE")
    ap.add_argument("--out", required=True, help="JSON file")
    args = ap.parse_args()

    from equibot.tasks import get_task

    env = get_task(args.task).make_env(scene=args.setup)
    out = {"command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
           "date": datetime.now(timezone.utc).date().isoformat(), "task": args.task, "setup": args.setup, "labels": {}}
    scales: dict[int, list[float]] = {}
    try:
        for item in args.inputs:
            label, sep, path = item.partition("=")
            if not sep:
                raise SystemExit(f"{item!r}: expected LABEL=FILE")
            eps = episodes(Path(path), args.setup, label)
            for e in eps:
                if e["seed"] not in scales:
                    env.reset(seed=e["seed"])
                    scales[e["seed"]] = [float(x) for x in np.asarray(env.unwrapped.scene_transform.scale)]
                e["scale"] = scales[e["seed"]]
            score = np.array([e["score"] for e in eps])
            cells = {}
            for name, value in features(np.array([e["scale"] for e in eps])).items():
                spread = bool(np.ptp(value) > 1e-12)
                below = value <= np.median(value)
                cells[name] = {
                    "correlation": float(np.corrcoef(value, score)[0, 1]) if spread else None,
                    "mean_score_at_or_below_median": float(score[below].mean()),
                    "mean_score_above_median": float(score[~below].mean()) if (~below).any() else None,
                }
            out["labels"][label] = {"file": path, "n": len(eps), "mean_score": float(score.mean()), "by": cells,
                                    "episodes": eps}
            print(f"{label}: n={len(eps)} mean {score.mean():.3f}; " + ", ".join(
                f"{k} r={v['correlation']:+.2f}" for k, v in cells.items() if v["correlation"] is not None))
    finally:
        env.close()
    atomic_write_text(args.out, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
