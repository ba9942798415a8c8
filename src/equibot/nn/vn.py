"""Vector-neuron (VN) layers: SO(3)-equivariant building blocks (the reference maths).

Tensor layout (used by every layer in this file):

* vector features ``v``: ``[B, C, 3, *rest]`` — channel axis 1, xyz axis 2, then time and/or points;
* scalar features ``s``: ``[B, C, *rest]`` with the same ``rest``, invariant under rotation.

Weights act on the channel axis only, identically for x, y and z, and vector paths carry no bias:
for any rotation R, ``layer(R v) = R layer(v)``. Scalars reach the vector path only as invariant
per-channel gains (unit-normalised over channels), and vectors reach the scalar path only through
invariant, channel-normalised projections onto learned directions. The maths follows the EquiBot
reference code (linear layers with scalar->vector gating and learned-direction vector->scalar readout,
the learned-direction VN nonlinearity); parameter names follow it too, so reference checkpoints map 1:1.

This module is the definition. :mod:`equibot.nn.vn_fused` computes the same functions faster or in
less memory (hand-written backwards, chunked fused layers, inference without autograd's per-call cost); it is used
while the switch :func:`set_fused` is on (the default), and ``tests/test_vn_fused.py`` checks that
both give the same values and gradients.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import nn

from .conv1d import conv_transpose1d, im2col, inference_weight_t, weight_matmul

# F.normalize's default eps: a vector shorter than this is treated as zero (direction 0).
NORM_EPS = 1e-12

_FUSED = True


def set_fused(enabled: bool) -> bool:
    """Use :mod:`equibot.nn.vn_fused` (True, the default) or this module's formulas (False);
    returns the previous setting."""
    global _FUSED
    previous, _FUSED = _FUSED, bool(enabled)
    return previous


@contextlib.contextmanager
def fused(enabled: bool = True) -> Iterator[None]:
    """``with fused(False): ...`` runs the reference formulas within the block."""
    previous = set_fused(enabled)
    try:
        yield
    finally:
        set_fused(previous)


def _use_fused() -> bool:
    # under torch.compile / export the reference formulas: the compiler fuses them and derives the backward
    return _FUSED and not torch.compiler.is_compiling()


def _channel_matmul(weight: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``weight`` [O, I] applied to the channel axis of ``v`` [B, I, *rest] -> [B, O, *rest]."""
    b, c = v.shape[:2]
    o = weight.shape[0]
    x = v.reshape(b, c, -1)
    m = x.shape[-1]
    if m >= o:
        # Many columns per sample (point features): one [O, I] x [I, M] product per sample. Its
        # weight gradient costs a [B, O, I] buffer, small next to the [B, I, M] input.
        out = torch.bmm(weight.expand(b, -1, -1), x)
    else:
        # Few columns (U-Net conditioning, short sequences): fold the batch into the columns of
        # one product W [O, I] x [I, B*M]; the [I, B*M] copy is small, the weight gradient is a
        # single GEMM, and the untransposed weight on the left streams fastest at batch 1.
        out = weight_matmul(weight, x.transpose(0, 1).reshape(c, b * m)).view(o, b, m).transpose(0, 1)
    return out.reshape(b, o, *v.shape[2:])


def _linear_on_channels(layer: nn.Linear, s: torch.Tensor) -> torch.Tensor:
    """An ``nn.Linear`` applied to the channel axis (dim 1) of ``s`` [B, C, *rest].

    The input is made row-major first: features that come out of :func:`_channel_matmul`'s
    few-column path are transposed views, and autograd then computes the layer's gradients as
    products of two transposed operands, which MKL runs many times slower than the same product
    row-major (benchmarks/README.md, "Products of two transposed operands"). The copy is of the
    layer's input, a few thousand numbers per sample.
    """
    x = s.movedim(1, -1)
    return layer(x if x.is_contiguous() else x.contiguous()).movedim(-1, 1)


