"""How fast are batch-1 products with torch and with equibot's few-column kernel? (a benchmark, not a test)

At batch 1 a denoising step is products ``W [O, K] @ X [K, n]`` with few columns (n = 3·L = 12..48)
and hundreds of MB of distinct weights, so each product is bound by reading W from memory
(``latency_floor.py``). This script measures, on one thread, the weight traffic (GB/s) that
``W @ X`` (torch) and ``torch.ops.equibot_fewcol.matmul`` (:mod:`equibot.kernels.fewcol`: an AVX2/FMA kernel on a
panel-packed copy of W) reach on about 200 MB of distinct weights, so that no cache helps, next to the machine's
streaming read bandwidth. Example (what benchmarks/README.md quotes)::

    python benchmarks/fewcol_kernels.py --out benchmarks/results-fewcol-kernels.md
"""

from __future__ import annotations

import argparse
from datetime import date

from _common import cpu_description, median_time, publish_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--columns", type=int, nargs="+", default=[3, 12, 16, 24, 32, 48])
    ap.add_argument("--shapes", nargs="+", default=["1024x3072", "2048x2048", "512x1536"], metavar="OxK",
                    help="weight shapes (default: a 1024 -> 1024 kernel-3 convolution, a FiLM layer of the 1024 level, "
                         "a 512 -> 512 convolution)")
    ap.add_argument("--weights-mb", type=float, default=200.0, help="total size of the distinct weight matrices per shape")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--prefetch", type=int, nargs="+", metavar="FLOATS",
                    help="instead: compare builds of the kernel with these software-prefetch distances "
                         "(floats ahead; 0 = none) on the same weights, round by round")
    ap.add_argument("--panels", action="store_true",
                    help="instead: compare the narrow kernel with the row-broadcast kernel (fewcol.NARROW, "
                         "fewcol.WIDE_VECS) on the same weights, round by round")
    ap.add_argument("--out", help="also write the markdown table to this file")
    args = ap.parse_args()

    import torch

    from equibot.kernels import fewcol

    torch.set_num_threads(1)
    try:
        fewcol.check_available()
    except RuntimeError as e:
        raise SystemExit(str(e))
    # Measure the kernels at every width they are built for (fewcol.KERNEL_COLUMNS), also above the
    # limit the backend's layers use (fewcol.MAX_COLUMNS); wider products have torch's column only.
    policy_limit = fewcol.MAX_COLUMNS

    buf = torch.ones(2**28)  # 1 GiB
    bandwidth = buf.numel() * 4 / median_time(buf.sum, args.repeats, warmup=1) / 1e9
    del buf

    gen = torch.Generator().manual_seed(0)
    if args.prefetch or args.panels:
        table = _variants_table(args, bandwidth, gen)
        publish_table(table, args.out, "fewcol_kernels.py")
        return
    rows = []
    for shape in args.shapes:
        o, k = (int(v) for v in shape.lower().split("x"))
        count = max(1, round(args.weights_mb * 1e6 / (o * k * 4)))
        weights = [torch.randn(o, k, generator=gen) for _ in range(count)]
        nbytes = count * o * k * 4
        for n in args.columns:
            x = torch.randn(k, n, generator=gen)
            matmul = fewcol.OPS["matmul"]
            with torch.no_grad():
                rates = {"torch": nbytes / median_time(lambda: [w @ x for w in weights], args.repeats, warmup=1) / 1e9}
                if n <= fewcol.KERNEL_COLUMNS:  # packed once, as the backend's layers cache them
                    panels = [fewcol.pack(w, n) for w in weights]
                    exact = (weights[0].double() @ x.double()).float()
                    error = float((matmul(panels[0], x, o) - exact).norm() / exact.norm())
                    rates["kernel"] = nbytes / median_time(lambda: [matmul(p, x, o) for p in panels], args.repeats, warmup=1) / 1e9
                    del panels
            if "kernel" in rates:
                rows.append(f"| {o} x {k} | {n} | {rates['torch']:.1f} | {rates['kernel']:.1f} | {rates['kernel'] / rates['torch']:.2f} | {error:.1e} |")
            else:
                rows.append(f"| {o} x {k} | {n} | {rates['torch']:.1f} | – (wider than the kernels) | – | – |")
        weights.clear()  # free this shape's matrices before the next
    header = (f"Conditions: {cpu_description()}, torch {torch.__version__}, one thread, fp32, about {args.weights_mb:.0f} MB "
              f"of distinct weights per shape, medians of {args.repeats} passes over them, {date.today()}.\n\n"
              f"Streaming read bandwidth (sum over a 1 GiB buffer): {bandwidth:.1f} GB/s. The layers send products with at most "
              f"{policy_limit} columns (`fewcol.MAX_COLUMNS`) to the kernels, which are built for at most {fewcol.KERNEL_COLUMNS}.\n\n"
              "| weight O x K | columns n | torch `W @ X` (GB/s) | kernel (GB/s) | kernel / torch | kernel's error vs float64 |\n"
              "|---|---:|---:|---:|---:|---:|")
    publish_table(header + "\n" + "\n".join(rows), args.out, "fewcol_kernels.py")


