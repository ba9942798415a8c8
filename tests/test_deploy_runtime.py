"""The deployment runtime: the latency rule in lockstep and real time, the safe hold, failures of
the inference process, agreement with evaluation, the simulated robot and ``equibot deploy``."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from deploy_fakes import HA, NoisyPushTPolicy, StepPolicy, StepRobot
from equibot.deploy.robot import Robot, SimRobot, safe_command
from equibot.deploy.runtime import Runtime
from equibot.envs.pusht import PushTEnv
from equibot.evaluation.rollout import evaluate
from equibot.tasks import get_task


@pytest.fixture(scope="module")
def lockstep():
    with Runtime(StepPolicy()) as rt:
        yield rt


def executed(robot):
    return [(step, value) for step, _, kind, value in robot.log if kind == "act"]


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_lockstep_latency_rule_skips_k_then_executes_ha(lockstep, k):
    """Chunk action i names the step it is meant for. With the rule every executed action is the one
    meant for its step; without it each is k steps late. Always Ha actions per chunk, k skipped."""
    robot = StepRobot(steps=24)
    out = lockstep.run_episode(robot, seed=0, latency_periods=k)
    assert out["error"] is None and out["steps"] == 24
    assert executed(robot) == [(s, float(s)) for s in range(k, 24)]  # on time, from step k on
    assert [kind for _, _, kind, _ in robot.log[:k]] == ["stop"] * k  # the first chunk is in flight: hold
    assert out["skipped"] == [k] * out["chunks"] and out["latency_s"] == pytest.approx([k * 0.1] * out["chunks"])
    assert out["chunks"] == -(-(24 - k) // HA) and out["held"] == k  # the last chunk is cut by the episode end

    robot = StepRobot(steps=24)
    out = lockstep.run_episode(robot, seed=0, latency_periods=k, latency_rule=False)
    assert executed(robot) == [(s, float(s - k)) for s in range(k, 24)]  # executed from the start: k late
    assert out["skipped"] == [0] * out["chunks"]


def test_safe_hold_while_no_chunk_is_ready(lockstep):
    """Asking for the next chunk only when the queue is empty (replan_at=0) with 2 periods of latency:
    the robot holds (stop) for 2 periods before every chunk, then executes Ha actions."""
    robot = StepRobot(steps=18)
    out = lockstep.run_episode(robot, seed=0, latency_periods=2, replan_at=0)
    kinds = "".join("s" if kind == "stop" else "a" for _, _, kind, _ in robot.log)
    assert kinds == "ss" + "aaaa" + "ss" + "aaaa" + "ss" + "aaaa"
    assert out["held"] == 6 and executed(robot)[:4] == [(2, 2.0), (3, 3.0), (4, 4.0), (5, 5.0)]


class LateRequests(Runtime):
    """Delivers each predict request only after the next frame has reached the inference process,
    as a busy machine may deliver messages from two processes out of order."""

    def _request(self, st, frame_time, latency_s, due_step):
        self._late = (st, frame_time, latency_s, due_step)

    def _send_frame(self, st, frame):
        super()._send_frame(st, frame)
        late, self._late = getattr(self, "_late", None), None
        if late is not None:
            time.sleep(0.2)  # the frame goes through the observation process meanwhile
            super()._request(*late)


def test_lockstep_predicts_from_the_requested_frame_when_a_newer_one_arrived_first():
    with LateRequests(StepPolicy()) as rt:
        robot = StepRobot(steps=13)
        out = rt.run_episode(robot, seed=0, latency_periods=1)
    assert executed(robot) == [(s, float(s)) for s in range(1, 13)] and out["skipped"] == [1] * out["chunks"]


def test_latency_periods_must_leave_actions(lockstep):
    with pytest.raises(ValueError, match="below the action horizon"):
        lockstep.run_episode(StepRobot(), latency_periods=HA)
    with pytest.raises(ValueError, match="takes latency_periods"):
        lockstep.run_episode(StepRobot(), latency_ms=10.0)
    with pytest.raises(ValueError, match="clock"):
        lockstep.run_episode(StepRobot(realtime=True), latency_periods=0)


def test_realtime_slow_inference_holds_then_executes_on_time():
    """Real time, 50 ms periods, 180 ms of inference: the executor keeps ticking (holding until the
    first chunk), and with the rule each executed action is the one meant for about its tick."""
    with Runtime(StepPolicy(sleep_s=0.18), realtime=True) as rt:
        robot = StepRobot(steps=30, control_period=0.05, realtime=True)
        out = rt.run_episode(robot, seed=0, latency_ms=0.0)
    assert out["error"] is None and out["steps"] == 30
    ticks = [t for _, t, _, _ in robot.log]
    assert np.median(np.diff(ticks)) == pytest.approx(0.05, abs=0.01)  # the loop kept its rate
    assert out["held"] >= 3 and robot.log[0][2] == "stop"
    assert min(out["skipped"]) >= 3  # 180 ms = 3.6 periods
    lags = [step - value for step, value in executed(robot)]
    assert max(abs(x) for x in lags) <= 1, lags


def test_a_killed_inference_process_stops_the_robot_in_the_next_period(lockstep):
    def kill_at_6(robot):
        if robot.step == 6:
            proc = lockstep.inference_process
            os.kill(proc.pid, signal.SIGKILL)
            proc.join(5)

    robot = StepRobot(steps=20, on_act=kill_at_6)
    out = lockstep.run_episode(robot, seed=0, latency_periods=1)
    assert "the inference process exited (exit code -9)" in out["error"] and "stopped at step 6" in out["error"]
    assert len(robot.log) == 7 and robot.log[-1][2] == "stop"  # the command after the kill is the safe hold
    assert lockstep.inference_process is None
    robot = StepRobot(steps=8)  # the next episode starts fresh processes
    assert lockstep.run_episode(robot, seed=0, latency_periods=1)["error"] is None


def test_realtime_kill_stops_the_robot_within_one_period():
    dt = 0.1
    with Runtime(StepPolicy(), realtime=True) as rt:
        killed = []

        def kill():
            killed.append(time.monotonic())
            os.kill(rt.inference_process.pid, signal.SIGKILL)

        timer = threading.Timer(0.55, kill)
        robot = StepRobot(steps=100, control_period=dt, realtime=True)
        timer.start()
        out = rt.run_episode(robot, seed=0, latency_ms=0.0)
        timer.join()
    assert "the inference process exited (exit code -9)" in out["error"]
    after = [(t, kind) for _, t, kind, _ in robot.log if t >= killed[0]]
    assert after[-1][1] == "stop" and len(after) <= 2  # at most the command already under way, then the hold
    assert after[-1][0] - killed[0] < dt


@pytest.mark.parametrize("realtime", [False, True])
def test_a_hung_inference_process_stops_the_robot_after_the_timeout(realtime):
    with Runtime(StepPolicy(hang_on_call=2), realtime=realtime) as rt:
        # 2 s: long enough that a spawned process on a loaded machine answers its first request
        # (0.5 s was not, in a clean-clone run beside the demonstrator checks), short against the
        # 60 s hang and the 4.5 s episode
        robot = StepRobot(steps=90, control_period=0.05, realtime=realtime)
        start = time.monotonic()
        kw = dict(latency_ms=0.0) if realtime else dict(latency_periods=0)
        out = rt.run_episode(robot, seed=0, inference_timeout_s=2.0, **kw)
        elapsed = time.monotonic() - start
        assert "did not answer within 2.0 s" in out["error"], out["error"]
        assert robot.log[-1][2] == "stop" and rt.inference_process is None
    assert elapsed < 10.0
    if not realtime:
        assert executed(robot) == [(s, float(s)) for s in range(HA)]  # the first chunk, then the stop
        assert len(robot.log) == HA + 1


class RecordingNoisyPolicy(NoisyPushTPolicy):
    def __init__(self):
        super().__init__()
        self.chunks = []

    def predict_action_chunk(self, obs, initial_noise=None):
        out = super().predict_action_chunk(obs, initial_noise)
        self.chunks.append(out[0].numpy().copy())
        return out


@pytest.mark.slow
def test_lockstep_without_latency_reproduces_evaluate():
    """Same seeds, same downsampling and noise streams (rotated with the scene): the runtime's
    episodes are evaluation's, command for command."""
    task = dataclasses.replace(get_task("pusht"), make_env=lambda scene=None, render_mode=None: PushTEnv(scene=scene, horizon=24),
                               max_episode_steps=24)
    with Runtime(NoisyPushTPolicy()) as rt:
        for seed in (0, 1):
            policy = RecordingNoisyPolicy()
            reference = evaluate(policy, task, "RSP", [seed], num_workers=1, progress=False)[0]
            robot = SimRobot(task, "RSP", seed)
            out = rt.run_episode(robot, seed, latency_periods=0)
            assert {key: out[key] for key in ("seed", "score", "success", "steps")} == reference
            commands = np.array([command for _, _, command in robot.log])
            expected = np.concatenate([c[: policy.config.action_horizon] for c in policy.chunks])[: reference["steps"]]
            np.testing.assert_array_equal(commands, expected)


