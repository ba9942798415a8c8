"""1-D convolutions over short sequences as im2col + one matrix product.

Tensor layout: ``x`` [B, C, D, L] — channels, then D rows that share the kernel (D = 3 for the xyz
coordinates of vector features, 1 for plain features), time last.

For the U-Nets' sequences (L = 4..16) and their channel widths (up to 2048), one GEMM
``W [O, C·k] @ columns [C·k, B·D·L']`` is several times faster on CPU than the convolution kernels
in training (``convolution_backward`` for L = 4 runs at a fraction of the GEMM rate), and at batch 1
the untransposed weight on the left streams fastest. The columns come from :func:`im2col`, whose
backward adds each tap's gradient into place. The U-Nets' upsampling (transposed convolutions) is
the mirror image, :func:`conv_transpose1d`: one GEMM to every tap's contribution, then k strided adds.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def weight_matmul(weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``weight`` [O, K] @ ``x`` [K, N] (few columns N at batch 1).

    Under ``torch.export`` (the ONNX back-end) the same product is written as ``(xᵀ weightᵀ)ᵀ``:
    exported, the weight is then the constant right operand of a MatMul, which ONNX Runtime packs
    once for its GEMM kernels (as a left operand it is re-read unpacked at every call).
    """
    if torch.compiler.is_exporting():
        return F.linear(x.t(), weight).t()
    return weight @ x


