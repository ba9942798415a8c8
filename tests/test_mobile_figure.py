"""experiments/mobile/figure.py: the paper's Fig. 4 layout from the tasks' results files."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments" / "mobile"))
import figure  # noqa: E402


def _results_dir(tmp_path):
    cell = {"mean": 0.5, "std": 0.1, "success_rate": 0.2, "n": 20}
    fold = tmp_path / "fold"
    fold.mkdir()
    results = {"equibot": {"original": cell, "RSP": cell}, "dp": {"original": cell, "RSP": cell},
               "dp3": {"original": cell, "RSP": cell}}
    (fold / "results.json").write_text(json.dumps(results))
    (fold / "results.md").write_text("# fold table\n\n| DP3 | row |\n")
    return tmp_path


def _drawn(monkeypatch, argv):
    seen = {}
    monkeypatch.setattr(figure, "write_task_grid_figure", lambda results, path, title="": seen.update(results))
    monkeypatch.setattr(sys, "argv", ["figure.py", *argv])
    figure.main()
    return seen


def test_the_figure_draws_fig_4s_methods_and_the_tables_keep_every_method(tmp_path, monkeypatch):
    d = _results_dir(tmp_path)
    seen = _drawn(monkeypatch, ["--dir", str(d)])
    assert list(seen["Cloth Folding (fold)"]) == ["equibot", "dp"]
    assert "| DP3 | row |" in (d / "results.md").read_text()
    seen = _drawn(monkeypatch, ["--dir", str(d), "--methods", "equibot", "dp3"])
    assert list(seen["Cloth Folding (fold)"]) == ["equibot", "dp3"]


def test_methods_that_no_results_file_holds_are_refused_by_name(tmp_path, monkeypatch):
    d = _results_dir(tmp_path)
    with pytest.raises(SystemExit, match="--methods equibot_no_rot: none of them is in the results of Cloth Folding"):
        _drawn(monkeypatch, ["--dir", str(d), "--methods", "equibot_no_rot"])
