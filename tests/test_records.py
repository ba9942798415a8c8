"""Per-episode records (equibot.evaluation.records): tables recomputed from committed records equal
the tables computed from the runs, with the spread across training seeds."""

import json

import pytest

from cli_errors import cli_error
from equibot.cli import main
from equibot.evaluation.protocol import aggregate
from equibot.evaluation.records import aggregate_records, read_records, records_from_runs, write_records


def _fake_run(root, method, seed, scores_by_setup):
    """A run directory with run.json and eval/<setup>.json (no checkpoints: the episodes name none)."""
    run = root / f"{method}_s{seed}"
    (run / "eval").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"method": method, "task": "pusht", "seed": seed}))
    for setup, scores in scores_by_setup.items():
        eps = [{"seed": 100 + i, "score": s, "success": s >= 0.9, "steps": 10} for i, s in enumerate(scores)]
        (run / "eval" / f"{setup}.json").write_text(json.dumps({"seeds": [e["seed"] for e in eps], "episodes": eps}))
    return run


@pytest.fixture
def runs(tmp_path):
    return {
        "equibot": [_fake_run(tmp_path, "equibot", 0, {"original": [1.0, 0.8], "RSP": [0.9, 0.7]}),
                    _fake_run(tmp_path, "equibot", 1, {"original": [0.6, 0.4], "RSP": [0.5, 0.3]})],
        "dp": [_fake_run(tmp_path, "dp", 0, {"original": [0.5, 0.5], "RSP": [0.1, 0.0]})],
    }


def test_records_reproduce_the_runs_table_with_the_spread_across_seeds(runs, tmp_path):
    path = tmp_path / "records.jsonl"
    assert write_records(path, records_from_runs(runs, ["original", "RSP"])) == 12
    from_records = aggregate_records(read_records(path))
    assert from_records == aggregate(runs, ["original", "RSP"])
    cell = from_records["equibot"]["original"]
    assert cell["n"] == 4 and cell["mean"] == pytest.approx(0.7)
    assert cell["train_seeds"] == {"0": {"mean": pytest.approx(0.9), "success_rate": 0.5, "n": 2},
                                   "1": {"mean": pytest.approx(0.5), "success_rate": 0.0, "n": 2}}
    assert cell["seed_mean"] == pytest.approx(0.7) and cell["seed_std"] == pytest.approx(0.2)
    assert from_records["dp"]["RSP"]["seed_std"] == 0.0


def test_cli_report_from_records_equals_report_from_runs(runs, tmp_path, capsys):
    dirs = [str(d) for ds in runs.values() for d in ds]
    main(["report", "--runs", *dirs, "--setups", "original", "RSP", "--out", str(tmp_path / "a"),
          "--save-records", str(tmp_path / "r.jsonl")])
    main(["report", "--records", str(tmp_path / "r.jsonl"), "--out", str(tmp_path / "b")])
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in "ab")
    assert a == b and set(a) == {"equibot", "dp"}
    assert "Across training seeds" in (tmp_path / "b" / "results.md").read_text()


def test_deeper_cells_nest_and_report_writes_their_json(tmp_path, capsys):
    rows = [{"cell": ["pusht", "dp", "original", f"latency_{k}", rule], "seed": s, "score": 0.1 * k, "success": False}
            for k in (0, 1) for rule in ("rule", "no_rule") for s in (1, 2)]
    write_records(tmp_path / "r.jsonl", rows)
    main(["report", "--records", str(tmp_path / "r.jsonl"), "--out", str(tmp_path / "o")])
    out = json.loads((tmp_path / "o" / "results.json").read_text())
    assert out["pusht"]["dp"]["original"]["latency_1"]["no_rule"]["mean"] == pytest.approx(0.1)
    assert out["pusht"]["dp"]["original"]["latency_0"]["rule"]["train_seeds"]["none"]["n"] == 2
    assert "deeper cells" in cli_error(capsys, ["report", "--records", str(tmp_path / "r.jsonl"), "--out", str(tmp_path / "o"),
                                                "--setups", "original"])


def test_bad_records_are_named(tmp_path, capsys):
    path = tmp_path / "r.jsonl"
    path.write_text('{"cell": ["dp", "original"], "seed": 1, "score": 0.5, "success": false}\n{not json\n')
    with pytest.raises(ValueError, match=r"r.jsonl, line 2: not JSON"):
        read_records(path)
    path.write_text('{"cell": ["dp", "original"], "seed": 1, "success": false}\n')
    with pytest.raises(ValueError, match=r"line 1: a record needs .* lacks \['score'\]"):
        read_records(path)
    with pytest.raises(FileNotFoundError, match="--save-records"):
        read_records(tmp_path / "missing.jsonl")
    twice = [{"cell": ["dp", "original"], "run": "dp_s0", "seed": 1, "score": 0.5, "success": False}] * 2
    with pytest.raises(ValueError, match="appears twice"):
        aggregate_records(twice)
    assert "exactly one" in cli_error(capsys, ["report", "--out", str(tmp_path / "o")])
