"""The trainer: exact resume, data-parallel equivalence, metrics and atomic checkpoints."""

import json
import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from equibot import EquiBotConfig, EquiBotPolicy
from equibot.data.store import EpisodeStore
from equibot.data.windows import WindowDataset
from equibot.policies import load_policy
from equibot.training import EMA, TrainConfig, Trainer

CFG = EquiBotConfig.preset("tiny")
HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("store") / "demos.zarr"
    st = EpisodeStore.create(path, CFG.state_layout, CFG.action_layout, num_points=40)
    rng = np.random.default_rng(0)
    for _ in range(2):
        st.append_episode(rng.normal(size=(12, 40, 3)), rng.normal(size=(12, CFG.state_layout.size)), rng.normal(size=(12, CFG.action_layout.size)))
    st.close()
    return str(path)


def _trainer(store, run_dir, resume=False, steps=6, compile=False):
    torch.manual_seed(123)
    ds = WindowDataset(store, CFG.obs_horizon, CFG.pred_horizon, num_points=32)
    tc = TrainConfig(steps=steps, batch_size=8, warmup_steps=2, log_every=1, save_every=100, compile=compile)
    return Trainer(EquiBotPolicy(CFG), ds, tc, run_dir, resume=resume, progress=False)


def assert_same_training_state(a: Trainer, b: Trainer) -> None:
    """Bit for bit: the weights, the EMA weights (what is evaluated), the optimizer's and the LR
    schedule's state, and the step counters of two trainers."""
    assert a.step == b.step and a.ema.num_updates == b.ema.num_updates
    for (k, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert torch.equal(x, y), f"weights {k}"
    assert len(a.ema.params) == len(b.ema.params)
    for i, (x, y) in enumerate(zip(a.ema.params, b.ema.params)):
        assert torch.equal(x, y), f"EMA weights, parameter {i}"
    sa, sb = a.optimizer.state_dict(), b.optimizer.state_dict()
    assert json.loads(json.dumps(sa["param_groups"])) == json.loads(json.dumps(sb["param_groups"]))  # tuples vs lists
    assert sa["state"].keys() == sb["state"].keys() and sa["state"]
    for pid in sa["state"]:
        for key, value in sa["state"][pid].items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(sb["state"][pid][key])), f"optimizer {pid}.{key}"
    assert a.lr_scheduler.state_dict() == b.lr_scheduler.state_dict()


def test_interrupted_run_resumes_exactly(store, tmp_path):
    whole = _trainer(store, tmp_path / "a")
    full = whole.train()["losses"]
    first = _trainer(store, tmp_path / "b").train(stop_after=4)["losses"]
    resumed = _trainer(store, tmp_path / "b", resume=True)
    assert resumed.step == 4
    rest = resumed.train()["losses"]
    assert first + rest == full  # bit-identical losses
    assert_same_training_state(resumed, whole)


class _SignalOnFetch:
    """A dataset that sends ``signum`` to this process when sample number ``at`` is fetched."""

    def __init__(self, dataset, signum, at):
        self._dataset, self._signum, self._at, self._fetched = dataset, signum, at, 0

    def __getattr__(self, name):
        return getattr(self._dataset, name)

    def __len__(self):
        return len(self._dataset)

    def __getitem__(self, index):
        self._fetched += 1
        if self._fetched == self._at:
            os.kill(os.getpid(), self._signum)
        return self._dataset[index]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_stop_signal_finishes_the_step_saves_and_resumes_exactly(store, tmp_path, signum):
    whole = _trainer(store, tmp_path / "a")
    full = whole.train()["losses"]
    before = signal.getsignal(signum)
    trainer = _trainer(store, tmp_path / "b")
    trainer.dataset = _SignalOnFetch(trainer.dataset, signum, at=2 * 8 + 3)  # during step 3's batch (batch 8)
    out = trainer.train()
    assert out["stopped_by"] == signal.Signals(signum).name and out["step"] == 3
    assert signal.getsignal(signum) is before  # the handler is put back
    run = tmp_path / "b"
    assert (run / "training_state" / "latest").read_text() == "step_0000003"
    assert not (run / "checkpoints").exists()  # a stop writes resume state, not an evaluation checkpoint
    resumed = _trainer(store, run, resume=True)
    assert resumed.step == 3
    assert out["losses"] + resumed.train()["losses"] == full
    assert_same_training_state(resumed, whole)


