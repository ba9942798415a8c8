"""EquivAct, the EquiBot paper's deterministic SIM(3)-equivariant baseline, and EquivAct with a
diffusion head (the paper's "Ablations on model architecture").

Sources: EquivAct (Yang et al. 2023, arXiv 2310.16050) and the EquiBot paper (§4 "Comparisons",
supplementary "Ablations on architecture designs"); where the papers leave a choice open, the
authors' EquivAct policy code was followed, and the choices are listed below and in
``docs/methods.md`` (section "EquivAct").

Observation and action conventions are those of :mod:`equibot.policies.base`; vector features are
[B, C, 3, N] (channel axis 1, xyz axis 2, points last).

Architecture (both policies):

* **Encoder**: the SIM(3) vector-neuron PointNet of :mod:`equibot.nn.sim3_encoder` (the same as
  EquiBot's), **trained from scratch, end to end** with the policy: EquivAct's simulation
  pre-training of the encoder is dropped, as the EquiBot paper's baseline does. It gives the last
  frame's per-point features f_j [c, 3], its global latent Θ_R [c, 3], centroid Θ_c and scale Θ_s;
  the earlier frames (Ho > 1, the diffusion head only) contribute their global latents.
* **Routing** (layout-driven, the same canonical frame and normalisation as EquiBot): state points
  (p − Θ_c)/Θ_s, state vectors v/Θ_s, directions d → the conditioning vectors z (with the earlier
  frames' Θ_R); scalar state fields → the scalar conditioning.
* **Heads** (:class:`equibot.nn.equivact_head.EquivActHead`): a per-point VN head maps [f_j, z] to
  the action's 3-vectors in the canonical frame, and each arm's vectors are read at the cloud
  point nearest to that arm's end-effector (world frame, last observation); an invariant VN head
  maps [Θ_R, z] to the scalar actions (the gripper). Outputs are scaled back: points ·Θ_s + Θ_c,
  vectors ·Θ_s, directions and scalars unscaled.
* **Arms and end-effectors** are derived from the layouts (:func:`end_effector_arms`): a field's
  arm is its name's prefix up to the last ``/`` (``robot0/lin_vel`` → ``robot0/``, ``target_pos``
  → ``""``); an arm's end-effector is the first ``point`` field of the state with that prefix
  (Push T: ``agent_pos``; Robomimic: ``eef_pos``; the mobile tasks: ``robot{i}/eef_pos``), unless
  ``eef_fields`` names them. A layout without such a field is refused with that explanation.

:class:`EquivActPolicy` (``"equivact"``): single step (Ho = Hp = Ha = 1), deterministic, trained
by MSE between the predicted and the demonstrated action in the canonical frame (normalised as
EquiBot normalises actions, so points, vectors and scalars are all O(1)).

:class:`EquivActDiffusionPolicy` (``"equivact_diffusion"``): the same encoder and heads as the
noise-prediction network of a DDPM/DDIM (the diffusion machinery of
:class:`~equibot.policies.base.DiffusionPolicyBase`): the noisy canonical action chunk's vectors
(all Hp steps) join z, its scalars and the diffusion-step embedding join the scalar conditioning,
and the heads predict ε for every step of the chunk at once (time flattened into channels; no
temporal convolution: this is the "naive extension" the paper ablates, at Hp = 1 and at EquiBot's
Ho = 2, Hp = 16, Ha = 8).

Choices the papers leave open (and what was chosen):

* per-arm output channels: each arm reads its own channels at its own nearest point (the
  authors' code shares one set of channels between arms of the same action layout);
* scalar actions are predicted in EquiBot's normalised [−1, 1] range with no squashing (the
  authors' code applies a sigmoid to a [0, 1] gripper);
* the history (Ho > 1) enters as the earlier frames' global latents and states only; the
  per-point features and the nearest points come from the last frame;
* the per-point head is evaluated only at the points it is read at (the same numbers; see
  :mod:`equibot.nn.equivact_head`);
* the nearest point is found in the world frame, between the raw end-effector position and the
  raw cloud (the authors' code compares a canonicalised position with the world cloud).

Guarantee: for g = (R, t, s) applied to every geometric input,
``predict_action_chunk(g·obs) = g·predict_action_chunk(obs)`` (for the diffusion head with the
initial and DDPM per-step noise rotated by R, and clipping ``none`` or ``per_vector_norm``), up to
nearest-point ties and floating-point rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch

from ..geometry import GEOMETRIC_KINDS, Layout
from ..nn.equivact_head import EquivActHead
from ..nn.sim3_encoder import SIM3Encoder
from .base import DiffusionPolicyBase, register_policy
from .config import EquiBotConfig
from .equibot import EquiBotPolicy, _VectorRouting

__all__ = [
    "Arm", "end_effector_arms", "EquivActConfig", "EquivActDiffusionConfig", "EquivActPolicy",
    "EquivActDiffusionPolicy", "PerPointSIM3Encoder",
]


# --------------------------------------------------------------------------------------------
# Arms: which action vectors are read at which end-effector (derived from the layouts)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Arm:
    """One arm: its name prefix, the state field of its end-effector position and the positions
    (in the action layout's order of 3-vectors, ``layout.vector_index(GEOMETRIC_KINDS)``) of the
    action 3-vectors read at that end-effector's nearest point."""

    prefix: str
    eef_field: str
    action_vectors: tuple[int, ...]


def _prefix(name: str) -> str:
    return name[: name.rfind("/") + 1]


def end_effector_arms(state_layout: Layout, action_layout: Layout, eef_fields: tuple[str, ...] = ()) -> list[Arm]:
    """The arms of an action layout and their end-effector fields in the state layout.

    An action field belongs to the arm named by its prefix up to the last ``/`` (``""`` without
    one); arms are ordered as they first appear among the action's geometric fields. Arm i's
    end-effector is ``eef_fields[i]`` if given, else the first ``point`` field of the state with
    the arm's prefix. It must be a state ``point`` field holding one point (size 3).

    Raises:
        ValueError: an arm has no such state field, ``eef_fields`` has the wrong length or names a
            field that is not a one-point state ``point`` field.
    """
    arms: dict[str, list[int]] = {}
    names: dict[str, list[str]] = {}
    k = 0
    for f in action_layout.fields:
        if f.kind not in GEOMETRIC_KINDS:
            continue
        p = _prefix(f.name)
        arms.setdefault(p, []).extend(range(k, k + f.num_vectors))
        names.setdefault(p, []).append(f.name)
        k += f.num_vectors
    if not arms:
        raise ValueError("EquivAct needs at least one geometric (point, vector or direction) action field to predict per point")
    state_points = [f for f in state_layout.fields if f.kind == "point"]
    fields = tuple(eef_fields)
    if fields and len(fields) != len(arms):
        raise ValueError(
            f"eef_fields names {len(fields)} end-effector fields {list(fields)}, but the action layout has {len(arms)} "
            f"arms {[p or '(no prefix)' for p in arms]}; name one state point field per arm, in that order"
        )
    out = []
    for i, (p, vecs) in enumerate(arms.items()):
        if fields:
            name = fields[i]
            try:
                f = state_layout.field(name)
            except KeyError:
                raise ValueError(f"eef_fields names {name!r}, which is not a field of the state layout {state_layout.names()}") from None
        else:
            candidates = [f for f in state_points if _prefix(f.name) == p]
            if not candidates:
                raise ValueError(
                    f"action fields {names[p]} belong to the arm {p or '(no prefix)'!r}, but the state layout has no point field "
                    f"with that prefix to find the arm's end-effector (state point fields: {[f.name for f in state_points]}); "
                    f"give the arms' end-effector position fields with eef_fields=(...), one per arm {list(arms)}"
                )
            f = candidates[0]
        if f.kind != "point" or f.size != 3:
            raise ValueError(
                f"the end-effector of arm {p or '(no prefix)'!r} must be a state point field of size 3, but {f.name!r} is a "
                f"{f.kind} of size {f.size}; name another with eef_fields=(...)"
            )
        out.append(Arm(p, f.name, tuple(vecs)))
    return out


# --------------------------------------------------------------------------------------------
# Configs
# --------------------------------------------------------------------------------------------

_TINY = dict(encoder_hidden_dim=8, encoder_latent_dim=8, knn=4, num_points=32, num_train_timesteps=10, num_inference_steps=10)


@dataclass
class EquivActConfig(EquiBotConfig):
    """EquivAct: the SIM(3) encoder + per-point / invariant VN heads, single step, MSE.

    Extra attributes (besides :class:`EquiBotConfig`'s encoder and normalisation settings):
        head_dim: hidden width of both heads (None: ``encoder_latent_dim``, as the authors' code).
        head_layers: hidden VN layers per head (2, as the authors' code).
        eef_fields: the state's end-effector position field of each arm, in the order the arms
            first appear in the action layout; ``()`` derives them (see :func:`end_effector_arms`).

    There is no U-Net: ``down_dims`` must stay ``()``. The diffusion settings of
    :class:`PolicyConfig` are unused by the deterministic policy.
    """

    obs_horizon: int = 1
    pred_horizon: int = 1
    action_horizon: int = 1
    down_dims: tuple[int, ...] = ()
    head_dim: int | None = None
    head_layers: int = 2
    eef_fields: tuple[str, ...] = ()

    single_step: ClassVar[bool] = True
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "reference": {},
        "cpu": dict(num_points=256),
        "tiny": dict(_TINY),
    }

    def __post_init__(self) -> None:
        self.eef_fields = tuple(str(f) for f in self.eef_fields)
        super().__post_init__()

    def validate(self) -> None:
        super().validate()
        name = type(self).__name__
        if self.down_dims:
            raise ValueError(f"{name} has no U-Net, so down_dims must be () (got {list(self.down_dims)}); the heads' width is head_dim")
        if self.single_step and (self.obs_horizon, self.pred_horizon, self.action_horizon) != (1, 1, 1):
            raise ValueError(
                "EquivAct predicts one action from one observation: obs_horizon, pred_horizon and action_horizon must be 1 "
                f"(got {self.obs_horizon}, {self.pred_horizon}, {self.action_horizon}); the diffusion variant "
                "(method equivact_diffusion_h16) takes longer horizons"
            )
        if self.encoder != "sim3" or tuple(self.equivariance) != ("rot", "trans", "scale"):
            raise ValueError(
                f"{name} uses EquiBot's SIM(3) encoder with all three symmetries; encoder={self.encoder!r} and "
                f"equivariance={tuple(self.equivariance)} are EquiBot's ablation switches (methods equibot_dp3, "
                "equibot_no_rot/no_trans/no_scale), not EquivAct's"
            )
        if self.head_layers < 1:
            raise ValueError(f"head_layers must be at least 1, got {self.head_layers}")
        if self.head_dim is not None and self.head_dim < 1:
            raise ValueError(f"head_dim must be positive or None, got {self.head_dim}")
        end_effector_arms(self.state_layout, self.action_layout, self.eef_fields)