def test_sim_robot_is_a_robot_with_a_simulated_clock_and_a_safe_hold():
    robot = SimRobot("pusht", "original", seed=3)
    assert isinstance(robot, Robot) and robot.control_period == pytest.approx(0.1)
    frame = robot.reset()
    assert frame.time == 0.0 and frame.pc.shape == (8, 3) and frame.state.shape == (9,)
    agent = frame.state[:3].astype(np.float64)
    robot.stop()  # Push T's safe hold: the agent's own position as the target
    np.testing.assert_allclose(robot.log[-1][2], agent)
    assert robot.observe().time == pytest.approx(0.1) and robot.result["steps"] == 1
    assert robot.result["seed"] == 3


def test_safe_command_of_velocity_actions_keeps_the_gripper():
    from equibot.envs.mobile.base import ACTION_LAYOUT, STATE_LAYOUT

    last = np.arange(1.0, 15.0)
    hold = safe_command(ACTION_LAYOUT, "zero", last, np.zeros(STATE_LAYOUT.size), STATE_LAYOUT)
    gripper = ACTION_LAYOUT.scalar_index()
    np.testing.assert_array_equal(hold[gripper], last[gripper])
    assert np.all(np.delete(hold, gripper) == 0) and len(gripper) == 2
    assert np.all(safe_command(ACTION_LAYOUT, "zero", None, np.zeros(STATE_LAYOUT.size), STATE_LAYOUT) == 0)


