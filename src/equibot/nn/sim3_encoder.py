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
from .vn import NORM_EPS, VecLinear, VecLinNormAct, _channel_matmul, edge_lin_act_mean, point_lin_act


def edge_features(x: torch.Tensor, k: int) -> torch.Tensor:
    """kNN graph features of a centred cloud: [B, N, 3] -> [B, N, k, 3ch, 3] (edge layout).

    Channels: x̂_i × x_j (x̂_i the unit direction of x_i from the centroid, x_j the neighbour's
    position), x_j − x_i, and x_i. The kNN set includes the point itself. As a VN tensor this is
    ``feats.permute(0, 3, 4, 1, 2)`` = [B, 3ch, 3, N, k]; the edge layout avoids that copy.
    """
    idx = knn(x, k)
    nbrs = gather_neighbours(x, idx)  # [B, N, k, 3]
    xi = x[:, :, None, :].expand_as(nbrs)
    xi_hat = F.normalize(xi, dim=-1, eps=NORM_EPS)
    cross = torch.cross(xi_hat, nbrs, dim=-1)
    return torch.stack([cross, nbrs - xi, xi], dim=3)  # [B, N, k, 3ch, 3]


def lin_act_with_pooled(layer: VecLinNormAct, y: torch.Tensor, y_mean: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``layer(cat[y, mean_N(y) broadcast])`` without building the concatenation.

    y [B, h, 3, N] (and its mean over N, [B, h, 3], if the caller has it) -> (out [B, h_out, 3, N],
    out's mean over N). The linear part splits as W_local·y + W_global·mean(y).
    """
    h = y.shape[1]
    w = layer.lin.weight
    pooled = _channel_matmul(w[:, h:], y.mean(dim=-1) if y_mean is None else y_mean)  # [B, h_out, 3]
    return point_lin_act(y, w[:, :h], layer.act.lin_dir.weight, layer.act_fn, bias=pooled)


class VecPointNet(nn.Module):
    """Vector-neuron PointNet: one kNN edge layer, then local/global layers with mean pooling.

    ``forward(x [B, N, 3]) -> (latent [B, c, 3], per_point [B, c, 3, N] or None)``; the per-point
    features are computed only with ``return_per_point=True`` (the policy needs just the latent,
    and the mean over points commutes with the final linear layer).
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

    def forward(self, x: torch.Tensor, return_per_point: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        feats = edge_features(x, self.knn)
        # conv_in on every edge, averaged over the k neighbours: [B, h, 3, N]
        y = edge_lin_act_mean(feats, self.conv_in).permute(0, 2, 3, 1).contiguous()
        outs, means = [], []
        for local, glob in zip(self.layers, self.global_layers):
            y_local, y_local_mean = point_lin_act(y, local.lin.weight, local.act.lin_dir.weight, local.act_fn)
            y, y_mean = lin_act_with_pooled(glob, y_local, y_local_mean)
            outs.append(y)
            means.append(y_mean)
        if return_per_point:
            per_point = self.conv_out(torch.cat(outs, dim=1))[0]  # [B, c, 3, N]
            return per_point.mean(dim=-1), per_point
        # The mean over points commutes with the (linear) output layer.
        return self.conv_out(torch.cat(means, dim=1))[0], None


class SIM3Encoder(nn.Module):
    """Canonicalise a cloud (centroid, mean radius) and encode it with :class:`VecPointNet`.

    ``forward(pc [B, N, 3], target_norm, fixed_scale=1.0) -> dict`` with

    * ``so3``    [B, c, 3]  rotation-equivariant latent,
    * ``inv``    [B, c]     invariant latent (sum over xyz of ``fc_inv(so3) ⊙ so3``),
    * ``center`` [B, 3]     centroid,
    * ``scale``  [B]        mean distance to the centroid divided by ``target_norm``, so that the
                            backbone always sees a cloud of mean radius ``target_norm``.

    Switches for other encoders and the ablations (keyword-only; the defaults are EquiBot's):

    * ``backbone``: another module in place of :class:`VecPointNet`, called on the canonical cloud
      [B, N, 3] and returning ``(latent [B, c, 3], ...)`` or a plain tensor ``[B, 3c]`` (read as c
      vectors; then ``so3`` and ``inv`` carry no guarantee);
    * ``center=False``: ``center`` is 0 (no centring; the scale is still measured about the
      centroid), so the encoder is no longer translation-equivariant;
    * ``scale=False``: ``scale`` is the constant ``fixed_scale`` for every cloud, so it is no longer
      scale-equivariant.
    """

    def __init__(self, hidden_dim: int = 32, latent_dim: int = 32, num_layers: int = 4, knn: int = 8, *,
                 backbone: nn.Module | None = None, center: bool = True, scale: bool = True):
        super().__init__()
        self.backbone = VecPointNet(hidden_dim, latent_dim, num_layers, knn) if backbone is None else backbone
        self.fc_inv = VecLinear(latent_dim, latent_dim)
        self.centers, self.scales = center, scale

    def forward(self, pc: torch.Tensor, target_norm: float | torch.Tensor = 1.0,
                fixed_scale: float = 1.0) -> dict[str, torch.Tensor]:
        centroid = pc.mean(dim=1)  # [B, 3]
        x = pc - centroid[:, None]
        if self.scales:
            radius = x.norm(dim=-1).mean(dim=1)  # [B]
            # The policy rejects degenerate clouds with a clear message before this point; the clamp
            # only keeps a direct caller from dividing by zero.
            scale = radius.clamp_min(torch.finfo(pc.dtype).tiny) / target_norm
        else:
            scale = pc.new_full(pc.shape[:1], float(fixed_scale))
        if self.centers:
            center = centroid
        else:
            center, x = torch.zeros_like(centroid), pc
        out = self.backbone(x / scale[:, None, None])
        so3 = out[0] if isinstance(out, tuple) else out
        if so3.dim() == 2:
            so3 = so3.reshape(so3.shape[0], -1, 3)
        inv = (self.fc_inv(so3)[0] * so3).sum(dim=2)
        return {"so3": so3, "inv": inv, "center": center, "scale": scale}
