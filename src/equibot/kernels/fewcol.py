"""Batch-1 CPU kernels as torch custom ops: ``torch.ops.equibot_fewcol.*`` (the ``fewcol`` extra).

At batch 1 every product in the U-Nets is ``W [O, K] @ X [K, n]`` with few columns (n = 3·L for
vector features, L = 4..16 steps; the FiLM pass has 3·K_steps), so its time is the time to read W
from memory. torch's CPU back-ends read such products at about half of this machine's streaming
bandwidth (``benchmarks/latency_floor.py``, ``benchmarks/fewcol_kernels.py``). This module holds a
small AVX2/FMA kernel that streams a panel-packed copy of W: ``P [ceil(O/8), K, 8]`` (eight rows of
W, k-major), up to twelve columns of X per pass, so that each k costs one 8-row load, one
broadcast of X[k, j] and one FMA per column, with a software prefetch a little ahead of the loads.
Products with more than twelve columns, which are bound by their loads and FMAs rather than by
memory, use a row-broadcast kernel instead (fewer loads per FMA; see :data:`WIDE_VECS`). Around the
products, C helpers do in one pass what costs dozens of small torch operations at batch 1
(``fewcol_helpers.c``): the columns of a temporal convolution and the VN nonlinearity fused with
the U-Net's vector FiLM.

Operations (all float32, CPU, contiguous results; each has a torch twin ``*_reference`` with the
same contract, which the tests compare it with):

* ``matmul(panels, x, out_rows)``: ``W @ x`` from :func:`pack`'s ``panels`` of W [O, K] and
  x [K, n] (n <= :data:`KERNEL_COLUMNS`) -> [out_rows = O, n];
* ``im2col(x, k, stride, pad)``: x [B, C, D, L] (time contiguous) -> columns [C·k, B·D·L'] of
  :func:`equibot.nn.conv1d.im2col`;
* ``im2col_taps(x, length, k, pad)``: x [C, D·L] (rows of ``length`` steps) -> tap-major columns
  [k·C, D·L] of a stride-1, length-keeping convolution (column j·C + c holds W[:, c, j]);
* ``vn_act(q, k, act, eps, scale, bias)``: the VN nonlinearity ``q + (act(p) - p) k / max(|k|, eps)``
  (``p = <q, k> / max(|k|, eps)``, act 0 = ReLU, 1 = Mish) of q, k [B, C, 3, *rest], then
  ``scale [B, C] · out + bias [B, C, 3]`` where given.

Why ``torch.library.custom_op`` and not a C++ ``TORCH_LIBRARY`` extension: the product kernel is
generated C text (one unrolled function per column count, see :func:`_panel_function`), built with
the system C compiler in about a second and loaded with ctypes; a C++ extension would compile
against torch's headers (about a minute, and ninja) for what is a pointer call. The registration
(with ``register_fake``) still makes the ops visible to the dispatcher, so ``torch.compile`` and
``torch.export`` trace around them as single nodes.

Nothing in :mod:`equibot.nn` uses this module: ``policy.optimize_for_inference("fewcol")`` (see
:mod:`equibot.kernels.fewcol_modules`) swaps the network's layers for ones that call these ops.
Needs an x86 CPU with AVX2 and FMA and a C compiler (``$CC`` or ``cc``); the library is built once
per machine and source into ``$EQUIBOT_CACHE/kernels`` (default ``~/.cache/equibot/kernels``).
:func:`check_available` raises :class:`FewcolUnavailableError` (a RuntimeError) naming what is missing. The kernel is single-threaded.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F

__all__ = ["OPS", "FewcolUnavailableError", "available", "check_available", "pack", "panel_rows", "matmul_reference", "im2col_reference",
           "im2col_taps_reference", "vn_act_reference", "ACTIVATIONS", "MAX_COLUMNS", "KERNEL_COLUMNS", "MIN_WEIGHT_ELEMS"]

# Beyond about 32 columns a product does enough arithmetic per weight that the kernels are bound by
# their FMAs, and torch's blocked GEMM is as fast or faster (benchmarks/results-fewcol-kernels.md).
# A setting, up to KERNEL_COLUMNS (the widest product the kernels are built for).
MAX_COLUMNS = 32
KERNEL_COLUMNS = 32
# Small weights stay in cache between steps; packing them gains nothing.
MIN_WEIGHT_ELEMS = 1 << 16

# Two kernels, by column count. Up to 12 columns: panels of 8 rows (one 256-bit vector of W per
# k) and all columns in one pass, so W is read from memory once; the accumulators are columns of
# Y. More columns, where the product is bound by its loads and FMAs rather than by memory: the
# row-broadcast kernel (:func:`_row_broadcast_function`), whose accumulators are rows of Y: per k
# it loads X[k, :] as ceil(n/8) vectors and broadcasts one weight per panel row (12 // ceil(n/8)
# rows), so fewer loads per FMA, again in one pass over W.
# NARROW: (rows, columns per pass, k per block when there are several passes). The layers never
# give it more than 12 columns; the k-blocked multi-pass form serves the comparison of the two
# kernels at wider products (benchmarks/fewcol_kernels.py --panels).
NARROW = (8, 12, 256)
WIDE_VECS = (2, 3, 4)  # row-broadcast kernels for 9..16, 17..24 and 25..32 columns: 6, 4 and 3 rows
assert 8 * max(WIDE_VECS) == 32  # KERNEL_COLUMNS, below
# Software prefetch of the panel this many floats (3 KB) ahead of the loads. A single core's
# hardware prefetcher does not keep enough reads in flight for a stream consumed this slowly
# (12 FMAs per 32 bytes): at 12 columns 5.9-7.1 -> 7.6-9.4 GB/s; 768 was the best, or within noise
# of it, of 0/512/768/1024 over 3 to 24 columns (benchmarks/results-fewcol-prefetch.md). 0 turns it off.
PREFETCH_FLOATS = 768


def _panel_function(rows: int, nb: int, prefetch: int = PREFETCH_FLOATS) -> str:
    """C for columns j0..j0+nb-1 of Y = W X on k0..k1-1 of one panel p [K, rows] (``rows``
    consecutive rows of W), into y [n, rows], adding to y's values when ``add`` is set. Per k:
    rows/8 vector loads of the panel, nb broadcasts of X[k, j], rows/8 · nb FMAs.

    The accumulators are spelled out as named variables: with an array, gcc keeps them in memory
    and stores all of them on every k, which makes the loop store-bound (2.5x slower here).
    """
    vecs = rows // 8
    acc = {(r, j): f"a{r}_{j}" for r in range(vecs) for j in range(nb)}
    # one prefetch per 64-byte line of the panel that a k consumes (at least one per k)
    prefetches = [f"    _mm_prefetch((const char*)(p + k * {rows} + {prefetch + 16 * i}), _MM_HINT_T0);"
                  for i in range(-(-rows // 16))] if prefetch else []
    return "\n".join([
        f"static void panel{rows}_{nb}(const float* p, const float* x, int64_t k0, int64_t k1, int64_t n, int64_t j0, float* y, int add) {{",
        *[f"  __m256 {a} = add ? _mm256_loadu_ps(y + (j0 + {j}) * {rows} + {8 * r}) : _mm256_setzero_ps();"
          for (r, j), a in acc.items()],
        "  for (int64_t k = k0; k < k1; ++k) {",
        *prefetches,
        *[f"    const __m256 w{r} = _mm256_loadu_ps(p + k * {rows} + {8 * r});" for r in range(vecs)],
        "    const float* xk = x + k * n + j0;",
        *[line for j in range(nb) for line in (
            f"    const __m256 x{j} = _mm256_broadcast_ss(xk + {j});",
            *[f"    {acc[r, j]} = _mm256_fmadd_ps(w{r}, x{j}, {acc[r, j]});" for r in range(vecs)])],
        "  }",
        *[f"  _mm256_storeu_ps(y + (j0 + {j}) * {rows} + {8 * r}, {a});" for (r, j), a in acc.items()],
        "}",
    ])


def _matmul_function(shape: tuple[int, int, int], prefetch: int = PREFETCH_FLOATS) -> str:
    """C of ``equibot_fewcol_matmul{rows}``: P [np, K, rows] (contiguous), X [K, n] (contiguous) ->
    Y [O, n] (contiguous, O <= np·rows). Each panel's rows x n block is accumulated in a local
    buffer, then written to its rows of Y."""
    rows, cols, k_block = shape
    return "\n".join([
        *[_panel_function(rows, nb, prefetch) for nb in range(1, cols + 1)],
        f"static const panel_fn PANELS{rows}[{cols + 1}] = {{0, " + ", ".join(f"panel{rows}_{nb}" for nb in range(1, cols + 1)) + "};",
        f"void equibot_fewcol_matmul{rows}(const float* P, const float* X, float* Y, int64_t np, int64_t K, int64_t n, int64_t O) {{",
        f"  float acc[n * {rows}];",
        f"  const int64_t kb = n > {cols} ? {k_block} : K;",
        "  for (int64_t b = 0; b < np; ++b) {",
        "    for (int64_t k0 = 0; k0 < K; k0 += kb)",
        f"      for (int64_t j0 = 0; j0 < n; j0 += {cols})",
        f"        PANELS{rows}[n - j0 < {cols} ? n - j0 : {cols}](P + b * K * {rows}, X, k0, k0 + kb < K ? k0 + kb : K, n, j0, acc, k0 > 0);",
        f"    const int64_t m = O - b * {rows} < {rows} ? O - b * {rows} : {rows};",
        "    for (int64_t r = 0; r < m; ++r)",
        f"      for (int64_t j = 0; j < n; ++j) Y[(b * {rows} + r) * n + j] = acc[j * {rows} + r];",
        "  }",
        "}",
    ])


def _row_broadcast_function(vecs: int, prefetch: int = PREFETCH_FLOATS) -> str:
    """C of ``equibot_fewcol_matmul{rows}`` for 8·(vecs-1) < n <= 8·vecs columns, rows = 12 // vecs:
    P [np, K, rows] (contiguous), X [K, n] (contiguous) -> Y [O, n] (contiguous, O <= np·rows).

    The mirror image of the narrow kernel: per k, ``vecs`` vector loads of the row X[k, :] (the
    last one masked to n), one broadcast of W[o, k] per panel row and rows·vecs FMAs, all columns
    in one pass over W; the accumulators are rows of Y and are stored straight into it. With 24
    columns that is 7 loads per 12 FMAs, against 13 for the narrow kernel.
    """
    rows = 12 // vecs
    acc = {(r, v): f"a{r}_{v}" for r in range(rows) for v in range(vecs)}
    last = vecs - 1
    return "\n".join([
        f"static void rb{rows}(const float* p, const float* x, int64_t K, int64_t n, float* y, int64_t m, __m256i mask) {{",
        *[f"  __m256 {a} = _mm256_setzero_ps();" for a in acc.values()],
        "  for (int64_t k = 0; k < K; ++k) {",
        *([f"    _mm_prefetch((const char*)(p + k * {rows} + {prefetch}), _MM_HINT_T0);"] if prefetch else []),
        "    const float* xk = x + k * n;",
        *[f"    const __m256 x{v} = _mm256_loadu_ps(xk + {8 * v});" for v in range(last)],
        f"    const __m256 x{last} = _mm256_maskload_ps(xk + {8 * last}, mask);",
        *[line for r in range(rows) for line in (
            f"    const __m256 w{r} = _mm256_broadcast_ss(p + k * {rows} + {r});",
            *[f"    {acc[r, v]} = _mm256_fmadd_ps(w{r}, x{v}, {acc[r, v]});" for v in range(vecs)])],
        "  }",
        *[line for r in range(rows) for line in (
            f"  if ({r} < m) {{",
            *[f"    _mm256_storeu_ps(y + {r} * n + {8 * v}, {acc[r, v]});" for v in range(last)],
            f"    _mm256_maskstore_ps(y + {r} * n + {8 * last}, mask, {acc[r, last]});",
            "  }")],
        "}",
        f"void equibot_fewcol_matmul{rows}(const float* P, const float* X, float* Y, int64_t np, int64_t K, int64_t n, int64_t O) {{",
        "  static const int32_t bits[16] = {-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0};",
        f"  const __m256i mask = _mm256_loadu_si256((const __m256i*)(bits + 8 - (n - {8 * last})));",
        "  for (int64_t b = 0; b < np; ++b)",
        f"    rb{rows}(P + b * K * {rows}, X, K, n, Y + b * {rows} * n, O - b * {rows}, mask);",
        "}",
    ])


def _kernel_source(prefetch: int = PREFETCH_FLOATS) -> str:
    """The C source of the library: the generated product kernel, then ``fewcol_helpers.c``."""
    return "\n".join([
        "#include <immintrin.h>",
        "#include <stdint.h>",
        "typedef void (*panel_fn)(const float*, const float*, int64_t, int64_t, int64_t, int64_t, float*, int);",
        _matmul_function(NARROW, prefetch),
        *[_row_broadcast_function(vecs, prefetch) for vecs in WIDE_VECS],
        "",
        (Path(__file__).parent / "fewcol_helpers.c").read_text(),
    ])


_ALL_ROWS = (NARROW[0], *(12 // v for v in WIDE_VECS))
_SOURCE = _kernel_source()
_CFLAGS = ["-O3", "-mavx2", "-mfma", "-shared", "-fPIC", "-lm"]

# The loaded library: {"matmul": {panel rows: C function}, "im2col": ..., "im2col_taps": ..., "vn_act": ...}
_state: dict = {"lib": None, "error": None}


def _library_path(source: str = _SOURCE) -> Path:
    root = os.environ.get("EQUIBOT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "equibot")
    tag = hashlib.sha1((source + " ".join(_CFLAGS)).encode()).hexdigest()[:16]
    return Path(root) / "kernels" / f"fewcol-{tag}.so"


def _compile(source: str = _SOURCE) -> ctypes.CDLL:
    """``source`` built into the cache folder (once per machine and source) and loaded.

    Raises OSError or RuntimeError (no compiler, a toolchain without AVX2, ...)."""
    path = _library_path(source)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            src, lib = Path(tmp) / "fewcol.c", Path(tmp) / "fewcol.so"
            src.write_text(source)
            cc = os.environ.get("CC", "cc")
            try:
                done = subprocess.run([cc, *_CFLAGS, str(src), "-o", str(lib)], capture_output=True, text=True)
            except FileNotFoundError as e:
                raise RuntimeError(f"no C compiler {cc!r} found") from e
            if done.returncode != 0:
                raise RuntimeError(f"{cc} failed: {done.stderr.strip()[-500:]}")
            os.replace(lib, path)  # atomic: a concurrent or interrupted build never leaves half a library
    lib = ctypes.CDLL(str(path))
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    for name, argtypes in (*((f"equibot_fewcol_matmul{rows}", [ptr] * 3 + [i64] * 4) for rows in _ALL_ROWS),
                           ("equibot_im2col", [ptr] * 2 + [i64] * 11),
                           ("equibot_im2col_taps", [ptr] * 2 + [i64] * 5),
                           ("equibot_vn_act", [ptr] * 3 + [i64] * 2 + [ctypes.c_int, ctypes.c_float, ptr, ptr])):
        getattr(lib, name).argtypes = argtypes
        getattr(lib, name).restype = None
    return lib


def _cpu_has_avx2() -> bool:
    from ..runtime import cpu_flags

    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    return {"avx2", "fma"} <= (cpu_flags() or frozenset())


class FewcolUnavailableError(RuntimeError, ValueError):
    """The kernel cannot run on this machine (no AVX2/FMA x86-64 CPU, or no working C compiler).
    A ValueError too, so that a command given ``--backend fewcol`` reports it as bad input."""


def check_available() -> None:
    """Build and load the library (once per process); raise :class:`FewcolUnavailableError` (a
    RuntimeError) naming what is missing."""
    if _state["lib"] is not None:
        return
    if not _cpu_has_avx2():
        raise FewcolUnavailableError(f"the fewcol kernel needs an x86-64 CPU with AVX2 and FMA (this is {platform.machine()} "
                           "without them); use another inference backend, e.g. 'eager' or 'onnxruntime'")
    if _state["error"] is None:
        try:
            lib = _compile()
            _state["lib"] = {"matmul": {rows: getattr(lib, f"equibot_fewcol_matmul{rows}") for rows in _ALL_ROWS},
                             "im2col": lib.equibot_im2col, "im2col_taps": lib.equibot_im2col_taps, "vn_act": lib.equibot_vn_act}
            return
        except (OSError, RuntimeError) as e:
            _state["error"] = f"{type(e).__name__}: {e}"
    raise FewcolUnavailableError(f"the fewcol kernel did not build ({_state['error']}); it needs a C compiler with AVX2 support "
                       "($CC or cc, e.g. apt-get install gcc); use another inference backend, e.g. 'eager' or 'onnxruntime'")


def available() -> bool:
    """Whether the kernel can run here (AVX2 + FMA CPU, and it builds); builds it on first call."""
    try:
        check_available()
    except RuntimeError:
        return False
    return True


def _lib() -> dict:
    if _state["lib"] is None:
        check_available()
    return _state["lib"]


def _check(name: str, t: torch.Tensor, dim: int | None = None) -> None:
    if t.dtype != torch.float32 or t.device.type != "cpu" or (dim is not None and t.dim() != dim):
        raise ValueError(f"equibot_fewcol.{name}: expected a float32 CPU tensor{f' with {dim} dims' if dim else ''}, "
                         f"got {t.dtype} on {t.device} with shape {tuple(t.shape)}")


# --- the products ------------------------------------------------------------------------------

def panel_rows(n: int) -> int:
    """Panel height for a product with n columns: :data:`NARROW`'s up to 12 columns, else the
    row-broadcast kernel's 12 // ceil(n / 8) (see :data:`WIDE_VECS`)."""
    return NARROW[0] if n <= NARROW[1] else 12 // -(-n // 8)


