"""Opt-in CPU kernel for the few-column matrix products of batch-1 inference.

At batch 1 every product in the U-Nets is ``W [O, K] @ X [K, n]`` with few columns (n = 3·L for
vector features, L = 4..16 steps; the FiLM pass has 3·K_steps), so its time is the time to read W
from memory. torch's CPU back-ends read such products at about half of this machine's streaming
bandwidth (``benchmarks/latency_floor.py``, ``benchmarks/fewcol_kernels.py``). This module holds a
small AVX2/FMA kernel that streams a panel-packed copy of W: ``P [ceil(O/8), K, 8]`` (eight rows of
W, k-major), up to twelve columns of X per pass, so that each k costs one 8-row load, one
broadcast of X[k, j] and one FMA per column.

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

__all__ = ["enable", "disable", "enabled", "available", "eligible", "matmul", "linear", "MAX_COLUMNS", "MIN_WEIGHT_ELEMS"]

# Beyond about 32 columns a product does enough arithmetic per weight that the kernel is bound by
# its FMAs, and torch's blocked GEMM is as fast or faster (benchmarks/results-fewcol-kernels.md).
MAX_COLUMNS = 32
# Small weights stay in cache between steps; packing them gains nothing.
MIN_WEIGHT_ELEMS = 1 << 16

ROWS = 8  # rows of W per packed panel: one 8-float vector per k
COLS = 12  # columns per pass: 12 accumulators + the weight vector + a broadcast fit AVX2's 16 registers
# k per block when n > COLS, so that a panel block of 8 KB stays in L1 across the column passes
# (a small gain: 3.7 -> 3.9 GB/s at 24 columns, measured in one process beside a training run).
K_BLOCK = 256
# Software prefetch of the panel this many floats (2 KB) ahead of the loads. A single core's
# hardware prefetcher does not keep enough reads in flight for a stream consumed this slowly
# (12 FMAs per 32 bytes): 6.8 -> 10.9 GB/s at 12 columns (benchmarks/README.md). 0 turns it off.
PREFETCH_FLOATS = 512


def _panel_function(nb: int, prefetch: int = PREFETCH_FLOATS) -> str:
    """C for columns j0..j0+nb-1 of Y = W X on rows k0..k1-1 of one panel p [K, 8] (rows 8b..8b+7
    of W), into y [n, 8], adding to y's values when ``add`` is set. Per k: one load of the panel,
    nb broadcasts of X[k, j], nb FMAs.

    The accumulators are spelled out as named variables: with an array, gcc keeps them in memory
    and stores all of them on every k, which makes the loop store-bound (2.5x slower here). A
    16-row panel with 6 columns per pass (fewer loads per FMA) measured no faster at 24 columns and
    slower at 12.
    """
    acc = [f"a{j}" for j in range(nb)]
    return "\n".join([
        f"static void panel{nb}(const float* p, const float* x, int64_t k0, int64_t k1, int64_t n, int64_t j0, float* y, int add) {{",
        *[f"  __m256 {a} = add ? _mm256_loadu_ps(y + (j0 + {j}) * {ROWS}) : _mm256_setzero_ps();" for j, a in enumerate(acc)],
        "  for (int64_t k = k0; k < k1; ++k) {",
        *([f"    _mm_prefetch((const char*)(p + k * {ROWS} + {prefetch}), _MM_HINT_T0);"] if prefetch else []),
        f"    const __m256 w = _mm256_loadu_ps(p + k * {ROWS});",
        "    const float* xk = x + k * n + j0;",
        *[f"    {a} = _mm256_fmadd_ps(w, _mm256_broadcast_ss(xk + {j}), {a});" for j, a in enumerate(acc)],
        "  }",
        *[f"  _mm256_storeu_ps(y + (j0 + {j}) * {ROWS}, {a});" for j, a in enumerate(acc)],
        "}",
    ])


def _kernel_source(prefetch: int = PREFETCH_FLOATS) -> str:
    """The C source of the kernel (see :func:`_panel_function`)."""
    return "\n".join([
        "#include <immintrin.h>",
        "#include <stdint.h>",
        *[_panel_function(nb, prefetch) for nb in range(1, COLS + 1)],
        "typedef void (*panel_fn)(const float*, const float*, int64_t, int64_t, int64_t, int64_t, float*, int);",
        f"static const panel_fn PANELS[{COLS + 1}] = {{0, " + ", ".join(f"panel{nb}" for nb in range(1, COLS + 1)) + "};",
        f"/* P [np, K, {ROWS}] (contiguous), X [K, n] (contiguous) -> Y [np, n, {ROWS}]. With more than {COLS}",
        f"   columns, k runs in blocks of {K_BLOCK} so that the column passes after the first read the",
        "   panel block from L1 instead of memory. */",
        "void equibot_fewcol_matmul(const float* P, const float* X, float* Y, int64_t np, int64_t K, int64_t n) {",
        f"  const int64_t kb = n > {COLS} ? {K_BLOCK} : K;",
        "  for (int64_t b = 0; b < np; ++b)",
        "    for (int64_t k0 = 0; k0 < K; k0 += kb)",
        f"      for (int64_t j0 = 0; j0 < n; j0 += {COLS})",
        f"        PANELS[n - j0 < {COLS} ? n - j0 : {COLS}](P + b * K * {ROWS}, X, k0, k0 + kb < K ? k0 + kb : K, n, j0,",
        f"                                               Y + b * n * {ROWS}, k0 > 0);",
        "}",
        "",
    ])


_SOURCE = _kernel_source()
_CFLAGS = ["-O3", "-mavx2", "-mfma", "-shared", "-fPIC"]

_state = {"enabled": False, "lib": None, "error": None}
# parameter -> {(shape, stride, storage offset) of the view: (parameter version, packed copy)}; weak
# identity keys, so a freed model frees its packed copies too.
_packed = WeakIdKeyDictionary()


def _library_path() -> Path:
    root = os.environ.get("EQUIBOT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "equibot")
    tag = hashlib.sha1((_SOURCE + " ".join(_CFLAGS)).encode()).hexdigest()[:16]
    return Path(root) / "kernels" / f"fewcol-{tag}.so"


def _build():
    """The compiled kernel (ctypes), built once per machine into the cache folder."""
    if _state["lib"] is None and _state["error"] is None:
        path = _library_path()
        try:
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
                    src, lib = Path(tmp) / "fewcol.c", Path(tmp) / "fewcol.so"
                    src.write_text(_SOURCE)
                    cc = os.environ.get("CC", "cc")
                    done = subprocess.run([cc, *_CFLAGS, str(src), "-o", str(lib)], capture_output=True, text=True)
                    if done.returncode != 0:
                        raise RuntimeError(f"{cc} failed: {done.stderr.strip()[-500:]}")
                    os.replace(lib, path)  # atomic: a concurrent or interrupted build never leaves half a library
            lib = ctypes.CDLL(str(path))
            fn = lib.equibot_fewcol_matmul
            fn.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int64] * 3
            fn.restype = None
            _state["lib"] = fn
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
    if weight.dim() != 2 or x.dim() != 2 or x.shape[1] > MAX_COLUMNS or weight.numel() < MIN_WEIGHT_ELEMS:
        return None
    if weight.dtype != torch.float32 or x.dtype != torch.float32 or weight.device.type != "cpu" or x.device.type != "cpu":
        return None
    return _parameter_of(weight)


def eligible(weight: torch.Tensor, x: torch.Tensor) -> bool:
    """Whether :func:`matmul` would run ``weight @ x`` on the kernel."""
    return _eligible(weight, x) is not None


def _pack(weight: torch.Tensor) -> torch.Tensor:
    """W [O, K] (any strides) -> P [ceil(O/ROWS), K, ROWS], rows past O zero."""
    o, k = weight.shape
    padded = weight.new_zeros(-(-o // ROWS) * ROWS, k)
    padded[:o] = weight
    return padded.view(-1, ROWS, k).transpose(1, 2).contiguous()


def _panels(param: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    view = (tuple(weight.shape), weight.stride(), weight.storage_offset())
    entries = _packed.get(param)
    if entries is None:
        entries = _packed[param] = {}
    hit = entries.get(view)
    if hit is None or hit[0] != param._version:
        hit = entries[view] = (param._version, _pack(weight.detach()))
    return hit[1]


def matmul(weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``weight @ x`` for weight [O, K], x [K, n]: on the kernel when eligible, else torch."""
    param = _eligible(weight, x)
    if param is None:
        return weight @ x
    panels = _panels(param, weight)
    x = x.contiguous()
    k, n = x.shape
    y = x.new_empty(panels.shape[0], n, ROWS)
    _state["lib"](panels.data_ptr(), x.data_ptr(), y.data_ptr(), panels.shape[0], k, n)
    return y.transpose(1, 2).reshape(-1, n)[: weight.shape[0]]


def linear(layer: torch.nn.Linear, s: torch.Tensor) -> torch.Tensor:
    """``layer(s)`` for s [R, in] with few rows R (the FiLM pass): ``(W sᵀ)ᵀ + b`` on the kernel."""
    if s.dim() != 2 or _eligible(layer.weight, s.t()) is None:
        return layer(s)
    out = matmul(layer.weight, s.t()).t()
    return out if layer.bias is None else out + layer.bias
