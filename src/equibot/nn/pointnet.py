"""PointNet encoder of the Diffusion Policy (DP) baseline.

A plain (non-equivariant) PointNet with per-layer global max-pool feedback,
matching the reference ``vision/pointnet_encoder.py`` parameter layout
(``conv_in``, ``layers.i``, ``global_layers.i``, ``conv_out``), so that a
reference checkpoint loads after stripping the ``encoder.`` prefix.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PointNetEncoder"]


def _pointwise(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """Apply a kernel-size-1 ``Conv1d`` to channels-last points.

    x: [B, N, C_in] -> [B, N, C_out]. Numerically the same map as the
    convolution on [B, C_in, N], but without transposing the point cloud.
    """
    return F.linear(x, conv.weight.squeeze(-1), conv.bias)


class PointNetEncoder(nn.Module):
    """PointNet with global-feature concatenation after every local layer.

    Architecture (h = ``hidden_dim``, c = ``out_dim``, L = ``num_layers``)::

        conv_in: Conv1d(in_dim -> h, 1) + ReLU
        L times:
            layers[i]:        Conv1d(h -> h, 1) + ReLU
            concat the global max-pool over points (broadcast to every point)
            global_layers[i]: Conv1d(2h -> h, 1) + ReLU
        concat the L per-layer outputs (L*h channels)
        conv_out: Conv1d(L*h -> c, 1)
        global max-pool over points -> [B, c]

    No kNN and no centring. With h = c = 32, L = 4, in_dim = 3 it has exactly
    16,800 parameters.

    Layouts: input ``pc`` is [B, N, in_dim] (points along dim 1, xyz last);
    output is [B, out_dim]. Internally features are kept channels-last,
    [B, N, C]; the 1x1 convolutions are applied as per-point linear maps, so
    the parameters have the reference Conv1d shapes [C_out, C_in, 1].
    """

    def __init__(
        self,
        in_dim: int = 3,
        hidden_dim: int = 32,
        out_dim: int = 32,
        num_layers: int = 4,
    ) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.hidden_dim = hidden_dim
        self.out_dim = out_dim
        self.num_layers = num_layers
        self.conv_in = nn.Conv1d(in_dim, hidden_dim, 1)
        self.layers = nn.ModuleList(
            [nn.Conv1d(hidden_dim, hidden_dim, 1) for _ in range(num_layers)]
        )
        self.global_layers = nn.ModuleList(
            [nn.Conv1d(2 * hidden_dim, hidden_dim, 1) for _ in range(num_layers)]
        )
        self.conv_out = nn.Conv1d(num_layers * hidden_dim, out_dim, 1)

    def forward(self, pc: torch.Tensor) -> torch.Tensor:
        """Encode a batch of point clouds.

        pc: [B, N, in_dim] -> [B, out_dim] (invariant to the order of the N points).
        """
        if pc.dim() != 3 or pc.shape[-1] != self.in_dim:
            raise ValueError(
                f"expected pc of shape [B, N, {self.in_dim}], got {tuple(pc.shape)}"
            )
        # The concatenations of the architecture ([x, pooled] before each global layer, the L
        # outputs before conv_out) are never built: a linear map of a concatenation is the sum of
        # its blocks' maps, and the pooled block is one row per cloud, broadcast over the points.
        # This halves the global layers' products and avoids [B, N, L·h] tensors.
        h = self.hidden_dim
        x = F.relu(_pointwise(self.conv_in, pc))  # [B, N, h]
        out = None
        for i, (local, glob) in enumerate(zip(self.layers, self.global_layers)):
            x = F.relu(_pointwise(local, x))  # [B, N, h]
            w = glob.weight.squeeze(-1)  # [h, 2h]: columns for x, then for the pooled x
            pooled = F.linear(x.amax(dim=1, keepdim=True), w[:, h:], glob.bias)  # [B, 1, h]
            x = F.relu(F.linear(x, w[:, :h]) + pooled)  # [B, N, h]
            part = F.linear(x, self.conv_out.weight.squeeze(-1)[:, i * h : (i + 1) * h])  # [B, N, c]
            out = part if out is None else out.add_(part)
        return (out + self.conv_out.bias).amax(dim=1)  # [B, c]