def _variants_table(args, bandwidth: float, gen) -> str:
    """Weight traffic (GB/s) of kernel variants on the same weights, each round running every
    variant once (so drift hits them alike): builds that differ only in their prefetch distance
    (``--prefetch``), or the two product kernels of one build (``--panels``)."""
    import statistics
    import time

    import torch

    from equibot.kernels import fewcol

    if args.panels:
        lib = fewcol._compile()
        variants = {"narrow kernel (8-row panels)": (lib, lambda n: fewcol.NARROW[0]),
                    "row-broadcast kernel (what n > 12 uses)": (lib, lambda n: 12 // -(-n // 8))}
    else:
        variants = {(f"prefetch {d} floats" if d else "no prefetch"): (fewcol._compile(fewcol._kernel_source(d)), fewcol.panel_rows)
                    for d in args.prefetch}
    rows = []
    for shape in args.shapes:
        o, k = (int(v) for v in shape.lower().split("x"))
        count = max(1, round(args.weights_mb * 1e6 / (o * k * 4)))
        weights = [torch.randn(o, k, generator=gen) for _ in range(count)]
        for n in args.columns:
            x, y = torch.randn(k, n, generator=gen), torch.empty(o, n)
            runs = []
            for lib, panel_rows in variants.values():
                height = panel_rows(n)
                runs.append((getattr(lib, f"equibot_fewcol_matmul{height}"), [fewcol._pack_rows(w, height) for w in weights], []))
            for _ in range(args.repeats):
                for fn, panels, rates in runs:
                    start = time.perf_counter()
                    for p in panels:
                        fn(p.data_ptr(), x.data_ptr(), y.data_ptr(), p.shape[0], k, n, o)
                    rates.append(count * o * k * 4 / (time.perf_counter() - start) / 1e9)
            cells = " | ".join(f"{statistics.median(rates):.1f}" for _, _, rates in runs)
            rows.append(f"| {o} x {k} | {n} | {cells} |")
            runs.clear()
        weights.clear()
    names = " | ".join(variants)
    return (f"Conditions: {cpu_description()}, one thread, fp32, about {args.weights_mb:.0f} MB of distinct weights per shape, "
            f"medians of {args.repeats} rounds (each variant once per round), {date.today()}.\n\n"
            f"Streaming read bandwidth (sum over a 1 GiB buffer): {bandwidth:.1f} GB/s. Weight traffic in GB/s:\n\n"
            f"| weight O x K | columns n | {names} |\n|---|---:|" + "---:|" * len(variants) + "\n" + "\n".join(rows))


if __name__ == "__main__":
    main()
