"""CI-sized end-to-end run through the command line: demos -> train -> eval -> report."""

import json

import numpy as np
import pytest
import torch

from equibot.cli import main
from equibot.data.augment import AugmentationConfig, AugmentedWindows
from equibot.data.windows import WindowDataset
from equibot.geometry import SIM3
from equibot.tasks import METHODS, build_policy, get_method, get_task


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = tmp_path_factory.mktemp("e2e") / "pusht.zarr"
    main(["demos", "--task", "pusht", "--num", "3", "--out", str(path), "--workers", "1"])
    return path


def test_demos_are_resumable(demos):
    from equibot.data.store import EpisodeStore

    main(["demos", "--task", "pusht", "--num", "4", "--out", str(demos), "--workers", "1"])
    store = EpisodeStore.open(demos)
    assert store.num_episodes == 4
    seeds = store.load(["episode_seed"])["episode_seed"]
    assert len(np.unique(seeds)) == 4
    assert store.generator["task"] == "pusht"
    store.close()
    # a complete store is left as it is, also when fewer episodes are asked for
    for num in ("4", "2"):
        main(["demos", "--task", "pusht", "--num", num, "--out", str(demos), "--workers", "1"])
        store = EpisodeStore.open(demos)
        assert store.num_episodes == 4
        store.close()


def test_ctrl_c_says_what_was_kept_instead_of_a_traceback(tmp_path, monkeypatch, capsys):
    import equibot.cli as cli

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "generate_demos", interrupted)
    monkeypatch.delenv("EQUIBOT_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exc:
        main(["demos", "--task", "pusht", "--num", "2", "--out", str(tmp_path / "d.zarr")])
    assert exc.value.code == 130
    err = capsys.readouterr().err
    assert "equibot demos: interrupted" in err and "the same command continues" in err and "Traceback" not in err


@pytest.mark.parametrize("method", ["equibot", "dp_aug"])
def test_train_eval_report(demos, tmp_path, method, capsys):
    run = tmp_path / method
    main(["train", "--task", "pusht", "--method", method, "--data", str(demos), "--run", str(run), "--steps", "3", "--batch-size", "4"])
    assert json.loads((run / "run.json").read_text())["method"] == method
    assert (run / "checkpoints" / "latest").is_file() and (run / "metrics.jsonl").read_text().strip()
    metrics = (run / "metrics.jsonl").read_text()
    capsys.readouterr()
    # the same command with --resume on a finished run trains nothing and says so
    main(["train", "--task", "pusht", "--method", method, "--data", str(demos), "--run", str(run), "--steps", "3",
          "--batch-size", "4", "--resume"])
    assert "already finished (trained to step 3); nothing to do" in capsys.readouterr().out
    assert (run / "metrics.jsonl").read_text() == metrics
    main(["eval", "--run", str(run), "--setups", "original", "RSP", "--episodes", "2", "--workers", "1", "--videos", "1", "--max-steps", "24"])
    for setup in ("original", "RSP"):
        record = json.loads((run / "eval" / f"{setup}.json").read_text())
        assert len(record["episodes"]) == 2
    assert list((run / "eval" / "videos").glob("*.gif"))
    main(["report", "--runs", str(run), "--out", str(tmp_path / "report"), "--setups", "original", "RSP"])
    results = json.loads((tmp_path / "report" / "results.json").read_text())
    cell = results[method]["RSP"]
    assert set(cell) >= {"mean", "std", "success_rate", "n"} and cell["n"] == 2
    assert (tmp_path / "report" / "results.png").stat().st_size > 0
    assert "R+S+P" in capsys.readouterr().out


def test_bad_input_gets_a_message_not_a_trace(tmp_path, capsys):
    """A missing store: exit code 2, one line that names the path and how to make it, no traceback."""
    missing = tmp_path / "missing.zarr"
    with pytest.raises(SystemExit) as e:
        main(["train", "--task", "pusht", "--method", "dp", "--data", str(missing), "--run", str(tmp_path / "r")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "equibot train: error" in err and "Traceback" not in err
    assert str(missing) in err and "does not exist" in err  # names the missing piece
    assert "equibot demos" in err  # and the fix
    assert not (tmp_path / "r").exists()  # nothing half-made


def test_augmentation_transforms_a_sample_consistently(demos):
    task = get_task("pusht")
    base = WindowDataset(demos, 2, 16, num_points=8)
    aug = AugmentationConfig.for_workspace(task.workspace_center, task.workspace_size)
    ds = AugmentedWindows(base, aug)
    ds.reseed(7)
    out = ds[5]
    base.reseed(7)
    raw = base[5]
    g = aug.sample(np.random.default_rng([7, 0xA06]))
    assert torch.allclose(out["pc"], g.apply_points(raw["pc"]), atol=1e-3)
    assert torch.allclose(out["action"], g.apply(task.action_layout, raw["action"]), atol=1e-3)
    assert torch.allclose(out["state"], g.apply(task.state_layout, raw["state"]), atol=1e-3)  # the goal axis turns
    # the relation between agent, block and targets is a similarity: distances scale uniformly
    d_raw = torch.cdist(raw["pc"][0], raw["state"][:1, :3])
    d_aug = torch.cdist(out["pc"][0], out["state"][:1, :3])
    assert torch.allclose(d_aug, g.scale * d_raw, rtol=1e-3)
    assert isinstance(g, SIM3) and 0.5 <= g.scale <= 1.5


def test_every_method_builds_for_the_task():
    task = get_task("pusht")
    for name in METHODS:
        policy = build_policy(task, get_method(name))
        assert policy.config.state_layout == task.state_layout and policy.config.num_points == 8
    with pytest.raises(ValueError, match="unknown task"):
        get_task("laundry")
