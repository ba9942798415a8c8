"""Fast paths of the VN layers: the same functions as :mod:`equibot.nn.vn`, computed faster or
in less memory.

:mod:`equibot.nn.vn` holds the reference maths and dispatches to these while its switch is on
(``equibot.nn.vn.set_fused``, on by default; off under ``torch.compile``, which fuses the reference
formulas itself, except for the edge layer). Each equals its reference up to floating-point
rounding, values and gradients (``tests/test_vn_fused.py``, float64):

* :class:`_VNActivation`: the VN nonlinearity with a hand-written backward that keeps only q and k
  (autograd would keep about six tensors of q's size); at inference the same arithmetic without
  the autograd Function's per-call cost;
* :func:`edge_lin_act_mean`: the encoder's first layer on every kNN edge and the mean over
  neighbours, from each edge's Gram matrix, in cache-sized chunks, without materialising the
  [B, C_out, 3, N, k] tensors (forward and backward);
* :func:`point_lin_act`: a per-point VN linear layer + nonlinearity and its mean over points, a
  few clouds at a time, keeping only its input for backward.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

from .vn import NORM_EPS, _xyz_dot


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
    """:func:`equibot.nn.vn.vn_activation` through :class:`_VNActivation` when a gradient is needed;
    at inference the same arithmetic without the autograd Function's per-call cost (about 0.1 ms,
    which at batch 1 is as much as the arithmetic itself)."""
    if not (torch.is_grad_enabled() and (q.requires_grad or k.requires_grad)):
        return torch.addcmul(q, _vn_coefficient(q, k, act), k)
    return _VNActivation.apply(q, k, act)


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
def edge_lin_act_mean(feats: torch.Tensor, layer, chunk_rows: int = EDGE_CHUNK_ROWS) -> torch.Tensor:
    """:func:`equibot.nn.vn.edge_lin_act_mean`, fused: ``layer`` applied to every edge, then the mean over the neighbours, computed without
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
    """:func:`equibot.nn.vn.point_lin_act`, fused: a pure-vector linear layer followed by the VN
    nonlinearity, on per-point features.

    ``y`` [B, C, 3, *rest] -> ``(out [B, O, 3, *rest], pooled [B, O, 3])``: q = w y (+ ``bias``
    [B, O, 3], one vector per sample, broadcast over rest), k = w_dir q, out = :func:`vn_activation`
    (q, k, act), and ``pooled`` = the mean of ``out`` over rest (what the encoder's global layers and
    its output need). Equal to that composition (a test checks it and its gradients in float64) but
    computed a few clouds at a time in cache, keeping only ``y`` for backward (instead of q and k);
    this is the encoder's per-point stack, elementwise-bound on [B·Ho, 32, 3, 1024] features at
    training batch sizes.
    """
    b, c = y.shape[:2]
    flat = y.reshape(b, c, 3, -1).contiguous()
    dtype = torch.promote_types(flat.dtype, w.dtype)
    chunk = max(1, (chunk_elems or POINT_CHUNK_ELEMS) // (w.shape[0] * flat[0, 0].numel()))
    with torch.autocast(y.device.type, enabled=False):
        flat, w, w_dir, bias = flat.to(dtype), w.to(dtype), w_dir.to(dtype), None if bias is None else bias.to(dtype)
        out, pooled = _PointLinAct.apply(flat, w, w_dir, bias, act, chunk)
    return out.view(b, -1, *y.shape[2:]), pooled