@dataclass
class EquivActDiffusionConfig(EquivActConfig):
    """EquivAct with a diffusion head: :class:`EquivActConfig` plus the diffusion settings of
    :class:`PolicyConfig` (scheduler, steps, clipping), at any horizons (Ho, Hp, Ha).

    ``diffusion_step_embed_dim`` None means ``head_dim`` (itself ``encoder_latent_dim`` if None).
    """

    single_step: ClassVar[bool] = False
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "reference": {},
        "cpu": dict(num_points=256, noise_scheduler="ddim", num_inference_steps=16),
        "tiny": dict(_TINY),
    }


# --------------------------------------------------------------------------------------------
# Encoder with per-point features
# --------------------------------------------------------------------------------------------


class PerPointSIM3Encoder(SIM3Encoder):
    """:class:`SIM3Encoder` that also returns the per-point equivariant features.

    ``forward(pc [B, N, 3], target_norm, per_point=False)``: without ``per_point`` exactly
    :meth:`SIM3Encoder.forward`; with it ``{"so3" [B, c, 3], "per_point" [B, c, 3, N], "center"
    [B, 3], "scale" [B]}`` computed by the same canonicalisation (``tests/test_equivact.py``
    checks that ``so3``, ``center`` and ``scale`` equal the parent's).
    """

    def forward(self, pc: torch.Tensor, target_norm: float | torch.Tensor = 1.0, per_point: bool = False) -> dict[str, torch.Tensor]:
        if not per_point:
            return super().forward(pc, target_norm)
        center = pc.mean(dim=1)
        x = pc - center[:, None]
        scale = x.norm(dim=-1).mean(dim=1).clamp_min(torch.finfo(pc.dtype).tiny) / target_norm
        so3, feats = self.backbone(x / scale[:, None, None], return_per_point=True)
        return {"so3": so3, "per_point": feats, "center": center, "scale": scale}


