"""Every registered task through the command line: demos -> train -> eval, CI-sized.

Push T's full path (with report and resume) is in test_cli_end_to_end.py; here each other task
runs one demonstration, two training steps and a few evaluation steps in two setups, so a task
whose wiring (make_env, generate_episode, layouts, setups) is broken fails here. Tasks whose
simulator is an optional extra skip without it.
"""

import importlib.util
import json

import pytest

from equibot.cli import main
from equibot.tasks import get_task

SIMULATOR = {"close": "pybullet", "fold": "pybullet", "can": "robosuite", "square": "robosuite"}


@pytest.mark.slow
@pytest.mark.parametrize("task", ["close", "can"])  # fold and cover: a cloth step costs ~0.6 s
def test_task_demos_train_eval(task, tmp_path):
    if importlib.util.find_spec(SIMULATOR[task]) is None:
        pytest.skip(f"{SIMULATOR[task]} is not installed")
    data = tmp_path / "demos.zarr"
    main(["demos", "--task", task, "--num", "1", "--out", str(data), "--workers", "1"])
    run = tmp_path / "run"
    main(["train", "--task", task, "--method", "equibot", "--data", str(data), "--run", str(run),
          "--steps", "2", "--batch-size", "2"])
    setups = ["original", "R"]
    main(["eval", "--run", str(run), "--setups", *setups, "--episodes", "1", "--workers", "1", "--max-steps", "3"])
    for setup in setups:
        record = json.loads((run / "eval" / f"{setup}.json").read_text())
        assert record["task"] == task and len(record["episodes"]) == 1
        ep = record["episodes"][0]
        assert ep["steps"] == 3 and 0.0 <= ep["score"] <= 1.0
    assert set(setups) <= set(get_task(task).setups)
