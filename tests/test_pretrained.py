"""Pretrained policies: loading by name, packing a run's checkpoint, evaluating a policy outside a run
directory (``equibot eval --policy``), the episode-seed ranges, and the shipped policies' predictions
on a stored observation (tests/data/pretrained_obs.npz, written by tools/make_pretrained_fixture.py)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import equibot.pretrained as pretrained
from equibot.cli import main
from equibot.evaluation.seeds import TEST_SEEDS, VALIDATION_SEEDS, episode_seeds, parse_seed_start
from equibot.evaluation.stats import summarize
from equibot.io import CheckpointError
from equibot.pretrained import PATH_ENV, PretrainedNotFoundError
from equibot.tasks import METHODS, build_policy, get_task
from cli_errors import cli_error

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "data" / "pretrained_obs.npz"
EVAL_FAST = ["--workers", "1", "--videos", "0", "--max-steps", "8"]
CELL_KEYS = {"mean", "std", "success_rate", "n", "success_ci95", "mean_ci95"}


def _tool():
    spec = importlib.util.spec_from_file_location("make_pretrained_fixture", ROOT / "tools" / "make_pretrained_fixture.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny policies gain nothing from a second thread, and lose much on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def task():
    return get_task("pusht")


def _tiny(task, seed: int = 0):
    torch.manual_seed(seed)
    return build_policy(task, METHODS["equibot"], down_dims=(16, 32), encoder_hidden_dim=8, encoder_latent_dim=8,
                        num_inference_steps=2, pred_horizon=8, action_horizon=4)


@pytest.fixture(scope="module")
def tiny_policy(task):
    return _tiny(task)


@pytest.fixture
def root(tmp_path, tiny_policy, monkeypatch):
    """A pretrained root holding pusht/tiny, searched before the shipped one."""
    r = tmp_path / "pretrained"
    tiny_policy.save_pretrained(r / "pusht" / "tiny")
    monkeypatch.setenv(PATH_ENV, str(r))
    return r


def _obs(task, n: int = 8):
    g = torch.Generator().manual_seed(1)
    return {"pc": 100 * torch.randn(1, 2, n, 3, generator=g), "state": 100 * torch.randn(1, 2, task.state_layout.size, generator=g)}


# ------------------------------------------------------------------------------------- by name
def test_a_policy_loads_by_name_and_predicts_as_saved(root, tiny_policy, task):
    assert pretrained.available(root) == ["pusht/tiny"]
    assert "pusht/tiny" in pretrained.available()  # found through EQUIBOT_PRETRAINED_PATH
    assert pretrained.path("pusht/tiny") == root / "pusht" / "tiny"
    assert pretrained.card("pusht/tiny") == {}  # saved by hand, not packed
    policy = pretrained.load("pusht/tiny")
    assert not policy.training
    noise = torch.randn(1, 8, task.action_layout.size, generator=torch.Generator().manual_seed(2))
    tiny_policy.eval()
    want = tiny_policy.predict_action_chunk(_obs(task), initial_noise=noise)
    torch.testing.assert_close(policy.predict_action_chunk(_obs(task), initial_noise=noise), want, rtol=0, atol=0)
    # a half-written directory (no weights) is not listed
    (root / "pusht" / "broken").mkdir()
    (root / "pusht" / "broken" / "config.json").write_text("{}")
    assert pretrained.available(root) == ["pusht/tiny"]
    with pytest.raises(PretrainedNotFoundError, match="exists but lacks config.json or model.safetensors"):
        pretrained.path("pusht/broken")


def test_an_unknown_name_is_refused_with_the_available_ones(root, tmp_path, capsys):
    with pytest.raises(PretrainedNotFoundError, match=r"no pretrained policy 'pusht/nope'; available: .*pusht/tiny"):
        pretrained.load("pusht/nope")
    for bad in ("pusht", "../pusht/tiny", "pusht/tiny/x", ""):
        with pytest.raises(ValueError, match="<task>/<method>"):
            pretrained.path(bad)
    with pytest.raises(PretrainedNotFoundError, match="none are installed"):
        pretrained.path("pusht/tiny", root=tmp_path / "empty")
    err = cli_error(capsys, ["eval", "--policy", "pretrained:pusht/nope", "--out", str(tmp_path / "o"), *EVAL_FAST])
    assert "no pretrained policy 'pusht/nope'" in err and "pusht/tiny" in err.split("available:")[1]
    err = cli_error(capsys, ["eval", "--policy", "pretrained:pusht/tiny", "--task", "fold", "--out", str(tmp_path / "o"), *EVAL_FAST])
    assert "was trained on task 'pusht', not 'fold'" in err
    assert not (tmp_path / "o").exists()


def test_modified_pretrained_weights_are_refused(root):
    f = root / "pusht" / "tiny" / "model.safetensors"
    data = bytearray(f.read_bytes())
    data[-3] ^= 0xFF  # a weight's byte, same size
    f.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        pretrained.load("pusht/tiny")


# ------------------------------------------------------------------------------------- packing
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, task):
    """A 2-step DP run (checkpoints step_1 and step_2) on a small random store, its step 2 evaluated for 1 episode."""
    from equibot.cli import train_run
    from equibot.data.store import EpisodeStore

    tmp = tmp_path_factory.mktemp("pack")
    rng = np.random.default_rng(0)
    store = EpisodeStore.create(tmp / "data.zarr", task.state_layout, task.action_layout, task.num_points)
    for length in (20, 25):
        store.append_episode(100 * rng.normal(size=(length, task.num_points, 3)), 100 * rng.normal(size=(length, task.state_layout.size)),
                             100 * rng.normal(size=(length, task.action_layout.size)))
    store.close()
    run = tmp / "dp_s3"
    train_run("pusht", "dp", tmp / "data.zarr", run, seed=3, steps=2, batch_size=4, progress=False,
              policy_overrides=dict(down_dims=(16, 32), pred_horizon=8, action_horizon=4))
    main(["eval", "--run", str(run), "--setups", "original", "--episodes", "1", *EVAL_FAST])
    return run


def test_pack_copies_the_newest_ema_checkpoint_with_its_card(tiny_run, tmp_path, capsys):
    r = tmp_path / "root"
    capsys.readouterr()
    main(["pretrained", "pack", "--run", str(tiny_run), "--name", "pusht/dp_tiny", "--root", str(r), "--commit", "abc1234"])
    assert "as pusht/dp_tiny" in capsys.readouterr().out
    d = r / "pusht" / "dp_tiny"
    assert sorted(p.name for p in d.iterdir()) == ["README.md", "card.json", "config.json", "model.safetensors"]
    assert not [p for p in (r / "pusht").iterdir() if p.name.startswith(".")]  # no temporary left
    ckpt = tiny_run / "checkpoints" / "step_0000002"
    assert (d / "model.safetensors").read_bytes() == (ckpt / "model.safetensors").read_bytes()
    card = json.loads((d / "card.json").read_text())
    assert card["task"] == "pusht" and card["method"] == "dp" and card["policy_type"] == "dp"
    assert card["source"] == {"run": tiny_run.name, "checkpoint": "step_0000002", "step": 2, "weights": "ema"}
    # the card ships with the package: no folder of the packing machine in it
    assert str(tiny_run.parent) not in json.dumps(card) and str(tiny_run.parent) not in (d / "README.md").read_text()
    assert card["training"]["seed"] == 3 and card["training"]["steps"] == 2 and card["commit"] == "abc1234"
    assert "equibot train --task pusht --method dp" in card["training"]["command"] and "--steps 2" in card["training"]["command"]
    assert card["size_bytes"] == (d / "config.json").stat().st_size + (d / "model.safetensors").stat().st_size
    episodes = json.loads((tiny_run / "eval" / "original.json").read_text())["episodes"]
    ev = card["evaluation"]["original"]
    assert ev["n"] == 1 and ev["seeds"] == [TEST_SEEDS.start] * 2 and ev["mean"] == summarize(episodes)["mean"]
    assert pretrained.load("pusht/dp_tiny", root=r).config.pred_horizon == 8
    # the same name again needs --overwrite; an older checkpoint has no evaluation of its own
    err = cli_error(capsys, ["pretrained", "pack", "--run", str(tiny_run), "--name", "pusht/dp_tiny", "--root", str(r)])
    assert "already holds a pretrained policy 'pusht/dp_tiny'" in err and "--overwrite" in err
    main(["pretrained", "pack", "--run", str(tiny_run), "--name", "pusht/dp_tiny", "--root", str(r), "--checkpoint", "1",
          "--overwrite"])
    card = json.loads((d / "card.json").read_text())
    assert card["source"]["checkpoint"] == "step_0000001" and card["evaluation"] == {}
    assert (d / "model.safetensors").read_bytes() == (tiny_run / "checkpoints" / "step_0000001" / "model.safetensors").read_bytes()
    capsys.readouterr()
    main(["pretrained", "list", "--root", str(r)])
    out = capsys.readouterr().out
    assert out.startswith("pusht/dp_tiny: ") and "step 1 of" in out and "not evaluated" in out
    err = cli_error(capsys, ["pretrained", "pack", "--run", str(tmp_path), "--name", "pusht/x", "--root", str(r)])
    assert "is not a training run (no run.json)" in err
    # an evaluation of other weights under the checkpoint's name (replaced since) is not the card's
    record_file = tiny_run / "eval" / "original.json"
    record = json.loads(record_file.read_text())
    record["checkpoint_sha256"]["step_0000002"] = "0" * 64
    record_file.write_text(json.dumps(record))
    main(["pretrained", "pack", "--run", str(tiny_run), "--name", "pusht/dp_tiny", "--root", str(r), "--overwrite"])
    card = json.loads((d / "card.json").read_text())
    assert card["source"]["checkpoint"] == "step_0000002" and card["evaluation"] == {}
    err = cli_error(capsys, ["pretrained", "pack", "--run", str(tiny_run), "--name", "pusht/x", "--root", str(r), "--checkpoint", "7"])
    assert "has no checkpoint '7'; it has step_0000001, step_0000002" in err


# ------------------------------------------------------------------------------------- eval --policy
def test_eval_of_a_pretrained_policy_writes_results_in_the_experiments_schema(root, tmp_path, capsys, monkeypatch):
    import equibot.evaluation.standalone as standalone

    out = tmp_path / "eval"
    argv = ["eval", "--policy", "pretrained:pusht/tiny", "--setups", "original", "R", "--episodes", "2", "--out", str(out),
            *EVAL_FAST]
    main(argv)
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ["tiny"] and list(results["tiny"]) == ["original", "R"]  # {method: {setup: cell}}
    for setup, cell in results["tiny"].items():
        record = json.loads((out / f"{setup}.json").read_text())
        assert record["seeds"] == [TEST_SEEDS.start, TEST_SEEDS.start + 1] == [e["seed"] for e in record["episodes"]]
        assert record["policy"] == "pretrained:pusht/tiny" and record["task"] == "pusht" and record["max_episode_steps"] == 8
        expected = json.loads(json.dumps(summarize(record["episodes"])))
        assert CELL_KEYS <= set(cell) and cell["n"] == 2 and {k: cell[k] for k in expected} == expected
    assert (out / "results.md").is_file()
    from equibot.evaluation.records import aggregate_records, read_records

    assert aggregate_records(read_records(out / "records.jsonl")) == results  # the table, from its records

    # resumable: finished setups are not played again, an interrupted one continues from its kept episodes
    calls = []
    real = standalone.evaluate

    def spy(policy, task, setup, seeds, **kw):
        calls.append((setup, sorted(kw["done"])))
        return real(policy, task, setup, seeds, **kw)

    monkeypatch.setattr(standalone, "evaluate", spy)
    r_record = json.loads((out / "R.json").read_text())
    (out / "R.json").unlink()
    settings = {k: r_record[k] for k in ("task", "setup", "seeds", "policy_sha256", "sample_seed", "noise", "max_episode_steps", "clouds")}
    (out / ".R.partial.json").write_text(json.dumps({"settings": settings, "episodes": {"policy": {
        str(TEST_SEEDS.start): r_record["episodes"][0]}}}))
    main(argv)
    assert calls == [("R", [TEST_SEEDS.start])]
    assert json.loads((out / "R.json").read_text())["episodes"] == r_record["episodes"]
    assert not (out / ".R.partial.json").exists()
    assert json.loads((out / "results.json").read_text()) == results


def test_eval_of_a_policy_directory_on_the_validation_seeds(tiny_policy, task, tmp_path, capsys):
    policy_dir = tiny_policy.save_pretrained(tmp_path / "my_policy")
    out = tmp_path / "eval"
    err = cli_error(capsys, ["eval", "--policy", str(policy_dir), "--out", str(out), *EVAL_FAST])
    assert "give --task" in err
    err = cli_error(capsys, ["eval", "--policy", str(policy_dir), "--task", "pusht", *EVAL_FAST])
    assert "needs --out DIR" in err
    err = cli_error(capsys, ["eval", "--policy", str(policy_dir), "--task", "pusht", "--out", str(out), "--checkpoints", "2"])
    assert "--checkpoints and --step choose checkpoints of a --run" in err
    err = cli_error(capsys, ["eval", "--policy", str(policy_dir), "--task", "fold", "--out", str(out), *EVAL_FAST])
    assert "trained for another task" in err
    main(["eval", "--policy", str(policy_dir), "--task", "pusht", "--setups", "original", "--episodes", "2",
          "--seed-start", "validation", "--out", str(out), *EVAL_FAST])
    record = json.loads((out / "original.json").read_text())
    assert record["seeds"] == [VALIDATION_SEEDS.start, VALIDATION_SEEDS.start + 1]
    assert list(json.loads((out / "results.json").read_text())) == ["equibot"]  # the policy type labels it
    other = _tiny(task, seed=1).save_pretrained(tmp_path / "other")
    err = cli_error(capsys, ["eval", "--policy", str(other), "--task", "pusht", "--setups", "original", "--episodes", "2",
                          "--out", str(out), *EVAL_FAST])
    assert "already holds the evaluation of another policy" in err


def test_seed_ranges():
    assert TEST_SEEDS.start == 100_000 and VALIDATION_SEEDS.start == 200_000  # committed results used 100000-100049
    assert not set(TEST_SEEDS) & set(VALIDATION_SEEDS)
    assert parse_seed_start("test") == 100_000 and parse_seed_start("validation") == 200_000 and parse_seed_start("7") == 7
    assert episode_seeds(100_000, 3) == [100_000, 100_001, 100_002]
    with pytest.raises(ValueError, match="across the edge of the test seed range"):
        episode_seeds(199_999, 2)
    with pytest.raises(ValueError, match="neither a number"):
        parse_seed_start("tests")


# ------------------------------------------------------------------------------------- shipped policies
def check_stored_prediction(name: str, root: Path | None, fixture: Path) -> None:
    """The pretrained policy ``name`` predicts the chunk stored in ``fixture`` from its stored inputs."""
    tool = _tool()
    assert fixture.is_file(), f"{fixture} is missing: run `python tools/make_pretrained_fixture.py`"
    data = np.load(fixture, allow_pickle=False)
    key = lambda what: tool.fixture_key(name, what)  # noqa: E731
    assert key("chunk") in data.files, f"{fixture} has no entry for {name}: run `python tools/make_pretrained_fixture.py`"
    from equibot.evaluation.protocol import checkpoint_sha256

    assert str(data[key("sha256")]) == checkpoint_sha256(pretrained.path(name, root)), (
        f"the weights of {name} changed since {fixture} was written: run `python tools/make_pretrained_fixture.py`")
    policy = pretrained.load(name, root)
    kw = {"initial_noise": torch.from_numpy(data[key("initial_noise")])}
    if key("step_noise") in data.files:
        kw["step_noise"] = torch.from_numpy(data[key("step_noise")])
    chunk = policy.predict_action_chunk({"pc": torch.from_numpy(data[key("pc")]), "state": torch.from_numpy(data[key("state")])}, **kw)
    want = data[key("chunk")]
    np.testing.assert_allclose(chunk.numpy(), want, rtol=1e-4, atol=1e-4 * (1 + float(np.abs(want).max())))


@pytest.mark.parametrize("name", pretrained.available(pretrained.SHIPPED_ROOT))
def test_a_shipped_pretrained_policy_predicts_its_stored_chunk(name):
    check_stored_prediction(name, pretrained.SHIPPED_ROOT, FIXTURE)


def test_the_fixture_tool_stores_what_the_check_reads(root, tmp_path, capsys):
    fixture = tmp_path / "obs.npz"
    assert _tool().make_fixture(root, fixture) == ["pusht/tiny"]
    check_stored_prediction("pusht/tiny", root, fixture)
    data = dict(np.load(fixture))
    data["pusht__tiny__chunk"] = data["pusht__tiny__chunk"] + 1.0  # a stored chunk the policy does not predict
    np.savez(fixture, **data)
    with pytest.raises(AssertionError):
        check_stored_prediction("pusht/tiny", root, fixture)


def test_the_shipped_policies_are_all_there():
    """Every shipped policy has its weights in the checkout (a missing one would only skip the check above)."""
    assert set(pretrained.available(pretrained.SHIPPED_ROOT)) >= {"pusht/dp", "pusht/dp_aug", "pusht/equibot"}


def test_a_pretrained_policys_records_name_its_training_run_and_merge_with_others(root, tmp_path, capsys):
    """The records of `eval --policy` carry the card's training run and seed, so they join other
    records in one `report --records A B` table with the spread across training seeds."""
    card = {"name": "pusht/tiny", "source": {"run": "tiny_s3"}, "training": {"seed": 3}}
    (root / "pusht" / "tiny" / "card.json").write_text(json.dumps(card))
    out = tmp_path / "eval"
    main(["eval", "--policy", "pretrained:pusht/tiny", "--setups", "original", "--episodes", "2", "--out", str(out), *EVAL_FAST])
    from equibot.evaluation.records import read_records, write_records

    rows = read_records(out / "records.jsonl")
    assert {(r["run"], r["train_seed"]) for r in rows} == {("tiny_s3", 3)}
    other = [{"cell": ["tiny", "original"], "run": "tiny_s4", "train_seed": 4, "seed": TEST_SEEDS.start + i,
              "score": 0.25, "success": False} for i in range(2)]
    write_records(tmp_path / "other.jsonl", other)
    main(["report", "--records", str(out / "records.jsonl"), str(tmp_path / "other.jsonl"), "--out", str(tmp_path / "merged")])
    cell = json.loads((tmp_path / "merged" / "results.json").read_text())["tiny"]["original"]
    assert cell["n"] == 4 and set(cell["train_seeds"]) == {"3", "4"}
    # the same file twice would count its episodes twice: refused, naming the episode
    assert "appears twice" in cli_error(capsys, ["report", "--records", str(out / "records.jsonl"), str(out / "records.jsonl"),
                                                 "--out", str(tmp_path / "twice")])
