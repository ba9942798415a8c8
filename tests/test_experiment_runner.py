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


def _fake_run(run: Path, steps: int, successes: list[bool] | None) -> None:
    """A run directory as training and `equibot eval` leave it (no checkpoints: --holdout 0)."""
    run.mkdir(parents=True)
    (run / "train_config.json").write_text(json.dumps({"steps": steps}))
    (run / "metrics.jsonl").write_text("".join(
        json.dumps({"step": s, "loss": 0.5, "time": float(s), "steps_per_s": 1.0}) + "\n" for s in (1, steps)))
    if successes is not None:
        (run / "eval").mkdir()
        eps = [{"seed": i, "score": float(x), "success": x, "steps": 10, "checkpoint": "step_1"} for i, x in enumerate(successes)]
        (run / "eval" / "original.json").write_text(json.dumps({"seeds": list(range(len(eps))), "episodes": eps}))


def test_data_efficiency_report_only_leaves_unevaluated_cells_empty(tmp_path):
    import subprocess

    work, out = tmp_path / "work", tmp_path / "out"
    _fake_run(work / "can" / "equibot_n25_s0", 100, [True, False, True, True])
    _fake_run(work / "can" / "equibot_n50_s0", 100, [True, True, True, True])
    _fake_run(work / "can" / "dp_n25_s0", 100, [False, False, False, True])
    _fake_run(work / "can" / "dp_n50_s0", 60, None)  # still training
    script = Path(__file__).resolve().parents[1] / "experiments" / "run_data_efficiency.py"
    proc = subprocess.run([sys.executable, str(script), "--tasks", "can", "--work", str(work), "--out", str(out),
                           "--demos", "25", "50", "--steps", "100", "--episodes", "4", "--holdout", "0", "--report-only"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    results = json.loads((out / "results.json").read_text())
    assert results["can"]["equibot"]["25"]["success_rate"] == pytest.approx(0.75)
    assert results["can"]["equibot"]["50"]["success_rate"] == pytest.approx(1.0)
    assert set(results["can"]["dp"]) == {"25"}
    md = (out / "results.md").read_text()
    assert "partial: 3 of 4 runs evaluated" in md
    assert "(60 steps, 1 min), in progress (of 100)" in md
    # the evaluated runs are recorded in the committed output: without their folders (another
    # machine, a fresh work folder) the report keeps their cells and training numbers
    records = json.loads((out / "runs.json").read_text())
    assert set(records) == {"can/equibot/25/0", "can/equibot/50/0", "can/dp/25/0"}
    assert records["can/equibot/25/0"]["steps"] == 100 and len(records["can/equibot/25/0"]["episodes"]) == 4
    import shutil
    shutil.rmtree(work / "can" / "equibot_n25_s0")
    (out / "results.json").unlink()
    proc = subprocess.run([sys.executable, str(script), "--tasks", "can", "--work", str(work), "--out", str(out),
                           "--demos", "25", "50", "--steps", "100", "--episodes", "4", "--holdout", "0", "--report-only"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    again = json.loads((out / "results.json").read_text())
    assert again == results
    assert "0.500 (100 steps, 2 min)" in (out / "results.md").read_text()
    # nothing evaluated: a clear message rather than an empty report
    proc = subprocess.run([sys.executable, str(script), "--tasks", "can", "--work", str(tmp_path / "empty"), "--out",
                           str(tmp_path / "out2"), "--demos", "25", "--steps", "100", "--holdout", "0", "--report-only"],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "no run under" in proc.stderr


def test_sh_sets_the_threads_of_the_step(tmp_path):
    from _runner import sh

    log = tmp_path / "log.txt"
    show = [sys.executable, "-c", "import os; print('threads', os.environ['OMP_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])"]
    sh(show, log)
    sh(show, log, threads=2)
    assert [x for x in log.read_text().splitlines() if x.startswith("threads")] == ["threads 1 1", "threads 2 2"]
    with pytest.raises(SystemExit, match="command failed"):
        sh([sys.executable, "-c", "raise SystemExit(3)"], log)


def test_training_options_pass_through_to_equibot_train():
    import argparse

    from _runner import add_training_options, train_overrides

    ap = argparse.ArgumentParser()
    add_training_options(ap)
    args = ap.parse_args(["--compile", "equibot", "--state-every", "500", "--mixed-precision", "bf16",
                          "--set", "num_points=256"])
    assert train_overrides(args, "equibot") == ["--compile", "--state-every", "500", "--mixed-precision", "bf16",
                                                "--set", "num_points=256"]
    assert train_overrides(args, "dp") == ["--state-every", "500", "--mixed-precision", "bf16", "--set", "num_points=256"]
    assert train_overrides(ap.parse_args([]), "dp") == []
