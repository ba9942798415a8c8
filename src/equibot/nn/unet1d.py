"""Conditional 1-D temporal U-Net of Diffusion Policy (Chi et al.), DP baseline.

Module structure and parameter names follow the reference
``policies/utils/diffusion/conditional_unet1d.py`` / ``conv1d_components.py``,
so a reference checkpoint loads after stripping the ``noise_pred_net.`` prefix.

Layouts: at the boundary of :class:`ConditionalUnet1D` the action sequence is
[B, T, C] (time second, action dims last); every block inside works on
[B, C, T] (channels second, time last), as ``nn.Conv1d`` expects. The convolutions are
:class:`~equibot.nn.conv1d.GemmConv1d` and the upsampling ``GemmConvTranspose1d`` (``nn.Conv1d`` /
``nn.ConvTranspose1d`` parameters, computed as im2col + one matrix product or its mirror image,
much faster in training for these short sequences).
"""

from __future__ import annotations

import math
from typing import Sequence, Union

import torch
from torch import nn

from .conv1d import GemmConv1d, GemmConvTranspose1d

__all__ = [
    "SinusoidalPosEmb",
    "Conv1dBlock",
    "Downsample1d",
    "Upsample1d",
    "ConditionalResidualBlock1D",
    "ConditionalUnet1D",
    "residual_blocks",
]


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of (diffusion) timesteps.

    x: [B] -> [B, dim] (x's dtype if floating, else float32) = cat[sin(x f), cos(x f)] with
    half = dim // 2 and f_i = exp(-ln(10^4) * i / (half - 1)), i < half.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4:
            raise ValueError("SinusoidalPosEmb needs dim >= 4")
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000.0) / (half - 1)
        dtype = x.dtype if x.is_floating_point() else torch.float32
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=dtype) * -scale)
        arg = x.to(dtype)[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d(k, padding k//2) -> GroupNorm(n_groups) -> Mish.

    x: [B, in_channels, T] -> [B, out_channels, T].
    """

    def __init__(self, inp_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8) -> None:
        super().__init__()
        self.block = nn.Sequential(
            GemmConv1d(inp_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class Downsample1d(nn.Module):
    """Strided Conv1d(dim, dim, 3, 2, 1): [B, dim, T] -> [B, dim, ceil(T/2)]."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = GemmConv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    """ConvTranspose1d(dim, dim, 4, 2, 1): [B, dim, T] -> [B, dim, 2T]."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = GemmConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM conditioning in between, plus a residual path.

    out = blocks[1](FiLM(blocks[0](x), cond)) + residual_conv(x), where FiLM is
    ``h + bias`` (cond_predict_scale=False) or ``scale * h + bias``
    (cond_predict_scale=True), with (scale, bias) = cond_encoder(cond).

    x: [B, in_channels, T], cond: [B, cond_dim] -> [B, out_channels, T].
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = False,
    ) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.cond_predict_scale = cond_predict_scale
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups=n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups=n_groups),
            ]
        )
        cond_channels = 2 * out_channels if cond_predict_scale else out_channels
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels))
        self.residual_conv = (
            GemmConv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None, embed: torch.Tensor | None = None) -> torch.Tensor:
        """``embed`` may hold a precomputed ``cond_encoder(cond)`` (then ``cond`` is unused)."""
        out = self.blocks[0](x)
        if embed is None:
            embed = self.cond_encoder(cond)  # [B, out] or [B, 2*out]
        if self.cond_predict_scale:
            embed = embed.view(embed.shape[0], 2, self.out_channels, 1)
            out = embed[:, 0] * out + embed[:, 1]
        else:
            out = out + embed.unsqueeze(-1)
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


def residual_blocks(unet: nn.Module) -> list[nn.Module]:
    """Every residual block of a U-Net with DP's topology (``down_modules`` and ``up_modules`` of
    [res, res, resample], ``mid_modules`` of res), in the order its forward pass uses them: the
    order of the FiLM parameters that ``precompute_film`` returns."""
    out = []
    for res1, res2, _ in unet.down_modules:
        out += [res1, res2]
    out += list(unet.mid_modules)
    for res1, res2, _ in unet.up_modules:
        out += [res1, res2]
    return out


