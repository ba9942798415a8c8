"""The SO(3)-equivariant conditional 1-D U-Net of EquiBot (vector FiLM).

Tensor layout inside the network: vector features [B, C, 3, L] (channel axis 1, xyz axis 2, time
last), scalar features [B, C, L]. At the boundary (``VecConditionalUnet1D.forward``):

* ``sample``         [B, L, Cv, 3]  noisy vector channels (canonical frame),
* ``scalar_sample``  [B, L, Cs]     noisy scalar channels (optional),
* ``cond``           [B, Vc, 3]     vector conditioning (encoder latent, canonical state vectors),
* ``scalar_cond``    [B, Sc0]       scalar conditioning (scalar state), joined to the timestep embedding,
* returns ``(eps_vec [B, L, Cv, 3], eps_scalar [B, L, Cs] or None)``.

Every layer is a VN layer: rotating ``sample`` and ``cond`` by R rotates ``eps_vec`` by R and leaves
``eps_scalar`` unchanged. Scale and translation are handled by the policy's canonicalisation (the
Mish nonlinearities are not homogeneous, so the network itself is not scale-equivariant).
The topology mirrors Diffusion Policy's U-Net (and the EquiBot reference), including DP's unused
first skip connection, so the parameter count and names match the reference.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .unet1d import SinusoidalPosEmb, residual_blocks
from .vn import VecConv1dBlock, VecDownsample1d, VecLinear, VecLinNormAct, VecUpsample1d


class VecConditionalResidualBlock1D(nn.Module):
    """Two VN conv blocks with vector FiLM in between, plus a residual connection.

    FiLM: ``l1 = VecLinNormAct(cond -> 2·out, Mish, gated by the scalar cond)``, then
    ``l2 = VecLinear(2·out -> out, s_out=out)`` gives a vector bias [B, out, 3] (rotates with the
    input) and an invariant scale [B, out]: ``h = scale · h + bias`` (broadcast over xyz / time).
    """

    def __init__(self, in_channels: int, out_channels: int, vec_cond_dim: int, scalar_cond_dim: int, kernel_size: int = 3, cond_predict_scale: bool = True):
        super().__init__()
        self.cond_predict_scale = cond_predict_scale
        self.blocks = nn.ModuleList(
            [VecConv1dBlock(in_channels, out_channels, kernel_size), VecConv1dBlock(out_channels, out_channels, kernel_size)]
        )
        film_channels = 2 * out_channels if cond_predict_scale else out_channels
        self.cond_encoder_l1 = VecLinNormAct(vec_cond_dim, film_channels, F.mish, s_in=scalar_cond_dim)
        self.cond_encoder_l2 = VecLinear(film_channels, out_channels, s_out=out_channels if cond_predict_scale else 0)
        self.residual_conv = (
            VecDownsample1d(in_channels, out_channels, 1, 1, 0) if in_channels != out_channels else nn.Identity()
        )

    def film(self, cond: torch.Tensor, scalar_cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """FiLM parameters from the conditioning: (bias [B, out, 3], scale [B, out] or None)."""
        h, _ = self.cond_encoder_l1(cond, scalar_cond)
        bias, scale = self.cond_encoder_l2(h)
        return bias, scale

    def forward(self, x: torch.Tensor, cond: torch.Tensor, scalar_cond: torch.Tensor,
                film: tuple[torch.Tensor, torch.Tensor | None] | None = None) -> torch.Tensor:
        """x [B, in, 3, L], cond [B, Vc, 3], scalar_cond [B, Sc] -> [B, out, 3, L].

        ``film`` may hold precomputed :meth:`film` output (then cond and scalar_cond are unused).
        """
        bias, scale = self.film(cond, scalar_cond) if film is None else film
        out = self.blocks[0](x, film=(bias, scale if self.cond_predict_scale else None))
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class VecConditionalUnet1D(nn.Module):
    """SO(3)-equivariant noise-prediction U-Net (see the module docstring for shapes).

    Args:
        input_dim: Cv, number of vector channels of the action.
        cond_dim: Vc, number of vector conditioning channels.
        scalar_input_dim: Cs, number of scalar action channels (0: none).
        scalar_cond_dim: Sc0, number of scalar conditioning channels besides the timestep embedding.
        diffusion_step_embed_dim: size of the timestep embedding.
        down_dims: channel widths of the U-Net levels.
    """

    def __init__(
        self,
        input_dim: int,
        cond_dim: int,
        scalar_input_dim: int = 0,
        scalar_cond_dim: int = 0,
        diffusion_step_embed_dim: int = 256,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 3,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        down_dims = list(down_dims)
        dsed = diffusion_step_embed_dim
        self.input_dim, self.scalar_input_dim = input_dim, scalar_input_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, 4 * dsed), nn.Mish(), nn.Linear(4 * dsed, dsed)
        )
        sc = dsed + scalar_cond_dim
        all_dims = [input_dim] + down_dims
        if scalar_input_dim > 0:
            # Noisy scalar actions enter as invariant gains on a first VN layer.
            self.scalar_fusion_module = VecLinNormAct(input_dim, down_dims[0], F.mish, s_in=scalar_input_dim)
            all_dims[0] = down_dims[0]
        in_out = list(zip(all_dims[:-1], all_dims[1:]))

        def res(cin: int, cout: int) -> VecConditionalResidualBlock1D:
            return VecConditionalResidualBlock1D(cin, cout, cond_dim, sc, kernel_size, cond_predict_scale)

        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.down_modules = nn.ModuleList()
        for i, (din, dout) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([res(din, dout), res(dout, dout), nn.Identity() if last else VecDownsample1d(dout)]))
        self.up_modules = nn.ModuleList()
        for din, dout in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([res(2 * dout, din), res(din, din), VecUpsample1d(din)]))
        d0 = down_dims[0]
        self.final_conv = nn.Sequential(VecConv1dBlock(d0, d0, kernel_size), VecDownsample1d(d0, input_dim, 1, 1, 0))
        if scalar_input_dim > 0:
            self.final_linear = VecLinear(d0, 0, s_out=scalar_input_dim)

    def _blocks(self) -> list[VecConditionalResidualBlock1D]:
        return residual_blocks(self)

    def _scalar_cond(self, timestep: torch.Tensor | int, scalar_cond: torch.Tensor | None, b: int, like: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(timestep, device=like.device).to(like.dtype).reshape(-1).expand(b)
        s_cond = self.diffusion_step_encoder(t)
        if scalar_cond is not None and scalar_cond.shape[-1] > 0:
            s_cond = torch.cat([s_cond, scalar_cond], dim=-1)
        return s_cond

    def precompute_film(self, timesteps: torch.Tensor, cond: torch.Tensor, scalar_cond: torch.Tensor | None) -> list[list]:
        """FiLM parameters of every block for each of K timesteps, in one batched pass.

        At inference the timesteps are known in advance and the FiLM layers (about 60 % of the
        weights) do not depend on the noisy sample, so computing them for all K steps at once
        reads their weights once instead of K times. Returns ``film[k][block] = (bias, scale)``.
        """
        k, b = len(timesteps), cond.shape[0]
        t = torch.as_tensor(timesteps, device=cond.device).to(cond.dtype).repeat_interleave(b)  # [K*B]
        s_cond = self.diffusion_step_encoder(t)
        if scalar_cond is not None and scalar_cond.shape[-1] > 0:
            s_cond = torch.cat([s_cond, scalar_cond.repeat(k, 1)], dim=-1)
        cond_k = cond.repeat(k, 1, 1)
        per_block = [blk.film(cond_k, s_cond) for blk in self._blocks()]
        return [
            [(bias[i * b:(i + 1) * b], None if scale is None else scale[i * b:(i + 1) * b]) for bias, scale in per_block]
            for i in range(k)
        ]

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | int,
        scalar_sample: torch.Tensor | None,
        cond: torch.Tensor,
        scalar_cond: torch.Tensor | None,
        film: list | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """See the module docstring; ``film`` is one entry of :meth:`precompute_film` (optional)."""
        b = sample.shape[0]
        s_cond = None if film is not None else self._scalar_cond(timestep, scalar_cond, b, sample)
        films = iter(film) if film is not None else None

        def res(block, h):
            return block(h, cond, s_cond, None if films is None else next(films))

        x = sample.permute(0, 2, 3, 1)  # [B, Cv, 3, L]
        if self.scalar_input_dim > 0:
            x, _ = self.scalar_fusion_module(x, scalar_sample.transpose(1, 2))
        skips = []
        for res1, res2, down in self.down_modules:
            x = res(res2, res(res1, x))
            skips.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = res(m, x)
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res(res2, res(res1, x)))
        eps_scalar = None
        if self.scalar_input_dim > 0:
            eps_scalar = self.final_linear.readout(x).transpose(1, 2)  # [B, L, Cs]
        eps_vec = self.final_conv(x).permute(0, 3, 1, 2)  # [B, L, Cv, 3]
        return eps_vec, eps_scalar
