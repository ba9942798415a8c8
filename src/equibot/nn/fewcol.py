"""Opt-in CPU kernels for batch-1 inference: the few-column matrix products and the work around them.

At batch 1 every product in the U-Nets is ``W [O, K] @ X [K, n]`` with few columns (n = 3·L for
vector features, L = 4..16 steps; the FiLM pass has 3·K_steps), so its time is the time to read W
from memory. torch's CPU back-ends read such products at about half of this machine's streaming
bandwidth (``benchmarks/latency_floor.py``, ``benchmarks/fewcol_kernels.py``). This module holds a
small AVX2/FMA kernel that streams a panel-packed copy of W: ``P [ceil(O/8), K, 8]`` (eight rows of
W, k-major), up to twelve columns of X per pass, so that each k costs one 8-row load, one
broadcast of X[k, j] and one FMA per column, with a software prefetch a little ahead of the loads.
Products with more than twelve columns, which are bound by their loads and FMAs rather than by
memory, use a row-broadcast kernel instead (fewer loads per FMA; see :data:`WIDE_VECS`).

Once the products are fast, the rest of a denoising step is dozens of small torch operations per
layer (the strided copy of im2col, the xyz-axis slices and broadcasts of the VN nonlinearity, the
FiLM affine), each costing more in per-call overhead than in arithmetic. The same library does
those in C: :func:`im2col` (the columns of a temporal convolution), :func:`vn_activation` (the
VN nonlinearity, optionally followed by the U-Net's vector FiLM), one pass each, and the encoder's
:func:`knn` (distances and selection per query, no N x N matrix). The layers call
them when enabled and eligible (same rules as the products) and fall back to torch otherwise.

Use::

    from equibot.nn import fewcol
    fewcol.enable()          # builds the kernel once per machine (a C compiler, about a second; cached)
    ...                      # inference: eligible products now run on it
    fewcol.disable()

Eligible: gradients disabled (inference), not under ``torch.compile``, one torch thread (the
kernel is single-threaded; the batch-1 control-loop setting), float32 on CPU, W a parameter (or a view of one) with at least
:data:`MIN_WEIGHT_ELEMS` elements, and n <= :data:`MAX_COLUMNS`. Everything else, and every product
while the kernels are disabled (the default), runs through torch as before. The packed copies are
cached per parameter (dropped when the parameter is freed, remade after an in-place update), so
memory grows by about the size of the eligible weights. Results equal torch's up to float32
rounding (a different summation order), not bit for bit.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

import torch
from torch.utils.weak import WeakIdKeyDictionary

__all__ = ["enable", "disable", "enabled", "available", "eligible", "matmul", "linear", "im2col", "conv1d_same", "vn_activation", "knn",
           "MAX_COLUMNS", "MIN_WEIGHT_ELEMS"]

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

_state = {"enabled": False, "lib": None, "im2col": None, "im2col_taps": None, "vn_act": None, "knn": None, "error": None}
# parameter -> {(shape, stride, storage offset) of the view: (parameter version, packed copy)}; weak
# identity keys, so a freed model frees its packed copies too.
_packed = WeakIdKeyDictionary()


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
            done = subprocess.run([cc, *_CFLAGS, str(src), "-o", str(lib)], capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"{cc} failed: {done.stderr.strip()[-500:]}")
            os.replace(lib, path)  # atomic: a concurrent or interrupted build never leaves half a library
    lib = ctypes.CDLL(str(path))
    ptr, i64 = ctypes.c_void_p, ctypes.c_int64
    for name, argtypes in (*((f"equibot_fewcol_matmul{rows}", [ptr] * 3 + [i64] * 4) for rows in _ALL_ROWS),
                           ("equibot_im2col", [ptr] * 2 + [i64] * 11),
                           ("equibot_knn", [ptr] * 2 + [i64] * 3 + [ptr]),
                           ("equibot_im2col_taps", [ptr] * 2 + [i64] * 5),
                           ("equibot_vn_act", [ptr] * 3 + [i64] * 2 + [ctypes.c_int, ctypes.c_float, ptr, ptr])):
        getattr(lib, name).argtypes = argtypes
        getattr(lib, name).restype = None
    return lib


def _build():
    """The compiled library's product kernel (ctypes), built once per machine into the cache folder."""
    if _state["lib"] is None and _state["error"] is None:
        try:
            lib = _compile()
            _state["im2col"], _state["vn_act"], _state["knn"] = lib.equibot_im2col, lib.equibot_vn_act, lib.equibot_knn
            _state["im2col_taps"] = lib.equibot_im2col_taps
            _state["lib"] = {rows: getattr(lib, f"equibot_fewcol_matmul{rows}") for rows in _ALL_ROWS}
        except (OSError, RuntimeError) as e:  # no compiler, no AVX2 support in the toolchain, ...
            _state["error"] = f"{type(e).__name__}: {e}"
    return _state["lib"]


def _cpu_has_avx2() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
        return " avx2" in flags and " fma" in flags
    except OSError:
        return False


