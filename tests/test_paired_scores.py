"""experiments/mobile/diagnostics/paired_scores.py: paired differences on shared episode seeds."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "mobile" / "diagnostics"))
from paired_scores import episode_scores, paired  # noqa: E402


def test_eval_files_keep_the_last_checkpoint_and_differences_pair_by_seed(tmp_path):
    ev = tmp_path / "original.json"
    ev.write_text(json.dumps({"format": "equibot-eval", "checkpoints": ["step_1", "step_2"], "episodes": [
        {"seed": 5, "score": 0.5, "checkpoint": "step_2"}, {"seed": 6, "score": 0.7, "checkpoint": "step_2"},
        {"seed": 5, "score": 0.9, "checkpoint": "step_1"}]}))
    still = tmp_path / "still.json"
    still.write_text(json.dumps({"episodes": [{"condition": "speed=0", "seed": s, "score": 0.3} for s in (6, 5, 7)]}))
    assert episode_scores(ev) == {5: 0.5, 6: 0.7}
    d = paired(episode_scores(ev), episode_scores(still))
    assert d["n"] == 2 and d["mean"] == pytest.approx(0.3) and (d["higher"], d["lower"]) == (2, 0)
    mixed = tmp_path / "mixed.json"
    mixed.write_text(json.dumps({"episodes": [{"condition": "speed=0", "seed": 1, "score": 0},
                                              {"condition": "speed=1", "seed": 1, "score": 1}]}))
    with pytest.raises(SystemExit, match="several conditions"):
        episode_scores(mixed)
    with pytest.raises(SystemExit, match="share no episode seed"):
        paired({1: 0.0}, {2: 0.0})


def test_paired_changes_from_records_pair_each_run_with_its_own_original():
    from paired_changes import paired_changes

    rows = [{"cell": ["m", setup], "run": run, "seed": seed, "score": score, "checkpoint": ck}
            for run, setup, seed, score, ck in [
                ("a", "original", 1, 0.5, "step_2"), ("a", "original", 2, 0.7, "step_2"), ("a", "S", 1, 0.2, "step_2"),
                ("a", "S", 2, 0.6, "step_2"), ("a", "S", 1, 0.9, "step_1"), ("a", "original", 1, 0.0, "step_1"),
                ("b", "original", 1, 0.1, "step_2"), ("b", "S", 1, 0.4, "step_2"), ("c", "S", 1, 0.4, "step_2")]]
    out = paired_changes(rows)
    assert set(out) == {"a", "b"}  # c has no Original episodes
    assert out["a"]["S"]["mean"] == pytest.approx(-0.2) and out["a"]["S"]["n"] == 2
    assert (out["a"]["S"]["higher"], out["a"]["S"]["lower"]) == (0, 2)
    assert out["b"]["S"]["mean"] == pytest.approx(0.3)
