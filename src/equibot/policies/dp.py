"""The Diffusion Policy baseline (Chi et al.) on point clouds, as in the EquiBot paper.

A PointNet encoder (max-pooled, no centring) maps each normalised frame to a feature vector; the
global conditioning is [feature, normalised state] per frame, flattened over the Ho frames; the
standard conditional U-Net denoises the normalised action chunk [B, Hp, A]. Every dimension of the
cloud (per axis), state and action is min-max normalised to [-1, 1] over the training set
(:func:`equibot.data.normalize.fit_diffusion_policy`). The layouts are used only for their sizes
and for the scale of dimensions that are constant in the training data (``constant_scale``):
nothing here is equivariant.

Subclasses (:class:`equibot.policies.dp3.DP3Policy`) replace the observation encoder through
:meth:`DiffusionPolicy._build_encoder` and :meth:`DiffusionPolicy._features`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torch import nn

from ..data.normalize import Normalizer, fit_diffusion_policy
from ..nn.pointnet import PointNetEncoder
from ..nn.unet1d import ConditionalUnet1D
from .base import DiffusionPolicyBase, register_policy
from .config import DiffusionPolicyConfig


@register_policy
class DiffusionPolicy(DiffusionPolicyBase):
    """Point-cloud Diffusion Policy: PointNet + conditional U-Net, per-dimension normalisation."""

    policy_type = "dp"
    config_class = DiffusionPolicyConfig

    def __init__(self, config: DiffusionPolicyConfig):
        super().__init__(config)
        self.encoder, obs_dim = self._build_encoder(config)
        cond_dim = config.obs_horizon * obs_dim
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

    def _build_encoder(self, config: DiffusionPolicyConfig) -> tuple[nn.Module, int]:
        """The observation encoder and the size of its per-frame feature (PointNet + raw state)."""
        h = config.encoder_hidden_dim
        return PointNetEncoder(3, h, h, config.encoder_layers), h + config.state_layout.size

    def _features(self, pc: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Per-frame features of normalised frames: pc [F, N, 3], state [F, S] -> [F, obs_dim]."""
        return torch.cat([self.encoder(pc), state], dim=-1)

    def set_normalization(self, stats: dict[str, Any] | None) -> None:
        """Set ``{"pc": {...}, "state": {...}, "action": {...}}`` normalisers; None = identity."""
        cfg = self.config
        if stats is None:
            self.pc_normalizer = Normalizer.identity(3)
            self.state_normalizer = Normalizer.identity(cfg.state_layout.size)
            self.action_normalizer = Normalizer.identity(cfg.action_layout.size)
            return
        norms = {k: v if isinstance(v, Normalizer) else Normalizer.from_dict(v) for k, v in stats.items()}
        for key, dim in (("pc", 3), ("state", cfg.state_layout.size), ("action", cfg.action_layout.size)):
            if key not in norms or norms[key].dim != dim:
                raise ValueError(f"DP normalisation needs a {dim}-d {key!r} normaliser")
        self.pc_normalizer, self.state_normalizer, self.action_normalizer = norms["pc"], norms["state"], norms["action"]

    def normalization_dict(self) -> dict[str, Any]:
        return {"pc": self.pc_normalizer.to_dict(), "state": self.state_normalizer.to_dict(), "action": self.action_normalizer.to_dict()}

    def set_normalization_from_data(self, pc: np.ndarray, state: np.ndarray, action: np.ndarray) -> None:
        cfg = self.config
        self.set_normalization(fit_diffusion_policy(pc, state, action, cfg.state_layout, cfg.action_layout, cfg.constant_scale))

    def _encode(self, pc: torch.Tensor, state: torch.Tensor) -> dict[str, torch.Tensor]:
        b, ho, n, _ = pc.shape
        pc_n = self.pc_normalizer.normalize(pc).reshape(b * ho, n, 3)
        state_n = self.state_normalizer.normalize(state).reshape(b * ho, -1)
        return {"global_cond": self._features(pc_n, state_n).reshape(b, -1)}

    def to_canonical(self, action: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.action_normalizer.normalize(action)

    def from_canonical(self, x: torch.Tensor, ctx: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.action_normalizer.unnormalize(x)

    def _precompute_film(self, timesteps: torch.Tensor, ctx: dict[str, Any]) -> list | None:
        if len(timesteps) * ctx["global_cond"].shape[0] > self.MAX_PRECOMPUTED_FILM_ROWS:
            return None
        return self.noise_pred_net.precompute_film(timesteps, ctx["global_cond"])

    def _predict_noise(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict[str, Any]) -> torch.Tensor:
        return self.noise_pred_net(x_t, t, ctx["global_cond"], film=self._film_of(ctx, t))
