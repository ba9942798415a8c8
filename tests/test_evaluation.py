"""Evaluation: batched parallel rollouts, statistics, results files and the run protocol."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from PIL import Image

from equibot.envs.pusht import PushTEnv
from equibot.evaluation.protocol import aggregate, evaluate_run
from equibot.evaluation.report import write_data_efficiency_results, write_results, write_task_grid_figure
from equibot.evaluation.rollout import cloud_schedule, evaluate
from equibot.evaluation.stats import paired_difference, summarize, wilson_interval
from equibot.tasks import METHODS, build_policy, get_task

HORIZON = 20


def _short_env(scene=None, render_mode=None):
    return PushTEnv(scene=scene, horizon=HORIZON, render_mode=render_mode)


LENIENT_THRESHOLD = 0.03  # the dummy policy below reaches it on some seeds and not on others


def _lenient_env(scene=None, render_mode=None):
    return PushTEnv(scene=scene, horizon=HORIZON, render_mode=render_mode, success_threshold=LENIENT_THRESHOLD)


@pytest.fixture(scope="module")
def task():
    return dataclasses.replace(get_task("pusht"), make_env=_short_env, max_episode_steps=HORIZON)


@pytest.fixture(scope="module")
def lenient_task():
    """Push T with a success threshold low enough that a random policy succeeds sometimes."""
    return dataclasses.replace(get_task("pusht"), make_env=_lenient_env, max_episode_steps=HORIZON)


class DummyPolicy:
    """Targets the current agent position plus 30 px of the given noise; checks its inputs' shapes."""

    def __init__(self, num_points: int = 8, ho: int = 2, hp: int = 8, ha: int = 4):
        self.config = SimpleNamespace(obs_horizon=ho, pred_horizon=hp, action_horizon=ha, num_points=num_points)
        self.calls = 0

    def predict_action_chunk(self, obs, initial_noise=None):
        b = obs["pc"].shape[0]
        c = self.config
        assert obs["pc"].shape == (b, c.obs_horizon, c.num_points, 3) and obs["pc"].dtype == torch.float32
        assert obs["state"].shape == (b, c.obs_horizon, 9)  # agent, goal position, goal axis
        assert initial_noise.shape == (b, c.pred_horizon, 3)
        self.calls += 1
        return obs["state"][:, -1:, :3].repeat(1, c.pred_horizon, 1) + 30.0 * initial_noise


@pytest.fixture(scope="module")
def tiny_equibot(task):
    torch.manual_seed(0)
    return build_policy(task, METHODS["equibot"], down_dims=(16, 32), encoder_hidden_dim=8, encoder_latent_dim=8,
                        num_inference_steps=2, pred_horizon=8, action_horizon=4)


def _strip(results):
    return [{k: v for k, v in r.items() if k != "video"} for r in results]


# ------------------------------------------------------------------------------------- rollouts
@pytest.mark.parametrize("setup", ["original", "RSP"])
def test_evaluate_fields_determinism_and_workers(lenient_task, setup):
    """Fields, determinism across worker counts, success = (score >= threshold) on a task where
    some episodes succeed (and end early) and some do not."""
    policy = DummyPolicy()
    seeds = [1, 0, 6, 3]
    r1 = evaluate(policy, lenient_task, setup, seeds, num_workers=1, progress=False)
    r2 = evaluate(policy, lenient_task, setup, seeds, num_workers=2, progress=False)
    r3 = evaluate(policy, lenient_task, setup, seeds, num_workers=2, progress=False)
    assert r1 == r2 == r3
    assert [r["seed"] for r in r1] == seeds
    for r in r1:
        assert set(r) == {"seed", "score", "success", "steps"}
        assert isinstance(r["success"], bool) and isinstance(r["steps"], int)
        assert 0.0 <= r["score"] <= 1.0 and 1 <= r["steps"] <= HORIZON
        assert r["success"] == (r["score"] >= LENIENT_THRESHOLD)
        if r["success"]:
            assert r["steps"] < HORIZON  # success ends the episode
    assert {r["success"] for r in r1} == {True, False}, [r["score"] for r in r1]
    # the noise streams are per episode: a seed's result does not depend on its batch-mates
    alone = evaluate(policy, lenient_task, setup, [3], num_workers=1, progress=False)
    assert alone[0] == r1[3]


