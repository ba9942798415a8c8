"""Vector-neuron (VN) layers: SO(3)-equivariant building blocks.

Tensor layout (used by every layer in this file):

* vector features ``v``: ``[B, C, 3, *rest]`` — channel axis 1, xyz axis 2, then time and/or points;
* scalar features ``s``: ``[B, C, *rest]`` with the same ``rest``, invariant under rotation.

Weights act on the channel axis only, identically for x, y and z, and vector paths carry no bias:
for any rotation R, ``layer(R v) = R layer(v)``. Scalars reach the vector path only as invariant
per-channel gains (unit-normalised over channels), and vectors reach the scalar path only through
invariant, channel-normalised projections onto learned directions. The maths follows the EquiBot
reference code (linear layers with scalar->vector gating and learned-direction vector->scalar readout,
the learned-direction VN nonlinearity); parameter names follow it too, so reference checkpoints map 1:1.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from . import fewcol
from .conv1d import conv_transpose1d, im2col, inference_weight_t

# F.normalize's default eps: a vector shorter than this is treated as zero (direction 0).
NORM_EPS = 1e-12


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
        out = fewcol.matmul(weight, x.transpose(0, 1).reshape(c, b * m)).view(o, b, m).transpose(0, 1)
    return out.reshape(b, o, *v.shape[2:])


def _linear_on_channels(layer: nn.Linear, s: torch.Tensor) -> torch.Tensor:
    """An ``nn.Linear`` applied to the channel axis (dim 1) of ``s`` [B, C, *rest]."""
    if s.dim() == 2:
        return fewcol.linear(layer, s)
    return layer(s.movedim(1, -1)).movedim(-1, 1)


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


class _VNActivation(torch.autograd.Function):
    """``q + (act(p) - p) k_hat`` with ``k_hat = k / max(|k|, eps)`` and ``p = <q, k_hat>``.

    Computed as ``q + c·k`` with the invariant scalar ``c = (act(p) - p) / |k|`` so that most of
    the work happens on [B, C, 1, *rest] scalars. A hand-written backward keeps only ``q`` and ``k``
    (autograd would keep about six tensors of q's size) and recomputes the rest; this matters on
    large feature maps. Gradients (u = k_hat, a = act(p) - p, a' = act'(p) - 1, g the output
    gradient): ``dq = g + a' (g·u) u`` and ``dk = (G - (G·u) u) / |k|`` with ``G = a g + a' (g·u) q``.
    """

    @staticmethod
    def forward(ctx, q, k, act):
        ctx.save_for_backward(q, k)
        ctx.act = act
        return torch.addcmul(q, _vn_coefficient(q, k, act), k)

    @staticmethod
    def backward(ctx, grad):
        q, k = ctx.saved_tensors
        grad_q, grad_k = _vn_activation_grads(q, k, grad, ctx.act)
        return grad_q, grad_k, None


def _vn_coefficient(q: torch.Tensor, k: torch.Tensor, act) -> torch.Tensor:
    """The invariant scalar ``(act(p) - p) / |k|`` [B, C, 1, *rest] of :func:`vn_activation`."""
    norm = _xyz_dot(k, k).sqrt_().clamp_min_(NORM_EPS)
    p = _xyz_dot(q, k).div_(norm)
    return (act(p) - p).div_(norm)


def _vn_activation_grads(q: torch.Tensor, k: torch.Tensor, grad: torch.Tensor, act) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients (dq, dk) of :func:`vn_activation` at (q, k) for the output gradient ``grad``
    (formulas in :class:`_VNActivation`); all [B, C, 3, *rest]."""
    grad = grad.contiguous()  # e.g. the broadcast gradient of a following mean
    norm = _xyz_dot(k, k).sqrt_().clamp_min_(NORM_EPS)
    inv = norm.reciprocal()
    p = _xyz_dot(q, k).mul_(inv)
    y, dact = _act_with_derivative(act, p)
    a = y.sub_(p)
    a_prime = dact.sub_(1)
    gu = _xyz_dot(grad, k).mul_(inv)  # g·u
    s = a_prime.mul_(gu)  # a' (g·u)
    grad_q = torch.addcmul(grad, s * inv, k)  # g + a'(g·u) u
    big = torch.addcmul(a * grad, s, q)  # G
    grad_k = torch.addcmul(big, _xyz_dot(big, k).mul_(-inv * inv), k).mul_(inv)
    return grad_q, grad_k


def vn_activation(q: torch.Tensor, k: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """The learned-direction VN nonlinearity: ``q + (act(p) - p) k_hat`` with ``p = <q, k_hat>``.

    ``q``, ``k``: [B, C, 3, *rest]. With ReLU this keeps q where p >= 0 and otherwise removes the
    component of q along k_hat (the VN-ReLU). Where k ~ 0, k_hat = 0 and the layer is the identity.
    """
    if torch.compiler.is_compiling():
        # Under torch.compile the plain formula lets the compiler fuse it and derive its backward
        # (the hand-written backward below exists to save memory and passes in eager mode).
        return _vn_activation_formula(q, k, act)
    if not (torch.is_grad_enabled() and (q.requires_grad or k.requires_grad)):
        # Inference: the same arithmetic without autograd.Function's per-call cost (about 0.1 ms,
        # which at batch 1 is as much as the arithmetic itself), in one C pass if fewcol is enabled.
        fused = fewcol.vn_activation(q, k, act, NORM_EPS)
        return fused if fused is not None else torch.addcmul(q, _vn_coefficient(q, k, act), k)
    return _VNActivation.apply(q, k, act)


def _vn_activation_formula(q: torch.Tensor, k: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """:func:`vn_activation` as plain tensor operations (what torch.compile traces)."""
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


def _act_with_derivative(act: Callable[[torch.Tensor], torch.Tensor], p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(act(p), act'(p))``; closed form for ReLU (the encoder's), autograd for anything else."""
    if act is F.relu:
        return p.clamp_min(0), (p > 0).to(p.dtype)
    with torch.enable_grad():
        p_ = p.detach().requires_grad_(True)
        y = act(p_)
        (dact,) = torch.autograd.grad(y, p_, torch.ones_like(y))
    return y.detach(), dact


def _edge_coefficient(qk: torch.Tensor, nk: torch.Tensor, act, with_grad: bool = False):
    """coef = (act(p) - p) / n with n = max(sqrt(nk), eps) and p = qk / n, elementwise.

    ``nk`` = |k|² and ``qk`` = <q, k> per edge and channel. With ``with_grad`` also returns the
    partial derivatives (d coef/d qk, d coef/d nk) = (a'/n², -(a' p + a)/(2 n³)), with a = act(p) - p
    and a' = act'(p) - 1, and d/d nk = 0 where n is clamped.
    """
    n = nk.clamp_min(0).sqrt_().clamp_min_(NORM_EPS)
    inv = n.reciprocal()
    p = qk * inv
    y, dact = _act_with_derivative(act, p)
    a = y.sub_(p)
    coef = a * inv
    if not with_grad:
        return coef, None, None
    a_prime = dact.sub_(1)
    inv2 = inv * inv
    d_qk = a_prime * inv2
    d_nk = a_prime.mul_(p).add_(a).mul_(inv2).mul_(inv).mul_(-0.5)
    d_nk.masked_fill_(nk <= NORM_EPS * NORM_EPS, 0.0)
    return coef, d_qk, d_nk


# Rows (point x frame pairs) per chunk of the fused edge layer: its [rows, k, 3, C_out] temporaries
# (about 1 MB at k = 8, C_out = 32, fp32) stay in the core's cache, and nothing of the edge tensor's
# size is kept for backward.
EDGE_CHUNK_ROWS = 256


class _EdgeLinActMean(torch.autograd.Function):
    """The fused edge layer of :func:`edge_lin_act_mean`, processed in chunks of rows.

    Inputs: ``feats`` [R, k, Ci, 3], ``w`` [Co, Ci], ``v`` [Co, Ci], ``wv``/``vv`` [Co, Ci*Ci] (the
    pair forms of ``w``/``v``, computed by the caller so that autograd maps their gradients back to
    w and v). Output [R, 3, Co]. Only ``feats`` is saved; the backward recomputes each chunk's
    Gram matrices, coefficients and direction vectors k_c = V F (a chunk of [rows, k, 3, Co]).

    Per row, with F_j [Ci, 3] the neighbours' features, G_j = F_j F_jᵀ, coef_jc from
    qk_jc = <wv_c, G_j>, nk_jc = <vv_c, G_j>, and the output gradient g [3, Co]:
    out = mean_j F_jᵀ wᵀ + (1/k) Σ_j coef_j ⊙ (F_jᵀ vᵀ);
    d coef_jc = (1/k) <g_c, (V F_j)_c>, dv += (1/k) Σ_j (coef_j ⊙ g)ᵀ F_jᵀ,
    dw += gᵀ mean_j F_jᵀ, d wv += Σ_j d qk_j G_j, d vv += Σ_j d nk_j G_j, and d F_j collects the
    three paths (mean, direction vectors, Gram matrix).
    """

    # Autocast is off inside, forward and backward (any device): the layer is elementwise-bound,
    # so bfloat16 would save no time, and its products must not mix dtypes with its accumulators.
    @staticmethod
    def forward(ctx, feats, w, v, wv, vv, act, chunk_rows):
        with torch.autocast(feats.device.type, enabled=False):
            return _EdgeLinActMean._forward(ctx, feats, w, v, wv, vv, act, chunk_rows)

    @staticmethod
    def _forward(ctx, feats, w, v, wv, vv, act, chunk_rows):
        rows, k, ci, _ = feats.shape
        co = w.shape[0]
        out = feats.new_empty(rows, 3, co)
        for s in range(0, rows, chunk_rows):
            f = feats[s : s + chunk_rows]
            r = f.shape[0]
            ft = f.transpose(-1, -2)  # [r, k, 3, Ci]
            gram = (f @ ft).reshape(r * k, ci * ci)
            coef, _, _ = _edge_coefficient(gram @ wv.T, gram @ vv.T, act)  # [r*k, Co]
            kvec = (ft.reshape(r * k * 3, ci) @ v.T).view(r, k, 3, co)  # direction vectors V F_j
            second = (kvec * coef.view(r, k, 1, co)).sum(1).div_(k)  # [r, 3, Co]
            torch.addmm(second.view(r * 3, co), ft.mean(1).reshape(r * 3, ci), w.T, out=out[s : s + r].view(r * 3, co))
        ctx.save_for_backward(feats, w, v, wv, vv)
        ctx.act = act
        ctx.chunk_rows = chunk_rows
        return out

    @staticmethod
    def backward(ctx, grad):
        with torch.autocast(grad.device.type, enabled=False):
            return _EdgeLinActMean._backward(ctx, grad)

    @staticmethod
    def _backward(ctx, grad):
        feats, w, v, wv, vv = ctx.saved_tensors
        act, chunk_rows = ctx.act, ctx.chunk_rows
        rows, k, ci, _ = feats.shape
        co = w.shape[0]
        need_feats = ctx.needs_input_grad[0]
        grad = grad.contiguous()
        d_w = torch.zeros_like(w)
        d_v = torch.zeros_like(v)
        d_wv = torch.zeros_like(wv)
        d_vv = torch.zeros_like(vv)
        d_feats = torch.empty_like(feats) if need_feats else None
        for s in range(0, rows, chunk_rows):
            f = feats[s : s + chunk_rows]
            g = grad[s : s + chunk_rows]  # [r, 3, Co]
            r = f.shape[0]
            ft = f.transpose(-1, -2)  # [r, k, 3, Ci]
            gram = (f @ ft).reshape(r * k, ci * ci)
            coef, dc_dqk, dc_dnk = _edge_coefficient(gram @ wv.T, gram @ vv.T, act, with_grad=True)
            kvec = (ft.reshape(r * k * 3, ci) @ v.T).view(r, k, 3, co)
            g_k = g.unsqueeze(1).div(k)  # [r, 1, 3, Co], the mean's 1/k folded in
            d_coef = (kvec * g_k).sum(2).view(r * k, co)
            d_kvec = coef.view(r, k, 1, co) * g_k  # [r, k, 3, Co]
            d_v.addmm_(d_kvec.reshape(r * k * 3, co).T, ft.reshape(r * k * 3, ci))
            mean_ft = ft.mean(1).reshape(r * 3, ci)
            d_w.addmm_(g.reshape(r * 3, co).T, mean_ft)
            d_qk = d_coef * dc_dqk
            d_nk = d_coef.mul_(dc_dnk)
            d_wv.addmm_(d_qk.T, gram)
            d_vv.addmm_(d_nk.T, gram)
            if need_feats:
                d_gram = (d_qk @ wv).addmm_(d_nk, vv).view(r, k, ci, ci)
                d_ft = (d_kvec.reshape(r * k * 3, co) @ v).view(r, k, 3, ci)
                d_ft += (g.reshape(r * 3, co) @ w).view(r, 1, 3, ci).div(k)
                d_f = d_ft.transpose(-1, -2) + (d_gram + d_gram.transpose(-1, -2)) @ f
                d_feats[s : s + r] = d_f
        return d_feats, d_w, d_v, d_wv, d_vv, None, None


# Left to eager mode under torch.compile: it is already a fused, chunked kernel, and tracing its
# chunk loop would unroll it.
@torch.compiler.disable
def edge_lin_act_mean(feats: torch.Tensor, layer: "VecLinNormAct", chunk_rows: int = EDGE_CHUNK_ROWS) -> torch.Tensor:
    """``layer`` applied to every edge, then the mean over the neighbours, computed without
    materialising the [B, C_out, 3, N, k] vector tensors.

    ``feats`` [B, N, k, C_in, 3] (kNN edge features in edge layout, C_in small) -> [B, N, C_out, 3].

    With q = W F and k = V F (V = W_dir W), everything the VN nonlinearity needs per edge and output
    channel is a quadratic form of the edge's C_in x C_in Gram matrix G = F Fᵀ:
    |k_c|² = V_cᵀ G V_c and <q_c, k_c> = W_cᵀ G V_c. The output q + coef·k, with the invariant
    scalar coef_c = (act(p_c) - p_c) / |k_c| and p_c = <q_c, k_c>/|k_c|, averaged over neighbours is
    W mean(F) + mean_j(coef_j ⊙ V F_j). The work runs in chunks of ``chunk_rows`` points that stay
    in cache, and the backward recomputes each chunk from ``feats`` (see :class:`_EdgeLinActMean`),
    so memory grows with the point features, not with the edges times the channels. It equals the
    generic composition exactly (a test checks it and its gradients in float64); it is only faster.
    """
    if layer.lin.s_in or layer.lin.s_out:
        raise ValueError("edge_lin_act_mean supports pure vector layers only")
    b, n, k, ci, _ = feats.shape
    # One dtype throughout and no autocast (see _EdgeLinActMean), V = W_dir W included.
    dtype = torch.promote_types(feats.dtype, layer.lin.weight.dtype)
    with torch.autocast(feats.device.type, enabled=False):
        w = layer.lin.weight.to(dtype)  # [Co, Ci]
        v = layer.act.lin_dir.weight.to(dtype) @ w  # [Co, Ci]
        wv = (w[:, :, None] * v[:, None, :]).reshape(-1, ci * ci)  # [Co, Ci*Ci]
        vv = (v[:, :, None] * v[:, None, :]).reshape(-1, ci * ci)
        flat = feats.reshape(b * n, k, ci, 3).to(dtype).contiguous()
        out = _EdgeLinActMean.apply(flat, w, v, wv, vv, layer.act_fn, chunk_rows)  # [B*N, 3, Co]
    return out.view(b, n, 3, -1).transpose(-1, -2)


# Elements of one chunk's [clouds, C_out, 3, N] tensors in the fused point layer: whole clouds per
# chunk, about 0.5 MB each in fp32, so that its half-dozen temporaries stay in the core's caches.
POINT_CHUNK_ELEMS = 2**17


class _PointLinAct(torch.autograd.Function):
    """The fused point layer of :func:`point_lin_act`, processed in chunks of whole clouds.

    Inputs: ``y`` [B, C, 3, M], ``w`` [O, C], ``w_dir`` [O, O], ``bias`` [B, O, 3] or None.
    Outputs: ``out`` [B, O, 3, M] and its mean over M, ``pooled`` [B, O, 3] (computed here so that
    its gradient joins the output's chunk by chunk, in cache, instead of as a broadcast sum over
    the whole feature map). Per chunk: q = w y (+ bias), k = w_dir q, out = q + coef·k (the VN
    nonlinearity). Only ``y`` is saved (the caller's next layer keeps ``out``); the backward
    recomputes q and k per chunk, takes (dq, dk) from :func:`_vn_activation_grads` for the output
    gradient g + g_pooled / M, then dq += w_dirᵀ dk, d w_dir = Σ dk qᵀ, d w = Σ dq yᵀ,
    d bias = Σ_M dq and dy = wᵀ dq.
    """

    # Autocast is off inside (as in _EdgeLinActMean): the layer is elementwise-bound, and its
    # products must not mix dtypes with its accumulators.
    @staticmethod
    def forward(ctx, y, w, w_dir, bias, act, chunk):
        with torch.autocast(y.device.type, enabled=False):
            out = torch.empty(y.shape[0], w.shape[0], *y.shape[2:], dtype=y.dtype, device=y.device)
            pooled = out.new_empty(out.shape[:3])
            for s in range(0, y.shape[0], chunk):
                q, k = _PointLinAct._qk(y[s : s + chunk], w, w_dir, None if bias is None else bias[s : s + chunk])
                o = torch.addcmul(q, _vn_coefficient(q, k, act), k, out=out[s : s + chunk])
                torch.mean(o, dim=-1, out=pooled[s : s + chunk])
        ctx.save_for_backward(y, w, w_dir, bias)
        ctx.act, ctx.chunk, ctx.device_type = act, chunk, y.device.type
        ctx.set_materialize_grads(False)
        return out, pooled

    @staticmethod
    def _qk(y, w, w_dir, bias):
        """q = w y (+ bias) and k = w_dir q for a chunk y [r, C, 3, M] -> two [r, O, 3, M]."""
        r, c, _, m = y.shape
        o = w.shape[0]
        # bmm with an expanded weight, not matmul: matmul would fold the batch through a transposed copy.
        q = torch.bmm(w.expand(r, -1, -1), y.view(r, c, 3 * m)).view(r, o, 3, m)
        if bias is not None:
            q += bias[..., None]
        k = torch.bmm(w_dir.expand(r, -1, -1), q.view(r, o, 3 * m)).view(r, o, 3, m)
        return q, k

    @staticmethod
    def backward(ctx, grad, grad_pooled):
        with torch.autocast(ctx.device_type, enabled=False):
            return _PointLinAct._backward(ctx, grad, grad_pooled)

    @staticmethod
    def _backward(ctx, grad, grad_pooled):
        if grad is None and grad_pooled is None:  # neither output was used
            return None, None, None, None, None, None
        y, w, w_dir, bias = ctx.saved_tensors
        act, chunk = ctx.act, ctx.chunk
        b, c, _, m = y.shape
        o = w.shape[0]
        d_w, d_dir = torch.zeros_like(w), torch.zeros_like(w_dir)
        d_bias = None if bias is None else torch.empty_like(bias)
        d_y = torch.empty_like(y) if ctx.needs_input_grad[0] else None
        for s in range(0, b, chunk):
            yc = y[s : s + chunk]
            r = yc.shape[0]
            q, k = _PointLinAct._qk(yc, w, w_dir, None if bias is None else bias[s : s + chunk])
            if grad_pooled is None:
                g = grad[s : s + r]
            else:
                g = (grad_pooled[s : s + r] / m)[..., None].expand(r, o, 3, m)
                if grad is not None:
                    g = g + grad[s : s + r]
            d_q, d_k = _vn_activation_grads(q, k, g, act)
            d_q, d_k, q = d_q.view(r, o, 3 * m), d_k.view(r, o, 3 * m), q.view(r, o, 3 * m)
            d_dir += torch.bmm(d_k, q.transpose(1, 2)).sum(0)
            d_q = d_q.baddbmm_(w_dir.T.expand(r, -1, -1), d_k)  # dq + w_dirᵀ dk
            d_w += torch.bmm(d_q, yc.view(r, c, 3 * m).transpose(1, 2)).sum(0)
            if d_bias is not None:
                d_bias[s : s + r] = d_q.view(r, o, 3, m).sum(-1)
            if d_y is not None:
                torch.bmm(w.T.expand(r, -1, -1), d_q, out=d_y[s : s + r].view(r, c, 3 * m))
        return d_y, d_w, d_dir, d_bias, None, None


def point_lin_act(
    y: torch.Tensor, w: torch.Tensor, w_dir: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor],
    bias: torch.Tensor | None = None, chunk_elems: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A pure-vector linear layer followed by the VN nonlinearity, on per-point features.

    ``y`` [B, C, 3, *rest] -> ``(out [B, O, 3, *rest], pooled [B, O, 3])``: q = w y (+ ``bias``
    [B, O, 3], one vector per sample, broadcast over rest), k = w_dir q, out = :func:`vn_activation`
    (q, k, act), and ``pooled`` = the mean of ``out`` over rest (what the encoder's global layers and
    its output need). Equal to that composition (a test checks it and its gradients in float64) but
    computed a few clouds at a time in cache, keeping only ``y`` for backward (instead of q and k);
    this is the encoder's per-point stack, elementwise-bound on [B·Ho, 32, 3, 1024] features at
    training batch sizes.
    """
    if torch.compiler.is_compiling():
        q = _channel_matmul(w, y)
        if bias is not None:
            q = q + bias.reshape(*bias.shape, *([1] * (y.dim() - 3)))
        out = _vn_activation_formula(q, _channel_matmul(w_dir, q), act)
        return out, out.flatten(3).mean(-1)
    b, c = y.shape[:2]
    flat = y.reshape(b, c, 3, -1).contiguous()
    dtype = torch.promote_types(flat.dtype, w.dtype)
    chunk = max(1, (chunk_elems or POINT_CHUNK_ELEMS) // (w.shape[0] * flat[0, 0].numel()))
    inference = not (torch.is_grad_enabled() and (y.requires_grad or w.requires_grad or w_dir.requires_grad))
    with torch.autocast(y.device.type, enabled=False):
        flat, w, w_dir, bias = flat.to(dtype), w.to(dtype), w_dir.to(dtype), None if bias is None else bias.to(dtype)
        if inference and fewcol.enabled():
            # The same chunks without the autograd Function, the nonlinearity in one C pass per chunk.
            out = flat.new_empty(b, w.shape[0], *flat.shape[2:])
            for s in range(0, b, chunk):
                q, k = _PointLinAct._qk(flat[s : s + chunk], w, w_dir, None if bias is None else bias[s : s + chunk])
                if fewcol.vn_activation(q, k, act, NORM_EPS, out=out[s : s + chunk]) is None:
                    torch.addcmul(q, _vn_coefficient(q, k, act), k, out=out[s : s + chunk])
            return out.view(b, -1, *y.shape[2:]), out.mean(-1)
        out, pooled = _PointLinAct.apply(flat, w, w_dir, bias, act, chunk)
    return out.view(b, -1, *y.shape[2:]), pooled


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
        if self.conv.stride[0] == 1:
            fast = fewcol.conv1d_same(x, weight, self.conv.padding[0])  # batch-1 inference with fewcol enabled
            if fast is not None:
                return fast
        b = x.shape[0]
        cols = im2col(x, k, self.conv.stride[0], self.conv.padding[0])  # [C*k, B*3*L']
        length = cols.shape[1] // (3 * b)
        # The weight is the left operand, untransposed: at batch 1 (inference) these products
        # stream the weights, and MKL reads a row-major left operand faster than a transposed
        # right one (about 13 % of a DDIM-8 chunk; training is unaffected).
        out = fewcol.matmul(weight.reshape(out_ch, in_ch * k), cols)  # [O, B*3*L']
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
    output (fused with the nonlinearity when :mod:`equibot.nn.fewcol` is enabled).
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
        if not (torch.is_grad_enabled() and (q.requires_grad or k.requires_grad)):
            fused = fewcol.vn_activation(q, k, act.act, NORM_EPS, scale, bias)
            if fused is not None:
                return fused
        out = vn_activation(q, k, act.act)
        return (out if scale is None else scale[:, :, None, None] * out) + bias[..., None]