# ------------------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def tiny_pusht_policy(tmp_path_factory):
    from equibot.tasks import METHODS, build_policy

    torch.manual_seed(0)
    policy = build_policy(get_task("pusht"), METHODS["equibot"], down_dims=(16, 32), encoder_hidden_dim=8, encoder_latent_dim=8,
                          num_inference_steps=2, pred_horizon=8, action_horizon=4)
    return policy.save_pretrained(tmp_path_factory.mktemp("policy") / "tiny")


def _deploy(args, tmp_path):
    out = tmp_path / "deploy.json"
    cmd = [sys.executable, "-m", "equibot.cli", "deploy", "--task", "pusht", "--episodes", "2", "--max-steps", "12",
           "--threads", "1", "--out", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout, json.loads(out.read_text())


@pytest.mark.slow
def test_equibot_deploy_with_a_local_policy(tiny_pusht_policy, tmp_path):
    stdout, record = _deploy(["--policy", str(tiny_pusht_policy), "--latency-periods", "2"], tmp_path)
    assert re.search(r"episode 0 \(seed 0\): score \d\.\d{3}", stdout) and "episode 1 (seed 1)" in stdout
    assert record["mode"] == "lockstep" and record["latency_periods"] == 2 and record["summary"]["n"] == 2
    assert all(e["steps"] == 12 and e["skipped"] == [2] * e["chunks"] and e["error"] is None for e in record["episodes"])


@pytest.mark.slow
def test_equibot_deploy_through_equibot_serve(tiny_pusht_policy, tmp_path):
    serve = subprocess.Popen([sys.executable, "-m", "equibot.cli", "serve", "--policy", str(tiny_pusht_policy), "--port", "0",
                              "--duration", "600", "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, OMP_NUM_THREADS="1"))
    # The server's own lifetime outlasts the client's timeout (240 s), so a loaded machine cannot
    # end it mid-test; the finally below stops it.
    try:
        line = serve.stdout.readline()
        address = re.search(r"on (tcp://127\.0\.0\.1:\d+)", line)
        assert address, line + (serve.stderr.read() if serve.poll() is not None else "")
        stdout, record = _deploy(["--server", address.group(1), "--latency-ms", "0"], tmp_path)
        assert record["mode"] == "realtime" and record["server"] == address.group(1)
        # Real time: how many chunks arrive within 12 periods depends on the machine's load (a cold
        # first request can take several periods, held safely meanwhile), so at least one must.
        assert all(e["steps"] == 12 and e["chunks"] >= 1 and e["error"] is None for e in record["episodes"])
        assert all(len(e["first_action_latency_s"]) == e["chunks"] for e in record["episodes"])
    finally:
        serve.send_signal(signal.SIGINT)
        serve.wait(30)


def test_equibot_deploy_refuses_bad_arguments(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "equibot.cli", "deploy", "--task", "pusht", "--policy", "x", "--server", "y"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "exactly one" in proc.stderr and proc.stderr.count("\n") == 1


@pytest.mark.slow
def test_the_latency_experiment_script_runs_on_a_tiny_policy(tiny_pusht_policy, tmp_path):
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "deploy" / "run_latency.py"
    out = tmp_path / "results.json"
    proc = subprocess.run([sys.executable, str(script), "--policy", f"pusht:equibot={tiny_pusht_policy}", "--episodes", "2",
                           "--max-steps", "8", "--latencies", "0", "1", "--setups", "original", "RSP", "--e2e-steps", "12",
                           "--out", str(out)], capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    results = json.loads(out.read_text())
    for setup in ("original", "RSP"):
        for k in (0, 1):
            cell = results["pusht"]["equibot"][setup][f"latency_{k}"]
            assert set(cell) == {"rule", "no_rule"}
            assert all({"mean", "std", "success_rate", "n"} <= set(c) and c["n"] == 2 for c in cell.values())
    # the table is recomputed from the per-episode records beside it
    from equibot.evaluation.records import aggregate_records, read_records

    assert aggregate_records(read_records(tmp_path / "records.jsonl")) == results
    table = (tmp_path / "results.md").read_text().splitlines()
    assert table[0].startswith("| task | method | setup | k = 0 | k = 1 |")
    rsp = next(line for line in table if "| R+S+P |" in line).split(" | ")
    c1 = results["pusht"]["equibot"]["RSP"]["latency_1"]
    assert rsp[4] == f"{c1['rule']['mean']:.3f} / {c1['no_rule']['mean']:.3f}"
    assert rsp[5] == f"{c1['rule']['mean'] - c1['no_rule']['mean']:+.3f}"
    # and the gain paired episode by episode, with its standard error
    records = read_records(tmp_path / "records.jsonl")
    by = {(tuple(r["cell"]), r["seed"]): r["score"] for r in records}
    d = [by[("pusht", "equibot", "RSP", "latency_1", "rule"), s] - by[("pusht", "equibot", "RSP", "latency_1", "no_rule"), s]
         for s in (100000, 100001)]
    paired = [line for line in table[table.index(next(x for x in table if x.startswith("The rule's gain"))):] if "| R+S+P |" in line]
    mean, se = sum(d) / 2, abs(d[0] - d[1]) / 2
    assert [c.strip() for c in paired[0].strip("|").split("|")][3] == f"{mean:+.3f} ± {se:.3f}"
    e2e = json.loads((tmp_path / "e2e_latency.json").read_text())["policies"]["pusht:equibot"]
    assert e2e["first_action_ms"]["n"] >= 1 and e2e["computed_ms"]["p50"] > 0


def test_the_inference_process_runs_the_chosen_backend(tiny_pusht_policy):
    from equibot.deploy.runtime import _LocalBackend

    assert _LocalBackend(str(tiny_pusht_policy), {}, "bf16").policy._inference_backend.name == "bf16"
    assert _LocalBackend(str(tiny_pusht_policy), {}).policy._inference_backend.name == "eager"
    with pytest.raises(ValueError, match="equibot serve --backend"):
        Runtime(server="tcp://127.0.0.1:1", inference_backend="fewcol")


def test_the_latency_table_pairs_the_schedules_episode_by_episode():
    """latency_table.py: the rule's gain per latency is rule − no rule on the same seed, with its standard
    error; rows follow the README's order (EquiBot before DP, Original before R+S+P), whatever the records' order."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "latency_table", Path(__file__).resolve().parents[1] / "experiments" / "deploy" / "latency_table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    scores = {("rule", 100000): 0.9, ("rule", 100001): 0.5, ("no_rule", 100000): 0.6, ("no_rule", 100001): 0.4}
    records = [{"cell": ["pusht", m, setup, "latency_1", rule], "seed": seed, "score": s}
               for m in ("dp", "equibot") for setup in ("RSP", "original") for (rule, seed), s in scores.items()]
    gains = table.paired_gains(records)
    mean, se, n = gains["pusht", "equibot", "original"][1]
    assert n == 2 and mean == pytest.approx(0.2) and se == pytest.approx(0.1)  # diffs 0.3 and 0.1
    rows = [line for line in table.paired_markdown(records).splitlines()[2:]]
    assert [r.split(" | ")[1:3] for r in rows] == [["EquiBot", "Original"], ["EquiBot", "R+S+P"], ["DP", "Original"], ["DP", "R+S+P"]]
    assert rows[0].endswith("| +0.200 ± 0.100 |")
