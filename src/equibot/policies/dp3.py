"""The DP3 baseline: Diffusion Policy with DP3's point-cloud encoder (Ze et al. 2024).

Everything but the observation encoder is :class:`equibot.policies.dp.DiffusionPolicy`'s: the
min-max normalisation of the cloud (per axis), state and action, the conditional U-Net and the
sampling. Per frame, the normalised cloud [N, 3] goes through DP3's point encoder (per-point MLP
with LayerNorm + ReLU, max-pool, projection with LayerNorm) and the normalised state through DP3's
state MLP; the two features, concatenated and flattened over the Ho frames, are the U-Net's global
conditioning (:class:`equibot.nn.dp3_encoder.DP3Encoder`). Nothing here is equivariant.

DP3 itself uses a wider U-Net (down_dims 512, 1024, 2048, kernel 5, FiLM with scale); here the
U-Net follows the task's Diffusion Policy settings, so that DP and DP3 differ only in the encoder.
"""

from __future__ import annotations

import torch
from torch import nn

from ..nn.dp3_encoder import DP3Encoder
from .base import register_policy
from .config import DP3Config
from .dp import DiffusionPolicy


@register_policy
class DP3Policy(DiffusionPolicy):
    """Point-cloud Diffusion Policy with DP3's encoder (see the module docstring)."""

    policy_type = "dp3"
    config_class = DP3Config

    def _build_encoder(self, config: DP3Config) -> tuple[nn.Module, int]:
        enc = DP3Encoder(config.state_layout.size, config.dp3_point_dims, config.dp3_out_dim, config.dp3_state_dims)
        return enc, enc.out_dim

    def _features(self, pc: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.encoder(pc, state)