def _expand_gain(gain: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Scalar gain [B, C, *rest'] -> broadcastable against v [B, C, 3, *rest]."""
    gain = gain.unsqueeze(2)
    while gain.dim() < v.dim():
        gain = gain.unsqueeze(-1)
    return gain


class VecLinear(nn.Module):
    """Hybrid vector/scalar linear layer (bias-free on the vector path).

    ``forward(v, s=None) -> (v_out or None, s_out or None)``

    * vector path: ``V_out = W V`` with ``W`` [v_out, v_in] shared by x, y, z;
    * scalar -> vector gating (``s_in > 0``): ``V_out *= normalize_C(Linear(s))``, an invariant
      per-channel gain whose vector over channels has unit norm;
    * vector -> scalar readout (``s_out > 0``): project each input channel onto a learned direction
      ``d = W_d V`` (unit-normalised per channel), normalise the projections across channels (so the
      readout is rotation- *and* scale-invariant), then ``nn.Linear(v_in, s_out)``; plus
      ``Linear(s)`` when ``s_in > 0``.

    Shapes: ``v`` [B, v_in, 3, *rest], ``s`` [B, s_in, *rest'] where rest' is rest or empty.
    """

    def __init__(self, v_in: int, v_out: int, s_in: int = 0, s_out: int = 0):
        super().__init__()
        self.v_in, self.v_out, self.s_in, self.s_out = v_in, v_out, s_in, s_out
        if v_out > 0:
            self.weight = nn.Parameter(torch.empty(v_out, v_in))
            # Same initialisation as nn.Linear (kaiming_uniform with a = sqrt(5)).
            nn.init.kaiming_uniform_(self.weight, a=5**0.5)
            if s_in > 0:
                self.sv_linear = nn.Linear(s_in, v_out)
        if s_out > 0:
            self.vs_dir_linear = VecLinear(v_in, v_in)
            self.vs_linear = nn.Linear(v_in, s_out)
            if s_in > 0:
                self.ss_linear = nn.Linear(s_in, s_out)

    def forward(
        self, v: torch.Tensor, s: torch.Tensor | None = None
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        v_out = s_out = None
        if self.v_out > 0:
            v_out = _channel_matmul(self.weight, v)
            if self.s_in > 0:
                if s is None:
                    raise ValueError("this VecLinear gates vectors with scalars (s_in > 0) but got s=None")
                gain = F.normalize(_linear_on_channels(self.sv_linear, s), dim=1, eps=NORM_EPS)
                v_out = v_out * _expand_gain(gain, v_out)
        if self.s_out > 0:
            s_out = self.readout(v)
            if self.s_in > 0:
                s_out = s_out + _linear_on_channels(self.ss_linear, s)
        return v_out, s_out

    def readout(self, v: torch.Tensor) -> torch.Tensor:
        """Invariant scalars [B, s_out, *rest] from vectors [B, v_in, 3, *rest]."""
        d = _normalize_xyz(self.vs_dir_linear(v)[0])
        proj = _xyz_dot(v, d).squeeze(2)  # [B, v_in, *rest]
        proj = F.normalize(proj, dim=1, eps=NORM_EPS)
        return _linear_on_channels(self.vs_linear, proj)

    def extra_repr(self) -> str:
        return f"v_in={self.v_in}, v_out={self.v_out}, s_in={self.s_in}, s_out={self.s_out}"



def _xyz_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Sum over the xyz axis (dim 2) of a * b, keeping the axis: [B, C, 3, *r] -> [B, C, 1, *r].

    Written as three slice products because a reduction over a middle, strided axis
    (``linalg.vector_norm(dim=2)``) is several times slower on CPU.
    """
    return (a[:, :, 0:1] * b[:, :, 0:1]).add_(a[:, :, 1:2] * b[:, :, 1:2]).add_(a[:, :, 2:3] * b[:, :, 2:3])


def vn_activation(q: torch.Tensor, k: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """The learned-direction VN nonlinearity: ``q + (act(p) - p) k_hat`` with ``p = <q, k_hat>``.

    ``q``, ``k``: [B, C, 3, *rest]. With ReLU this keeps q where p >= 0 and otherwise removes the
    component of q along k_hat (the VN-ReLU). Where k ~ 0, k_hat = 0 and the layer is the identity.
    """
    if _use_fused():
        return _fused.vn_activation(q, k, act)
    return vn_activation_reference(q, k, act)


def vn_activation_reference(q: torch.Tensor, k: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """:func:`vn_activation` as plain tensor operations, with |k_hat| = 1 written as a division by
    ``max(|k|, eps)``: ``q + ((act(p) - p) / |k|) k``."""
    norm = _xyz_dot(k, k).sqrt().clamp_min(NORM_EPS)
    p = _xyz_dot(q, k) / norm
    return torch.addcmul(q, (act(p) - p) / norm, k)


def _normalize_xyz(x: torch.Tensor) -> torch.Tensor:
    """x / max(|x|, eps) per channel over the xyz axis (dim 2), as ``F.normalize(x, dim=2)``."""
    return x / _xyz_dot(x, x).sqrt().clamp_min(NORM_EPS)


class VecActivation(nn.Module):
    """VN nonlinearity with a learned direction per channel: ``k = W_dir q``.

    Equivariant to rotations; equivariant to scale only for positively homogeneous ``act``
    (ReLU yes, Mish no). Shapes: [B, C, 3, *rest] -> same.
    """

    def __init__(self, channels: int, act: Callable[[torch.Tensor], torch.Tensor]):
        super().__init__()
        self.lin_dir = VecLinear(channels, channels)
        self.act = act

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return vn_activation(q, self.lin_dir(q)[0], self.act)


class VecLinNormAct(nn.Module):
    """``VecLinear`` followed by ``VecActivation`` (and ``act`` on the scalar output, if any).

    ``forward(v, s=None) -> (v_out, s_out or None)``. When the linear layer has no scalar gating
    and widens the channels (v_in < v_out), the activation's direction ``W_dir (W v)`` is computed
    as ``(W_dir W) v``, which is the same number at a fraction of the cost (this matters for the
    encoder's first layer, applied to every edge of the kNN graph). A pure vector layer that does
    not widen, on features with a trailing axis ([B, C, 3, N]), runs as :func:`point_lin_act`.
    """

    def __init__(self, v_in: int, v_out: int, act: Callable[[torch.Tensor], torch.Tensor], s_in: int = 0, s_out: int = 0):
        super().__init__()
        self.lin = VecLinear(v_in, v_out, s_in=s_in, s_out=s_out)
        self.act = VecActivation(v_out, act)
        self.act_fn = act

    def forward(self, v: torch.Tensor, s: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.lin.s_in == 0 and self.lin.s_out == 0 and self.lin.v_in >= self.lin.v_out and v.dim() > 3:
            return point_lin_act(v, self.lin.weight, self.act.lin_dir.weight, self.act_fn)[0], None
        if self.lin.s_in == 0 and self.lin.v_in < self.lin.v_out:
            q = _channel_matmul(self.lin.weight, v)
            k = _channel_matmul(self.act.lin_dir.weight @ self.lin.weight, v)
            s_out = self.lin.readout(v) if self.lin.s_out > 0 else None
            out = vn_activation(q, k, self.act_fn)
        else:
            q, s_out = self.lin(v, s)
            out = self.act(q)
        if s_out is not None:
            s_out = self.act_fn(s_out)
        return out, s_out


def edge_lin_act_mean(feats: torch.Tensor, layer: VecLinNormAct) -> torch.Tensor:
    """``layer`` (a pure vector :class:`VecLinNormAct`) applied to every kNN edge, then the mean over
    the k neighbours: ``feats`` [B, N, k, C_in, 3] (edge layout) -> [B, N, C_out, 3].

    The fused form (:func:`equibot.nn.vn_fused.edge_lin_act_mean`) computes it from each edge's
    Gram matrix without materialising the [B, C_out, 3, N, k] tensors.
    """
    if layer.lin.s_in or layer.lin.s_out:
        raise ValueError("edge_lin_act_mean supports pure vector layers only")
    if _FUSED:  # also under torch.compile, which leaves the fused layer to eager mode
        return _fused.edge_lin_act_mean(feats, layer)
    return layer(feats.permute(0, 3, 4, 1, 2))[0].mean(-1).permute(0, 3, 1, 2)


def point_lin_act(
    y: torch.Tensor, w: torch.Tensor, w_dir: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor],
    bias: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A pure-vector linear layer followed by the VN nonlinearity, on per-point features.

    ``y`` [B, C, 3, *rest] -> ``(out [B, O, 3, *rest], pooled [B, O, 3])``: q = w y (+ ``bias``
    [B, O, 3], one vector per sample, broadcast over rest), k = w_dir q, out = :func:`vn_activation`
    (q, k, act), and ``pooled`` = the mean of ``out`` over rest (what the encoder's global layers and
    its output need). The fused form (:func:`equibot.nn.vn_fused.point_lin_act`) works a few clouds
    at a time in cache and keeps only ``y`` for backward.
    """
    if _use_fused():
        return _fused.point_lin_act(y, w, w_dir, act, bias)
    q = _channel_matmul(w, y)
    if bias is not None:
        q = q + bias.reshape(*bias.shape, *([1] * (y.dim() - 3)))
    out = vn_activation_reference(q, _channel_matmul(w_dir, q), act)
    return out, out.flatten(3).mean(-1)


# --------------------------------------------------------------------------------------------
# 1-D (temporal) layers on [B, C, 3, L]: the same bias-free convolution for x, y and z.
# --------------------------------------------------------------------------------------------


class VecDownsample1d(nn.Module):
    """Per-coordinate bias-free ``Conv1d`` on [B, C_in, 3, L] -> [B, C_out, 3, L'].

    The defaults (kernel 3, stride 2, padding 1) halve L; kernel 1 / stride 1 gives a per-timestep
    channel mixer, and (k, 1, k//2) a length-preserving convolution.
    """

    def __init__(self, in_channels: int, out_channels: int | None = None, kernel_size: int = 3, stride: int = 2, padding: int = 1):
        super().__init__()
        # The Conv1d module holds the weights (and names them as the reference does); the forward
        # pass is an explicit im2col + matrix product, whose backward is much faster on CPU than
        # convolution_backward for the short sequences (L = 4..16) of a U-Net over action chunks.
        self.conv = nn.Conv1d(in_channels, out_channels or in_channels, kernel_size, stride, padding, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight = self.conv.weight  # [O, C, k]
        out_ch, in_ch, k = weight.shape
        if k == 1 and self.conv.stride[0] == 1 and self.conv.padding[0] == 0:
            return _channel_matmul(weight[:, :, 0], x)
        b = x.shape[0]
        cols = im2col(x, k, self.conv.stride[0], self.conv.padding[0])  # [C*k, B*3*L']
        length = cols.shape[1] // (3 * b)
        # The weight is the left operand, untransposed: at batch 1 (inference) these products
        # stream the weights, and MKL reads a row-major left operand faster than a transposed
        # right one (about 13 % of a DDIM-8 chunk; training is unaffected).
        out = weight_matmul(weight.reshape(out_ch, in_ch * k), cols)  # [O, B*3*L']
        return out.view(out_ch, b, 3, length).transpose(0, 1)


class VecUpsample1d(nn.Module):
    """Per-coordinate bias-free ``ConvTranspose1d(C, C, 4, 2, 1)``: [B, C, 3, L] -> [B, C, 3, 2L]."""

    def __init__(self, channels: int):
        super().__init__()
        # The module holds the weight under the reference's name; the forward pass is one GEMM and
        # four strided adds (equibot.nn.conv1d), faster than the transposed-convolution kernel here.
        self.conv = nn.ConvTranspose1d(channels, channels, 4, 2, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.conv.weight
        return conv_transpose1d(x, w, self.conv.stride[0], self.conv.padding[0], weight_t=inference_weight_t(self, w))


class VecConv1dBlock(nn.Module):
    """Length-preserving per-coordinate convolution followed by the VN-Mish nonlinearity.

    No GroupNorm: a norm over channels and time would not commute with rotation of the vectors.
    ``forward(x, film=None)``: x [B, C_in, 3, L] -> [B, C_out, 3, L]; ``film = (bias [B, C_out, 3],
    scale [B, C_out] or None)`` applies the U-Net's vector FiLM ``scale · out + bias`` to the
    output.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3):
        super().__init__()
        self.block = nn.Sequential(
            VecDownsample1d(in_channels, out_channels, kernel_size, stride=1, padding=kernel_size // 2),
            VecActivation(out_channels, F.mish),
        )

    def forward(self, x: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor | None] | None = None) -> torch.Tensor:
        conv, act = self.block
        if film is None:
            return act(conv(x))
        q = conv(x)
        k = act.lin_dir(q)[0]
        bias, scale = film
        out = vn_activation(q, k, act.act)
        return (out if scale is None else scale[:, :, None, None] * out) + bias[..., None]


from . import vn_fused as _fused  # noqa: E402  (it imports this module's helpers)
