"""The ``"fewcol"`` inference backend's layer swap: the network's layers, computed on the ops of
:mod:`equibot.kernels.fewcol` where a call is eligible.

:func:`install` changes the class of every layer of a network that has a kernel form (in place, to
a subclass defined here: same parameters, names and state dict) and nothing else; the layers in
:mod:`equibot.nn` do not know about it. Each swapped ``forward`` runs a call on the kernel when it
is eligible and otherwise the layer's own (torch) code:

* eligible: gradients disabled, one torch thread (the kernel is single-threaded), not under
  ``torch.compile``, float32 CPU tensors; for a product, a weight of at least
  :data:`~equibot.kernels.fewcol.MIN_WEIGHT_ELEMS` elements meeting at most
  :data:`~equibot.kernels.fewcol.MAX_COLUMNS` columns (batch 1 of the U-Nets); for the stride-1
  convolutions' one-pass columns, batch 1;
* swapped (``SWAPS``): ``nn.Linear`` (the FiLM and timestep layers, inputs [R, in]),
  :class:`~equibot.nn.vn.VecLinear` (its vector product), :class:`~equibot.nn.vn.VecActivation`
  and :class:`~equibot.nn.vn.VecConv1dBlock` (the VN nonlinearity, with the U-Net's FiLM),
  :class:`~equibot.nn.vn.VecDownsample1d` / :class:`~equibot.nn.vn.VecUpsample1d` and
  :class:`~equibot.nn.conv1d.GemmConv1d` / :class:`~equibot.nn.conv1d.GemmConvTranspose1d` (the
  temporal convolutions).

The products read panel-packed copies of the weights (:func:`~equibot.kernels.fewcol.pack`),
made on first use and cached on the layer (not in its state dict; remade when the parameter is
updated in place or replaced), so memory grows by about the size of the eligible weights. Results
equal the torch layers' up to float32 rounding (another summation order), not bit for bit.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..nn import conv1d, vn
from . import fewcol
from .fewcol import OPS

__all__ = ["install", "SWAPS", "active"]


def active() -> bool:
    """Whether calls may run on the kernel now (grad mode, threads, compilation)."""
    return not torch.is_grad_enabled() and torch.get_num_threads() == 1 and not torch.compiler.is_compiling()


def _f32(*tensors: torch.Tensor) -> bool:
    return all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors)


def _product(module: nn.Module, key: str, param: torch.Tensor, weight: Callable[[], torch.Tensor], out_rows: int,
             x: torch.Tensor) -> torch.Tensor | None:
    """``weight()`` [out_rows, K] (``param``, a view of it or a rearranged copy with as many
    elements) @ x [K, n] on the kernel, or None when not eligible. The packed copy is cached on
    ``module`` under ``key``, so ``weight()`` runs once per packing, not per call."""
    n = x.shape[1]
    if (x.dim() != 2 or not 1 <= n <= min(fewcol.MAX_COLUMNS, fewcol.KERNEL_COLUMNS)
            or param.numel() < fewcol.MIN_WEIGHT_ELEMS or not _f32(param, x)):
        return None
    rows = fewcol.panel_rows(n)
    cache = module.__dict__.setdefault("_fewcol_panels", {})
    stamp = (param._version, param.data_ptr())
    hit = cache.get((key, rows))
    if hit is None or hit[0] != stamp:
        hit = cache[(key, rows)] = (stamp, fewcol.pack(weight().detach(), n))
    return OPS["matmul"](hit[1], x, out_rows)


def _channel_product(module: nn.Module, weight: torch.Tensor, v: torch.Tensor) -> torch.Tensor | None:
    """:func:`equibot.nn.vn._channel_matmul` (``weight`` [O, I] on the channel axis of v [B, I, *rest])
    on the kernel for its few-column form (B·M columns, M = prod(rest) < O), or None."""
    b, c = v.shape[:2]
    o = weight.shape[0]
    x = v.reshape(b, c, -1)
    m = x.shape[-1]
    if m >= o:
        return None
    out = _product(module, "weight", weight, lambda: weight, o, x.transpose(0, 1).reshape(c, b * m))
    return None if out is None else out.view(o, b, m).transpose(0, 1).reshape(b, o, *v.shape[2:])


def _vn_act(q: torch.Tensor, k: torch.Tensor, act, scale: torch.Tensor | None = None,
            bias: torch.Tensor | None = None) -> torch.Tensor | None:
    """The VN nonlinearity (then ``scale · out + bias``) of q, k [B, C, 3, *rest] in one C pass, or None."""
    code = fewcol.ACTIVATIONS.get(act)
    extra = [t for t in (scale, bias) if t is not None]
    if code is None or q.shape != k.shape or q.dim() < 3 or not _f32(q, k, *extra):
        return None
    return OPS["vn_act"](q, k, code, vn.NORM_EPS, scale, bias)


def _conv_same(module: nn.Module, x: torch.Tensor, weight: torch.Tensor, pad: int) -> torch.Tensor | None:
    """A stride-1, length-keeping convolution (``2·pad == k - 1``) of one sample: x [1, C, D, L],
    weight [O, C, k] -> [1, O, D, L] from tap-major columns, or None (not eligible)."""
    o, c, k = weight.shape
    if x.shape[0] != 1 or 2 * pad != k - 1 or not _f32(x, weight):
        return None
    _, _, d, length = x.shape
    if weight.numel() < fewcol.MIN_WEIGHT_ELEMS or d * length > fewcol.MAX_COLUMNS:
        return None
    cols = OPS["im2col_taps"](x[0].reshape(c, d * length), length, k, pad) if k > 1 else x[0].reshape(c, d * length)
    # tap-major weight: column j·C + c holds W[:, c, j]
    out = _product(module, "taps", weight, lambda: weight.permute(0, 2, 1).reshape(o, k * c), o, cols)
    return None if out is None else out.view(1, o, d, length)


def _conv(module: nn.Module, x: torch.Tensor, weight: torch.Tensor, stride: int, pad: int) -> torch.Tensor | None:
    """Any convolution of x [B, C, D, L] with weight [O, C, k] -> [B, O, D, L'] as one C im2col
    pass and a kernel product, or None (not eligible)."""
    o, c, k = weight.shape
    b, _, d, length = x.shape
    out_len = (length + 2 * pad - k) // stride + 1
    if b * d * out_len > fewcol.MAX_COLUMNS or weight.numel() < fewcol.MIN_WEIGHT_ELEMS or not _f32(x, weight):
        return None
    out = _product(module, "weight", weight, lambda: weight.reshape(o, c * k), o, OPS["im2col"](x, k, stride, pad))
    return None if out is None else out.view(o, b, d, out_len).transpose(0, 1)


def _conv_transpose(module: nn.Module, x: torch.Tensor, weight: torch.Tensor, stride: int, pad: int) -> torch.Tensor | None:
    """:func:`equibot.nn.conv1d.conv_transpose1d` (no bias) of x [B, C, D, L] with weight [C, O, k]
    -> [B, O, D, L'], its product on the kernel, or None (not eligible)."""
    b, c, d, length = x.shape
    _, out_ch, k = weight.shape
    z = _product(module, "weight_t", weight, lambda: weight.reshape(c, out_ch * k).t(), out_ch * k,
                 x.transpose(0, 1).reshape(c, b * d * length))
    if z is None:
        return None
    z = z.view(out_ch, k, b, d, length)
    full = (length - 1) * stride + k
    y = z.new_zeros(out_ch, b, d, full)
    for j in range(k):  # tap j of input step s lands on output step s·stride + j - pad
        y[..., j : j + stride * (length - 1) + 1 : stride] += z[:, j]
    return y[..., pad : full - pad].permute(1, 0, 2, 3)


class FewcolLinear(nn.Linear):
    """``nn.Linear``; inputs [R, in] with few rows R on the kernel: ``(W sᵀ)ᵀ + b``."""

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        if s.dim() == 2 and active():
            out = _product(self, "weight", self.weight, lambda: self.weight, self.out_features, s.t())
            if out is not None:
                return out.t() if self.bias is None else out.t() + self.bias
        return super().forward(s)


class FewcolVecLinear(vn.VecLinear):
    """:class:`~equibot.nn.vn.VecLinear`; the vector product on the kernel (its few-column form)."""

    def forward(self, v: torch.Tensor, s: torch.Tensor | None = None):
        if not (self.v_out > 0 and active()):
            return super().forward(v, s)
        v_out = _channel_product(self, self.weight, v)
        if v_out is None:
            return super().forward(v, s)
        s_out = None
        if self.s_in > 0:
            if s is None:
                raise ValueError("this VecLinear gates vectors with scalars (s_in > 0) but got s=None")
            gain = F.normalize(vn._linear_on_channels(self.sv_linear, s), dim=1, eps=vn.NORM_EPS)
            v_out = v_out * vn._expand_gain(gain, v_out)
        if self.s_out > 0:
            s_out = self.readout(v)
            if self.s_in > 0:
                s_out = s_out + vn._linear_on_channels(self.ss_linear, s)
        return v_out, s_out


class FewcolVecActivation(vn.VecActivation):
    """:class:`~equibot.nn.vn.VecActivation`; the nonlinearity in one C pass."""

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        k = self.lin_dir(q)[0]
        out = _vn_act(q, k, self.act) if active() else None
        return vn.vn_activation(q, k, self.act) if out is None else out


class FewcolVecConv1dBlock(vn.VecConv1dBlock):
    """:class:`~equibot.nn.vn.VecConv1dBlock`; the nonlinearity and the FiLM in one C pass."""

    def forward(self, x: torch.Tensor, film=None) -> torch.Tensor:
        if film is None or not active():
            return super().forward(x, film)
        conv, act = self.block
        q = conv(x)
        k = act.lin_dir(q)[0]
        bias, scale = film
        out = _vn_act(q, k, act.act, scale, bias)
        if out is not None:
            return out
        out = vn.vn_activation(q, k, act.act)
        return (out if scale is None else scale[:, :, None, None] * out) + bias[..., None]


class FewcolVecDownsample1d(vn.VecDownsample1d):
    """:class:`~equibot.nn.vn.VecDownsample1d`; its convolution on the kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if active():
            weight, (stride,), (pad,) = self.conv.weight, self.conv.stride, self.conv.padding
            if weight.shape[2] == 1 and stride == 1 and pad == 0:
                out = _channel_product(self, weight[:, :, 0], x)
            elif stride == 1 and x.shape[0] == 1:
                out = _conv_same(self, x, weight, pad)
            else:
                out = _conv(self, x, weight, stride, pad)
            if out is not None:
                return out
        return super().forward(x)


class FewcolVecUpsample1d(vn.VecUpsample1d):
    """:class:`~equibot.nn.vn.VecUpsample1d`; its product on the kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = _conv_transpose(self, x, self.conv.weight, self.conv.stride[0], self.conv.padding[0]) if active() else None
        return super().forward(x) if out is None else out


class FewcolGemmConv1d(conv1d.GemmConv1d):
    """:class:`~equibot.nn.conv1d.GemmConv1d` (x [B, C, L]); on the kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if active():
            (stride,), (pad,) = self.stride, self.padding
            xd = x[:, :, None]
            out = _conv_same(self, xd, self.weight, pad) if stride == 1 and x.shape[0] == 1 else None
            if out is None:
                out = _conv(self, xd, self.weight, stride, pad)
            if out is not None:
                out = out[:, :, 0]
                return out if self.bias is None else out + self.bias[:, None]
        return super().forward(x)


class FewcolGemmConvTranspose1d(conv1d.GemmConvTranspose1d):
    """:class:`~equibot.nn.conv1d.GemmConvTranspose1d` (x [B, C, L]); its product on the kernel."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = _conv_transpose(self, x[:, :, None], self.weight, self.stride[0], self.padding[0]) if active() else None
        if out is None:
            return super().forward(x)
        out = out[:, :, 0]
        return out if self.bias is None else out + self.bias[:, None]


# layer class -> its kernel form (exact classes only: a subclass of these keeps its own forward)
SWAPS: dict[type, type] = {
    nn.Linear: FewcolLinear,
    vn.VecLinear: FewcolVecLinear,
    vn.VecActivation: FewcolVecActivation,
    vn.VecConv1dBlock: FewcolVecConv1dBlock,
    vn.VecDownsample1d: FewcolVecDownsample1d,
    vn.VecUpsample1d: FewcolVecUpsample1d,
    conv1d.GemmConv1d: FewcolGemmConv1d,
    conv1d.GemmConvTranspose1d: FewcolGemmConvTranspose1d,
}


def install(module: nn.Module) -> int:
    """Swap every layer of ``module`` that has a kernel form (``SWAPS``) for it, in place; returns
    how many were swapped. Raises RuntimeError (from :func:`equibot.kernels.fewcol.check_available`)
    when the kernel cannot run on this machine."""
    fewcol.check_available()
    count = 0
    for m in module.modules():
        swap = SWAPS.get(type(m))
        if swap is not None:
            m.__class__ = swap
            count += 1
    return count