def available() -> bool:
    """Whether the kernel can run here (AVX2 + FMA CPU, and it builds); builds it on first call."""
    return _cpu_has_avx2() and _build() is not None


def enable() -> None:
    """Route eligible products through the kernel (built once per machine, about a second; cached on disk).

    Raises RuntimeError naming the reason when the kernel cannot be used on this machine.
    """
    if not _cpu_has_avx2():
        raise RuntimeError("the few-column kernel needs a CPU with AVX2 and FMA; inference keeps using torch's products")
    if _build() is None:
        raise RuntimeError(
            f"the few-column kernel did not build ({_state['error']}); it needs a C compiler ($CC or cc) "
            "with AVX2 support; inference keeps using torch's products"
        )
    _state["enabled"] = True


def disable() -> None:
    """Back to torch's products for everything."""
    _state["enabled"] = False


def enabled() -> bool:
    return _state["enabled"]


def _parameter_of(weight: torch.Tensor) -> torch.Tensor | None:
    base = weight if weight._base is None else weight._base
    return base if isinstance(base, torch.nn.Parameter) else None


def _eligible(weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor | None:
    """The parameter behind ``weight`` if ``weight @ x`` should run on the kernel, else None."""
    if not _state["enabled"] or torch.is_grad_enabled() or torch.compiler.is_compiling() or torch.get_num_threads() != 1:
        return None
    if weight.dim() != 2 or x.dim() != 2 or x.shape[1] > min(MAX_COLUMNS, KERNEL_COLUMNS) or weight.numel() < MIN_WEIGHT_ELEMS:
        return None
    if weight.dtype != torch.float32 or x.dtype != torch.float32 or weight.device.type != "cpu" or x.device.type != "cpu":
        return None
    return _parameter_of(weight)


def eligible(weight: torch.Tensor, x: torch.Tensor) -> bool:
    """Whether :func:`matmul` would run ``weight @ x`` on the kernel."""
    return _eligible(weight, x) is not None


def _pack(weight: torch.Tensor, rows: int) -> torch.Tensor:
    """W [O, K] or [O, K1, K2] (any strides; K = K1·K2, row-major) -> P [ceil(O/rows), K, rows], rows past O zero."""
    o = weight.shape[0]
    flat = weight.reshape(o, -1)
    k = flat.shape[1]
    padded = weight.new_zeros(-(-o // rows) * rows, k)
    padded[:o] = flat
    return padded.view(-1, rows, k).transpose(1, 2).contiguous()


def _panel_rows(n: int) -> int:
    """Panel height for a product with n columns: :data:`NARROW`'s up to 12 columns, else the
    row-broadcast kernel's 12 // ceil(n / 8) (see :data:`WIDE_VECS`)."""
    return NARROW[0] if n <= NARROW[1] else 12 // -(-n // 8)


def _run(param: torch.Tensor, weight: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """y [O, n] = weight [O, K] (or a 3-D view, K = K1·K2) @ x [K, n] (contiguous) on the kernel."""
    k, n = x.shape
    rows = _panel_rows(n)
    panels = _panels(param, weight, rows)
    _state["lib"][rows](panels.data_ptr(), x.data_ptr(), y.data_ptr(), panels.shape[0], k, n, weight.shape[0])
    return y


def _panels(param: torch.Tensor, weight: torch.Tensor, rows: int) -> torch.Tensor:
    view = (tuple(weight.shape), weight.stride(), weight.storage_offset(), rows)
    entries = _packed.get(param)
    if entries is None:
        entries = _packed[param] = {}
    hit = entries.get(view)
    if hit is None or hit[0] != param._version:
        hit = entries[view] = (param._version, _pack(weight.detach(), rows))
    return hit[1]


def matmul(weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``weight @ x`` for weight [O, K], x [K, n]: on the kernel when eligible, else torch."""
    param = _eligible(weight, x)
    if param is None:
        return weight @ x
    x = x.contiguous()
    return _run(param, weight, x, x.new_empty(weight.shape[0], x.shape[1]))


def conv1d_same(x: torch.Tensor, weight: torch.Tensor, pad: int) -> torch.Tensor | None:
    """A stride-1, length-keeping 1-D convolution (``2·pad == k - 1``) of one sample on the kernel:
    x [1, C, D, L] (D rows sharing the kernel), weight [O, C, k] (a parameter) -> [1, O, D, L].

    The columns are built tap-major ([k·C, D·L], one shifted copy of x per tap) and the weight is
    packed to match (column j·C + c holds W[:, c, j]). None when not eligible (the rules of
    :func:`matmul`, batch 1, this convolution shape); the caller then takes the general path.
    """
    if x.dim() != 4 or x.shape[0] != 1 or weight.dim() != 3 or 2 * pad != weight.shape[2] - 1 or not _fused_ok(x, weight):
        return None
    _, c, d, length = x.shape
    o, _, k = weight.shape
    n = d * length
    param = _parameter_of(weight)
    if param is None or n > min(MAX_COLUMNS, KERNEL_COLUMNS) or weight.numel() < MIN_WEIGHT_ELEMS:
        return None
    xc = x[0].contiguous()
    cols = x.new_empty(k * c, n)
    _state["im2col_taps"](xc.data_ptr(), cols.data_ptr(), c, n, length, k, pad)
    taps = weight.permute(0, 2, 1)  # [O, k, C]: row-major, column j·C + c, like cols
    return _run(param, taps, cols, x.new_empty(o, n)).view(1, o, d, length)


def linear(layer: torch.nn.Linear, s: torch.Tensor) -> torch.Tensor:
    """``layer(s)`` for s [R, in] with few rows R (the FiLM pass): ``(W sᵀ)ᵀ + b`` on the kernel."""
    if s.dim() != 2 or _eligible(layer.weight, s.t()) is None:
        return layer(s)
    out = matmul(layer.weight, s.t()).t()
    return out if layer.bias is None else out + layer.bias


# The elementwise work around the products: at batch 1 each of these is a few dozen small torch
# operations (strided copies, slices over the xyz axis, broadcasts) whose per-call cost adds up to
# as much as the products themselves; in C each is one pass over its data.

def _fused_ok(*tensors: torch.Tensor, differentiable: bool = True) -> bool:
    """Whether the C helpers may run on ``tensors``; ``differentiable=False`` for results that carry
    no gradient whatever the grad mode (neighbour indices)."""
    if not _state["enabled"] or torch.compiler.is_compiling() or torch.get_num_threads() != 1:
        return False
    if differentiable and torch.is_grad_enabled():
        return False
    return all(t.dtype == torch.float32 and t.device.type == "cpu" for t in tensors)


def im2col(x: torch.Tensor, k: int, stride: int, pad: int) -> torch.Tensor | None:
    """:func:`equibot.nn.conv1d.im2col` of x [B, C, D, L] in one C pass, or None when not enabled
    (or not eligible: gradients, threads, dtype; see the module docstring)."""
    if not _fused_ok(x) or x.stride(-1) != 1:
        return None
    b, c, d, length = x.shape
    out_len = (length + 2 * pad - k) // stride + 1
    cols = x.new_empty(c * k, b * d * out_len)
    sb, sc, sd, _ = x.stride()
    _state["im2col"](x.data_ptr(), cols.data_ptr(), c, b, d, length, sc, sb, sd, k, stride, pad, out_len)
    return cols


ACTIVATIONS = {torch.nn.functional.relu: 0, torch.nn.functional.mish: 1}


def vn_activation(q: torch.Tensor, k: torch.Tensor, act, eps: float, scale: torch.Tensor | None = None,
                  bias: torch.Tensor | None = None, out: torch.Tensor | None = None) -> torch.Tensor | None:
    """The VN nonlinearity ``q + (act(p) - p) k / max(|k|, eps)`` (``p = <q, k> / max(|k|, eps)``) of q, k
    [B, C, 3, *rest] in one C pass, then FiLM ``scale [B, C] · out + bias [B, C, 3]`` if given; into
    ``out`` (contiguous, q's shape) if given. None when not enabled or not eligible (act other than
    ReLU / Mish, gradients, threads, dtype)."""
    code = ACTIVATIONS.get(act)
    extra = [t for t in (scale, bias) if t is not None]
    if code is None or q.shape != k.shape or q.dim() < 3 or q.shape[2] != 3 or not _fused_ok(q, k, *extra):
        return None
    if out is not None and (out.shape != q.shape or not out.is_contiguous() or not _fused_ok(out)):
        return None
    q, k = q.contiguous(), k.contiguous()
    rows = q.shape[0] * q.shape[1]
    length = q.numel() // (3 * rows)
    out = torch.empty_like(q) if out is None else out
    if scale is None and bias is not None:
        scale = torch.ones(rows)
    if scale is not None:
        scale = scale.contiguous()
        bias = bias.contiguous() if bias is not None else torch.zeros(rows, 3)
        if scale.numel() != rows or bias.numel() != 3 * rows:
            return None
    _state["vn_act"](q.data_ptr(), k.data_ptr(), out.data_ptr(), rows, length, code, eps,
                     None if scale is None else scale.data_ptr(), None if scale is None else bias.data_ptr())
    return out


# Neighbour lists longer than this go to torch (the C selection keeps them in a fixed-size buffer).
KNN_MAX_K = 64


def knn(points: torch.Tensor, k: int) -> torch.Tensor | None:
    """:func:`equibot.nn.knn.knn` (self first, then ascending distance) in C, without the [B, N, N]
    distance matrix and its top-k: points [B, N, 3] -> idx [B, N, k] (int64); None when not enabled
    or not eligible. Exact ties may be ordered differently from torch's topk."""
    if not _fused_ok(points, differentiable=False) or points.dim() != 3 or points.shape[-1] != 3 or not 1 <= k <= min(KNN_MAX_K, points.shape[1]):
        return None
    b, n, _ = points.shape
    points = points.contiguous()
    idx = torch.empty(b, n, k, dtype=torch.int64)
    work = points.new_empty(5 * n)
    _state["knn"](points.data_ptr(), idx.data_ptr(), b, n, k, work.data_ptr())
    return idx
