r"""Where a training step's arithmetic goes, and the time floor it sets on this CPU.

For EquiBot and Diffusion Policy in the reference configuration (``EquiBotConfig.preset("reference")``:
1024 points, U-Net widths 256/512/1024; random inputs), the floating-point operations of one
training step's forward and backward pass (``torch.utils.flop_counter``: matrix products and
convolutions, which are nearly all of it) at the given batch sizes, split by the kind of leaf
module that performs them (forward only; backward is about twice the forward). The floor is those
operations at the rate this CPU's single-threaded fp32 matrix product reaches on a large square
product (the median of ``--repeats`` timings): no implementation of the same maths in fp32 on one
thread can be faster. FLOP counts do not depend on the machine; the rate does (the CPU is named).

    python benchmarks/train_step_flops.py --batches 8 32 --out benchmarks/results-train-step-flops.md
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime, timezone
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_description, median_time, publish_table  # noqa: E402
from bench_policies import _inputs, _policy  # noqa: E402


def flops_by_kind(policy, batch: int) -> tuple[float, float, dict[str, float]]:
    """(forward + backward GFLOP, forward GFLOP, {leaf module kind: forward GFLOP})."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = _inputs(policy, batch)
    with FlopCounterMode(display=False, depth=64) as fc:
        loss = policy.compute_loss(inputs)
    forward = fc.get_total_flops()
    counts = {k: sum(v.values()) for k, v in fc.get_flop_counts().items() if k != "Global"}
    leaves = [k for k in counts if not any(o.startswith(k + ".") for o in counts)]
    tops = {type(m).__name__: m for _, m in policy.named_children()}
    kinds: dict[str, float] = {}
    for k in leaves:
        head, _, rest = k.partition(".")
        top = tops.get(head)
        if top is None:
            kind = k
        else:
            mod = top.get_submodule(rest) if rest else top
            parent = top.get_submodule(rest.rsplit(".", 1)[0]) if "." in rest else top
            kind = f"{type(parent).__name__}.{type(mod).__name__}" if rest else type(mod).__name__
        kinds[kind] = kinds.get(kind, 0.0) + counts[k] / 1e9
    with FlopCounterMode(display=False) as fc:
        loss = policy.compute_loss(inputs)
        loss.backward()
    return fc.get_total_flops() / 1e9, forward / 1e9, kinds


def sgemm_gflops(n: int, repeats: int) -> float:
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / median_time(lambda: torch.mm(a, b), repeats, warmup=1) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--policies", nargs="+", default=["equibot", "dp"])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--note", default="", help="conditions to state under the machine line (e.g. other jobs running)")
    ap.add_argument("--out", default=None, help="markdown file (default: print only)")
    a = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    rate = sgemm_gflops(2048, a.repeats)
    lines = [
        "# Training-step arithmetic and its fp32 floor",
        "",
        f"- date: {datetime.now(timezone.utc).strftime('%Y-%m-%d')}",
        f"- machine: {cpu_description()}; one thread" + (f"; {a.note}" if a.note else ""),
        f"- fp32 matrix product, 2048 × 2048, one thread: **{rate:.0f} GFLOP/s** (median of {a.repeats})",
        "",
        "| policy | batch | parameters | forward + backward GFLOP | floor at that rate |",
        "|---|---:|---:|---:|---:|",
    ]
    kinds_tables = []
    for name in a.policies:
        policy = _policy(name, "reference")
        params = sum(p.numel() for p in policy.parameters()) / 1e6
        for batch in a.batches:
            total, forward, kinds = flops_by_kind(policy, batch)
            lines.append(f"| {name} | {batch} | {params:.1f} M | {total:.1f} | {total / rate:.2f} s |")
            if batch == a.batches[0]:
                top = sorted(kinds.items(), key=lambda kv: -kv[1])
                rows = [f"| {k} | {v:.2f} | {100 * v / forward:.0f} % |" for k, v in top if v / forward >= 0.005]
                kinds_tables += ["", f"Forward GFLOP of `{name}` at batch {batch} by leaf module (parent.kind), {forward:.2f} in all:",
                                 "", "| module | GFLOP | share |", "|---|---:|---:|", *rows]
    table = "\n".join(lines + kinds_tables) + "\n"
    publish_table(table, a.out, Path(__file__).name)


if __name__ == "__main__":
    main()
