"""experiments/pusht/diagnostics/scene_dependence.py: how far each Push T scene moves the origin, and its scale."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT_DIR = Path(__file__).resolve().parents[1] / "experiments" / "pusht" / "diagnostics"
sys.path.insert(0, str(SCRIPT_DIR))
from scene_dependence import scene_properties  # noqa: E402

from equibot.envs.pusht import PushTEnv  # noqa: E402

SEEDS = list(range(100_000, 100_006))
CENTRE = np.array([256.0, 256.0])


def _transform(setup: str, seed: int):
    env = PushTEnv(scene=setup)
    env.reset(seed=seed)
    return env.unwrapped.scene_transform


def test_origin_shift_in_closed_form():
    """R about the workspace centre c moves the origin by 2|c| sin(|yaw| / 2); P by its offset; S by
    |(I - diag(s)) c|; the original scene not at all."""
    for setup, expected in {
        "original": lambda t: 0.0,
        "R": lambda t: 2 * np.linalg.norm(CENTRE) * abs(math.sin(t.yaw / 2)),
        "P": lambda t: float(np.linalg.norm(t.offset[:2])),
        "S": lambda t: float(np.linalg.norm((1 - t.scale[:2]) * CENTRE)),
    }.items():
        props = scene_properties(setup, SEEDS)
        for seed in SEEDS:
            assert props[seed]["shift_px"] == pytest.approx(expected(_transform(setup, seed)), abs=1e-6), (setup, seed)
    assert all(p["shift_px"] > 0 for p in scene_properties("R", SEEDS).values())


def test_mean_scale():
    props = scene_properties("S", SEEDS)
    for seed in SEEDS:
        sx, sy = _transform("S", seed).scale[:2]
        assert props[seed]["mean_scale"] == pytest.approx(math.sqrt(sx * sy))
        assert 1.0 <= props[seed]["mean_scale"] <= 2.0
    assert all(p["mean_scale"] == 1.0 for p in scene_properties("R", SEEDS).values())


def _write_records(path: Path, score_of) -> None:
    rows = []
    for setup in ("original", "R", "S", "P", "RSP"):
        props = scene_properties(setup, SEEDS)
        for seed in SEEDS:
            rows.append({"cell": ["m", setup], "run": "m_s0", "train_seed": 0, "seed": seed,
                         "score": score_of(props[seed]), "success": False})
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")


def test_script_bands_and_correlation(tmp_path):
    """A synthetic policy whose score falls with the origin's shift: every band's mean and the sign
    of the correlations come out as built; a missing method is named."""
    records = tmp_path / "records.jsonl"
    _write_records(records, lambda p: max(0.0, 1.0 - p["shift_px"] / 1000.0))
    out = tmp_path / "out.json"
    subprocess.run([sys.executable, str(SCRIPT_DIR / "scene_dependence.py"), "--records", str(records),
                    "--methods", "m", "--out", str(out)], check=True, capture_output=True, text=True)
    result = json.loads(out.read_text())["methods"]["m"]
    assert result["original"] == {"n": len(SEEDS), "mean_score": 1.0}
    shift = result["shift_px"]
    assert sum(b["n"] for b in shift["bands"]) == 4 * len(SEEDS)
    assert shift["corr_pooled"] == pytest.approx(-1.0)
    means = [b["mean_score"] for b in shift["bands"] if b["mean_score"] is not None]
    assert means == sorted(means, reverse=True)
    assert sum(b["n"] for b in result["mean_scale"]["bands"]) == 2 * len(SEEDS)
    bad = subprocess.run([sys.executable, str(SCRIPT_DIR / "scene_dependence.py"), "--records", str(records),
                          "--methods", "other", "--out", str(out)], capture_output=True, text=True)
    assert bad.returncode != 0 and "no records for other" in bad.stderr
