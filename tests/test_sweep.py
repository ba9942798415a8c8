"""equibot.sweep: job graphs run as Ray tasks (order, resumability, failures, stopping), its done checks,
and the experiment drivers' sweep (their graph keeps the work folder's layout; no Ray: a clear message).

The tests that run jobs share one local Ray instance of 2 CPUs (module-scoped); they skip when Ray
(the ``sweep`` extra) is not installed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from equibot.sweep import (
    Job, SweepStopped, SweepUnavailable, _argv, demos_done, evaluation_todo, job_env, log_tail, run_jobs, training_done,
)

PY = sys.executable
EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray", reason="the sweep extra (ray) is not installed: pip install 'equibot[sweep]'")
    # the jobs' commands run `python -m equibot.cli` / this package from the workers: same import path
    src = str(Path(__file__).resolve().parents[1] / "src")
    before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in [src, before or ""] if p)
    for attempt in (1, 2):
        try:
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=80 * 1024**2)
            break
        except Exception as e:  # Ray allows its node 30 s to start (fixed in Ray), which a crowded machine misses
            ray.shutdown()
            if attempt == 2:
                pytest.skip(f"a local Ray instance did not start on this machine, twice ({e}); the machine is overloaded")
    yield ray
    ray.shutdown()
    if before is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = before


def stamp(path: Path, seconds: float = 0.0, code: int = 0) -> list[str]:
    """A command that writes its start and end times to ``path`` (JSON), sleeping ``seconds`` between."""
    prog = (f"import json,time,sys; t=time.time(); time.sleep({seconds}); "
            f"open({str(path)!r},'w').write(json.dumps([t,time.time()])); print('stamped'); sys.exit({code})")
    return [PY, "-c", prog]


def times(path: Path) -> tuple[float, float]:
    return tuple(json.loads(path.read_text()))


def test_graph_order_and_the_evaluation_first(ray_local, tmp_path):
    # demos -> (train_a, train_b, train_c), eval_x after train_x. With 2 CPUs, train_a and train_b
    # start after demos; train_a runs until eval_b has run, so eval_b (listed before train_c) must take
    # the CPU that train_b frees, ahead of train_c (else this sweep waits 30 s and the order is wrong)
    t = tmp_path
    wait_for_eval_b = [PY, "-c", f"import os,time,json; t=time.time()\nwhile not os.path.exists({str(t / 'eval_b')!r}) "
                                 f"and time.time()<t+30: time.sleep(0.05)\nopen({str(t / 'train_a')!r},'w').write(json.dumps([t,time.time()]))"]
    jobs = [Job("demos", stamp(t / "demos"), t / "logs/demos.log"),
            Job("train_a", wait_for_eval_b, t / "logs/train_a.log", after=["demos"]),
            Job("train_b", stamp(t / "train_b", 0.1), t / "logs/train_b.log", after=["demos"]),
            Job("eval_b", stamp(t / "eval_b"), t / "logs/eval_b.log", after=["train_b"]),
            Job("train_c", stamp(t / "train_c"), t / "logs/train_c.log", after=["demos"]),
            # the command is made when the job starts: it sees what train_a left
            Job("eval_a", lambda: [PY, "-c", f"import shutil; shutil.copy({str(t / 'train_a')!r}, {str(t / 'eval_a')!r})"],
                t / "logs/eval_a.log", after=["train_a"])]
    seen, lines = [], []
    res = run_jobs(jobs, progress=lines.append, on_result=lambda job, r: seen.append((job.name, r.status)))
    assert res.ok and [r.status for r in res.results] == ["done"] * 6
    assert sorted(seen) == sorted((j.name, "done") for j in jobs)
    demos = times(t / "demos")
    for name in ("train_a", "train_b", "train_c"):
        assert times(t / name)[0] >= demos[1]
    assert times(t / "eval_b")[0] >= times(t / "train_b")[1]
    started = [x.split()[1].rstrip(":") for x in lines if x.endswith(".log)") and ": started" in x]
    assert started.index("eval_b") < started.index("train_c")  # the evaluation went ahead of the next training
    assert times(t / "eval_a") == times(t / "train_a")
    assert (t / "logs/demos.log").read_text().startswith(f"$ {PY} -c ")
    assert "stamped" in (t / "logs/demos.log").read_text()


def test_a_done_job_is_skipped_and_a_failed_one_reported(ray_local, tmp_path):
    t = tmp_path
    (t / "a").write_text("[0, 0]")
    jobs = [Job("a", stamp(t / "a_ran"), t / "a.log", done=lambda: (t / "a").exists()),
            Job("bad", [PY, "-c", "import sys; print('line 1'); print('the cause'); sys.exit(3)"], t / "bad.log", after=["a"]),
            Job("after_bad", stamp(t / "after_bad"), t / "after_bad.log", after=["bad"]),
            Job("other", stamp(t / "other", 0.3), t / "other.log", after=["a"], done=lambda: (t / "other").exists())]
    res = run_jobs(jobs, progress=None)
    status = {r.name: r for r in res.results}
    assert [status[n].status for n in ("a", "bad", "after_bad", "other")] == ["skipped", "failed", "blocked", "done"]
    assert not (t / "a_ran").exists() and not (t / "after_bad").exists() and (t / "other").exists()
    assert not res.ok
    assert status["bad"].message == "exit status 3" and status["bad"].log_tail.endswith("line 1\nthe cause")
    report = res.failure_report()
    assert "bad failed: exit status 3" in report and "the cause" in report and "after_bad" in report
    # everything done now but `bad`: a second sweep skips them and runs `bad` again only
    again = run_jobs([j for j in jobs if j.name != "after_bad"], progress=None)
    assert [r.status for r in again.results] == ["skipped", "failed", "skipped"]


def test_nothing_to_do_needs_no_ray(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    done = [Job("a", ["false"], tmp_path / "a.log", done=lambda: True),
            Job("b", ["false"], tmp_path / "b.log", after=["a"], done=lambda: True)]
    assert [r.status for r in run_jobs(done, progress=None).results] == ["skipped", "skipped"]
    with pytest.raises(SweepUnavailable, match=r"equibot\[sweep\]"):
        run_jobs(done + [Job("c", ["false"], tmp_path / "c.log", after=["b"])], progress=None)


def test_log_tail_shows_a_progress_bar_as_the_terminal_does(tmp_path):
    (tmp_path / "x.log").write_text("$ cmd\ntrain: 1/3\rtrain: 2/3\rtrain: 3/3\r\nerror: the cause\n\n")
    assert log_tail(tmp_path / "x.log") == "$ cmd\ntrain: 3/3\nerror: the cause"
    assert log_tail(tmp_path / "x.log", lines=1) == "error: the cause"
    assert log_tail(tmp_path / "missing.log") == ""


def test_bad_graphs_are_refused(tmp_path):
    log = tmp_path / "x.log"
    with pytest.raises(ValueError, match="repeated: a"):
        run_jobs([Job("a", ["true"], log), Job("a", ["true"], log)])
    with pytest.raises(ValueError, match="unknown job"):
        run_jobs([Job("a", ["true"], log, after=["nope"])])
    with pytest.raises(ValueError, match="cycle: a, b"):
        run_jobs([Job("a", ["true"], log, after=["b"]), Job("b", ["true"], log, after=["a"]), Job("c", ["true"], log)])


def test_the_job_environment_and_the_equibot_command(ray_local, tmp_path):
    show = [PY, "-c", "import os; print('env', os.environ['OMP_NUM_THREADS'], os.environ['MKL_NUM_THREADS'], "
                      "repr(os.environ['CUDA_VISIBLE_DEVICES']))"]
    assert run_jobs([Job("two", show, tmp_path / "two.log", cpus=2)], progress=None).ok
    assert "env 2 2 ''" in (tmp_path / "two.log").read_text()
    assert job_env(1, 1, {})["OMP_NUM_THREADS"] == "1" and "CUDA_VISIBLE_DEVICES" not in job_env(1, 1, {})
    # a leading "equibot" is the CLI under the worker's interpreter
    assert _argv(["equibot", "train", "--steps", 3]) == [PY, "-m", "equibot.cli", "train", "--steps", "3"]
    assert _argv([PY, "-c", "pass"]) == [PY, "-c", "pass"]


def test_stopping_the_sweep_stops_its_jobs_with_sigterm(ray_local, tmp_path):
    # the job saves its "state" on SIGTERM as `equibot train` does; the sweep raises SweepStopped
    prog = ("import signal,sys,time\n"
            "def stop(s, f):\n    print('saving state', flush=True); time.sleep(0.3); sys.exit(143)\n"
            "signal.signal(signal.SIGTERM, stop)\nprint('started', flush=True)\ntime.sleep(30)\nprint('fin' + 'ished')")
    log = tmp_path / "train.log"
    jobs = [Job("train", [PY, "-c", prog], log), Job("eval", stamp(tmp_path / "eval"), tmp_path / "eval.log", after=["train"])]

    def stop_when_started():
        deadline = time.time() + 30
        while time.time() < deadline and "started" not in (log.read_text() if log.exists() else ""):
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    threading.Thread(target=stop_when_started, daemon=True).start()
    t0 = time.time()
    with pytest.raises(SweepStopped, match="SIGTERM.*train") as e:
        run_jobs(jobs, progress=None)
    assert e.value.stopped == ["train"] and time.time() - t0 < 25
    text = log.read_text()
    assert "saving state" in text and "finished" not in text
    assert not (tmp_path / "eval").exists()
    assert signal.getsignal(signal.SIGTERM) == before  # the sweep's handler is gone again


# ----------------------------------------------------------------------------------- done checks
def _fake_trained_run(run: Path, steps: int, saved_step: int, ckpts: list[int]) -> None:
    """A run directory as `equibot train` leaves it (run.json, train_config.json, training state, checkpoints)."""
    (run / "training_state" / f"step_{saved_step:07d}").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"task": "pusht", "method": "dp"}))
    (run / "train_config.json").write_text(json.dumps({"steps": steps}))
    (run / "training_state" / "latest").write_text(f"step_{saved_step:07d}")
    (run / "training_state" / f"step_{saved_step:07d}" / "trainer.json").write_text(json.dumps({"step": saved_step}))
    for c in ckpts:
        (run / "checkpoints" / f"step_{c:07d}").mkdir(parents=True)


def test_training_done(tmp_path):
    _fake_trained_run(tmp_path / "done", 100, 100, [20, 100])
    _fake_trained_run(tmp_path / "half", 100, 40, [20, 40])
    _fake_trained_run(tmp_path / "unsaved", 100, 80, [20, 100])  # stopped after its last checkpoint, before the state
    assert training_done(tmp_path / "done", 100)
    assert not training_done(tmp_path / "done", 200)  # extended: more steps asked for
    assert not training_done(tmp_path / "half", 100)
    assert not training_done(tmp_path / "unsaved", 100)
    assert not training_done(tmp_path / "missing", 100)


def test_evaluation_todo(tmp_path):
    run = tmp_path / "run"
    _fake_trained_run(run, 100, 100, [20, 40, 60, 80, 100])
    (run / "eval").mkdir()

    def write(setup, seeds, ckpts):
        eps = [{"seed": s, "score": 1.0, "success": True, "steps": 1, "checkpoint": c} for c in ckpts for s in seeds]
        (run / "eval" / f"{setup}.json").write_text(json.dumps({"seeds": seeds, "checkpoints": ckpts, "episodes": eps}))

    write("original", [0, 1], ["step_0000100"])
    write("R", [0], ["step_0000100"])  # fewer episodes than asked
    write("S", [0, 1], ["step_0000080"])  # an older checkpoint than the run's last
    (run / "eval" / "P.json").write_text("{not json")
    assert evaluation_todo(run, ["original", "R", "S", "P", "RSP"], 2) == ["R", "S", "P", "RSP"]
    assert evaluation_todo(run, ["original"], 2) == []
    assert evaluation_todo(run, ["original"], 2, checkpoints=2) == ["original"]


def test_demos_done(tmp_path):
    import numpy as np

    from equibot.data.store import EpisodeStore
    from equibot.geometry import Layout

    assert not demos_done(tmp_path / "none.zarr", 1)
    store = EpisodeStore.create(tmp_path / "d.zarr", Layout([("pos", "point", 3)]), Layout([("vel", "vector", 3)]), num_points=4)
    store.append_episode(np.zeros((3, 4, 3), np.float32), np.zeros((3, 3), np.float32), np.zeros((3, 3), np.float32))
    store.close()
    assert demos_done(tmp_path / "d.zarr", 1) and not demos_done(tmp_path / "d.zarr", 2)


# ----------------------------------------------------------------------------------- the drivers
def _load_driver(name: str):
    import importlib.util

    sys.path.insert(0, str(EXPERIMENTS))
    try:
        spec = importlib.util.spec_from_file_location(f"driver_{name.replace('/', '_')}", EXPERIMENTS / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(EXPERIMENTS))
    return mod


def _args(**kw):
    base = dict(jobs=2, cpus_per_job=1, gpus_per_job=0, address=None, batch_size=None, lr=None, compile=[],
                state_every=None, episodes=3, checkpoints=1, first_seed_only=[])
    return SimpleNamespace(**{**base, **kw})


def test_run_ood_graph_keeps_the_work_folder_layout(tmp_path):
    ood = _load_driver("run_ood")
    args = _args(task="pusht", methods=["dp", "equibot"], seeds=[0, 1], demos=5, steps=10, setups=["original", "RSP"],
                 eval_workers=1, compile=["equibot"])
    jobs, runs = ood.sweep_jobs(args, tmp_path)
    names = [j.name for j in jobs]
    assert names == ["demos", "train_dp_s0", "eval_dp_s0", "train_dp_s1", "eval_dp_s1",
                     "train_equibot_s0", "eval_equibot_s0", "train_equibot_s1", "eval_equibot_s1"]
    assert runs[("equibot", 1)] == tmp_path / "equibot_s1"
    by = {j.name: j for j in jobs}
    assert by["demos"].cmd[:2] == ["equibot", "demos"] and str(tmp_path / "pusht_demos.zarr") in by["demos"].cmd
    train = by["train_equibot_s1"].cmd()
    assert train[:2] == ["equibot", "train"] and "--resume" not in train and "--compile" in train
    assert train[train.index("--run") + 1] == str(tmp_path / "equibot_s1")
    (tmp_path / "equibot_s1").mkdir()
    (tmp_path / "equibot_s1" / "run.json").write_text("{}")
    assert "--resume" in by["train_equibot_s1"].cmd()  # made when the job starts
    ev = by["eval_dp_s0"].cmd()
    assert ev[ev.index("--setups") + 1: ev.index("--episodes")] == ["original", "RSP"]
    assert by["eval_dp_s0"].after == ["train_dp_s0"] and by["train_dp_s0"].after == ["demos"]
    assert by["train_dp_s0"].log == tmp_path / "logs" / "train_dp_s0.log"
    assert not by["train_dp_s0"].done() and not by["eval_dp_s0"].done() and not by["demos"].done()


def test_run_ood_first_seed_only_methods_get_one_run(tmp_path):
    ood = _load_driver("run_ood")
    args = _args(task="pusht", methods=["dp", "equivact"], seeds=[0, 1, 2], demos=5, steps=10, setups=["original"],
                 eval_workers=1, first_seed_only=["equivact"])
    _, runs = ood.sweep_jobs(args, tmp_path)
    assert sorted(runs) == [("dp", 0), ("dp", 1), ("dp", 2), ("equivact", 0)]


def test_human_demos_graph_runs_each_training_after_its_data(tmp_path):
    hd = _load_driver("human_demos/run")
    args = SimpleNamespace(demos=3, steps=10, lr=1e-3, seed=0, episodes=2, setups=["original", "RSP"], workers=1,
                           compile=True, cpus_per_job=2)
    jobs, runs = hd.sweep_jobs(args, tmp_path)
    by = {j.name: j for j in jobs}
    assert [j.name for j in jobs] == ["synthesize", "process", "scripted_demos", "train_equibot_human", "eval_equibot_human",
                                      "train_equibot_scripted", "eval_equibot_scripted", "train_dp_human", "eval_dp_human"]
    assert by["train_equibot_human"].after == ["process"] and by["train_equibot_scripted"].after == ["scripted_demos"]
    assert by["train_equibot_human"].cpus == 2 and "--compile" in by["train_equibot_human"].cmd()
    assert "--compile" not in by["train_dp_human"].cmd() and runs["dp_human"] == tmp_path / "dp_human_s0"
    assert not any(j.done() for j in jobs)


def test_data_efficiency_graph_keeps_the_work_folder_layout(tmp_path):
    de = _load_driver("run_data_efficiency")
    args = _args(tasks=["can"], methods=["equibot", "dp"], seeds=[0], demos=[25, 50], steps=10, holdout=5)
    keys = [("can", m, n, 0) for n in (25, 50) for m in ("equibot", "dp")]
    runs = {k: tmp_path / k[0] / f"{k[1]}_n{k[2]}_s{k[3]}" for k in keys}
    jobs = de.sweep_jobs(args, tmp_path, {"can": tmp_path / "can_demos.zarr"}, runs, keys)
    assert [j.name for j in jobs][:5] == ["demos_can", "train_can_equibot_n25_s0", "eval_can_equibot_n25_s0",
                                          "train_can_dp_n25_s0", "eval_can_dp_n25_s0"]
    by = {j.name: j for j in jobs}
    assert by["demos_can"].cmd[by["demos_can"].cmd.index("--num") + 1] == "55"
    train = by["train_can_dp_n50_s0"].cmd()
    assert train[train.index("--run") + 1] == str(tmp_path / "can" / "dp_n50_s0") and "--num-demos" in train
    assert by["eval_can_dp_n50_s0"].cmd[:6] == ["equibot", "eval", "--run", str(tmp_path / "can" / "dp_n50_s0"),
                                                 "--setups", "original"]


def test_a_driver_without_ray_says_what_to_install(tmp_path):
    fake = tmp_path / "noray" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named ray')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path / "noray"), str(Path(__file__).resolve().parents[1] / "src"),
                                                      os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([PY, str(EXPERIMENTS / "run_ood.py"), "--out", str(tmp_path / "out"), "--work", str(tmp_path / "w"),
                           "--demos", "1", "--steps", "1", "--methods", "dp", "--seeds", "0"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode != 0
    assert 'pip install "equibot[sweep]"' in proc.stderr and "Traceback" not in proc.stderr