# --------------------------------------------------------------------------------------------
# Policies
# --------------------------------------------------------------------------------------------


class _EquivActBase(DiffusionPolicyBase):
    """What both EquivAct policies share: routing, arms, encoder, heads and :meth:`_encode`.

    Normalisation, the canonical frame (``to_canonical`` / ``from_canonical``) and the cloud
    checks are EquiBot's (:class:`~equibot.policies.equibot.EquiBotPolicy`), reused as they are.
    """

    config_class = EquivActConfig
    head_name: ClassVar[str] = "action_head"
    diffusion: ClassVar[bool] = False

    set_normalization = EquiBotPolicy.set_normalization
    normalization_dict = EquiBotPolicy.normalization_dict
    set_normalization_from_data = EquiBotPolicy.set_normalization_from_data
    _check_cloud = EquiBotPolicy._check_cloud
    to_canonical = EquiBotPolicy.to_canonical
    from_canonical = EquiBotPolicy.from_canonical

    def __init__(self, config: EquivActConfig):
        super().__init__(config)
        self.rotation_equivariant = True  # read by EquiBot's canonical-frame methods reused here
        self.state_routing = _VectorRouting(config.state_layout)
        self.action_routing = _VectorRouting(config.action_layout)
        self.arms = end_effector_arms(config.state_layout, config.action_layout, config.eef_fields)
        eef_idx = [list(range(config.state_layout.slices[a.eef_field].start, config.state_layout.slices[a.eef_field].stop)) for a in self.arms]
        self.register_buffer("_eef_index", torch.tensor(eef_idx, dtype=torch.long), persistent=False)  # [E, 3]
        arm_of = torch.empty(self.action_routing.num_vectors, dtype=torch.long)
        for i, arm in enumerate(self.arms):
            arm_of[list(arm.action_vectors)] = i
        self.register_buffer("_arm_of_vector", arm_of, persistent=False)  # [n action vectors]
        c = config.encoder_latent_dim
        ho = config.obs_horizon
        steps = config.pred_horizon if self.diffusion else 0  # noisy action steps fed to the heads
        self.out_steps = config.pred_horizon if self.diffusion else 1
        cond_dim = ho * self.state_routing.num_vectors + (ho - 1) * c + steps * self.action_routing.num_vectors
        scalar_dim = ho * self.state_routing.num_scalars + steps * self.action_routing.num_scalars
        hidden = config.head_dim or c
        self.encoder = PerPointSIM3Encoder(config.encoder_hidden_dim, c, config.encoder_layers, config.knn)
        head = EquivActHead(
            feat_dim=c,
            cond_dim=cond_dim,
            scalar_cond_dim=scalar_dim,
            out_vectors=self.out_steps * self.action_routing.num_vectors,
            out_scalars=self.out_steps * self.action_routing.num_scalars,
            hidden_dim=hidden,
            head_layers=config.head_layers,
            timestep_embed_dim=(config.diffusion_step_embed_dim or hidden) if self.diffusion else 0,
        )
        setattr(self, self.head_name, head)
        self.set_normalization(None)

    @property
    def head(self) -> EquivActHead:
        return getattr(self, self.head_name)

    # ------------------------------------------------------------------ encoding
    def _encode(self, pc: torch.Tensor, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """pc [B, Ho, N, 3], state [B, Ho, S] (world) -> the heads' inputs and the canonical frame."""
        b, ho, n, _ = pc.shape
        last = pc[:, -1]
        enc = self.encoder(last, self.target_norm, per_point=True)
        center, scale = enc["center"], enc["scale"]
        s = self.state_normalizer.normalize(state)
        z = [self.state_routing.canonicalize(self.state_routing.vectors(s), center, scale).reshape(b, -1, 3)]
        if ho > 1:
            earlier = self.encoder(pc[:, :-1].reshape(b * (ho - 1), n, 3), self.target_norm)["so3"]
            z.insert(0, earlier.reshape(b, -1, 3))
        # each arm's end-effector (raw world position, last frame) and its nearest cloud point
        eef = state[:, -1][:, self._eef_index]  # [B, E, 3]
        nearest = ((last[:, None] - eef[:, :, None]) ** 2).sum(-1).argmin(dim=-1)  # [B, E]
        feats = enc["per_point"]
        point_feat = feats.gather(3, nearest[:, None, None, :].expand(-1, feats.shape[1], 3, -1))  # [B, c, 3, E]
        return {
            "point_feat": point_feat,
            "global_feat": enc["so3"],
            "z": torch.cat(z, dim=1),
            "scalar_cond": self.state_routing.scalars(s).reshape(b, -1),
            "center": center,
            "scale": scale,
            "nearest": nearest,
        }

    def _heads(self, ctx: dict[str, torch.Tensor], z_extra: torch.Tensor | None = None, s_extra: torch.Tensor | None = None,
               timestep: torch.Tensor | None = None) -> torch.Tensor:
        """Run the heads and assemble their outputs into a canonical chunk [B, T, A] (T = out_steps)."""
        z, s = ctx["z"], ctx["scalar_cond"]
        if z_extra is not None:
            z = torch.cat([z, z_extra], dim=1)
        if s_extra is not None:
            s = torch.cat([s, s_extra], dim=1)
        vec, scal = self.head(ctx["point_feat"], ctx["global_feat"], z, s, timestep)  # [B, T*n, 3, E], [B, T*m]
        r = self.action_routing
        b, t = vec.shape[0], self.out_steps
        vec = vec.reshape(b, t, r.num_vectors, 3, -1)
        arm_of = self._arm_of_vector
        vec = vec[:, :, torch.arange(r.num_vectors, device=vec.device), :, arm_of]  # each vector at its arm's point
        # advanced indexing moves the indexed axis first: [n, B, T, 3] -> [B, T, n, 3]
        vec = vec.permute(1, 2, 0, 3)
        scal = scal.reshape(b, t, r.num_scalars) if scal is not None else None
        return r.assemble(vec, scal, self.config.action_layout.size)


@register_policy
class EquivActPolicy(_EquivActBase):
    """Deterministic, single-step EquivAct (see the module docstring). ``compute_loss`` is the MSE
    in the canonical frame; ``predict_action_chunk`` is one forward pass ([B, 1, A])."""

    policy_type = "equivact"
    config_class = EquivActConfig

    def _predict(self, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        return self._heads(ctx)

    def compute_loss(self, batch: dict[str, torch.Tensor], noise: torch.Tensor | None = None,
                     timesteps: torch.Tensor | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """MSE between the predicted and the demonstrated action in the canonical frame. ``noise``,
        ``timesteps`` and ``generator`` (the trainer's diffusion draws) are accepted and unused.
        Under autocast the encoder runs in full precision; only the action heads follow it."""
        self._check_inputs(batch, need_action=True)
        batch = self._cast(batch)
        with torch.autocast(batch["pc"].device.type, enabled=False):  # the encoder in full precision, as at inference
            ctx = self._encode(batch["pc"], batch["state"])
            target = self.to_canonical(batch["action"], ctx)
        return torch.mean((self._predict(ctx) - target) ** 2)

    @torch.no_grad()
    def predict_action_chunk(self, obs: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """The action [B, 1, A] in world units (``generator`` is accepted and unused: deterministic)."""
        self._check_inputs(obs, need_action=False)
        obs = self._cast(obs)
        with torch.autocast(obs["pc"].device.type, enabled=False):
            ctx = self._encode(obs["pc"], obs["state"])
            return self.from_canonical(self._predict(ctx), ctx)

    def compile_networks(self, **compile_kwargs: Any) -> "EquivActPolicy":
        """Compile the encoder and the heads with ``torch.compile``, in place (see the base class)."""
        for net in (self.encoder, self.head):
            net.compile(**compile_kwargs)
        return self

    def optimize_for_inference(self, backend: str) -> "EquivActPolicy":
        """Only ``"eager"``: the inference back-ends speed up a diffusion policy's denoising loop,
        and EquivAct has none (one forward pass per action)."""
        if backend != "eager":
            raise ValueError(
                f"EquivAct is one forward pass per action, with no denoising network for the {backend!r} back-end to run; "
                "only 'eager' applies (use torch.compile through compile_networks() for speed)"
            )
        return self


@register_policy
class EquivActDiffusionPolicy(_EquivActBase):
    """EquivAct's encoder and heads as the noise-prediction network of a diffusion policy (see the
    module docstring). Loss, sampling and the receding horizon are the base class's."""

    policy_type = "equivact_diffusion"
    config_class = EquivActDiffusionConfig
    head_name = "noise_pred_net"
    diffusion = True

    def _predict_noise(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        """ε for the noisy canonical chunk x_t [B, Hp, A] at timestep(s) t ([B] or 0-d)."""
        r = self.action_routing
        b = x_t.shape[0]
        z_extra = r.vectors(x_t).reshape(b, -1, 3)  # step-major, as the heads' output
        s_extra = r.scalars(x_t).reshape(b, -1) if r.num_scalars else None
        return self._heads(ctx, z_extra, s_extra, timestep=t)
