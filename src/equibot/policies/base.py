"""What every diffusion policy shares: input checks, the loss, sampling, the receding-horizon
queue, normalisation statistics and the self-describing checkpoint.

Observation and batch conventions (world units, float tensors):

* ``obs = {"pc": [B, Ho, N, 3], "state": [B, Ho, S]}`` — Ho frames, oldest first;
* ``batch = obs | {"action": [B, Hp, A]}`` for training;
* ``predict_action_chunk(obs) -> [B, Hp, A]``.

A subclass provides the method-specific parts: ``_encode`` (observation -> conditioning context),
``to_canonical`` / ``from_canonical`` (world actions <-> the frame the diffusion runs in) and
``_predict_noise``. Checkpoints are a directory with ``config.json`` (policy type, config with
layouts, normalisation statistics) and ``model.safetensors`` (weights): no pickle anywhere.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from ..deploy.controller import ChunkController, Frame
from ..diffusion import add_noise, make_scheduler, sample_chunk
from ..io import CheckpointError, atomic_save_safetensors, atomic_write_bytes, describe_weight_mismatch, load_safetensors
from .config import PolicyConfig
from .inference import BACKENDS, EagerBackend, cast_floats, make_backend

CHECKPOINT_FORMAT = "equibot-policy"
CHECKPOINT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


class DiffusionPolicyBase(nn.Module):
    """Base class of :class:`EquiBotPolicy` and :class:`DiffusionPolicy`."""

    policy_type: ClassVar[str] = ""
    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig

    def __init__(self, config: PolicyConfig):
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}")
        config.validate()
        self.config = config
        self.noise_scheduler = make_scheduler(config.noise_scheduler, config.num_train_timesteps, config.beta_schedule)
        self._controller = ChunkController(config.obs_horizon, config.pred_horizon, config.action_horizon, control_period=1.0)
        self._control_step = 0  # select_action calls since reset(), the controller's clock
        self._inference_backend = EagerBackend()

    # ------------------------------------------------------------------ method-specific parts
    def _encode(self, pc: torch.Tensor, state: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def to_canonical(self, action: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def from_canonical(self, x: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def _predict_noise(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    # Precompute FiLM for all denoising steps only up to this many (steps x batch) rows, so that a
    # large batch with DDPM-100 does not hold hundreds of MB of FiLM outputs at once.
    MAX_PRECOMPUTED_FILM_ROWS = 4096

    def _prepare_sampling(self, ctx: dict[str, Any], timesteps: torch.Tensor) -> dict[str, Any]:
        """Run once per chunk before the denoising loop: the FiLM conditioning of every step.

        The timesteps are known in advance and FiLM depends only on them and the observation, so
        one batched pass reads the FiLM weights once instead of once per step (at batch 1 each
        step's small products would otherwise run at a fraction of the memory bandwidth).
        """
        films = self._precompute_film(timesteps, ctx)
        return ctx if films is None else {**ctx, "film": {int(t): f for t, f in zip(timesteps, films)}}

    def _precompute_film(self, timesteps: torch.Tensor, ctx: dict[str, Any]) -> list | None:
        """Per timestep, the network's FiLM parameters for ``ctx`` (None: compute them in each step)."""
        return None

    @staticmethod
    def _film_of(ctx: dict[str, Any], t: torch.Tensor) -> Any:
        """The precomputed FiLM parameters of timestep ``t`` (a 0-d tensor), or None."""
        return ctx["film"].get(int(t)) if "film" in ctx and t.dim() == 0 else None

    def normalization_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def set_normalization(self, stats: dict[str, Any]) -> None:
        raise NotImplementedError

    def set_normalization_from_data(self, pc: np.ndarray, state: np.ndarray, action: np.ndarray) -> None:
        """Fit normalisation statistics on the whole training set: pc [T, N, 3], state [T, S], action [T, A]."""
        raise NotImplementedError

    def _check_cloud(self, pc: torch.Tensor) -> None:
        """Method-specific checks of a cloud [B, Ho, N, 3] (e.g. enough points for kNN)."""

    # ------------------------------------------------------------------ input checks
    def _check_inputs(self, data: dict[str, torch.Tensor], need_action: bool) -> None:
        cfg = self.config
        keys = ("pc", "state", "action") if need_action else ("pc", "state")
        for key in keys:
            if key not in data:
                raise KeyError(f"{'batch' if need_action else 'observation'} is missing {key!r}; it needs keys {list(keys)}")
            if not torch.is_tensor(data[key]):
                raise TypeError(f"{key!r} must be a torch tensor, got {type(data[key]).__name__}")
        pc, state = data["pc"], data["state"]
        if pc.dim() != 4 or pc.shape[-1] != 3:
            raise ValueError(f"pc must have shape [B, Ho, N, 3], got {tuple(pc.shape)}")
        if pc.shape[1] != cfg.obs_horizon:
            raise ValueError(f"pc has {pc.shape[1]} observation frames but the policy was configured with obs_horizon={cfg.obs_horizon}")
        if pc.shape[2] == 0:
            raise ValueError("point cloud is empty (N = 0): the camera saw no object points; check the segmentation or crop")
        if state.dim() != 3 or state.shape[:2] != pc.shape[:2]:
            raise ValueError(f"state must have shape [B, Ho, S] = [{pc.shape[0]}, {pc.shape[1]}, S], got {tuple(state.shape)}")
        cfg.state_layout.check(state, "state")
        if need_action:
            action = data["action"]
            if action.dim() != 3 or action.shape[0] != pc.shape[0] or action.shape[1] != cfg.pred_horizon:
                raise ValueError(f"action must have shape [B, Hp={cfg.pred_horizon}, A], got {tuple(action.shape)}")
            cfg.action_layout.check(action, "action")
        for key in keys:
            if not torch.isfinite(data[key]).all():
                raise ValueError(f"{key!r} contains NaN or inf values; check the sensor data / dataset before calling the policy")
        radius = (pc - pc.mean(dim=2, keepdim=True)).norm(dim=-1).amax(dim=-1)  # [B, Ho]
        if bool((radius <= 0).any()):
            raise ValueError(
                "point cloud is degenerate: all points of a frame are identical, so its scale is 0; "
                "the policy needs at least two distinct points per frame"
            )
        self._check_cloud(pc)

    def _cast(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        p = next(self.encoder.parameters())
        return {k: (v.to(device=p.device, dtype=p.dtype) if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in data.items()}

    # ------------------------------------------------------------------ training
    def compute_loss(
        self,
        batch: dict[str, torch.Tensor],
        noise: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """ε-prediction MSE on a batch (world units). ``noise`` [B, Hp, A] and ``timesteps`` [B]
        may be given (the trainer draws them for the global batch so data-parallel runs match)."""
        eps, noise = self.training_prediction(batch, noise, timesteps, generator)
        return torch.mean((eps - noise) ** 2)

    def training_prediction(
        self,
        batch: dict[str, torch.Tensor],
        noise: torch.Tensor | None = None,
        timesteps: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The forward of :meth:`compute_loss` up to its loss: ``(predicted noise, target noise)``,
        both [B, Hp, A] in the canonical frame (arguments as there).

        Under autocast the encoder still runs in the policy's own precision (as in
        :meth:`predict_action_chunk`); only the noise-prediction network follows autocast."""
        self._check_inputs(batch, need_action=True)
        batch = self._cast(batch)
        with torch.autocast(batch["pc"].device.type, enabled=False):
            # the encoder in full precision under autocast too, as at inference: mixed precision
            # (TrainConfig.mixed_precision) reaches only the noise-prediction network
            ctx = self._encode(batch["pc"], batch["state"])
            x0 = self.to_canonical(batch["action"], ctx)
        if noise is None:
            noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
        if timesteps is None:
            timesteps = torch.randint(0, self.config.num_train_timesteps, (x0.shape[0],), generator=generator, device=x0.device)
        noise = noise.to(x0)
        x_t = add_noise(self.noise_scheduler, x0, noise, timesteps)
        return self._predict_noise(x_t, timesteps, ctx), noise

    def forward(self, batch: dict[str, torch.Tensor], noise: torch.Tensor | None = None,
                timesteps: torch.Tensor | None = None) -> torch.Tensor:
        """The training loss (so that data-parallel wrappers, which hook ``forward``, see it)."""
        return self.compute_loss(batch, noise=noise, timesteps=timesteps)

    # ------------------------------------------------------------------ inference
    def clip_limit(self) -> float:
        """The limit that ``clip_sample`` clips the predicted clean sample to (the config's
        ``clip_sample_range``; a policy may derive it from its training data)."""
        return float(self.config.clip_sample_range)

    @torch.no_grad()
    def predict_action_chunk(
        self,
        obs: dict[str, torch.Tensor],
        initial_noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        step_noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Sample an action chunk [B, Hp, A] in world units.

        ``initial_noise`` [B, Hp, A] is x_T in the action layout's canonical frame; ``step_noise``
        [K, B, Hp, A] fixes DDPM's per-step noise (K inference steps). Both default to draws from
        ``generator``. The encoder runs once per chunk.
        """
        self._check_inputs(obs, need_action=False)
        p = next(self.encoder.parameters())  # the encoder's and the sampler's dtype
        if p.dtype not in (torch.float32, torch.float64):
            raise ValueError(
                f"this policy's encoder is in {p.dtype}; sampling needs the encoder and the sampler in float32 or "
                "float64 (in bfloat16 the schedule's 1 - alpha_bar rounds to 0 and the encoder loses its precision). "
                "Keep the policy in float32 and call policy.optimize_for_inference('bf16') to run the "
                "noise-prediction network in bfloat16."
            )
        obs = self._cast(obs)
        with torch.autocast(obs["pc"].device.type, enabled=False):
            # the encoder in its own (full) precision even under autocast: see equibot.policies.inference
            ctx = self._encode(obs["pc"], obs["state"])
        b = obs["pc"].shape[0]
        shape = (b, self.config.pred_horizon, self.config.action_layout.size)
        if initial_noise is None:
            initial_noise = torch.randn(shape, generator=generator, dtype=p.dtype, device=p.device)
        elif tuple(initial_noise.shape) != shape:
            raise ValueError(f"initial_noise must have shape {list(shape)}, got {list(initial_noise.shape)}")
        backend = self._inference_backend
        net_dtype = backend.dtype(self)
        self.noise_scheduler.set_timesteps(self.config.num_inference_steps)
        net_ctx = backend.prepare(self, cast_floats(ctx, net_dtype), self.noise_scheduler.timesteps)

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            # the network's dtype at its boundary only; the schedule's arithmetic stays in x's
            return backend.step(self, x.to(net_dtype), t, net_ctx).to(x.dtype)

        x0 = sample_chunk(
            denoise,
            self.noise_scheduler,
            self.config.num_inference_steps,
            initial_noise.to(p),
            self.config.action_layout,
            self.config.clip_sample,
            self.clip_limit(),
            step_noise=None if step_noise is None else step_noise.to(p),
            generator=generator,
        )
        return self.from_canonical(x0, ctx)

    def reset(self) -> None:
        """Forget the observation history and the queued actions (call at the start of an episode)."""
        self._controller.reset()
        self._control_step = 0

    @torch.no_grad()
    def select_action(self, obs: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Receding-horizon control: ``obs = {"pc": [B, N, 3], "state": [B, S]}`` (the latest frame)
        -> the next action [B, A]. A new chunk is predicted when the queue of Ha actions runs out;
        the history is padded with copies of the first frame at the start of an episode. One call
        is one control period and prediction takes no time (the synchronous case of
        :class:`equibot.deploy.ChunkController`, which this delegates to)."""
        ctl = self._controller
        ctl.observe(Frame(time=float(self._control_step), pc=obs["pc"], state=obs["state"]))
        if ctl.needs_chunk():
            window = ctl.window(axis=1)
            chunk = self.predict_action_chunk({"pc": window["pc"], "state": window["state"]}, generator=generator)
            ctl.accept_chunk(chunk.transpose(0, 1), observed_at=ctl.observed_at, ready_at=ctl.observed_at)
        self._control_step += 1
        return ctl.next_action()

    # ------------------------------------------------------------------ speed
    def compile_networks(self, **compile_kwargs: Any) -> "DiffusionPolicyBase":
        """Compile the encoder and the noise-prediction network with ``torch.compile``, in place.

        Parameter names, checkpoints and results are unchanged (up to floating-point rounding);
        what changes is speed and memory: the compiler fuses the elementwise work between matrix
        products (in the VN layers, most of the time on CPU) and chooses what to keep for backward.
        The first calls compile (minutes on CPU for the reference configuration, cached on disk
        afterwards) and each new input shape compiles again, so it pays off for training runs and
        long-lived inference servers, not for one-off predictions. It needs a C++ compiler on CPU.
        ``compile_kwargs`` go to ``torch.compile`` (e.g. ``mode``, ``dynamic``). A deep copy (the
        trainer's EMA policy) is not compiled. Returns ``self``.
        """
        for net in (self.encoder, self.noise_pred_net):
            net.compile(**compile_kwargs)
        return self

    def optimize_for_inference(self, backend: str) -> "DiffusionPolicyBase":
        """Run the noise-prediction network of :meth:`predict_action_chunk` on ``backend``, in place.

        ``backend`` is one of ``BACKENDS`` (see :mod:`equibot.policies.inference`): ``"eager"``
        (PyTorch, the default), ``"bf16"`` (the network's weights and products in bfloat16),
        ``"compile"`` (``torch.compile`` with frozen weights) or ``"onnxruntime"`` (the FiLM pass
        and the denoising step exported to ONNX and run by ONNX Runtime). The encoder and the
        sampler stay in the policy's dtype (float32 or wider) whatever the back-end, and the chunk
        stays what the eager policy computes up to the back-end's rounding (``tests/test_inference
        _backends.py`` bounds it at 1e-2 relative, rotation equivariance included). Training
        (``compute_loss``) is not affected, except by ``"bf16"``, which casts the network's
        weights: optimise a copy for inference. A policy is optimised once; choosing another
        back-end afterwards raises. Returns ``self``.
        """
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        current = self._inference_backend.name
        if current == backend:
            return self
        if current != "eager":
            raise RuntimeError(f"this policy already runs on the {current!r} back-end; optimise a fresh copy for {backend!r}")
        if next(self.encoder.parameters()).dtype not in (torch.float32, torch.float64):
            raise ValueError("optimize_for_inference needs a float32 or float64 policy (the encoder and sampler run in it)")
        impl = make_backend(backend)
        impl.install(self)
        self._inference_backend = impl
        return self

    @property
    def inference_backend(self) -> str:
        """The name of the back-end :meth:`predict_action_chunk` runs the network on."""
        return self._inference_backend.name

    # ------------------------------------------------------------------ checkpoints
    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into ``directory`` (each atomically)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        atomic_save_safetensors(self.state_dict(), directory / WEIGHTS_NAME)  # config.json names the format
        meta = {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "policy_type": self.policy_type,
            "config": self.config.to_dict(),
            "normalization": self.normalization_dict(),
        }
        atomic_write_bytes(directory / CONFIG_NAME, json.dumps(meta, indent=2).encode())
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu",
                        **config_overrides: Any) -> "DiffusionPolicyBase":
        """Load a policy saved by :meth:`save_pretrained` (CPU by default; no CUDA needed).

        ``config_overrides`` replace saved config fields before the policy is built, for the
        sampling settings (``noise_scheduler``, ``num_inference_steps``, ``clip_sample``, ...),
        e.g. ``from_pretrained(d, noise_scheduler="ddpm", num_inference_steps=100)``. A field that
        changes the architecture makes the weights not fit and gets that error.
        """
        meta = read_checkpoint_config(directory)
        if cls.policy_type and meta["policy_type"] != cls.policy_type:
            raise CheckpointError(
                f"{directory} holds a {meta['policy_type']!r} policy, not {cls.policy_type!r}; "
                "load it with equibot.policies.load_policy() or the matching class"
            )
        policy_cls = cls if cls.policy_type else POLICY_TYPES[meta["policy_type"]]
        try:
            config = policy_cls.config_class.from_dict(meta["config"])
        except (TypeError, ValueError, KeyError) as e:
            raise CheckpointError(f"{directory}/{CONFIG_NAME} holds an invalid config: {e}") from e
        if config_overrides:
            try:
                config = config.replace(**config_overrides)
            except TypeError as e:
                raise ValueError(f"cannot override the config of {directory}: {e}") from e
        policy = policy_cls(config)
        policy.set_normalization(meta["normalization"])
        state = load_safetensors(Path(directory) / WEIGHTS_NAME)
        policy.load_weights(state, source=str(directory))
        return policy.to(map_location)

    def load_weights(self, state: dict[str, torch.Tensor], source: str = "state dict") -> None:
        """Load weights, with a clear error naming missing, unexpected or mis-shaped tensors."""
        problem = describe_weight_mismatch(self.state_dict(), state)
        if problem:
            raise CheckpointError(f"weights in {source} do not match this policy's architecture: {problem}")
        self.load_state_dict(state)


POLICY_TYPES: dict[str, type[DiffusionPolicyBase]] = {}


def register_policy(cls: type[DiffusionPolicyBase]) -> type[DiffusionPolicyBase]:
    POLICY_TYPES[cls.policy_type] = cls
    return cls


def read_checkpoint_config(directory: str | os.PathLike) -> dict[str, Any]:
    directory = Path(directory)
    path = directory / CONFIG_NAME
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint directory {directory} does not exist")
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: a checkpoint directory needs {CONFIG_NAME} next to {WEIGHTS_NAME}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} is truncated or corrupt (not valid JSON: {e})") from e
    if meta.get("format") != CHECKPOINT_FORMAT or "policy_type" not in meta:
        raise CheckpointError(f"{path} is not an equibot policy config (no format/policy_type entries)")
    if meta["policy_type"] not in POLICY_TYPES:
        raise CheckpointError(f"{path} names an unknown policy type {meta['policy_type']!r}; known: {sorted(POLICY_TYPES)}")
    return meta


def load_policy(directory: str | os.PathLike, map_location: str | torch.device = "cpu", **config_overrides: Any) -> DiffusionPolicyBase:
    """Load any saved policy; the type is read from its ``config.json`` (overrides: see
    :meth:`DiffusionPolicyBase.from_pretrained`)."""
    return DiffusionPolicyBase.from_pretrained(directory, map_location, **config_overrides)
