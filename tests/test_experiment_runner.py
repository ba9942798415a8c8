"""Helpers of the experiment scripts (experiments/_runner.py)."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from _runner import training_seconds  # noqa: E402


def _write_metrics(run: Path, rows: list[tuple[int, float, float]]) -> None:
    run.mkdir()
    (run / "metrics.jsonl").write_text("".join(json.dumps({"step": s, "time": t, "steps_per_s": r}) + "\n" for s, t, r in rows))


def test_training_seconds_counts_steps_not_pauses(tmp_path):
    # 10 steps/s, a row every 10 steps; stopped after step 30 and resumed an hour later, the
    # resumed process logging step 30 again (no new steps) and then 40
    rows = [(10, 1.0, 10.0), (20, 2.0, 10.0), (30, 3.0, 10.0), (30, 3603.0, 10.0), (40, 3604.0, 10.0)]
    _write_metrics(tmp_path / "run", rows)
    assert training_seconds(tmp_path / "run") == pytest.approx(3.0)
    # a pause between two rows counts as the rows' steps at their rate, not as its wall time
    _write_metrics(tmp_path / "run2", [(10, 1.0, 10.0), (20, 3601.0, 10.0)])
    assert training_seconds(tmp_path / "run2") == pytest.approx(1.0)
    assert training_seconds(tmp_path / "missing") is None