def _tap_ranges(length: int, k: int, stride: int, pad: int) -> tuple[int, list[tuple[int, int, int]]]:
    """Output length L' and, per kernel tap j, (t_lo, t_hi, src): outputs t_lo..t_hi-1 read the
    input at src, src + stride, ... (the other outputs of that tap fall into the zero padding)."""
    out_len = (length + 2 * pad - k) // stride + 1
    ranges = []
    for j in range(k):
        t_lo = max(0, -((j - pad) // stride))  # first t with t*stride + j - pad >= 0
        t_hi = min(out_len, (length - 1 + pad - j) // stride + 1)
        ranges.append((t_lo, max(t_lo, t_hi), t_lo * stride + j - pad))
    return out_len, ranges


class _Im2Col(torch.autograd.Function):
    """Columns of a 1-D convolution (see :func:`im2col`), with a backward that adds
    each tap's gradient into place (``Tensor.unfold``'s generic backward is several times slower on
    CPU for these short sequences)."""

    @staticmethod
    def forward(ctx, x, k, stride, pad):
        b, c, d, length = x.shape
        out_len, ranges = _tap_ranges(length, k, stride, pad)
        xt = x.transpose(0, 1)  # [C, B, D, L], a view
        cols = x.new_empty(c, k, b, d, out_len)
        for j, (lo, hi, src) in enumerate(ranges):
            n = hi - lo
            if n:
                cols[:, j, :, :, lo:hi] = xt[..., src : src + stride * (n - 1) + 1 : stride]
            if lo:
                cols[:, j, :, :, :lo] = 0
            if hi < out_len:
                cols[:, j, :, :, hi:] = 0
        ctx.meta = (x.shape, ranges, stride)
        return cols.view(c * k, b * d * out_len)

    @staticmethod
    def backward(ctx, grad):
        shape, ranges, stride = ctx.meta
        b, c, d, length = shape
        k = len(ranges)
        g = grad.reshape(c, k, b, d, -1)
        dx = grad.new_zeros(shape)
        dxt = dx.transpose(0, 1)
        for j, (lo, hi, src) in enumerate(ranges):
            n = hi - lo
            if n:
                dxt[..., src : src + stride * (n - 1) + 1 : stride] += g[:, j, :, :, lo:hi]
        return dx, None, None, None


def im2col(x: torch.Tensor, k: int, stride: int = 1, pad: int = 0) -> torch.Tensor:
    """x [B, C, D, L] -> columns [C*k, B*D*L'] with row (c, j) holding x[:, c, :, t*stride + j - pad]
    (zero outside 0..L-1), so that ``conv.weight.reshape(O, C*k) @ columns`` is the convolution
    over L, applied alike to each of the D rows (D = 3 for vector features, 1 for plain ones)."""
    if torch.compiler.is_exporting():
        # Exported (ONNX), unfold becomes a Gather over an index tensor; k strided slices of the
        # padded input are the same columns at the cost of a copy.
        xp = F.pad(x, (pad, pad))
        out_len = (x.shape[-1] + 2 * pad - k) // stride + 1
        taps = torch.stack([xp[..., j : j + stride * (out_len - 1) + 1 : stride] for j in range(k)], dim=2)  # [B, C, k, D, L']
        return taps.permute(1, 2, 0, 3, 4).reshape(x.shape[1] * k, -1)
    if torch.compiler.is_compiling() or not (x.requires_grad and torch.is_grad_enabled()):
        # Compiled, the plain unfold is fused and its backward derived; without a gradient for x
        # (inference, or an input that is data) it is fewer operations than the tap loop.
        c = x.shape[1]
        windows = F.pad(x, (pad, pad)).unfold(-1, k, stride)  # [B, C, D, L', k]
        return windows.permute(1, 4, 0, 2, 3).reshape(c * k, -1)
    return _Im2Col.apply(x, k, stride, pad)


class GemmConv1d(nn.Conv1d):
    """``nn.Conv1d`` (same parameters and names) computed as im2col + one matrix product.

    x [B, C, L] -> [B, O, L']; groups and dilation are not supported (the U-Nets use neither).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros" or isinstance(self.padding, str):
            raise ValueError("GemmConv1d supports groups=1, dilation=1 and numeric zero padding only")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out_ch, in_ch, k = self.weight.shape
        b = x.shape[0]
        cols = im2col(x[:, :, None], k, self.stride[0], self.padding[0])  # [C*k, B*L']
        weight = self.weight.reshape(out_ch, in_ch * k)
        if torch.compiler.is_exporting():
            out = weight_matmul(weight, cols)
            out = out if self.bias is None else out + self.bias[:, None]
        else:
            out = weight @ cols if self.bias is None else torch.addmm(self.bias[:, None], weight, cols)
        return out.view(out_ch, b, -1).transpose(0, 1)  # [B, O, L']


def conv_transpose1d(x: torch.Tensor, weight: torch.Tensor, stride: int, pad: int, bias: torch.Tensor | None = None,
                     weight_t: torch.Tensor | None = None) -> torch.Tensor:
    """``F.conv_transpose1d`` over the time axis of x [B, C, D, L] with ``weight`` [C, O, k] (the
    ``nn.ConvTranspose1d`` layout), applied alike to each of the D rows -> [B, O, D, L'] with
    L' = (L - 1)·stride - 2·pad + k.

    One product ``weight.reshape(C, O·k)ᵀ @ x`` [O·k, B·D·L] gives every tap's contribution; tap j of
    input step s lands on output step s·stride + j - pad, so k strided adds assemble the output.
    Autograd differentiates both steps (two GEMMs and k strided slices in backward), which on CPU is
    much faster than ``convolution_backward`` for these short sequences. ``weight_t``, the same
    weight as a contiguous [O·k, C] matrix (see :func:`inference_weight_t`), replaces the
    transposed view on the left of the product: with the few columns of batch-1 inference a
    contiguous left operand streams about twice as fast.
    """
    b, c, d, length = x.shape
    _, out_ch, k = weight.shape
    full = (length - 1) * stride + k
    left = weight.reshape(c, out_ch * k).t()
    right = x.transpose(0, 1).reshape(c, b * d * length)
    if weight_t is not None:
        left = weight_t
    z = weight_matmul(left, right)  # [O*k, B*D*L]
    z = z.view(out_ch, k, b, d, length)
    y = z.new_zeros(out_ch, b, d, full)
    for j in range(k):
        y[..., j : j + stride * (length - 1) + 1 : stride] += z[:, j]
    y = y[..., pad : full - pad]
    if bias is not None:
        y = y + bias[:, None, None, None]
    return y.permute(1, 0, 2, 3)  # [B, O, D, L']


def inference_weight_t(module: nn.Module, weight: torch.Tensor) -> torch.Tensor | None:
    """A transposed-convolution ``weight`` [C, O, k] as a contiguous [O·k, C] copy for inference.

    Returns None (use the transposed view) when gradients are enabled or under torch.compile
    (which plans its own layouts). The copy is cached on ``module`` and remade when the weight's
    storage, version (an in-place update) or dtype changes; it is not part of the state dict.
    """
    if torch.is_grad_enabled() or torch.compiler.is_compiling():
        return None
    key = (weight.data_ptr(), weight._version, weight.dtype, weight.device)
    cached = module.__dict__.get("_inference_weight_t")
    if cached is None or cached[0] != key:
        cached = (key, weight.detach().reshape(weight.shape[0], -1).t().contiguous())
        module.__dict__["_inference_weight_t"] = cached
    return cached[1]


class GemmConvTranspose1d(nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` (same parameters and names) computed by :func:`conv_transpose1d`.

    x [B, C, L] -> [B, O, L']; groups, dilation and output padding are not supported (the U-Nets
    use none of them).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if (self.groups != 1 or self.dilation != (1,) or self.output_padding != (0,) or self.padding_mode != "zeros"
                or isinstance(self.padding, str)):
            raise ValueError("GemmConvTranspose1d supports groups=1, dilation=1, output_padding=0 and zero padding only")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight_t = inference_weight_t(self, self.weight)
        return conv_transpose1d(x[:, :, None], self.weight, self.stride[0], self.padding[0], self.bias, weight_t)[:, :, 0]
