"""experiments/mobile/diagnostics/scene_scale.py: episode scores against their scene's scale."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "mobile" / "diagnostics"))
from scene_scale import episodes, features  # noqa: E402


def test_episodes_of_each_file_kind(tmp_path):
    ev = tmp_path / "S.json"
    ev.write_text(json.dumps({"format": "equibot-eval", "setup": "S", "checkpoints": ["step_1", "step_2"], "episodes": [
        {"seed": 5, "score": 0.5, "checkpoint": "step_2"}, {"seed": 5, "score": 0.9, "checkpoint": "step_1"}]}))
    assert episodes(ev, "S", "any") == [{"seed": 5, "score": 0.5}]
    with pytest.raises(SystemExit, match="not 'RSP'"):
        episodes(ev, "RSP", "any")
    demo = tmp_path / "demonstrator.json"
    demo.write_text(json.dumps({"episodes": [{"setup": "S", "seed": 1, "score": 0.7}, {"setup": "original", "seed": 1, "score": 0.9}]}))
    assert episodes(demo, "S", "demonstrator") == [{"seed": 1, "score": 0.7}]
    records = tmp_path / "records.jsonl"
    records.write_text("\n".join(json.dumps(r) for r in [
        {"cell": ["equibot", "S"], "run": "equibot_s0", "seed": 3, "score": 0.4},
        {"cell": ["equibot", "S"], "run": "equibot_s1", "seed": 3, "score": 0.6},
        {"cell": ["equibot", "original"], "run": "equibot_s0", "seed": 3, "score": 0.8}]) + "\n")
    assert episodes(records, "S", "equibot_s0") == [{"seed": 3, "score": 0.4}]
    with pytest.raises(SystemExit, match="no episodes of run 'dp_s0'"):
        episodes(records, "S", "dp_s0")


def test_scale_features():
    f = features(np.array([[1.0, 2.0, 1.5], [1.2, 1.2, 1.2]]))
    np.testing.assert_allclose(f["largest scale"], [2.0, 1.2])
    np.testing.assert_allclose(f["smallest scale"], [1.0, 1.2])
    np.testing.assert_allclose(f["volume factor"], [3.0, 1.728])
    np.testing.assert_allclose(f["aspect ratio"], [2.0, 1.0])
