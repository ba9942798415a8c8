"""EquivAct's action heads: vector-neuron MLPs on per-point and on global features.

Tensor layout (as in :mod:`equibot.nn.vn`): vector features [B, C, 3, *rest] (channel axis 1, xyz
axis 2), scalar features [B, S] (one row per sample, applied to every column of ``rest``).

:class:`EquivActHead` is the pair of heads of EquivAct (Yang et al. 2023, arXiv 2310.16050), as
the authors' code builds them:

* the **per-point head** maps, for each point j, ``[f_j, z]`` (the encoder's per-point feature
  f_j [C, 3] and the shared conditioning vectors z [V, 3]) to ``out_vectors`` 3-vectors; scalar
  conditioning gates its first layer. It has no layer that mixes points, so its value at a point
  depends only on that point's feature: the caller evaluates it at just the points it reads
  (the end-effectors' nearest points), which gives the same numbers as evaluating it at every
  point and reading those columns.
* the **invariant head** maps ``[Θ_R, z]`` (the global latent [C, 3] and z) to ``out_scalars``
  rotation-invariant scalars (EquivAct's gripper head), through the VN readout of
  :class:`~equibot.nn.vn.VecLinear`.

Both are ``head_layers`` × :class:`~equibot.nn.vn.VecLinNormAct` (ReLU, width ``hidden_dim``)
followed by a :class:`~equibot.nn.vn.VecLinear`. With ``timestep_embed_dim > 0`` (the diffusion
head) a diffusion-step embedding (sinusoidal + MLP, as Diffusion Policy's U-Net) joins the scalar
conditioning of both heads.

Equivariance: rotating f, Θ_R and z by R rotates the per-point output by R and leaves the
invariant output unchanged (every layer is a VN layer; scalars enter only as invariant gains).
Scale and translation are the policy's job (it canonicalises inputs by the encoder's centroid and
scale and scales the outputs back).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .unet1d import SinusoidalPosEmb
from .vn import VecLinear, VecLinNormAct


class VecMLP(nn.Module):
    """``layers`` × VecLinNormAct(ReLU) then a VecLinear with ``v_out`` vectors / ``s_out`` scalars.

    ``forward(v [B, v_in, 3, *rest], s [B, s_in] or None) -> (v_out [B, v_out, 3, *rest] or None,
    s_out [B, s_out] or None)``; ``s`` (needed iff ``s_in > 0``) gates the first layer's vectors.
    ``s_out`` needs ``rest`` empty (one readout per sample).
    """

    def __init__(self, v_in: int, hidden_dim: int, layers: int, v_out: int = 0, s_in: int = 0, s_out: int = 0):
        super().__init__()
        if layers < 1:
            raise ValueError(f"a VecMLP needs at least one hidden layer, got layers={layers}")
        if v_out <= 0 and s_out <= 0:
            raise ValueError("a VecMLP needs vector or scalar outputs (v_out > 0 or s_out > 0)")
        self.s_in = s_in
        self.hidden = nn.ModuleList(
            [VecLinNormAct(v_in, hidden_dim, F.relu, s_in=s_in)]
            + [VecLinNormAct(hidden_dim, hidden_dim, F.relu) for _ in range(layers - 1)]
        )
        self.out = VecLinear(hidden_dim, v_out, s_out=s_out)

    def forward(self, v: torch.Tensor, s: torch.Tensor | None = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        h, _ = self.hidden[0](v, s if self.s_in else None)
        for layer in self.hidden[1:]:
            h, _ = layer(h)
        return self.out(h)


class EquivActHead(nn.Module):
    """EquivAct's per-point vector head and invariant scalar head (see the module docstring).

    Args:
        feat_dim: C, channels of the per-point feature and of the global latent.
        cond_dim: V, conditioning vectors z shared by both heads (may be 0).
        scalar_cond_dim: S, scalar conditioning (may be 0).
        out_vectors: 3-vectors the per-point head predicts at each point.
        out_scalars: invariant scalars the invariant head predicts (0: no invariant head).
        hidden_dim / head_layers: width and number of hidden VN layers of each head.
        timestep_embed_dim: size of the diffusion-step embedding (0: no timestep input).

    ``forward(point_feat [B, C, 3, E], global_feat [B, C, 3], z [B, V, 3], s [B, S] or None,
    timestep [B] or a 0-d tensor or None) -> (vectors [B, out_vectors, 3, E], scalars [B,
    out_scalars] or None)``: the per-point head at E points, the invariant head once per sample.
    """

    def __init__(self, feat_dim: int, cond_dim: int, scalar_cond_dim: int, out_vectors: int, out_scalars: int,
                 hidden_dim: int, head_layers: int, timestep_embed_dim: int = 0):
        super().__init__()
        if out_vectors <= 0:
            raise ValueError("EquivActHead needs at least one vector output")
        self.cond_dim, self.scalar_cond_dim, self.timestep_embed_dim = cond_dim, scalar_cond_dim, timestep_embed_dim
        d = timestep_embed_dim
        if d:
            self.diffusion_step_encoder = nn.Sequential(SinusoidalPosEmb(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        s_in = scalar_cond_dim + d
        self.point_head = VecMLP(feat_dim + cond_dim, hidden_dim, head_layers, v_out=out_vectors, s_in=s_in)
        self.scalar_head = (
            VecMLP(feat_dim + cond_dim, hidden_dim, head_layers, v_out=0, s_in=s_in, s_out=out_scalars) if out_scalars > 0 else None
        )

    def forward(self, point_feat: torch.Tensor, global_feat: torch.Tensor, z: torch.Tensor, s: torch.Tensor | None = None,
                timestep: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, _, _, e = point_feat.shape
        if z.shape[1] != self.cond_dim:
            raise ValueError(f"EquivActHead was built for {self.cond_dim} conditioning vectors, got {z.shape[1]}")
        scalars = [] if s is None or s.shape[1] == 0 else [s]
        if self.timestep_embed_dim:
            if timestep is None:
                raise ValueError("this head predicts diffusion noise and needs the timestep")
            t = torch.as_tensor(timestep, device=point_feat.device).to(point_feat.dtype).reshape(-1).expand(b)
            scalars.append(self.diffusion_step_encoder(t))
        s_all = torch.cat(scalars, dim=1) if scalars else None
        v_in = torch.cat([point_feat, z[..., None].expand(-1, -1, -1, e)], dim=1)
        vectors, _ = self.point_head(v_in, s_all)
        out_scalars = None
        if self.scalar_head is not None:
            _, out_scalars = self.scalar_head(torch.cat([global_feat, z], dim=1), s_all)
        return vectors, out_scalars
