r"""Scores of several policies on the same episode seeds, and their paired differences.

Each input is ``LABEL=FILE``: an ``equibot eval`` result (``<run>/eval/<setup>.json``, its last
checkpoint's episodes) or an ``expert_sensitivity.py`` output (its episodes of one condition). For
every label: the mean score ± its standard error over episodes and the success count; for every
label after the first: the mean paired difference to the first on the seeds both have ± its
standard error (std of the differences / sqrt(n)), and in how many seeds it is higher and lower.

    python experiments/mobile/diagnostics/paired_scores.py \
        still=experiments/mobile/close/diagnostics/pilot_256/standing_still.json \
        max=runs/close_pilot256/equibot_max/eval/original.json \
        mean=runs/close_pilot256/equibot_mean/eval/original.json --out paired.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from equibot.evaluation.stats import paired_difference
from equibot.io import atomic_write_text


def episode_scores(path: Path) -> dict[int, float]:
    """``{episode seed: final score}`` of one evaluation file (the last checkpoint's episodes)."""
    data = json.loads(Path(path).read_text())
    episodes = data.get("episodes")
    if not episodes:
        raise SystemExit(f"{path} has no episodes")
    if data.get("format") == "equibot-eval":
        last = data["checkpoints"][-1]
        episodes = [e for e in episodes if e.get("checkpoint", last) == last]
    else:
        conditions = {e.get("condition") for e in episodes}
        if len(conditions) > 1:
            raise SystemExit(f"{path} holds several conditions {sorted(conditions)}; give a file of one")
    return {int(e["seed"]): float(e["score"]) for e in episodes}


def summary(scores: dict[int, float], threshold: float) -> dict:
    v = np.array(list(scores.values()))
    return {"n": len(v), "mean": float(v.mean()), "sem": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else None,
            "successes": int((v >= threshold).sum())}


def paired(scores: dict[int, float], base: dict[int, float]) -> dict:
    try:
        out = paired_difference(scores, base)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    out.pop("per_episode")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+", metavar="LABEL=FILE")
    ap.add_argument("--success", type=float, default=0.9, help="score counted as a success")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    scores = {}
    for item in args.inputs:
        label, sep, path = item.partition("=")
        if not sep or not label:
            ap.error(f"inputs are LABEL=FILE, got {item!r}")
        scores[label] = episode_scores(Path(path))
    labels = list(scores)
    out = {"command": "python " + " ".join(sys.argv), "reference": labels[0], "policies": {}}
    for label in labels:
        entry = {"summary": summary(scores[label], args.success), "scores": {str(k): v for k, v in sorted(scores[label].items())}}
        if label != labels[0]:
            entry["paired_vs_reference"] = paired(scores[label], scores[labels[0]])
        out["policies"][label] = entry
        s, p = entry["summary"], entry.get("paired_vs_reference")
        line = f"{label:>12}: {s['mean']:.3f} ± {s['sem'] or 0:.3f} ({s['successes']}/{s['n']} ≥ {args.success})"
        if p:
            line += f"   vs {labels[0]}: {p['mean']:+.3f} ± {p['sem'] or 0:.3f} (higher in {p['higher']}, lower in {p['lower']} of {p['n']})"
        print(line)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