def pack(weight: torch.Tensor, n: int) -> torch.Tensor:
    """W [O, K] (any strides) -> panels [ceil(O/rows), K, rows] for products with n columns
    (rows = :func:`panel_rows`), rows past O zero; the first argument of ``matmul``."""
    return _pack_rows(weight, panel_rows(n))


def _pack_rows(weight: torch.Tensor, rows: int) -> torch.Tensor:
    o, k = weight.shape
    padded = weight.new_zeros(-(-o // rows) * rows, k)
    padded[:o] = weight
    return padded.view(-1, rows, k).transpose(1, 2).contiguous()


def _matmul(panels: torch.Tensor, x: torch.Tensor, out_rows: int) -> torch.Tensor:
    _check("matmul", panels, 3)
    _check("matmul", x, 2)
    k, n = x.shape
    rows = panels.shape[2]
    if not 1 <= n <= KERNEL_COLUMNS or panels.shape[1] != k or rows != panel_rows(n) or not 0 < out_rows <= panels.shape[0] * rows:
        raise ValueError(f"equibot_fewcol.matmul: panels {tuple(panels.shape)} do not fit x {tuple(x.shape)} and {out_rows} "
                         f"rows (pack the weight with pack(weight, n={n}); n <= {KERNEL_COLUMNS})")
    panels, x = panels.contiguous(), x.contiguous()
    y = x.new_empty(out_rows, n)
    _lib()["matmul"][rows](panels.data_ptr(), x.data_ptr(), y.data_ptr(), panels.shape[0], k, n, out_rows)
    return y


def _matmul_fake(panels, x, out_rows):
    return x.new_empty(out_rows, x.shape[1])


def matmul_reference(panels: torch.Tensor, x: torch.Tensor, out_rows: int) -> torch.Tensor:
    """``torch.ops.equibot_fewcol.matmul`` in torch: the weight unpacked from ``panels``, times x."""
    weight = panels.transpose(1, 2).reshape(-1, panels.shape[1])[:out_rows]
    return weight @ x


# --- the columns of temporal convolutions --------------------------------------------------------

def _im2col(x: torch.Tensor, k: int, stride: int, pad: int) -> torch.Tensor:
    _check("im2col", x, 4)
    if x.stride(-1) != 1:
        x = x.contiguous()
    b, c, d, length = x.shape
    out_len = (length + 2 * pad - k) // stride + 1
    cols = x.new_empty(c * k, b * d * out_len)
    sb, sc, sd, _ = x.stride()
    _lib()["im2col"](x.data_ptr(), cols.data_ptr(), c, b, d, length, sc, sb, sd, k, stride, pad, out_len)
    return cols


def _im2col_fake(x, k, stride, pad):
    b, c, d, length = x.shape
    return x.new_empty(c * k, b * d * ((length + 2 * pad - k) // stride + 1))


def im2col_reference(x: torch.Tensor, k: int, stride: int, pad: int) -> torch.Tensor:
    """``torch.ops.equibot_fewcol.im2col`` in torch: x [B, C, D, L] -> [C·k, B·D·L'], row (c, j)
    holding x[:, c, :, t·stride + j - pad] (zero outside 0..L-1)."""
    windows = F.pad(x, (pad, pad)).unfold(-1, k, stride)  # [B, C, D, L', k]
    return windows.permute(1, 4, 0, 2, 3).reshape(x.shape[1] * k, -1)


def _im2col_taps(x: torch.Tensor, length: int, k: int, pad: int) -> torch.Tensor:
    _check("im2col_taps", x, 2)
    c, m = x.shape
    if length < 1 or m % length:
        raise ValueError(f"equibot_fewcol.im2col_taps: {m} columns are not rows of {length} steps")
    x = x.contiguous()
    cols = x.new_empty(k * c, m)
    _lib()["im2col_taps"](x.data_ptr(), cols.data_ptr(), c, m, length, k, pad)
    return cols


def _im2col_taps_fake(x, length, k, pad):
    return x.new_empty(k * x.shape[0], x.shape[1])


def im2col_taps_reference(x: torch.Tensor, length: int, k: int, pad: int) -> torch.Tensor:
    """``torch.ops.equibot_fewcol.im2col_taps`` in torch: x [C, D·L] -> [k·C, D·L] with row j·C + c
    holding x[c, d·L + t + j - pad] (zero where t + j - pad falls outside 0..L-1)."""
    c, m = x.shape
    rows = F.pad(x.reshape(c, m // length, length), (pad, k - 1 - pad))  # [C, D, L + k - 1]
    return torch.stack([rows[..., j : j + length] for j in range(k)]).reshape(k * c, m)


# --- the VN nonlinearity, with the U-Net's FiLM ----------------------------------------------------

# The activations in C and their codes.
ACTIVATIONS = {F.relu: 0, F.mish: 1}


def _vn_act(q: torch.Tensor, k: torch.Tensor, act: int, eps: float, scale: torch.Tensor | None = None,
            bias: torch.Tensor | None = None) -> torch.Tensor:
    _check("vn_act", q)
    _check("vn_act", k)
    if q.shape != k.shape or q.dim() < 3 or q.shape[2] != 3 or act not in (0, 1):
        raise ValueError(f"equibot_fewcol.vn_act: q and k must share a shape [B, C, 3, *rest] and act be 0 (ReLU) or 1 "
                         f"(Mish), got {tuple(q.shape)}, {tuple(k.shape)}, act={act}")
    q, k = q.contiguous(), k.contiguous()
    rows = q.shape[0] * q.shape[1]
    length = q.numel() // (3 * rows)
    if scale is None and bias is not None:
        scale = q.new_ones(rows)
    if scale is not None:
        scale = scale.contiguous()
        bias = bias.contiguous() if bias is not None else q.new_zeros(rows, 3)
        _check("vn_act", scale)
        _check("vn_act", bias)
        if scale.numel() != rows or bias.numel() != 3 * rows:
            raise ValueError(f"equibot_fewcol.vn_act: scale {tuple(scale.shape)} / bias {tuple(bias.shape)} do not fit "
                             f"q {tuple(q.shape)} (expected [B, C] and [B, C, 3])")
    out = torch.empty_like(q)
    _lib()["vn_act"](q.data_ptr(), k.data_ptr(), out.data_ptr(), rows, length, act, eps,
                     None if scale is None else scale.data_ptr(), None if scale is None else bias.data_ptr())
    return out


def _vn_act_fake(q, k, act, eps, scale=None, bias=None):
    return torch.empty_like(q, memory_format=torch.contiguous_format)


def vn_act_reference(q: torch.Tensor, k: torch.Tensor, act: int, eps: float, scale: torch.Tensor | None = None,
                     bias: torch.Tensor | None = None) -> torch.Tensor:
    """``torch.ops.equibot_fewcol.vn_act`` in torch (any float dtype)."""
    fn = {code: f for f, code in ACTIVATIONS.items()}[act]
    norm = k.pow(2).sum(2, keepdim=True).sqrt().clamp_min(eps)
    p = (q * k).sum(2, keepdim=True) / norm
    out = q + (fn(p) - p) / norm * k
    if scale is not None or bias is not None:
        b, c = q.shape[:2]
        extra = (1,) * (q.dim() - 3)
        s = q.new_ones(b, c) if scale is None else scale
        z = q.new_zeros(b, c, 3) if bias is None else bias
        out = s.reshape(b, c, 1, *extra) * out + z.reshape(b, c, 3, *extra)
    return out


# --- registration ---------------------------------------------------------------------------------

# The schemas, the CPU implementations above, and fake (meta) implementations for tracing. The
# low-level Library.define / impl registration: a call costs about a third of what a
# torch.library.custom_op call costs (which adds its own Python layers), and at batch 1 a chunk
# makes over a thousand of them.
_SCHEMAS = {
    "matmul": ("matmul(Tensor panels, Tensor x, int out_rows) -> Tensor", _matmul, _matmul_fake),
    "im2col": ("im2col(Tensor x, int k, int stride, int pad) -> Tensor", _im2col, _im2col_fake),
    "im2col_taps": ("im2col_taps(Tensor x, int length, int k, int pad) -> Tensor", _im2col_taps, _im2col_taps_fake),
    "vn_act": ("vn_act(Tensor q, Tensor k, int act, float eps, Tensor? scale=None, Tensor? bias=None) -> Tensor", _vn_act, _vn_act_fake),
}
_LIBRARY = torch.library.Library("equibot_fewcol", "DEF")
for _name, (_schema, _impl, _fake) in _SCHEMAS.items():
    _LIBRARY.define(_schema)
    _LIBRARY.impl(_name, _impl, "CPU")
    torch.library.register_fake(f"equibot_fewcol::{_name}", _fake, lib=_LIBRARY)
OPS = {name: getattr(torch.ops.equibot_fewcol, name).default for name in _SCHEMAS}
