"""EquiBot: the SIM(3)-equivariant diffusion policy (paper §3.3).

Routing, derived from the layouts (no hard-coded dimensions). With (center, scale) the centroid and
scale of the *last* observation frame's cloud (the encoder's Θ_c, Θ_s):

* vector conditioning, per frame: [encoder latent Θ_R (c channels), state points (p − Θ_c)/Θ_s,
  state vectors v/Θ_s, state directions d] in layout order → [B, Ho·(c + n_state_vectors), 3];
* scalar conditioning: the normalised scalar state fields → [B, Ho·n_state_scalars] (the U-Net
  appends the diffusion-step embedding);
* the diffusion runs on the canonical action chunk [B, Hp, A]: action points (a − Θ_c)/Θ_s,
  action vectors v/Θ_s, directions d (per-field isotropic normalisation), scalars normalised to
  [−1, 1]; vectors go to the U-Net's vector channels, scalars to its scalar channels;
* the output is assembled back: points ·Θ_s + Θ_c, vectors ·Θ_s, directions and scalars unscaled.

Guarantee: for g = (R, t, s) in SIM(3) applied to every geometric input (cloud, points, vectors,
directions — gravity included), with the initial (and DDPM per-step) noise rotated by R,
``predict_action_chunk(g·obs) = g·predict_action_chunk(obs)``. Clipping must be ``none`` or
``per_vector_norm``; ``per_coordinate`` breaks rotation equivariance.

The same class builds the paper's comparisons as config switches (see :class:`EquiBotConfig`):
``encoder="vn_dp3"`` (DP3's encoder made equivariant; the guarantee holds) and ``equivariance``
without ``"rot"`` / ``"trans"`` / ``"scale"`` (the guarantee holds for the remaining symmetries
only: without ``"trans"``, rotation and scale about the world origin). Without ``"rot"`` the
conditioning is flattened to numbers (vectors first, frame-major, then the scalar state) and
Diffusion Policy's U-Net denoises the canonical chunk.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..data.normalize import Normalizer, check_equivariant_normalizer, fit_equibot
from ..geometry import GEOMETRIC_KINDS, Layout
from ..nn.dp3_encoder import DP3PointEncoder, VecDP3Backbone
from ..nn.pointnet import PointNetEncoder
from ..nn.sim3_encoder import SIM3Encoder
from ..nn.unet1d import ConditionalUnet1D
from ..nn.vec_unet1d import VecConditionalUnet1D
from .base import DiffusionPolicyBase, register_policy
from .config import EquiBotConfig


class _VectorRouting:
    """Indices of a layout's 3-vectors and scalars, and which vectors are centred / scaled."""

    def __init__(self, layout: Layout):
        self.vec_idx = torch.as_tensor(layout.vector_index(GEOMETRIC_KINDS).reshape(-1))
        kinds = layout.vector_kinds(GEOMETRIC_KINDS)
        self.num_vectors = len(kinds)
        self.is_point = torch.tensor([k == "point" for k in kinds], dtype=torch.bool)
        self.is_scaled = torch.tensor([k in ("point", "vector") for k in kinds], dtype=torch.bool)
        self.scalar_idx = torch.as_tensor(layout.scalar_index())
        self.num_scalars = len(self.scalar_idx)

    def vectors(self, x: torch.Tensor) -> torch.Tensor:
        """[..., D] -> [..., n, 3]."""
        return x[..., self.vec_idx.to(x.device)].reshape(*x.shape[:-1], self.num_vectors, 3)

    def scalars(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., self.scalar_idx.to(x.device)]

    def canonicalize(self, v: torch.Tensor, center: torch.Tensor, scale: torch.Tensor, inverse: bool = False) -> torch.Tensor:
        """Centre points and scale points and vectors. v [B, T, n, 3], center [B, 3], scale [B]."""
        is_point = self.is_point.to(v.device)[:, None]
        is_scaled = self.is_scaled.to(v.device)[:, None]
        c = center[:, None, None, :] * is_point  # zero for non-points
        s = torch.where(is_scaled, scale[:, None, None, None], torch.ones_like(scale)[:, None, None, None])
        return v * s + c if inverse else (v - c) / s

    def assemble(self, vectors: torch.Tensor, scalars: torch.Tensor | None, size: int) -> torch.Tensor:
        """Inverse of (vectors, scalars): [..., n, 3], [..., m] -> [..., D]."""
        out = vectors.new_zeros(*vectors.shape[:-2], size)
        out[..., self.vec_idx.to(out.device)] = vectors.reshape(*vectors.shape[:-2], -1)
        if self.num_scalars:
            out[..., self.scalar_idx.to(out.device)] = scalars
        return out


