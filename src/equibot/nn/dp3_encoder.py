"""DP3's point-cloud encoder (Ze et al. 2024, "3D Diffusion Policy") and its SO(3)-equivariant form.

Tensor layout: clouds are [B, N, 3] (points along dim 1, xyz last); plain features are [B, N, C]
(channels last); vector features are [B, C, 3, N] (channel axis 1, xyz axis 2, points last), as in
:mod:`equibot.nn.vn`.

* :class:`DP3PointEncoder` — DP3's ``PointNetEncoderXYZ``: a per-point MLP (widths 64, 128, 256 in
  DP3) with LayerNorm + ReLU after every linear layer, a max-pool over points and a final
  projection (Linear + LayerNorm) to ``out_dim`` (64 in DP3). No T-Net, no kNN, no centring.
* :class:`DP3Encoder` — the observation encoder of the DP3 baseline: the cloud feature above,
  concatenated with the state through DP3's state MLP (Linear -> ReLU -> Linear, 64 -> 64).
* :class:`VecDP3Backbone` — "DP3 w/ Equivariance": the same structure with vector-neuron layers
  (:class:`equibot.nn.vn.VecLinear`, :class:`VecLayerNorm`, the VN-ReLU of
  :class:`equibot.nn.vn.VecActivation`) and a VN max-pool (:class:`VecMaxPool`), so
  ``backbone(x R^T) = backbone(x) R^T``. It is a backbone for
  :class:`equibot.nn.sim3_encoder.SIM3Encoder`, which adds the translation and scale
  canonicalisation. Its first layer reads each point's kNN edge features (three vector channels
  per edge: x̂_i × x_j, x_j − x_i, x_i, averaged over the k neighbours after the layer), the input
  layer of the VN-PointNet of Deng et al. 2021 and of EquiBot's encoder, instead of the point
  alone. A point alone is one vector channel, and every per-point VN layer maps one vector x to
  a multiple of it, so a plain VN port of DP3's MLP computes per-point features that are fixed
  multiples of x̂ (its LayerNorm removes |x|): every point's projection in the max-pool is the same
  number, and which point the pool picks is decided by rounding.
  Exact up to ties in the pool's arg-max and floating-point rounding.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .sim3_encoder import edge_features
from .vn import NORM_EPS, VecActivation, VecLinear, VecLinNormAct, _xyz_dot, edge_lin_act_mean


def _mlp_layers(in_dim: int, dims: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for d in dims:
        layers += [nn.Linear(in_dim, d), nn.LayerNorm(d), nn.ReLU()]
        in_dim = d
    return nn.Sequential(*layers)


class DP3PointEncoder(nn.Module):
    """DP3's point encoder: ``forward(pc [B, N, in_dim]) -> [B, out_dim]`` (permutation-invariant).

    ``mlp`` = (Linear -> LayerNorm -> ReLU) per width of ``dims``; max over points;
    ``final_projection`` = Linear(dims[-1] -> out_dim) -> LayerNorm.
    """

    def __init__(self, in_dim: int = 3, dims: Sequence[int] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        self.in_dim = in_dim
        self.mlp = _mlp_layers(in_dim, dims)
        self.final_projection = nn.Sequential(nn.Linear(dims[-1], out_dim), nn.LayerNorm(out_dim))

    def forward(self, pc: torch.Tensor) -> torch.Tensor:
        if pc.dim() != 3 or pc.shape[-1] != self.in_dim:
            raise ValueError(f"expected pc of shape [B, N, {self.in_dim}], got {tuple(pc.shape)}")
        return self.final_projection(self.mlp(pc).amax(dim=1))


class DP3Encoder(nn.Module):
    """DP3's observation encoder: ``forward(pc [B, N, 3], state [B, S]) -> [B, out_dim + state_dims[-1]]``,
    the cloud feature of :class:`DP3PointEncoder` then the state feature.

    ``state_mlp`` = Linear(S -> state_dims[0]) -> ReLU -> ... -> Linear(-> state_dims[-1]), no
    activation after the last layer (DP3's ``create_mlp``).
    """

    def __init__(self, state_dim: int, point_dims: Sequence[int] = (64, 128, 256), out_dim: int = 64,
                 state_dims: Sequence[int] = (64, 64)):
        super().__init__()
        self.point = DP3PointEncoder(3, point_dims, out_dim)
        layers: list[nn.Module] = []
        d = state_dim
        for i, width in enumerate(state_dims):
            layers.append(nn.Linear(d, width))
            if i < len(state_dims) - 1:
                layers.append(nn.ReLU())
            d = width
        self.state_mlp = nn.Sequential(*layers)
        self.out_dim = out_dim + d

    def forward(self, pc: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.point(pc), self.state_mlp(state)], dim=-1)


class VecLayerNorm(nn.Module):
    """LayerNorm of vector features over channels, acting on their norms.

    ``v`` [B, C, 3, *rest] -> ``v_c · LN(|v|)_c / |v_c|`` where LN (with affine weights) normalises
    the C norms of each point (norms below ``NORM_EPS`` read as ``NORM_EPS``): rotations leave the
    norms, hence the gains, unchanged, so the layer commutes with them. A zero vector stays zero.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(channels)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        # |v| as three slice products (_xyz_dot): a norm over the strided xyz axis is several times
        # slower on CPU; norms below NORM_EPS read as NORM_EPS, which keeps the square root's
        # gradient finite at a zero vector.
        norms = _xyz_dot(v, v).clamp_min(NORM_EPS**2).sqrt()  # [B, C, 1, *rest]
        gains = self.norm(norms.squeeze(2).movedim(1, -1)).movedim(-1, 1).unsqueeze(2) / norms
        return v * gains


class VecMaxPool(nn.Module):
    """VN max-pool over points: per channel, the point's vector with the largest projection on a
    learned direction (Deng et al. 2021). ``v`` [B, C, 3, N] -> [B, C, 3].

    The direction ``d = W v`` rotates with ``v``, so the projections and the chosen points are
    rotation-invariant and the output rotates with the input. The choice takes no gradient (as a
    max-pool's does not); the chosen vectors do.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.direction = VecLinear(channels, channels)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        d = self.direction(v)[0]
        idx = _xyz_dot(v, d).squeeze(2).argmax(dim=-1)  # [B, C]
        return v.gather(3, idx[:, :, None, None].expand(-1, -1, 3, 1)).squeeze(-1)


class VecDP3Backbone(nn.Module):
    """SO(3)-equivariant DP3 point encoder: ``forward(x [B, N, 3]) -> (latent [B, c, 3], None)``.

    ``x`` is a centred cloud (:class:`equibot.nn.sim3_encoder.SIM3Encoder` centres and scales it).
    First width of ``dims``: ``edge_in`` = VecLinear(3 -> dims[0]) -> VN-ReLU on every edge of the
    ``knn``-nearest-neighbour graph (:func:`equibot.nn.sim3_encoder.edge_features`), the mean over
    the k neighbours, then :class:`VecLayerNorm`; each further width w: VecLinear -> VecLayerNorm ->
    VN-ReLU (learned direction); then :class:`VecMaxPool`; then ``final_projection`` =
    VecLinear(dims[-1] -> c) -> :class:`VecLayerNorm`. Vector paths carry no bias. The output pair
    matches :class:`equibot.nn.sim3_encoder.VecPointNet`'s (no per-point features).
    """

    def __init__(self, dims: Sequence[int] = (64, 128, 256), latent_dim: int = 32, knn: int = 8):
        super().__init__()
        if not dims:
            raise ValueError("dims must name at least one layer width")
        self.knn = knn
        self.edge_in = VecLinNormAct(3, dims[0], F.relu)
        self.edge_norm = VecLayerNorm(dims[0])
        layers: list[nn.Module] = []
        c = dims[0]
        for d in dims[1:]:
            layers += [VecLinear(c, d), VecLayerNorm(d), VecActivation(d, F.relu)]
            c = d
        self.mlp = nn.ModuleList(layers)
        self.pool = VecMaxPool(c)
        self.final_linear = VecLinear(c, latent_dim)
        self.final_norm = VecLayerNorm(latent_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, None]:
        if x.dim() != 3 or x.shape[-1] != 3:
            raise ValueError(f"expected a cloud of shape [B, N, 3], got {tuple(x.shape)}")
        v = edge_lin_act_mean(edge_features(x, self.knn), self.edge_in).permute(0, 2, 3, 1)  # [B, dims[0], 3, N]
        v = self.edge_norm(v)
        for layer in self.mlp:
            v = layer(v)[0] if isinstance(layer, VecLinear) else layer(v)
        return self.final_norm(self.final_linear(self.pool(v))[0]), None
