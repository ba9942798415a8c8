"""Runs a user can trust, through the command line: reproducible seeds, protected run directories,
checkpoints whose evaluation names them, and clear one-line errors for careless input."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from equibot.cli import main
from cli_errors import cli_error

TINY = ["--steps", "3", "--batch-size", "4"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs") / "pusht.zarr"
    main(["demos", "--task", "pusht", "--num", "3", "--out", str(path), "--workers", "1"])
    return path


def _train(demos, run, *extra, method="equibot"):
    main(["train", "--task", "pusht", "--method", method, "--data", str(demos), "--run", str(run), *TINY, *extra])


def _losses_of(text: str) -> list[tuple[int, float]]:
    return [(m["step"], m["loss"]) for m in map(json.loads, text.splitlines())]


def _losses(run: Path) -> list[tuple[int, float]]:
    return _losses_of((run / "metrics.jsonl").read_text())


def _digest(run: Path) -> dict[str, str]:
    return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*.safetensors"))}


def test_the_same_command_twice_gives_bit_identical_checkpoints(demos, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, "-m", "equibot.cli", "train", "--task", "pusht", "--method", "dp_aug",
                               "--data", str(demos), "--run", str(tmp_path / name), "--seed", "3", *TINY],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for name in ("a", "b")]  # side by side: two separate processes, as two runs of the command
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err.decode()
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert a and a == b


@pytest.mark.parametrize("num", ["100", "0"])
def test_asking_for_more_demos_than_the_store_holds_says_how_many_it_holds(demos, tmp_path, capsys, num):
    err = cli_error(capsys, ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(tmp_path / "r"),
                          "--num-demos", num, *TINY])
    assert f"--num-demos {num}, but the store {demos} holds 3 demonstrations" in err
    assert not (tmp_path / "r").exists()  # nothing was written


def test_a_non_empty_run_directory_needs_resume_or_overwrite(demos, tmp_path, capsys):
    run = tmp_path / "r"
    _train(demos, run, method="dp")
    (run / "eval").mkdir()
    (run / "eval" / "original.json").write_text("{}")  # an old evaluation of this run
    before = _digest(run)
    metrics = (run / "metrics.jsonl").read_text()
    err = cli_error(capsys, ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), *TINY])
    assert "already holds a training run; continue it with --resume, replace it with --overwrite" in err
    assert _digest(run) == before and (run / "metrics.jsonl").read_text() == metrics  # nothing lost or appended
    _train(demos, run, "--overwrite", method="dp")
    assert not (run / "eval").exists()  # the old model's scores went with it
    assert _losses(run) == _losses_of(metrics)  # the same seed: the same run, logged once
    # --overwrite never deletes a directory that is not a run
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    err = cli_error(capsys, ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(tmp_path / "notes"),
                          "--overwrite", *TINY])
    assert "holds files but no training run" in err and (tmp_path / "notes" / "todo.txt").read_text() == "keep me"


def test_resume_refuses_what_is_not_this_run_and_names_the_difference(demos, tmp_path, capsys):
    run = tmp_path / "r"
    _train(demos, run, method="dp")
    base = ["train", "--task", "pusht", "--data", str(demos), "--resume"]
    cases = [
        (["--method", "dp", "--run", str(tmp_path / "typo")], "cannot resume .*typo: it does not exist"),
        (["--method", "equibot", "--run", str(run)], "it is a run with --method dp, not equibot; resume it with --method dp"),
        (["--method", "dp", "--run", str(run), "--seed", "5"], "it is a run with --seed 0, not 5"),
        (["--method", "dp", "--run", str(run), "--batch-size", "8"], r"batch_size=4 \(--batch-size\), not 8"),
        (["--method", "dp", "--run", str(run), "--num-demos", "2"], "it is a run with --num-demos None, not 2"),
    ]
    for extra, message in cases:
        assert __import__("re").search(message, cli_error(capsys, base + extra)), extra
    # a changed layout (e.g. a task redefined between versions) is named
    meta = json.loads((run / "run.json").read_text())
    meta["policy_config"]["state_layout"] = meta["policy_config"]["state_layout"][:1]
    (run / "run.json").write_text(json.dumps(meta))
    assert "different layout 'state_layout'" in cli_error(capsys, base + ["--method", "dp", "--run", str(run)])


def test_resume_of_a_finished_run_says_so_and_extends_only_when_asked(demos, tmp_path, capsys):
    run = tmp_path / "r"
    _train(demos, run, method="dp")
    before = _digest(run)
    capsys.readouterr()
    main(["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), "--resume"])  # no --steps
    out = capsys.readouterr().out
    assert "already finished (trained to step 3); nothing to do" in out and "--steps N with N > 3" in out
    assert _digest(run) == before
    main(["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), "--resume", "--steps", "4"])
    assert "extended the finished 3-step run" in capsys.readouterr().err
    assert [step for step, _ in _losses(run)] == [3, 4]  # logged at each run end (log_every is 10)


def test_report_refuses_scores_of_a_checkpoint_that_is_gone(demos, tmp_path, capsys):
    run = tmp_path / "r"
    _train(demos, run, method="dp")
    main(["eval", "--run", str(run), "--setups", "original", "--episodes", "1", "--workers", "1", "--videos", "0",
          "--max-steps", "8"])
    record = json.loads((run / "eval" / "original.json").read_text())
    assert set(record["checkpoint_sha256"]) == {"step_0000003"}
    report = ["report", "--runs", str(run), "--out", str(tmp_path / "rep"), "--setups", "original"]
    main(report)
    # the run is retrained in place (same step names, other weights): its old scores are refused
    _train(demos, run, "--overwrite", "--seed", "1", method="dp")
    (run / "eval").mkdir()
    (run / "eval" / "original.json").write_text(json.dumps(record))
    err = cli_error(capsys, report)
    assert "scored checkpoint step_0000003" in err and "has been replaced since" in err and "re-run `equibot eval" in err
    import shutil

    shutil.rmtree(run / "checkpoints" / "step_0000003")
    assert "which no longer exists" in cli_error(capsys, report)


def _children(pid: int) -> set[int]:
    """Environment workers of ``pid`` (spawned multiprocessing children)."""
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return set()
    out = set()
    for kid in kids:
        try:
            if b"spawn_main" in Path(f"/proc/{kid}/cmdline").read_bytes():
                out.add(int(kid))
        except OSError:
            pass
    return out


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc to find the workers")
@pytest.mark.parametrize("signame, target", [("SIGINT", "group"), ("SIGTERM", "worker")])
def test_an_interrupted_eval_keeps_its_finished_episodes_and_prints_one_line(demos, tmp_path, signame, target):
    """Ctrl-C (SIGINT to the whole group) or SIGTERM to one worker alone, during the second checkpoint."""
    import signal
    import time

    run = tmp_path / "r"
    _train(demos, run, method="dp")
    cmd = [sys.executable, "-m", "equibot.cli", "eval", "--run", str(run), "--setups", "original", "--episodes", "2",
           "--checkpoints", "2", "--workers", "2", "--videos", "0", "--max-steps", "16"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    partial = run / "eval" / ".original.partial.json"
    deadline = time.time() + 120
    while not partial.exists() and time.time() < deadline:  # the first checkpoint's episodes are done ...
        time.sleep(0.05)
    first = _children(proc.pid)
    second: set[int] = set()
    while not second and time.time() < deadline:  # ... and the second checkpoint's workers are starting
        second = _children(proc.pid) - first
        time.sleep(0.02)
    assert second, "the evaluation never started its second checkpoint's workers"
    sig = getattr(signal, signame)
    if target == "group":
        os.killpg(proc.pid, sig)
    else:
        os.kill(min(second), sig)
    _, err = proc.communicate(timeout=60)
    err = err.decode()
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip() and "it/s" not in line and "s/it" not in line
             and "%|" not in line]
    assert proc.returncode == 128 + sig, err
    assert lines == [f"equibot eval: interrupted by {signame}. Every finished episode is kept under {run / 'eval'}; "
                     "the same command continues from them."], err
    kept = json.loads(partial.read_text())["episodes"]
    assert len(kept["step_0000002"]) == 2  # the first checkpoint evaluated (names are zero-padded steps)
    if target == "group":  # the same command continues: the kept episodes are reused, the rest played
        subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=120)
        record = json.loads((run / "eval" / "original.json").read_text())
        assert [e["checkpoint"] for e in record["episodes"]] == ["step_0000002"] * 2 + ["step_0000003"] * 2
        assert record["episodes"][:2] == [{**e, "checkpoint": "step_0000002"} for e in kept["step_0000002"].values()]
        assert not partial.exists()


@pytest.mark.parametrize("flag, value, message", [("--steps", "0", "steps must be positive, got 0"),
                                                  ("--batch-size", "0", "batch_size must be positive, got 0"),
                                                  ("--lr", "-1", "lr must be a positive learning rate, got -1.0")])
def test_bad_training_settings_are_named_and_leave_no_run_behind(demos, tmp_path, capsys, flag, value, message):
    run = tmp_path / "r"
    err = cli_error(capsys, ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), flag, value])
    assert message in err and not run.exists()  # so the corrected command needs no --overwrite


def test_resume_on_other_data_is_refused(demos, tmp_path, capsys):
    import shutil

    run, other = tmp_path / "r", tmp_path / "other.zarr"
    _train(demos, run, method="dp")
    shutil.copytree(demos, other)
    err = cli_error(capsys, ["train", "--task", "pusht", "--method", "dp", "--data", str(other), "--run", str(run), "--resume"])
    assert f"it was trained on --data {demos}, not {other}" in err


def test_eval_of_an_overwritten_checkpoint_is_one_line_naming_the_file(demos, tmp_path, capsys):
    run = tmp_path / "r"
    _train(demos, run, method="dp")
    weights = run / "checkpoints" / "step_0000003" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-64:] = b"\xff" * 64  # the same size, NaN bit patterns in the last weight
    weights.write_bytes(bytes(data))
    err = cli_error(capsys, ["eval", "--run", str(run), "--setups", "original", "--episodes", "1", "--workers", "1"])
    assert f"{weights} is corrupt" in err and "SHA-256" in err


def test_a_run_recorded_before_a_config_field_existed_resumes_with_the_value_its_absence_means(demos, tmp_path):
    """A DP run written before ``constant_scale`` existed ran with 'unit'; resuming it keeps 'unit'
    (a newer default must neither refuse the resume nor change the policy under it)."""
    run = tmp_path / "old_dp"
    main(["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), "--steps", "2", "--batch-size", "4"])
    meta = json.loads((run / "run.json").read_text())
    assert meta["policy_config"].pop("constant_scale") == "layout"  # the new default, written because it is not the legacy value
    (run / "run.json").write_text(json.dumps(meta))
    main(["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), "--resume", "--steps", "3"])
    resumed = json.loads((run / "run.json").read_text())["policy_config"]
    assert "constant_scale" not in resumed  # still the legacy value ('unit'), left out as before
    saved = json.loads(sorted((run / "checkpoints").glob("step_*"))[-1].joinpath("config.json").read_text())
    assert saved["config"].get("constant_scale", "unit") == "unit"


def test_set_overrides_the_policy_config_and_resume_keeps_it(demos, tmp_path, capsys):
    run = tmp_path / "small"
    base = ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), "--batch-size", "4"]
    main(base + ["--steps", "2", "--set", "down_dims=[8, 16]", "--set", "num_inference_steps=4"])
    meta = json.loads((run / "run.json").read_text())
    assert meta["policy_config"]["down_dims"] == [8, 16] and meta["policy_config"]["num_inference_steps"] == 4
    assert meta["policy_overrides"] == {"down_dims": [8, 16], "num_inference_steps": 4}
    main(base + ["--steps", "3", "--resume"])  # no --set: the run's overrides
    saved = json.loads(sorted((run / "checkpoints").glob("step_*"))[-1].joinpath("config.json").read_text())
    assert saved["config"]["down_dims"] == [8, 16]
    assert "was trained with policy overrides" in cli_error(capsys, base + ["--steps", "4", "--resume", "--set", "down_dims=[8, 32]"])
    assert "has no field 'widths'" in cli_error(capsys, base + ["--run", str(tmp_path / "x"), "--set", "widths=[8]"])
    assert "layouts come from the task" in cli_error(capsys, base + ["--run", str(tmp_path / "x"), "--set", "state_layout=[]"])
    assert "FIELD=VALUE" in cli_error(capsys, base + ["--run", str(tmp_path / "x"), "--set", "num_points"])
    assert not (tmp_path / "x").exists()


def test_mixed_precision_is_a_setting_of_the_run_that_resume_keeps(demos, tmp_path, capsys):
    run = tmp_path / "bf16"
    base = ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(run), "--batch-size", "4",
            "--set", "down_dims=[8, 16]"]
    main(base + ["--steps", "2", "--mixed-precision", "bf16"])
    assert json.loads((run / "train_config.json").read_text())["mixed_precision"] == "bf16"
    main(base + ["--steps", "3", "--resume"])  # left out: the run's
    assert json.loads((run / "train_config.json").read_text())["mixed_precision"] == "bf16"
    assert [s for s, _ in _losses(run)][-1] == 3
    err = cli_error(capsys, base + ["--steps", "4", "--resume", "--mixed-precision", "no"])
    assert "trained with mixed_precision=bf16, not no" in err
    main(["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(tmp_path / "fp32"), *TINY])
    assert json.loads((tmp_path / "fp32" / "train_config.json").read_text())["mixed_precision"] == "no"