@register_policy
class EquiBotPolicy(DiffusionPolicyBase):
    """SIM(3)-equivariant diffusion policy. See the module docstring for routing and guarantees."""

    policy_type = "equibot"
    config_class = EquiBotConfig

    def __init__(self, config: EquiBotConfig):
        super().__init__(config)
        self.state_routing = _VectorRouting(config.state_layout)
        self.action_routing = _VectorRouting(config.action_layout)
        eq = config.equivariance
        self.rotation_equivariant = "rot" in eq
        c = config.encoder_latent_dim
        vec_cond = config.obs_horizon * (c + self.state_routing.num_vectors)
        scalar_cond = config.obs_horizon * self.state_routing.num_scalars
        self.encoder = SIM3Encoder(config.encoder_hidden_dim, c, config.encoder_layers, config.knn,
                                   backbone=self._backbone(config), center="trans" in eq, scale="scale" in eq)
        if self.rotation_equivariant:
            self.noise_pred_net = VecConditionalUnet1D(
                input_dim=self.action_routing.num_vectors,
                cond_dim=vec_cond,
                scalar_input_dim=self.action_routing.num_scalars,
                scalar_cond_dim=scalar_cond,
                diffusion_step_embed_dim=config.diffusion_step_embed_dim or vec_cond,
                down_dims=config.down_dims,
                kernel_size=config.kernel_size,
                cond_predict_scale=config.cond_predict_scale,
            )
        else:
            cond_dim = 3 * vec_cond + scalar_cond
            self.noise_pred_net = ConditionalUnet1D(
                input_dim=config.action_layout.size,
                global_cond_dim=cond_dim,
                diffusion_step_embed_dim=config.diffusion_step_embed_dim or cond_dim,
                down_dims=config.down_dims,
                kernel_size=config.kernel_size,
                n_groups=config.n_groups,
                cond_predict_scale=config.cond_predict_scale,
            )
        self.set_normalization(None)

    @staticmethod
    def _backbone(config: EquiBotConfig) -> torch.nn.Module | None:
        """The point backbone inside the canonicalisation (None: the SIM(3) encoder's VN-PointNet)."""
        c = config.encoder_latent_dim
        if "rot" in config.equivariance:
            return None if config.encoder == "sim3" else VecDP3Backbone(config.dp3_point_dims, c, config.knn)
        if config.encoder == "sim3":
            return PointNetEncoder(3, config.encoder_hidden_dim, 3 * c, config.encoder_layers)
        return DP3PointEncoder(3, config.dp3_point_dims, 3 * c)

    # ------------------------------------------------------------------ normalisation
    def set_normalization(self, stats: dict[str, Any] | None) -> None:
        """Set ``{"target_norm": float, "state": {...}, "action": {...}}`` (and ``"fixed_scale"``
        without scale equivariance; default 1; and ``"max_action_norm"``, which
        ``clip_sample_range_from_data`` needs); None = identity."""
        cfg = self.config
        if stats is None:
            self.target_norm = 1.0
            self.fixed_scale = 1.0
            self.max_action_norm = 1.0
            self.state_normalizer = Normalizer.identity(cfg.state_layout.size)
            self.action_normalizer = Normalizer.identity(cfg.action_layout.size)
            return
        state = stats["state"] if isinstance(stats["state"], Normalizer) else Normalizer.from_dict(stats["state"])
        action = stats["action"] if isinstance(stats["action"], Normalizer) else Normalizer.from_dict(stats["action"])
        if state.dim != cfg.state_layout.size or action.dim != cfg.action_layout.size:
            raise ValueError(
                f"normalisation statistics have {state.dim}-d state / {action.dim}-d action, the layouts "
                f"{cfg.state_layout.size} / {cfg.action_layout.size}"
            )
        check_equivariant_normalizer(state, cfg.state_layout, "state")
        check_equivariant_normalizer(action, cfg.action_layout, "action")
        target = float(stats["target_norm"])
        fixed = float(stats.get("fixed_scale", 1.0))
        if cfg.clip_sample_range_from_data and "max_action_norm" not in stats:
            raise ValueError(
                "clip_sample_range_from_data needs the normalisation's max_action_norm, which these statistics lack; "
                "refit them from the training data (fit_equibot) or set clip_sample_range_from_data=False"
            )
        largest = float(stats.get("max_action_norm", 1.0))
        for name, value in (("target_norm", target), ("fixed_scale", fixed), ("max_action_norm", largest)):
            if not (value > 0 and np.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        self.target_norm, self.state_normalizer, self.action_normalizer = target, state, action
        self.fixed_scale = fixed
        self.max_action_norm = largest

    def normalization_dict(self) -> dict[str, Any]:
        out = {
            "target_norm": self.target_norm,
            "state": self.state_normalizer.to_dict(),
            "action": self.action_normalizer.to_dict(),
        }
        if "scale" not in self.config.equivariance:
            out["fixed_scale"] = self.fixed_scale
        if self.config.clip_sample_range_from_data:
            out["max_action_norm"] = self.max_action_norm
        return out

    def clip_limit(self) -> float:
        """``clip_sample_range``, times the training data's ``max_action_norm`` under
        ``clip_sample_range_from_data``."""
        limit = float(self.config.clip_sample_range)
        return limit * self.max_action_norm if self.config.clip_sample_range_from_data else limit

    def set_normalization_from_data(self, pc: np.ndarray, state: np.ndarray, action: np.ndarray) -> None:
        cfg = self.config
        eq = cfg.equivariance
        self.set_normalization(fit_equibot(pc, state, action, cfg.state_layout, cfg.action_layout, cfg.action_scale_stat,
                                           centred="trans" in eq, scaled="scale" in eq))

    # ------------------------------------------------------------------ checks
    def _check_cloud(self, pc: torch.Tensor) -> None:
        if self.config.encoder == "sim3" and self.rotation_equivariant and pc.shape[2] < self.config.knn:
            raise ValueError(f"point cloud has {pc.shape[2]} points, but the encoder needs at least k={self.config.knn}")

    # ------------------------------------------------------------------ method parts
    def _encode(self, pc: torch.Tensor, state: torch.Tensor) -> dict[str, torch.Tensor]:
        b, ho, n, _ = pc.shape
        enc = self.encoder(pc.reshape(b * ho, n, 3), self.target_norm, self.fixed_scale)
        so3 = enc["so3"].reshape(b, ho, -1, 3)
        center = enc["center"].reshape(b, ho, 3)[:, -1]
        scale = enc["scale"].reshape(b, ho)[:, -1]
        s = self.state_normalizer.normalize(state)
        vecs = self.state_routing.canonicalize(self.state_routing.vectors(s), center, scale)
        cond = torch.cat([so3, vecs], dim=2).reshape(b, -1, 3)  # frame-major channels
        scalar_cond = self.state_routing.scalars(s).reshape(b, -1)
        ctx = {"cond": cond, "scalar_cond": scalar_cond, "center": center, "scale": scale}
        if not self.rotation_equivariant:
            ctx["global_cond"] = torch.cat([cond.reshape(b, -1), scalar_cond], dim=-1)
        return ctx

    def to_canonical(self, action: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        """World actions [B, Hp, A] -> the canonical frame the diffusion runs in."""
        r = self.action_routing
        a = self.action_normalizer.normalize(action)
        v = r.canonicalize(r.vectors(a), ctx["center"], ctx["scale"])
        return r.assemble(v, r.scalars(a), a.shape[-1])

    def from_canonical(self, x: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        r = self.action_routing
        v = r.canonicalize(r.vectors(x), ctx["center"], ctx["scale"], inverse=True)
        return self.action_normalizer.unnormalize(r.assemble(v, r.scalars(x), x.shape[-1]))

    def _precompute_film(self, timesteps: torch.Tensor, ctx: dict[str, Any]) -> list | None:
        if len(timesteps) * ctx["cond"].shape[0] > self.MAX_PRECOMPUTED_FILM_ROWS:
            return None
        if not self.rotation_equivariant:
            return self.noise_pred_net.precompute_film(timesteps, ctx["global_cond"])
        return self.noise_pred_net.precompute_film(timesteps, ctx["cond"], ctx["scalar_cond"])

    def _predict_noise(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict[str, Any]) -> torch.Tensor:
        if not self.rotation_equivariant:
            return self.noise_pred_net(x_t, t, ctx["global_cond"], film=self._film_of(ctx, t))
        r = self.action_routing
        scalars = r.scalars(x_t) if r.num_scalars else None
        film = self._film_of(ctx, t)
        eps_vec, eps_scalar = self.noise_pred_net(r.vectors(x_t), t, scalars, ctx["cond"], ctx["scalar_cond"], film=film)
        return r.assemble(eps_vec, eps_scalar, x_t.shape[-1])
