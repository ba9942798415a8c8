"""Typed, self-describing policy configurations with named presets.

A config is a dataclass that round-trips through JSON (layouts included), so a checkpoint's
``config.json`` alone rebuilds the policy. Presets are plain configuration::

    EquiBotConfig.preset("reference")                       # the paper's mobile bimanual setting
    EquiBotConfig.preset("cpu", state_layout=..., action_layout=..., num_points=16)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from ..diffusion import CLIP_MODES, SCHEDULERS
from ..geometry import Layout
from ..layouts import eef_state_layout, eef_velocity_action_layout


def _reference_state() -> Layout:
    return eef_state_layout(2)


def _reference_action() -> Layout:
    return eef_velocity_action_layout(2)


@dataclass
class PolicyConfig:
    """Settings shared by every diffusion policy.

    Attributes:
        state_layout / action_layout: the geometric layouts of the state [S] and action [A] vectors.
        obs_horizon (Ho), pred_horizon (Hp), action_horizon (Ha): observe Ho frames, predict Hp
            actions, execute the first Ha of them (receding horizon).
        num_points: points per cloud that datasets subsample to.
        encoder_hidden_dim / encoder_layers: point-cloud encoder width and depth.
        down_dims / kernel_size: U-Net level widths and temporal kernel.
        diffusion_step_embed_dim: size of the timestep embedding (None: the conditioning size).
        noise_scheduler: ``"ddpm"`` or ``"ddim"``; num_inference_steps: denoising steps at inference
            (DDPM-100 is the paper's simulation setting, DDIM-8 its real-robot one).
        clip_sample: how the predicted clean sample x̂₀ is clipped at each denoising step, with
            either scheduler: ``"none"``; ``"per_coordinate"`` (every coordinate to ±limit, as
            diffusers' ``clip_sample=True`` and the reference implementation; breaks rotation
            equivariance); ``"per_vector_norm"`` (each 3-vector shrunk to norm <= limit, scalars
            clamped; rotation-equivariant). DDPM steps from the clipped x̂₀; DDIM combines the
            clipped x̂₀ with the network's own ε (diffusers' default); see
            :mod:`equibot.diffusion`. clip_sample_range: the limit.
    """

    state_layout: Layout = field(default_factory=_reference_state)
    action_layout: Layout = field(default_factory=_reference_action)
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    num_points: int = 1024
    encoder_hidden_dim: int = 32
    encoder_layers: int = 4
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 3
    diffusion_step_embed_dim: int | None = None
    cond_predict_scale: bool = True
    noise_scheduler: str = "ddpm"
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 100
    clip_sample: str = "per_vector_norm"
    clip_sample_range: float = 1.0

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}
    # Fields added after configs were written without them, with the value such a config means.
    # ``to_dict`` leaves a field out while it holds that value and ``from_dict`` fills it back in,
    # so checkpoints and run records written before the field existed read, and compare, the same.
    LEGACY: ClassVar[dict[str, Any]] = {}

    def __post_init__(self) -> None:
        if isinstance(self.state_layout, (list, tuple)):
            self.state_layout = Layout(self.state_layout)
        if isinstance(self.action_layout, (list, tuple)):
            self.action_layout = Layout(self.action_layout)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.validate()

    def validate(self) -> None:
        if self.noise_scheduler not in SCHEDULERS:
            raise ValueError(f"noise_scheduler must be one of {SCHEDULERS}, got {self.noise_scheduler!r}")
        if self.clip_sample not in CLIP_MODES:
            raise ValueError(f"clip_sample must be one of {CLIP_MODES}, got {self.clip_sample!r}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps={self.num_inference_steps} must lie in [1, num_train_timesteps={self.num_train_timesteps}]"
            )
        if not 1 <= self.action_horizon <= self.pred_horizon:
            raise ValueError(f"action_horizon={self.action_horizon} must lie in [1, pred_horizon={self.pred_horizon}]")
        if self.obs_horizon < 1:
            raise ValueError("obs_horizon must be at least 1")
        factor = 2 ** (len(self.down_dims) - 1)
        if self.pred_horizon % factor:
            raise ValueError(
                f"pred_horizon={self.pred_horizon} must be divisible by {factor}: the U-Net halves the time axis "
                f"{len(self.down_dims) - 1} times (down_dims={list(self.down_dims)})"
            )

    # ---- presets ---------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "PolicyConfig":
        """A named preset with keyword overrides (any field)."""
        if name not in cls.PRESETS:
            raise ValueError(f"unknown {cls.__name__} preset {name!r}; available: {sorted(cls.PRESETS)}")
        kwargs = dict(cls.PRESETS[name])
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{cls.__name__} has no fields {sorted(unknown)}")
        kwargs.update(overrides)
        return cls(**kwargs)

    # ---- serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in self.LEGACY and v == self.LEGACY[f.name]:
                continue
            out[f.name] = v.to_dict() if isinstance(v, Layout) else (list(v) if isinstance(v, tuple) else v)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PolicyConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"config has fields {sorted(unknown)} that {cls.__name__} does not know (a newer equibot?)")
        kw = {**cls.LEGACY, **data}
        for key in ("state_layout", "action_layout"):
            if key in kw:
                kw[key] = Layout.from_dict(kw[key])
        return cls(**kw)

    def replace(self, **changes: Any) -> "PolicyConfig":
        return dataclasses.replace(self, **changes)


_SMALL = dict(down_dims=(64, 128, 256), num_points=256)
_TINY = dict(down_dims=(16, 32), encoder_hidden_dim=8, num_points=32, pred_horizon=8, action_horizon=4,
             num_train_timesteps=10, num_inference_steps=10)


ENCODERS = ("sim3", "vn_dp3")
SYMMETRIES = ("rot", "trans", "scale")
DP3_POINT_DIMS = (64, 128, 256)


def _tuple(value: Any, cast: type) -> tuple:
    return tuple(cast(v) for v in value)


@dataclass
class EquiBotConfig(PolicyConfig):
    """EquiBot: SIM(3) encoder + SO(3)-equivariant U-Net, and its ablations.

    Extra attributes:
        encoder_latent_dim: c, channels of the equivariant latent; knn: neighbours in the edge layer
            (of either encoder).
        action_scale_stat: how the action scale of the joint normalisation is measured ("max" or "mean").
        clip_sample_range_from_data: False: clip the predicted clean sample at ``clip_sample_range``;
            True: at ``clip_sample_range`` times the training data's largest canonical action norm
            (``max_action_norm`` of :func:`equibot.data.normalize.fit_equibot`: 1 under
            ``action_scale_stat="max"``, largest / mean action norm under ``"mean"``), so that with
            the mean scale clipping caps no demonstrated action. Stored with the normalisation.
        encoder: the point-cloud backbone inside the SIM(3) canonicalisation: ``"sim3"`` (the paper's
            VN-PointNet with a kNN edge layer, :class:`equibot.nn.sim3_encoder.VecPointNet`) or
            ``"vn_dp3"`` (DP3's per-point MLP made SO(3)-equivariant, its first layer on the kNN
            edge features, :class:`equibot.nn.dp3_encoder.VecDP3Backbone`; "DP3 w/ Equivariance").
        dp3_point_dims: the per-point layer widths of ``"vn_dp3"`` (VN channels; DP3's 64, 128, 256).
        equivariance: which symmetries the policy builds in, a subset of ``("rot", "trans", "scale")``
            (all three: EquiBot). Removing one is an ablation; the canonical frame and network
            otherwise stay as they are:

            * without ``"trans"``: no centring: the encoder's centre is 0, so the cloud and the state
              and action points enter in world coordinates (divided by the scale); the action scale
              of the normalisation is measured from the world origin. Equivariant to rotation and
              scale about the origin only.
            * without ``"scale"``: no division by the cloud's scale (and none multiplied back): the
              scale is one constant, the training clouds' mean radius divided by ``target_norm``
              (so training inputs have EquiBot's magnitudes), stored with the normalisation as
              ``fixed_scale``.
            * without ``"rot"``: the same canonicalised inputs through ordinary layers: the backbone
              is the plain counterpart of ``encoder`` (``"sim3"``: the PointNet of Diffusion Policy,
              :class:`equibot.nn.pointnet.PointNetEncoder`, hidden width ``encoder_hidden_dim``,
              ``encoder_layers`` layers; ``"vn_dp3"``: DP3's MLP,
              :class:`equibot.nn.dp3_encoder.DP3PointEncoder`) with 3·c outputs read as c
              vectors; the conditioning [latent, canonical state vectors] is flattened to 3·(c + n)
              numbers per frame and joined by the scalar state; Diffusion Policy's U-Net
              (:class:`equibot.nn.unet1d.ConditionalUnet1D`, ``n_groups``) denoises the canonical
              action chunk [B, Hp, A] as A numbers. Equivariant to translation and scale only.
        n_groups: GroupNorm groups of the plain U-Net (used only without ``"rot"``).
    """

    encoder_latent_dim: int = 32
    knn: int = 8
    action_scale_stat: str = "max"
    clip_sample_range_from_data: bool = False
    encoder: str = "sim3"
    dp3_point_dims: tuple[int, ...] = DP3_POINT_DIMS
    equivariance: tuple[str, ...] = SYMMETRIES
    n_groups: int = 8

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "reference": {},
        "cpu": dict(_SMALL, noise_scheduler="ddim", num_inference_steps=16),
        "tiny": dict(_TINY, encoder_latent_dim=8, knn=4, dp3_point_dims=(8, 16, 16), n_groups=4),
    }
    LEGACY: ClassVar[dict[str, Any]] = dict(encoder="sim3", dp3_point_dims=DP3_POINT_DIMS, equivariance=SYMMETRIES, n_groups=8,
                                            clip_sample_range_from_data=False)

    def __post_init__(self) -> None:
        self.dp3_point_dims = _tuple(self.dp3_point_dims, int)
        if isinstance(self.equivariance, str):
            raise ValueError(f"equivariance must be a list of symmetries from {SYMMETRIES}, got the string {self.equivariance!r}")
        self.equivariance = _tuple(self.equivariance, str)
        super().__post_init__()

    def validate(self) -> None:
        super().validate()
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        unknown = [s for s in self.equivariance if s not in SYMMETRIES]
        if unknown or len(set(self.equivariance)) != len(self.equivariance):
            raise ValueError(f"equivariance must be distinct entries of {SYMMETRIES}, got {list(self.equivariance)}")
        if len(self.dp3_point_dims) < 1 or min(self.dp3_point_dims) < 1:
            raise ValueError(f"dp3_point_dims must be positive widths, got {list(self.dp3_point_dims)}")
        if "rot" not in self.equivariance and any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"without rotation equivariance the U-Net's GroupNorm needs down_dims {list(self.down_dims)} divisible by n_groups={self.n_groups}")
        if self.action_layout.count("point") + self.action_layout.count("vector") + self.action_layout.count("direction") == 0:
            raise ValueError("EquiBot needs at least one geometric (point, vector or direction) action field")
        if self.action_scale_stat not in ("max", "mean"):
            raise ValueError(f"action_scale_stat must be 'max' or 'mean', got {self.action_scale_stat!r}")


@dataclass
class DiffusionPolicyConfig(PolicyConfig):
    """The Diffusion Policy baseline: PointNet encoder + the standard conditional U-Net.

    Defaults follow the reference baseline: additive FiLM and per-coordinate clipping.
    """

    cond_predict_scale: bool = False
    clip_sample: str = "per_coordinate"
    n_groups: int = 8
    constant_scale: str = "layout"

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "reference": {},
        "cpu": dict(_SMALL, noise_scheduler="ddim", num_inference_steps=16),
        "tiny": dict(_TINY, n_groups=4),
    }
    # Checkpoints written before ``constant_scale`` existed were fitted with scale 1 for constant
    # dimensions: they read as "unit", so that a refit (e.g. fine-tuning) keeps their behaviour.
    LEGACY: ClassVar[dict[str, Any]] = dict(constant_scale="unit")

    def validate(self) -> None:
        super().validate()
        from ..data.normalize import CONSTANT_SCALES

        if self.constant_scale not in CONSTANT_SCALES:
            raise ValueError(f"constant_scale must be one of {CONSTANT_SCALES}, got {self.constant_scale!r}")


@dataclass
class DP3Config(DiffusionPolicyConfig):
    """Diffusion Policy with DP3's point-cloud encoder (Ze et al. 2024, "3D Diffusion Policy").

    The U-Net, normalisation and sampling are Diffusion Policy's (the fields above); only the
    observation encoder differs (:class:`equibot.nn.dp3_encoder.DP3Encoder`). ``encoder_hidden_dim``
    and ``encoder_layers`` are not used.

    Extra attributes:
        dp3_point_dims: widths of the per-point MLP (DP3: 64, 128, 256; LayerNorm + ReLU after each).
        dp3_out_dim: the cloud feature after max-pooling and the projection (DP3: 64).
        dp3_state_dims: the state MLP's widths (DP3: 64, 64; ReLU between, none after the last).
    """

    dp3_point_dims: tuple[int, ...] = DP3_POINT_DIMS
    dp3_out_dim: int = 64
    dp3_state_dims: tuple[int, ...] = (64, 64)

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "reference": {},
        "cpu": dict(_SMALL, noise_scheduler="ddim", num_inference_steps=16),
        "tiny": dict(_TINY, n_groups=4, dp3_point_dims=(8, 16, 16), dp3_out_dim=8, dp3_state_dims=(8, 8)),
    }
    LEGACY: ClassVar[dict[str, Any]] = {}  # a new policy type: every field is written

    def __post_init__(self) -> None:
        self.dp3_point_dims = _tuple(self.dp3_point_dims, int)
        self.dp3_state_dims = _tuple(self.dp3_state_dims, int)
        super().__post_init__()

    def validate(self) -> None:
        super().validate()
        for name in ("dp3_point_dims", "dp3_state_dims"):
            dims = getattr(self, name)
            if len(dims) < 1 or min(dims) < 1:
                raise ValueError(f"{name} must be one or more positive widths, got {list(dims)}")
        if self.dp3_out_dim < 1:
            raise ValueError(f"dp3_out_dim must be positive, got {self.dp3_out_dim}")
