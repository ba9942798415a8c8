"""The SIM(3)-equivariant point-cloud encoder of EquiBot (a vector-neuron PointNet).

Tensor layout: the input cloud is [B, N, 3] (world frame). Inside the backbone, vector features
are [B, C, 3, N] (channel axis 1, xyz axis 2, points last) and edge features [B, C, 3, N, k].

Equivariance: for g = (R, t, s) acting on the cloud,

* ``center`` -> s R center + t, ``scale`` -> s · scale (both computed before the backbone),
* ``so3`` -> R so3 and ``inv`` -> inv, because the backbone sees the cloud centred and rescaled to
  a fixed mean radius (``target_norm``), and every backbone layer is rotation-equivariant.

The cross-product edge channel makes the encoder SO(3)- but not O(3)-equivariant (reflections are
not a symmetry). Exactness holds up to kNN ties (duplicated points) and floating-point rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .knn import gather_neighbours, knn
from .vn import NORM_EPS, VecLinear, VecLinNormAct


def edge_features(x: torch.Tensor, k: int) -> torch.Tensor:
    """kNN graph features of a centred cloud: [B, N, 3] -> [B, 3, 3, N, k].

    Channels: x̂_i × x_j (x̂_i the unit direction of x_i from the centroid, x_j the neighbour's
    position), x_j − x_i, and x_i. The kNN set includes the point itself.
    """
    idx = knn(x, k)
    nbrs = gather_neighbours(x, idx)  # [B, N, k, 3]
    xi = x[:, :, None, :].expand_as(nbrs)
    xi_hat = F.normalize(xi, dim=-1, eps=NORM_EPS)
    cross = torch.cross(xi_hat, nbrs, dim=-1)
    feats = torch.stack([cross, nbrs - xi, xi], dim=1)  # [B, 3ch, N, k, 3]
    return feats.permute(0, 1, 4, 2, 3)  # [B, 3ch, 3, N, k]


class VecPointNet(nn.Module):
    """Vector-neuron PointNet: one kNN edge layer, then local/global layers with mean pooling.

    ``forward(x [B, N, 3]) -> (latent [B, c, 3], per_point [B, c, 3, N])``.
    """

    def __init__(self, hidden_dim: int = 32, latent_dim: int = 32, num_layers: int = 4, knn: int = 8):
        super().__init__()
        self.knn = knn
        relu = F.relu
        self.conv_in = VecLinNormAct(3, hidden_dim, relu)
        self.layers = nn.ModuleList([VecLinNormAct(hidden_dim, hidden_dim, relu) for _ in range(num_layers)])
        self.global_layers = nn.ModuleList([VecLinNormAct(2 * hidden_dim, hidden_dim, relu) for _ in range(num_layers)])
        self.conv_out = VecLinear(num_layers * hidden_dim, latent_dim)
        # Present in the reference architecture and its checkpoints but never used in its forward
        # pass; kept so that parameter counts and reference checkpoints match. It gets no gradient.
        self.fc_inv = VecLinear(latent_dim, 3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats = edge_features(x, self.knn)
        y = self.conv_in(feats)[0].mean(dim=-1)  # [B, h, 3, N]
        outs = []
        for local, glob in zip(self.layers, self.global_layers):
            y = local(y)[0]
            pooled = y.mean(dim=-1, keepdim=True).expand_as(y)
            y = glob(torch.cat([y, pooled], dim=1))[0]
            outs.append(y)
        per_point = self.conv_out(torch.cat(outs, dim=1))[0]  # [B, c, 3, N]
        return per_point.mean(dim=-1), per_point


class SIM3Encoder(nn.Module):
    """Canonicalise a cloud (centroid, mean radius) and encode it with :class:`VecPointNet`.

    ``forward(pc [B, N, 3], target_norm) -> dict`` with

    * ``so3``    [B, c, 3]  rotation-equivariant latent,
    * ``inv``    [B, c]     invariant latent (sum over xyz of ``fc_inv(so3) ⊙ so3``),
    * ``center`` [B, 3]     centroid,
    * ``scale``  [B]        mean distance to the centroid divided by ``target_norm``, so that the
                            backbone always sees a cloud of mean radius ``target_norm``.
    """

    def __init__(self, hidden_dim: int = 32, latent_dim: int = 32, num_layers: int = 4, knn: int = 8):
        super().__init__()
        self.backbone = VecPointNet(hidden_dim, latent_dim, num_layers, knn)
        self.fc_inv = VecLinear(latent_dim, latent_dim)

    def forward(self, pc: torch.Tensor, target_norm: float | torch.Tensor = 1.0) -> dict[str, torch.Tensor]:
        center = pc.mean(dim=1)  # [B, 3]
        x = pc - center[:, None]
        radius = x.norm(dim=-1).mean(dim=1)  # [B]
        # The policy rejects degenerate clouds with a clear message before this point; the clamp
        # only keeps a direct caller from dividing by zero.
        scale = radius.clamp_min(torch.finfo(pc.dtype).tiny) / target_norm
        so3, _ = self.backbone(x / scale[:, None, None])
        inv = (self.fc_inv(so3)[0] * so3).sum(dim=2)
        return {"so3": so3, "inv": inv, "center": center, "scale": scale}