TimestepLike = Union[int, float, torch.Tensor]


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's conditional temporal U-Net (global conditioning only).

    Topology (d = down_dims, in_out = pairs of [input_dim, *d]):

    * ``diffusion_step_encoder``: SinusoidalPosEmb(dsed) -> Linear(dsed, 4 dsed)
      -> Mish -> Linear(4 dsed, dsed). The FiLM condition of every residual
      block is cat[timestep embedding, global_cond] (dsed + global_cond_dim).
    * ``down_modules[i]`` = [res(din->dout), res(dout->dout), Downsample1d(dout)
      or Identity at the last level]; the output of each level's second res
      block is kept as a skip.
    * ``mid_modules`` = 2 x res(d[-1] -> d[-1]).
    * ``up_modules[i]`` over reversed(in_out[1:]) = [res(2 dout -> din),
      res(din -> din), Upsample1d(din)] applied to cat[x, skip]; every up
      level upsamples (as in DP, whose last-level test never triggers).
    * ``final_conv`` = Conv1dBlock(d[0], d[0]) -> Conv1d(d[0], input_dim, 1).

    Layouts: ``sample`` [B, T, input_dim] -> output [B, T, input_dim]; inside,
    features are [B, C, T]. T must be divisible by 2^(len(down_dims) - 1).

    With input_dim=14, global_cond_dim=116, dsed=116, down_dims=(256, 512, 1024)
    and cond_predict_scale=False it has exactly 40,117,202 parameters.
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = False,
    ) -> None:
        super().__init__()
        down_dims = list(down_dims)
        all_dims = [input_dim] + down_dims
        dsed = diffusion_step_embed_dim
        self.input_dim = input_dim
        self.global_cond_dim = global_cond_dim

        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed),
            nn.Linear(dsed, dsed * 4),
            nn.Mish(),
            nn.Linear(dsed * 4, dsed),
        )
        cond_dim = dsed + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:]))

        def res(cin: int, cout: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(
                cin,
                cout,
                cond_dim=cond_dim,
                kernel_size=kernel_size,
                n_groups=n_groups,
                cond_predict_scale=cond_predict_scale,
            )

        mid_dim = all_dims[-1]
        self.mid_modules = nn.ModuleList([res(mid_dim, mid_dim), res(mid_dim, mid_dim)])

        self.down_modules = nn.ModuleList()
        for ind, (din, dout) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        res(din, dout),
                        res(dout, dout),
                        Downsample1d(dout) if not is_last else nn.Identity(),
                    ]
                )
            )

        self.up_modules = nn.ModuleList()
        for din, dout in reversed(in_out[1:]):
            self.up_modules.append(
                nn.ModuleList([res(dout * 2, din), res(din, din), Upsample1d(din)])
            )

        start_dim = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start_dim, start_dim, kernel_size=kernel_size, n_groups=n_groups),
            GemmConv1d(start_dim, input_dim, 1),
        )

    def _blocks(self) -> list[ConditionalResidualBlock1D]:
        return residual_blocks(self)

    def _cond(self, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """cat[timestep embedding, global_cond]: timestep [B], global_cond [B, G] -> [B, dsed + G]."""
        return torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)

    def precompute_film(self, timesteps: torch.Tensor, global_cond: torch.Tensor) -> list[list[torch.Tensor]]:
        """The FiLM embeddings of every block for each of K timesteps, in one batched pass:
        ``film[k][block]`` [B, out] (or [B, 2*out] with ``cond_predict_scale``); see ``forward``."""
        k, b = len(timesteps), global_cond.shape[0]
        t = torch.as_tensor(timesteps, device=global_cond.device).to(global_cond.dtype).repeat_interleave(b)
        cond = self._cond(t, global_cond.repeat(k, 1))  # [K*B, dsed + G]
        # cond_encoder = (Mish, Linear): the Linear reads its weights once for all K steps' rows
        per_block = [blk.cond_encoder(cond) for blk in self._blocks()]
        return [[e[i * b:(i + 1) * b] for e in per_block] for i in range(k)]

    def forward(
        self,
        sample: torch.Tensor,
        timestep: TimestepLike,
        global_cond: torch.Tensor,
        film: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Predict the noise (or sample) for a noisy action sequence.

        sample: [B, T, input_dim]; timestep: int / float, 0-d tensor or [B]
        tensor; global_cond: [B, global_cond_dim]; film: optionally this
        timestep's entry of :meth:`precompute_film`. Returns [B, T, input_dim].
        """
        B = sample.shape[0]
        x = sample.transpose(1, 2)  # [B, C, T]
        cond = None
        if film is None:
            timestep = torch.as_tensor(timestep, device=sample.device).to(sample.dtype)
            cond = self._cond(timestep.reshape(-1).expand(B), global_cond)  # [B, dsed + global_cond_dim]
        embeds = iter(film) if film is not None else None

        def res(block: ConditionalResidualBlock1D, h: torch.Tensor) -> torch.Tensor:
            return block(h, cond, None if embeds is None else next(embeds))

        skips = []
        for resnet, resnet2, downsample in self.down_modules:
            x = res(resnet2, res(resnet, x))
            skips.append(x)
            x = downsample(x)

        for mid in self.mid_modules:
            x = res(mid, x)

        for resnet, resnet2, upsample in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res(resnet2, res(resnet, x)))

        x = self.final_conv(x)  # [B, input_dim, T]
        return x.transpose(1, 2)  # [B, T, input_dim]