def test_evaluate_score_is_max_score(task):
    """Push T reports DP's best coverage over the episode; compare with a hand-run episode."""
    policy = DummyPolicy(hp=4, ha=4)
    (res,) = evaluate(policy, task, "original", [11], num_workers=1, progress=False)
    env = _short_env()
    obs, info = env.reset(seed=11)
    best = info["score"]
    from equibot.evaluation.rollout import episode_streams

    _, gen = episode_streams(0, 11)
    steps = 0
    done = False
    while not done:
        noise = torch.randn((4, 3), generator=gen, dtype=torch.float32)
        chunk = torch.as_tensor(obs["state"][:3])[None].repeat(4, 1) + 30.0 * noise
        for a in chunk.double().numpy():
            obs, _, term, trunc, info = env.step(a)
            steps += 1
            best = max(best, info["score"])
            if term or trunc:
                done = True
                break
    assert res["steps"] == steps
    assert res["score"] == pytest.approx(best, abs=1e-12) == pytest.approx(info["max_score"], abs=1e-12)


def test_evaluate_tiny_equibot_reproducible(task, tiny_equibot):
    seeds = [0, 1]
    a = evaluate(tiny_equibot, task, "RSP", seeds, num_workers=2, progress=False)
    b = evaluate(tiny_equibot, task, "RSP", seeds, num_workers=1, progress=False)
    assert a == b
    assert all(r["steps"] >= 1 for r in a)


class PushingPolicy:
    """Targets a point between the block and the goal plus 40 px of noise (so it pushes the block
    about): equivariant to the scene's rotation when the noise rotates with it."""

    def __init__(self):
        from equibot.envs.pusht import PUSHT_ACTION_LAYOUT

        self.config = SimpleNamespace(obs_horizon=2, pred_horizon=8, action_horizon=4, num_points=8,
                                      action_layout=PUSHT_ACTION_LAYOUT)

    def predict_action_chunk(self, obs, initial_noise=None):
        block = obs["pc"][:, -1].double().mean(1, keepdim=True)  # [B, 1, 3]
        goal = obs["state"][:, -1:, 3:6].double()
        return block + 0.3 * (goal - block) + 40.0 * initial_noise.double()


def test_paired_noise_makes_rotated_episodes_equal_the_original_ones(task):
    policy, seeds = PushingPolicy(), list(range(6))
    original = evaluate(policy, task, "original", seeds, num_workers=1, progress=False)
    rotated = evaluate(policy, task, "R", seeds, num_workers=1, progress=False)
    for a, b in zip(original, rotated):
        assert b["score"] == pytest.approx(a["score"], abs=1e-6) and b["steps"] == a["steps"]
    # control: with independently drawn noise the rotated episodes are different episodes
    independent = evaluate(policy, task, "R", seeds, num_workers=1, progress=False, paired_noise=False)
    assert max(abs(a["score"] - b["score"]) for a, b in zip(original, independent)) > 1e-4
    # translation needs no pairing: P matches the original either way
    shifted = evaluate(policy, task, "P", seeds, num_workers=1, progress=False, paired_noise=False)
    assert [r["score"] for r in shifted] == pytest.approx([r["score"] for r in original], abs=1e-6)


@pytest.mark.parametrize("num_points", [8, 24])
def test_point_subsampling(task, num_points):
    policy = DummyPolicy(num_points=num_points)  # shape assertion inside predict_action_chunk
    res = evaluate(policy, task, "original", [5], num_workers=1, progress=False)
    assert res[0]["steps"] == HORIZON and policy.calls == math.ceil(HORIZON / 4)


def test_gif_written(task, tmp_path):
    policy = DummyPolicy()
    res = evaluate(policy, task, "RSP", [2, 4], num_workers=2, video_dir=tmp_path, num_videos=1, progress=False)
    gifs = sorted(tmp_path.glob("*.gif"))
    assert len(gifs) == 1
    assert re.fullmatch(rf"RSP_seed2_score{res[0]['score']:.2f}\.gif", gifs[0].name)
    assert res[0]["video"] == str(gifs[0]) and "video" not in res[1]
    with Image.open(gifs[0]) as im:
        assert im.is_animated and im.n_frames == res[0]["steps"] + 1  # the reset frame + one per step
    assert _strip(res) == evaluate(policy, task, "RSP", [2, 4], num_workers=1, progress=False)
    with pytest.raises(ValueError, match="video_dir"):
        evaluate(policy, task, "RSP", [2], num_videos=1, progress=False)


