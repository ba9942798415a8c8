"""One trainer for every policy.

AdamW, a cosine learning-rate schedule with linear warm-up (diffusers' ``get_scheduler``), an EMA
copy of the weights used for inference (the reference's schedule: decay 0 for the first two updates,
then ``1 - (1 + n - 2)^-0.75``, at most 0.9999), gradient-norm clipping, seeding of torch, numpy and
python, a tqdm progress bar with loss and steps/s, and metrics as JSON lines (``metrics.jsonl``).
wandb logging is optional and off by default.

Data parallelism goes through ``accelerate``: the same script runs unchanged under
``accelerate launch`` (multi-GPU, multi-node, or several CPU processes with gloo). Every process
draws the *global* batch (indices, diffusion noise, timesteps and point subsamples are functions of
``(seed, step)`` only) and trains on its contiguous share; gradients are averaged across processes,
so N processes compute exactly what one process computes on the combined batch.

Run directory layout::

    run_dir/
      train_config.json        the resolved training settings
      metrics.jsonl            one JSON object per logged step
      checkpoints/step_0001000/{config.json, model.safetensors}   EMA weights, ready for inference
      checkpoints/latest       name of the newest checkpoint
      training_state/step_0001000/...   live weights, EMA, optimizer, LR schedule, RNG states, step
      training_state/latest

Every directory is written under a temporary name and renamed into place, and the ``latest``
pointers are replaced atomically, so a crash never leaves a corrupt latest checkpoint; a killed run
continues with ``resume=True`` and reproduces the uninterrupted run's losses exactly. A single-process
run asked to stop (SIGINT, i.e. Ctrl-C, or SIGTERM, what schedulers and session ends send) finishes
the step in progress, saves its training state and returns, so it loses nothing; a second Ctrl-C
interrupts at once. A run killed outright (SIGKILL, power loss) loses the steps since the last saved
training state: ``TrainConfig.state_every`` sets how often that is.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shutil
import signal
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .io import atomic_save_safetensors, atomic_write_bytes, load_safetensors
from .policies.base import DiffusionPolicyBase, load_policy


@dataclass
class TrainConfig:
    """Training settings (all JSON-serialisable).

    Attributes:
        steps: optimisation steps; batch_size: the *global* batch (split across processes).
        lr, weight_decay, warmup_steps: AdamW and the cosine schedule with linear warm-up.
        grad_clip_norm: max global gradient norm (None: no clipping).
        ema_power / ema_max_decay: EMA schedule (see the module docstring).
        seed: seeds python, numpy, torch, batch sampling, noise and point subsampling. The
            policy's initial weights are drawn when it is built, before the trainer exists: call
            :func:`seed_everything` with the same seed before building it (``equibot train`` does),
            and the same seed gives bit-identical checkpoints on the same machine.
        log_every / save_every: steps between metric lines / checkpoints (the last step always saves).
        state_every: steps between saved training states, for resuming (None: with every
            checkpoint). Smaller than ``save_every`` on long runs that may be killed: a training
            state is cheap to write and does not count as a checkpoint for evaluation.
        keep_checkpoints: how many EMA checkpoints to keep (the evaluation protocol uses the last 5).
        mixed_precision: "no" or "bf16": the loss's forward under ``torch.autocast`` in bfloat16 (the
            backward follows it; weights, optimiser and EMA stay float32, and ``compute_loss`` keeps
            the policy's encoder out of autocast, as inference does). Fast only where the hardware has bfloat16
            arithmetic (CPUs with avx512_bf16 or AMX, recent GPUs); ``docs/training.md`` has the
            measured speed and equivariance error.
        compile: compile the policy's networks with torch.compile before training (see
            ``DiffusionPolicyBase.compile_networks``: faster steps for long runs, minutes of
            compilation first; needs a C++ compiler on CPU).
        wandb_project: log to this wandb project as well (None: off).
    """

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    grad_clip_norm: float | None = 1.0
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    seed: int = 0
    log_every: int = 10
    save_every: int = 500
    state_every: int | None = None
    keep_checkpoints: int = 5
    mixed_precision: str = "no"
    compile: bool = False
    wandb_project: str | None = None

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)} (equibot train --{name.replace('_', '-')})")
        if not self.lr > 0 or not math.isfinite(self.lr):
            raise ValueError(f"lr must be a positive learning rate, got {self.lr} (equibot train --lr)")
        if self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError(f"weight_decay and warmup_steps must be >= 0, got {self.weight_decay} and {self.warmup_steps}")
        for name in ("log_every", "save_every", "state_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be a positive number of steps, got {value}")
        if self.mixed_precision not in ("no", "bf16"):
            raise ValueError(f"mixed_precision must be 'no' or 'bf16', got {self.mixed_precision!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class EMA:
    """Exponential moving average of a model's parameters (buffers are copied)."""

    def __init__(self, model: torch.nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.power, self.max_decay = power, max_decay
        self.params = [p.detach().clone() for p in model.parameters()]
        self.num_updates = 0

    def decay(self) -> float:
        step = max(0, self.num_updates - 2)
        if step == 0:
            return 0.0
        return min(self.max_decay, max(0.0, 1 - (1 + step) ** -self.power))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.num_updates += 1
        weight = 1.0 - self.decay()
        torch._foreach_lerp_(self.params, [p.detach() for p in model.parameters()], weight)

    @torch.no_grad()
    def copy_to(self, model: torch.nn.Module) -> None:
        for e, p in zip(self.params, model.parameters()):
            p.copy_(e)


def _adamw(params, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with the fused kernel where this torch build has one (much faster on CPU)."""
    params = list(params)
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's global random generators (call it before building a policy)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _sample_seed(seed: int, step: int, position: int) -> int:
    return int(np.random.SeedSequence([seed, step, position]).generate_state(1, np.uint64)[0])


def _update_pointer(directory: Path, name: str) -> None:
    atomic_write_bytes(directory / "latest", name.encode())


def _read_pointer(directory: Path) -> Path | None:
    ptr = directory / "latest"
    if not ptr.is_file():
        return None
    target = directory / ptr.read_text().strip()
    return target if target.is_dir() else None


def _atomic_dir(final: Path, write) -> None:
    """Write a directory under a temporary name with ``write(tmp)``, then rename it into place."""
    tmp = final.with_name(f".tmp-{final.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    write(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)


class _StopRequests:
    """While active (main thread only): SIGINT / SIGTERM set ``signal`` instead of killing the process,
    so the training loop can finish its step and save; a second SIGINT raises KeyboardInterrupt."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signum

    def __enter__(self) -> "_StopRequests":
        if self.enabled:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class Trainer:
    """Train a policy on a :class:`~equibot.data.windows.WindowDataset`.

    Args:
        policy: an :class:`EquiBotPolicy` or :class:`DiffusionPolicy` (normalisation statistics are
            fitted on the whole training set unless ``fit_normalization=False``).
        dataset: the training windows; its horizons must match the policy config.
        config: :class:`TrainConfig`.
        run_dir: where metrics and checkpoints go.
        resume: continue from ``run_dir/training_state/latest`` if it exists (from step 0 if not),
            dropping metric lines of steps after it. Refusing to mix runs in one directory is the
            caller's job (:mod:`equibot.rundir`; ``equibot train`` does it).
    """

    def __init__(self, policy: DiffusionPolicyBase, dataset, config: TrainConfig, run_dir: str | os.PathLike,
                 resume: bool = False, fit_normalization: bool = True, progress: bool = True):
        from accelerate import Accelerator, DistributedDataParallelKwargs

        self.config, self.dataset, self.run_dir = config, dataset, Path(run_dir)
        pc = policy.config
        if dataset.obs_horizon != pc.obs_horizon or dataset.pred_horizon != pc.pred_horizon:
            raise ValueError(
                f"dataset windows are Ho={dataset.obs_horizon}, Hp={dataset.pred_horizon} but the policy needs "
                f"Ho={pc.obs_horizon}, Hp={pc.pred_horizon}; build the WindowDataset with the policy's horizons"
            )
        if dataset.state_layout != pc.state_layout or dataset.action_layout != pc.action_layout:
            raise ValueError(
                f"dataset layouts {dataset.state_layout} / {dataset.action_layout} differ from the policy's "
                f"{pc.state_layout} / {pc.action_layout}"
            )
        # EquiBot keeps reference parameters that take no part in the forward pass (see
        # nn.sim3_encoder); DDP must be told, or it waits for their gradients.
        ddp = DistributedDataParallelKwargs(find_unused_parameters=True)
        # Autocast is the trainer's own (see _optimize), not accelerate's mixed_precision: accelerate
        # keeps that setting in process-wide state, so a second trainer in the same process with
        # another precision would be refused.
        self.accelerator = Accelerator(kwargs_handlers=[ddp], cpu=not torch.cuda.is_available())
        if config.mixed_precision == "bf16" and self.accelerator.device.type == "cpu":
            from .runtime import cpu_has_native_bf16

            if cpu_has_native_bf16() is False:
                warnings.warn(
                    "mixed_precision='bf16' on a CPU without bfloat16 arithmetic (no avx512_bf16 or amx_bf16 flag): "
                    "PyTorch emulates it, and a step takes several times longer than in float32; train with "
                    "--mixed-precision no here", stacklevel=2)
        self.is_main = self.accelerator.is_main_process
        self.world, self.rank = self.accelerator.num_processes, self.accelerator.process_index
        if config.batch_size % self.world:
            raise ValueError(f"batch_size={config.batch_size} must be divisible by the number of processes ({self.world})")
        seed_everything(config.seed)
        if fit_normalization:
            frames = dataset.all_frames()
            policy.set_normalization_from_data(frames["pc"], frames["state"], frames["action"])
        self.policy = policy.to(self.accelerator.device)
        self.optimizer = _adamw(self.policy.parameters(), config.lr, config.weight_decay)
        from diffusers.optimization import get_scheduler

        self.lr_scheduler = get_scheduler("cosine", self.optimizer, num_warmup_steps=config.warmup_steps,
                                          num_training_steps=config.steps)
        self.ema = EMA(self.policy, config.ema_power, config.ema_max_decay)
        if config.compile:
            self.policy.compile_networks()
        self.noise_generator = torch.Generator().manual_seed(config.seed)
        self.step = 0
        if resume:
            self._load_training_state()
            if self.is_main:
                self._drop_metrics_after(self.step)
        self.model = self.accelerator.prepare_model(self.policy)
        self.progress = progress and self.is_main
        self._wandb = None

    def _drop_metrics_after(self, step: int) -> None:
        """Keep only the metric lines of steps up to ``step``: a run killed after its last saved
        state logged steps that the resumed run trains (and logs) again."""
        path = self.run_dir / "metrics.jsonl"
        if not path.is_file():
            return
        lines = path.read_text().splitlines(keepends=True)
        kept = []
        for line in lines:
            try:
                if int(json.loads(line)["step"]) <= step:
                    kept.append(line)
            except (ValueError, KeyError, TypeError):
                pass  # a torn last line
        if len(kept) != len(lines):
            atomic_write_bytes(path, "".join(kept).encode())

    # ------------------------------------------------------------------ data
    def _global_batch(self, step: int) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        """This process's share of the global batch of ``step``, with its diffusion noise and timesteps."""
        cfg, n = self.config, len(self.dataset)
        idx = np.random.default_rng([cfg.seed, step]).choice(n, size=cfg.batch_size, replace=n < cfg.batch_size)
        share = cfg.batch_size // self.world
        lo, hi = self.rank * share, (self.rank + 1) * share
        samples = []
        for pos in range(lo, hi):
            self.dataset.reseed(_sample_seed(cfg.seed, step, pos))
            samples.append(self.dataset[int(idx[pos])])
        batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
        pcfg = self.policy.config
        shape = (cfg.batch_size, pcfg.pred_horizon, pcfg.action_layout.size)
        noise = torch.randn(shape, generator=self.noise_generator, dtype=torch.float32)
        t = torch.randint(0, pcfg.num_train_timesteps, (cfg.batch_size,), generator=self.noise_generator)
        dev = self.accelerator.device
        return {k: v.to(dev) for k, v in batch.items()}, noise[lo:hi].to(dev), t[lo:hi].to(dev)

    # ------------------------------------------------------------------ loop
    def train(self, stop_after: int | None = None) -> dict[str, Any]:
        """Run until ``config.steps`` (or for at most ``stop_after`` more steps, saving at the stop,
        so that a time-limited session can continue later with ``resume=True``).

        Returns ``{"step", "losses" (this call's), "last" (the last metrics line), "stopped_by"}``;
        ``stopped_by`` is the signal's name ("SIGINT", "SIGTERM") when a stop was requested, after
        which the training state of the last finished step is saved; otherwise None."""
        cfg = self.config
        stop_at = cfg.steps if stop_after is None else min(cfg.steps, self.step + stop_after)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.is_main:
            atomic_write_bytes(self.run_dir / "train_config.json", json.dumps(cfg.to_dict(), indent=2).encode())
            if cfg.wandb_project:
                import wandb

                self._wandb = wandb.init(project=cfg.wandb_project, config=cfg.to_dict(), dir=str(self.run_dir))
        metrics_path = self.run_dir / "metrics.jsonl"
        bar = tqdm(total=cfg.steps, initial=self.step, desc="train", disable=not self.progress, dynamic_ncols=True)
        losses: list[float] = []
        last = {"loss": math.nan}
        t_last, steps_since = time.perf_counter(), 0
        stopped_by = None
        self.model.train()
        # Only a single-process run turns SIGINT / SIGTERM into a clean stop: several processes
        # would first have to agree on the step to stop at.
        with _StopRequests(enabled=self.world == 1) as stop:
            while self.step < stop_at:
                step = self.step + 1
                loss_value, grad_norm = self._optimize(step)
                self.step = step
                losses.append(loss_value)
                steps_since += 1
                if step % cfg.log_every == 0 or step == cfg.steps:
                    now = time.perf_counter()
                    sps = steps_since / max(now - t_last, 1e-9)
                    t_last, steps_since = now, 0
                    last = {"step": step, "loss": loss_value, "lr": self.lr_scheduler.get_last_lr()[0],
                            "grad_norm": grad_norm, "ema_decay": self.ema.decay(), "steps_per_s": sps, "time": time.time()}
                    if self.is_main:
                        with open(metrics_path, "a") as f:
                            f.write(json.dumps(last) + "\n")
                        if self._wandb is not None:
                            self._wandb.log(last, step=step)
                bar.set_postfix(loss=f"{loss_value:.4f}", refresh=False)
                bar.update(1)
                state_saved = True
                if step % cfg.save_every == 0 or step == stop_at:
                    self.save(step)
                elif step % (cfg.state_every or cfg.save_every) == 0:
                    self.save_training_state(step)
                else:
                    state_saved = False
                if stop.signal is not None and step < stop_at:
                    stopped_by = signal.Signals(stop.signal).name
                    if not state_saved:
                        self.save_training_state(step)
                    break
        bar.close()
        if self._wandb is not None:
            self._wandb.finish()
        return {"step": self.step, "losses": losses, "last": last, "stopped_by": stopped_by}

    def _optimize(self, step: int) -> tuple[float, float | None]:
        """One optimisation step on the global batch of ``step``: (mean loss, gradient norm or None)."""
        cfg = self.config
        batch, noise, timesteps = self._global_batch(step)
        with torch.autocast(self.accelerator.device.type, dtype=torch.bfloat16, enabled=cfg.mixed_precision == "bf16"):
            loss = self.model(batch, noise=noise, timesteps=timesteps)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"loss became {loss.item()} at step {step}; lower the learning rate, check the data for outliers, "
                "or resume from the last checkpoint"
            )
        self.accelerator.backward(loss)
        grad_norm = None
        if cfg.grad_clip_norm is not None:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip_norm))
        self.optimizer.step()
        self.lr_scheduler.step()
        self.ema.update(self.policy)
        # Free the gradients now rather than after the next forward pass: they would otherwise
        # sit beside its activations (about 0.1 GiB less peak memory at the reference size).
        self.optimizer.zero_grad(set_to_none=True)
        return float(self.accelerator.reduce(loss.detach(), reduction="mean")), grad_norm

    # ------------------------------------------------------------------ checkpoints
    def ema_policy(self) -> DiffusionPolicyBase:
        """A copy of the policy carrying the EMA weights (what inference uses)."""
        import copy

        ema_policy = copy.deepcopy(self.policy)
        self.ema.copy_to(ema_policy)
        return ema_policy.eval()

    def save(self, step: int) -> None:
        self.accelerator.wait_for_everyone()
        if not self.is_main:
            return
        name = f"step_{step:07d}"
        ckpt_root = self.run_dir / "checkpoints"
        ckpt_root.mkdir(parents=True, exist_ok=True)
        ema_policy = self.ema_policy()
        _atomic_dir(ckpt_root / name, ema_policy.save_pretrained)
        _update_pointer(ckpt_root, name)
        # Retention: keep the newest EMA checkpoints.
        for old in sorted(p for p in ckpt_root.glob("step_*") if p.is_dir())[: -self.config.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
        self.save_training_state(step, synced=True)

    def save_training_state(self, step: int, synced: bool = False) -> None:
        """Write what ``resume=True`` needs (not an evaluation checkpoint); keeps only the newest."""
        if not synced:
            self.accelerator.wait_for_everyone()
        if not self.is_main:
            return
        name = f"step_{step:07d}"
        state_root = self.run_dir / "training_state"
        state_root.mkdir(parents=True, exist_ok=True)
        _atomic_dir(state_root / name, self._write_training_state)
        _update_pointer(state_root, name)
        for old in sorted(p for p in state_root.glob("step_*") if p.is_dir() and p.name != name):
            shutil.rmtree(old, ignore_errors=True)

    def _write_training_state(self, directory: Path) -> None:
        self.policy.save_pretrained(directory / "policy")
        atomic_save_safetensors({f"p{i}": t for i, t in enumerate(self.ema.params)}, directory / "ema.safetensors")
        opt = self.optimizer.state_dict()
        tensors, groups = {}, opt["param_groups"]
        for pid, st in opt["state"].items():
            for key, value in st.items():
                tensors[f"{pid}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
        tensors["rng.torch"] = torch.get_rng_state()
        tensors["rng.noise"] = self.noise_generator.get_state()
        atomic_save_safetensors(tensors, directory / "optimizer_and_rng.safetensors")
        np_state = np.random.get_state()
        py_state = random.getstate()
        meta = {
            "step": self.step,
            "ema_updates": self.ema.num_updates,
            "param_groups": groups,
            "lr_scheduler": self.lr_scheduler.state_dict(),
            "rng_numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "rng_python": [py_state[0], list(py_state[1]), py_state[2]],
            "train_config": self.config.to_dict(),
        }
        atomic_write_bytes(directory / "trainer.json", json.dumps(meta).encode())

    def _load_training_state(self) -> None:
        directory = _read_pointer(self.run_dir / "training_state")
        if directory is None:
            return
        saved = load_policy(directory / "policy")
        self.policy.set_normalization(saved.normalization_dict())
        self.policy.load_weights(saved.state_dict(), source=str(directory / "policy"))
        ema = load_safetensors(directory / "ema.safetensors", "EMA weights")
        self.ema.params = [ema[f"p{i}"].to(p) for i, p in enumerate(self.policy.parameters())]
        tensors = load_safetensors(directory / "optimizer_and_rng.safetensors", "optimizer state")
        meta = json.loads((directory / "trainer.json").read_text())
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("rng."):
                continue
            pid, name = key.split(".", 1)
            state.setdefault(int(pid), {})[name] = value
        self.optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
        self.lr_scheduler.load_state_dict(meta["lr_scheduler"])
        torch.set_rng_state(tensors["rng.torch"])
        self.noise_generator.set_state(tensors["rng.noise"])
        n = meta["rng_numpy"]
        np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
        p = meta["rng_python"]
        random.setstate((p[0], tuple(p[1]), p[2]))
        self.step, self.ema.num_updates = int(meta["step"]), int(meta["ema_updates"])


__all__ = ["TrainConfig", "Trainer", "EMA", "seed_everything"]