def test_training_state_every_n_steps_without_checkpoints(store, tmp_path, monkeypatch):
    ds = WindowDataset(store, CFG.obs_horizon, CFG.pred_horizon, num_points=32)
    tc = TrainConfig(steps=6, batch_size=4, warmup_steps=1, save_every=3, state_every=2)
    trainer = Trainer(EquiBotPolicy(CFG), ds, tc, tmp_path, progress=False)
    saved_states = []
    real = trainer.save_training_state
    monkeypatch.setattr(trainer, "save_training_state", lambda step, **kw: (saved_states.append(step), real(step, **kw)))
    trainer.train()
    assert saved_states == [2, 3, 4, 6]  # every 2 steps, and with each checkpoint (3, 6)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir() if p.is_dir()) == ["step_0000003", "step_0000006"]
    assert [p.name for p in (tmp_path / "training_state").iterdir() if p.is_dir()] == ["step_0000006"]
    with pytest.raises(ValueError, match="state_every must be a positive"):
        TrainConfig(state_every=0)


def test_mixed_precision_runs_the_forward_under_bf16_autocast_and_one_process_may_mix_settings(store, tmp_path):
    ds = WindowDataset(store, CFG.obs_horizon, CFG.pred_horizon, num_points=32)
    seen = {}
    for i, precision in enumerate(("no", "bf16", "no")):  # a later trainer in one process may take another precision
        policy = EquiBotPolicy(CFG)
        modes = []
        policy.register_forward_pre_hook(
            lambda m, args: modes.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"))))
        tc = TrainConfig(steps=2, batch_size=4, warmup_steps=1, mixed_precision=precision)
        out = Trainer(policy, ds, tc, tmp_path / f"{i}_{precision}", progress=False).train()
        assert out["step"] == 2 and all(np.isfinite(out["losses"]))
        assert all(p.dtype == torch.float32 for p in policy.parameters())  # the weights stay float32
        seen[precision] = set(modes)
    assert seen["no"] == {(False, torch.get_autocast_dtype("cpu"))} and seen["bf16"] == {(True, torch.bfloat16)}


def test_run_directory_artefacts(store, tmp_path):
    trainer = _trainer(store, tmp_path / "run", steps=4)
    trainer.train()
    run = tmp_path / "run"
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [1, 2, 3, 4] and all(np.isfinite(m["loss"]) for m in lines)
    assert json.loads((run / "train_config.json").read_text())["steps"] == 4
    latest = (run / "checkpoints" / "latest").read_text()
    policy = load_policy(run / "checkpoints" / latest)
    assert policy.normalization_dict()["target_norm"] > 0  # statistics fitted on the data
    # a half-written temporary directory left by a crash does not disturb loading or resuming
    (run / "training_state" / ".tmp-step_0000009-1").mkdir()
    assert _trainer(store, run, resume=True, steps=4).step == 4


def test_checkpoint_holds_ema_weights(store, tmp_path):
    trainer = _trainer(store, tmp_path / "run", steps=3)
    trainer.train()
    saved = load_policy(tmp_path / "run" / "checkpoints" / "step_0000003")
    ema = trainer.ema_policy()
    for (k, a), (_, b) in zip(saved.state_dict().items(), ema.state_dict().items()):
        assert torch.equal(a, b), k


def test_ema_schedule_follows_the_reference():
    ema = EMA(torch.nn.Linear(2, 2), power=0.75)
    decays = []
    for _ in range(4):
        ema.num_updates += 1
        decays.append(ema.decay())
    assert decays[:2] == [0.0, 0.0]
    assert decays[2] == pytest.approx(1 - 2**-0.75) and decays[3] == pytest.approx(1 - 3**-0.75)


def test_ema_update_is_a_moving_average_with_that_decay():
    """ema <- decay·ema + (1 − decay)·param, with the schedule above (decay 0 for the first two)."""
    model = torch.nn.Linear(3, 1, bias=False).double()
    ema = EMA(model, power=0.75)
    expected = model.weight.detach().clone()
    g = torch.Generator().manual_seed(0)
    for _ in range(6):
        with torch.no_grad():
            model.weight.copy_(torch.randn(1, 3, generator=g, dtype=torch.float64))
        ema.update(model)
        d = ema.decay()
        expected = d * expected + (1 - d) * model.weight.detach()
        torch.testing.assert_close(ema.params[0], expected, rtol=1e-12, atol=1e-12)
    assert 0 < ema.decay() < 1
    target = torch.nn.Linear(3, 1, bias=False).double()
    ema.copy_to(target)
    assert torch.equal(target.weight, ema.params[0])


def test_horizon_mismatch_is_explained(store, tmp_path):
    ds = WindowDataset(store, CFG.obs_horizon, CFG.pred_horizon + 8, num_points=32)
    with pytest.raises(ValueError, match="horizons"):
        Trainer(EquiBotPolicy(CFG), ds, TrainConfig(steps=1), tmp_path)


def test_two_processes_equal_one_process_on_the_combined_batch(store, tmp_path):
    """Two gloo processes, each on its half of the global batch with its gradients averaged, train
    exactly what one process trains on the whole batch. Checked three ways, each of which a broken
    data-parallel path fails: the ranks fetch disjoint halves whose concatenation is the single
    process's batch (every rank on the whole batch fails here), the applied first-step gradient
    equals the single process's on every rank (no averaging or summing fails here), and the final
    weights agree."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    single = tmp_path / "single.safetensors"
    multi = tmp_path / "multi.safetensors"
    subprocess.run([sys.executable, str(HERE / "ddp_worker.py"), store, str(single)], check=True, env=env, capture_output=True)
    out = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
         str(HERE / "ddp_worker.py"), store, str(multi)],
        check=True, env=env, capture_output=True, text=True,
    )
    assert "world=2" in out.stdout
    # data: per step, rank 0 fetched the first half of the single process's batch, rank 1 the second
    fetched_single = json.loads(Path(f"{single}.rank0.json").read_text())
    fetched = [json.loads(Path(f"{multi}.rank{r}.json").read_text()) for r in (0, 1)]
    steps, half = 3, 4
    assert len(fetched_single) == steps * 2 * half and [len(f) for f in fetched] == [steps * half] * 2
    for s in range(steps):
        batch = fetched_single[2 * half * s : 2 * half * (s + 1)]
        assert fetched[0][half * s : half * (s + 1)] + fetched[1][half * s : half * (s + 1)] == batch, f"step {s + 1}"
    # gradients: averaged over the two halves, on both ranks, equal to the whole batch's
    g_single = load_file(f"{single}.rank0.grads.safetensors")
    for r in (0, 1):
        g = load_file(f"{multi}.rank{r}.grads.safetensors")
        assert g.keys() == g_single.keys() and g
        for k in g:
            assert torch.allclose(g[k], g_single[k], rtol=1e-9, atol=1e-12), (r, k)
    # weights after three steps
    a, b = load_file(single), load_file(multi)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=0, atol=1e-12), k
    # and the training really moved the weights
    torch.manual_seed(0)
    init = EquiBotPolicy(CFG).double().state_dict()
    assert any(not torch.allclose(init[k], a[k]) for k in a)


@pytest.mark.skipif(os.environ.get("EQUIBOT_COMPILE_TESTS") != "1",
                    reason="compiles for minutes on CPU; set EQUIBOT_COMPILE_TESTS=1 to run")
def test_compiled_training_matches_eager_and_saves_loadable_checkpoints(store, tmp_path):
    def losses(run_dir):
        return [json.loads(line)["loss"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]

    _trainer(store, tmp_path / "eager", steps=4).train()
    _trainer(store, tmp_path / "compiled", steps=4, compile=True).train()
    assert np.allclose(losses(tmp_path / "compiled"), losses(tmp_path / "eager"), rtol=1e-3)
    run = tmp_path / "compiled"
    policy = load_policy(run / "checkpoints" / (run / "checkpoints" / "latest").read_text())
    assert isinstance(policy, EquiBotPolicy)


def test_retain_freed_memory_applies_on_glibc_and_can_be_turned_off(monkeypatch):
    import sys

    from equibot.runtime import retain_freed_memory

    if sys.platform.startswith("linux"):
        import platform

        if platform.libc_ver()[0] == "glibc":
            assert retain_freed_memory() is True
    monkeypatch.setenv("EQUIBOT_MALLOC", "default")
    assert retain_freed_memory() is False


def test_a_resumed_run_logs_each_step_once(store, tmp_path):
    """A run killed after its last saved state logged steps that the resumed run trains again."""
    run = tmp_path / "r"
    full = _trainer(store, tmp_path / "full").train()
    first = _trainer(store, run)
    first.train(stop_after=2)  # training state at step 2 ...
    with open(run / "metrics.jsonl", "a") as f:  # ... then steps 3-4 logged, and the process killed
        f.write(json.dumps({"step": 3, "loss": 9.0}) + "\n" + json.dumps({"step": 4, "loss": 9.0}) + "\n")
    _trainer(store, run, resume=True).train()
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 7))
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert losses == full["losses"]


def test_bf16_on_a_cpu_without_bfloat16_arithmetic_warns(store, tmp_path, monkeypatch):
    import equibot.runtime as runtime

    ds = WindowDataset(store, CFG.obs_horizon, CFG.pred_horizon, num_points=32)
    tc = TrainConfig(steps=1, batch_size=4, warmup_steps=1, mixed_precision="bf16")
    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: False)
    with pytest.warns(UserWarning, match="emulates it"):
        Trainer(EquiBotPolicy(CFG), ds, tc, tmp_path / "a", progress=False)
    for native in (True, None):  # native, or not known: no warning
        monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: native)
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)
            Trainer(EquiBotPolicy(CFG), ds, tc, tmp_path / str(native), progress=False)
    monkeypatch.undo()
    for flags, native in ((frozenset({"avx2", "avx512f"}), False), (frozenset({"avx512_bf16"}), True),
                          (frozenset({"amx_bf16", "amx_tile"}), True), (None, None)):
        monkeypatch.setattr(runtime, "cpu_flags", lambda flags=flags: flags)
        assert runtime.cpu_has_native_bf16() is native