class _EarlyEnv(gym.Env):
    """Succeeds at step 3 (score 1), then its score drops; counts the steps it is given."""

    steps_taken = 0

    def __init__(self, scene=None, render_mode=None):
        self.observation_space = spaces.Dict({"pc": spaces.Box(-np.inf, np.inf, (8, 3), np.float32),
                                              "state": spaces.Box(-np.inf, np.inf, (9,), np.float32)})
        self.action_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)

    def _obs(self):
        return {"pc": np.zeros((8, 3), np.float32), "state": np.zeros(9, np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {"score": 0.0, "max_score": 0.0, "success": False}

    def step(self, action):
        type(self).steps_taken += 1
        self.t += 1
        s = 1.0 if self.t == 3 else 0.1
        return self._obs(), 0.0, self.t == 3, False, {"score": s, "max_score": max(s, 0.1), "success": s >= 0.95}


class _CountingEnv(gym.Env):
    """The x of every point of a rendered cloud is the step it was rendered at, the state always the
    current step; has the mobile tasks' ``observe_clouds`` switch and counts the clouds it renders."""

    renders = 0

    def __init__(self, scene=None, render_mode=None):
        self.observation_space = spaces.Dict({"pc": spaces.Box(-np.inf, np.inf, (8, 3), np.float32),
                                              "state": spaces.Box(-np.inf, np.inf, (9,), np.float32)})
        self.action_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.observe_clouds = True

    def _obs(self, render: bool):
        if render:
            type(self).renders += 1
            self.pc = np.stack([np.full(8, self.t), np.arange(8), np.zeros(8)], axis=1).astype(np.float32)
        return {"pc": self.pc.copy(), "state": np.full(9, self.t, np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(True), {"score": 0.0, "max_score": 0.0, "success": False}

    def step(self, action):
        self.t += 1
        return self._obs(self.observe_clouds), 0.0, False, self.t >= 21, {"score": 0.0, "max_score": 0.0, "success": False}


class _WindowPolicy(DummyPolicy):
    """Keeps the steps of every window's clouds and states."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.windows = []

    def predict_action_chunk(self, obs, initial_noise=None):
        self.windows.append((obs["pc"][:, :, 0, 0].tolist(), obs["state"][:, :, 0].tolist()))
        return torch.zeros(obs["pc"].shape[0], self.config.pred_horizon, 3)


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("ho, ha", [(2, 8), (2, 5), (3, 3)])
def test_unread_clouds_are_not_rendered_and_every_window_holds_its_own_steps_clouds(task, workers, ho, ha):
    t = dataclasses.replace(task, make_env=_CountingEnv, max_episode_steps=50)
    windows, renders = {}, {}
    for skip in (False, True):
        _CountingEnv.renders = 0
        policy = _WindowPolicy(ho=ho, ha=ha)
        res = evaluate(policy, t, "original", [0, 1, 2], num_workers=workers, progress=False, skip_unread_clouds=skip)
        assert [r["steps"] for r in res] == [21] * 3
        windows[skip], renders[skip] = policy.windows, _CountingEnv.renders
        for pcs, states in policy.windows:
            assert pcs == states  # each cloud is its own step's
    assert windows[True] == windows[False]
    chunks = math.ceil(21 / ha)
    if workers == 1:  # the counter lives in this process
        assert renders[False] == 3 * 22
        assert renders[True] == 3 * (1 + 21 - sum(min(ha - ho, 21 - c * ha) for c in range(chunks)))


def test_skipped_clouds_draw_nothing_from_the_episode_subsampling_stream(task, monkeypatch):
    """Only rendered clouds are subsampled: the episode's stream advances once per rendered cloud,
    so a skipped step leaves the points of every later window as they would be had it not been."""
    import equibot.evaluation.rollout as rollout

    calls = []

    def counting(pc, num_points, rng):
        calls.append(int(pc[0, 0]))  # the step the cloud was rendered at
        return subsample(pc, num_points, rng)

    subsample = rollout.subsample_cloud
    monkeypatch.setattr(rollout, "subsample_cloud", counting)
    t = dataclasses.replace(task, make_env=_CountingEnv, max_episode_steps=50)
    _CountingEnv.renders = 0
    evaluate(_WindowPolicy(ho=2, ha=8), t, "original", [0], num_workers=1, progress=False, skip_unread_clouds=True)
    assert len(calls) == _CountingEnv.renders == 1 + 21 - (6 + 6 + 5)
    assert calls == [0, 7, 8, 15, 16]  # the reset, then the last Ho steps of each full chunk


def test_cloud_schedule_is_recorded(task, tiny_equibot, tmp_path):
    assert cloud_schedule(task) == "every step"  # Push T has no camera to skip
    t = dataclasses.replace(task, make_env=_CountingEnv, max_episode_steps=21)
    assert cloud_schedule(t) == "read only"
    assert cloud_schedule(t, skip_unread_clouds=False) == "every step"
    tiny_equibot.save_pretrained(tmp_path / "run" / "checkpoints" / "step_0000010")
    for skip, clouds in ((True, "read only"), (False, "every step")):
        evaluate_run(tmp_path / "run", t, ["original"], episodes=1, num_workers=1, progress=False, skip_unread_clouds=skip)
        assert json.loads((tmp_path / "run" / "eval" / "original.json").read_text())["clouds"] == clouds


def test_finished_episodes_stop(task):
    t = dataclasses.replace(task, make_env=_EarlyEnv, max_episode_steps=50)
    _EarlyEnv.steps_taken = 0
    res = evaluate(DummyPolicy(ha=8), t, "original", [0, 1, 2], num_workers=1, progress=False)
    assert [r["steps"] for r in res] == [3, 3, 3]
    assert all(r["success"] and r["score"] == 1.0 for r in res)
    assert _EarlyEnv.steps_taken == 9  # no step after an episode ended


# ------------------------------------------------------------------------------------- statistics
def test_summarize_known_values():
    scores = [1.0, 1.0, 0.96, 0.97, 0.99, 1.0, 0.95, 0.98, 0.2, 0.0]
    eps = [{"score": s, "success": s >= 0.95} for s in scores]
    out = summarize(eps)
    assert out["n"] == 10
    assert out["mean"] == pytest.approx(np.mean(scores))
    assert out["std"] == pytest.approx(np.std(scores, ddof=0))  # population std
    assert out["success_rate"] == pytest.approx(0.8)
    # Wilson score interval for 8 / 10 at 95 %: (0.4902, 0.9433)
    assert out["success_ci95"] == pytest.approx([0.49016, 0.94332], abs=2e-5)
    half = 1.96 * np.std(scores) / math.sqrt(10)
    assert out["mean_ci95"] == pytest.approx([np.mean(scores) - half, np.mean(scores) + half])
    # closed forms at the edges: upper bound for 0 / n is z^2 / (n + z^2)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 1.96**2 / (10 + 1.96**2)))
    assert wilson_interval(50, 100) == pytest.approx((0.40383, 0.59617), abs=2e-5)
    with pytest.raises(ValueError):
        summarize([])


# ------------------------------------------------------------------------------------- report
def _cells():
    def cell(m, s, n):
        eps = [{"score": min(1.0, max(0.0, m + s * z)), "success": m + s * z >= 0.95} for z in np.linspace(-1, 1, n)]
        return summarize(eps)

    return {
        "dp": {"RSP": cell(0.2, 0.1, 6), "original": cell(0.8, 0.1, 6)},
        "equibot": {"original": cell(0.85, 0.1, 6), "RSP": cell(0.8, 0.15, 6), "R": cell(0.8, 0.1, 6)},
    }


def test_write_results(tmp_path):
    results = _cells()
    md = write_results(results, tmp_path / "out", title="Push T OOD", task_key="pusht")
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "results.md", "results.png"]
    data = json.loads((out / "results.json").read_text())
    assert set(data) == {"dp", "equibot"} and set(data["equibot"]) == {"original", "R", "RSP"}
    for row in data.values():
        for c in row.values():
            assert {"mean", "std", "success_rate", "n", "success_ci95", "mean_ci95"} <= set(c)
            assert isinstance(c["n"], int) and len(c["success_ci95"]) == 2 and len(c["mean_ci95"]) == 2
    assert data["dp"]["RSP"]["mean"] == pytest.approx(results["dp"]["RSP"]["mean"])
    assert md == (out / "results.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| Method"))
    assert header == "| Method | Original | R | R+S+P |"
    rows = [line for line in md.splitlines() if line.startswith("| EquiBot") or line.startswith("| DP")]
    assert rows[0].startswith("| EquiBot") and rows[1].startswith("| DP |")
    assert "—" in rows[1]  # dp has no R cell
    c = results["equibot"]["original"]
    assert f"{c['mean']:.3f} ± {c['std']:.3f} ({100 * c['success_rate']:.0f} %)" in rows[0]
    assert "n = 6" in md
    with Image.open(out / "results.png") as im:
        assert im.format == "PNG" and im.size[0] > 100
    with pytest.raises(ValueError, match="summarize"):
        write_results({"dp": {"original": {"mean": 1.0}}}, tmp_path / "bad", title="x")


def test_write_task_grid_figure(tmp_path):
    path = tmp_path / "fig4.png"
    write_task_grid_figure({"fold": _cells(), "close": {"dp": _cells()["dp"]}}, path, title="mobile")
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > im.size[1]  # two panels side by side
    one = tmp_path / "one.png"
    write_task_grid_figure({"fold": _cells()}, one)
    with Image.open(one) as a, Image.open(path) as b:
        assert b.size[0] > 1.5 * a.size[0]
    with pytest.raises(ValueError, match="empty"):
        write_task_grid_figure({}, tmp_path / "none.png")
    with pytest.raises(ValueError, match="summarize"):
        write_task_grid_figure({"fold": {"dp": {"original": {"mean": 1.0}}}}, tmp_path / "bad.png")


def test_write_data_efficiency_results(tmp_path, monkeypatch):
    import equibot.evaluation.report as report

    figures = []
    save = report._save_figure
    monkeypatch.setattr(report, "_save_figure", lambda fig, path: (figures.append(fig), save(fig, path)))

    def cell(k, n):
        return summarize([{"score": float(i < k), "success": i < k} for i in range(n)])

    results = {
        "can": {"dp": {"25": cell(1, 10), "100": cell(8, 10), "50": cell(4, 10)},
                "equibot": {"25": cell(6, 10), "50": cell(7, 10), "100": cell(9, 10)}},
        "square": {"equibot": {"25": cell(2, 10)}},
    }
    out = tmp_path / "de"
    md = write_data_efficiency_results(results, out, title="Data efficiency")
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "results.md", "results.png"]
    data = json.loads((out / "results.json").read_text())
    assert data["can"]["dp"]["25"]["success_rate"] == pytest.approx(0.1)
    assert set(data["can"]["equibot"]) == {"25", "50", "100"} and data["square"]["equibot"]["25"]["n"] == 10
    lines = md.splitlines()
    i = lines.index("## `can`")
    assert lines[i + 2] == "| Method | 25 demos | 50 demos | 100 demos |"  # counts in numeric order
    assert lines[i + 4].startswith("| EquiBot | 60 % [") and lines[i + 5].startswith("| DP | 10 % [")
    lo, hi = results["can"]["dp"]["100"]["success_ci95"]
    assert f"80 % [{100 * lo:.0f}, {100 * hi:.0f}] (n=10)" in lines[i + 5]
    with Image.open(out / "results.png") as im:
        assert im.format == "PNG" and im.size[0] > 300
    # one legend names every method, although the last panel (square) has EquiBot only
    (fig,) = figures
    assert [t.get_text() for t in fig.axes[-1].get_legend().get_texts()] == ["EquiBot", "DP"]
    # and the partial panel shares the full one's x axis
    assert [list(ax.get_xticks()) for ax in fig.axes] == [[25, 50, 100]] * 2
    assert fig.axes[0].get_xlim() == fig.axes[1].get_xlim()
    with pytest.raises(ValueError, match="demonstration counts"):
        write_data_efficiency_results({"can": {"dp": {"few": cell(1, 2)}}}, tmp_path / "bad", title="x")
    with pytest.raises(ValueError, match="summarize"):
        write_data_efficiency_results({"can": {"dp": {"25": {"mean": 1.0}}}}, tmp_path / "bad", title="x")


# ------------------------------------------------------------------------------------- protocol
def test_evaluate_run_and_aggregate(task, tiny_equibot, tmp_path):
    run = tmp_path / "equibot_s0"
    for step in (10, 20, 30):
        tiny_equibot.save_pretrained(run / "checkpoints" / f"step_{step:07d}")
    out = evaluate_run(run, task, ["original", "RSP"], episodes=2, num_checkpoints=2, seed_base=500,
                       num_workers=2, num_videos=1, progress=False)
    assert set(out) == {"original", "RSP"}
    for setup, eps in out.items():
        assert [(e["checkpoint"], e["seed"]) for e in eps] == [
            ("step_0000020", 500), ("step_0000020", 501), ("step_0000030", 500), ("step_0000030", 501)]
        stored = json.loads((run / "eval" / f"{setup}.json").read_text())
        assert stored["seeds"] == [500, 501] and stored["episodes"] == eps and stored["clouds"] == "every step"
    assert len(list((run / "eval" / "videos").glob("*.gif"))) == 2  # one per setup, newest checkpoint
    agg = aggregate({"equibot": [run]}, ["original", "RSP"])
    assert agg["equibot"]["RSP"]["n"] == 4
    cell = agg["equibot"]["original"]
    assert {k: cell[k] for k in summarize(out["original"])} == summarize(out["original"])
    assert cell["train_seeds"] == {"none": {k: cell[k] for k in ("mean", "success_rate", "n")}}  # no run.json here


def test_evaluate_run_one_intermediate_step(task, tiny_equibot, tmp_path):
    run = tmp_path / "equibot_s0"
    for step in (10, 20):
        tiny_equibot.save_pretrained(run / "checkpoints" / f"step_{step:07d}")
    out = evaluate_run(run, task, ["original"], episodes=1, step=10, num_workers=1, progress=False)
    assert [e["checkpoint"] for e in out["original"]] == ["step_0000010"]
    stored = json.loads((run / "eval" / "step_0000010" / "original.json").read_text())
    assert stored["checkpoints"] == ["step_0000010"]
    assert not (run / "eval" / "original.json").exists()  # the run's own evaluation is not touched
    with pytest.raises(FileNotFoundError, match="no checkpoint of step 15; it has step_0000010, step_0000020"):
        evaluate_run(run, task, ["original"], episodes=1, step=15, progress=False)


def test_aggregate_missing_file(tmp_path):
    run = tmp_path / "dp_s1"
    run.mkdir()
    with pytest.raises(FileNotFoundError) as e:
        aggregate({"dp": [run]}, ["RSP"])
    msg = str(e.value)
    assert str(run / "eval" / "RSP.json") in msg and f"equibot eval --run {run}" in msg


def test_evaluate_run_refuses_setups_the_task_lacks(task, tmp_path):
    narrow = dataclasses.replace(task, setups=("original", "R"))
    with pytest.raises(ValueError, match=r"no OOD setup \['S'\]; its setups are \['original', 'R'\]"):
        evaluate_run(tmp_path, narrow, ["original", "S"], episodes=1, progress=False)


def test_evaluate_run_without_checkpoints(task, tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        evaluate_run(tmp_path, task, ["original"], episodes=1, progress=False)


def test_paired_difference_pairs_episodes_by_seed():
    a = {3: 0.9, 1: 0.5, 2: 0.7, 7: 1.0}  # seed 7 has no partner and is left out
    b = {1: 0.4, 2: 0.7, 3: 0.5, 9: 0.0}
    p = paired_difference(a, b)
    d = np.array([0.1, 0.0, 0.4])  # seeds 1, 2, 3
    assert p["n"] == 3 and p["per_episode"] == pytest.approx(d)
    assert p["mean"] == pytest.approx(d.mean()) and p["sem"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
    assert (p["higher"], p["lower"]) == (2, 0)
    assert paired_difference({1: 0.2}, {1: 0.5})["sem"] is None
    with pytest.raises(ValueError, match="share no episode seed"):
        paired_difference({1: 0.2}, {2: 0.5})
