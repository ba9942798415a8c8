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

TINY = ["--steps", "3", "--batch-size", "4"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs") / "pusht.zarr"
    main(["demos", "--task", "pusht", "--num", "3", "--out", str(path), "--workers", "1"])
    return path


def _train(demos, run, *extra, method="equibot"):
    main(["train", "--task", "pusht", "--method", method, "--data", str(demos), "--run", str(run), *TINY, *extra])


def _error(capsys, argv) -> str:
    """The one-line error an argv gets (exit status 2, no traceback)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def _digest(run: Path) -> dict[str, str]:
    return {str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.rglob("*.safetensors"))}


def test_the_same_command_twice_gives_bit_identical_checkpoints(demos, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name in ("a", "b"):
        subprocess.run([sys.executable, "-m", "equibot.cli", "train", "--task", "pusht", "--method", "dp_aug",
                        "--data", str(demos), "--run", str(tmp_path / name), "--seed", "3", *TINY],
                       check=True, env=env, capture_output=True)
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert a and a == b


@pytest.mark.parametrize("num", ["100", "0"])
def test_asking_for_more_demos_than_the_store_holds_says_how_many_it_holds(demos, tmp_path, capsys, num):
    err = _error(capsys, ["train", "--task", "pusht", "--method", "dp", "--data", str(demos), "--run", str(tmp_path / "r"),
                          "--num-demos", num, *TINY])
    assert f"--num-demos {num}, but the store {demos} holds 3 demonstrations" in err
    assert not (tmp_path / "r").exists()  # nothing was written
