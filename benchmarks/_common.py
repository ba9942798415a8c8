"""Helpers shared by the benchmark scripts (run as ``python benchmarks/<script>.py``, so this
directory is on ``sys.path``)."""

from __future__ import annotations

import platform
import statistics
import shlex
import sys
import time


def cpu_description() -> str:
    """The CPU's model name and its vector extensions (e.g. ``AMD EPYC (avx2)``): the machines
    these benchmarks run on differ between sessions, and the numbers depend on it."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    name = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    extensions = [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]
    return f"{name} ({', '.join(extensions)})" if extensions else name


def median_time(fn, repeats: int, warmup: int = 0) -> float:
    """Median wall time in seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def publish_table(table: str, out: str | None, script: str) -> None:
    """Print a markdown table and, if ``out`` is given, write it atomically with the command line
    that produced it (``python benchmarks/<script> <this run's arguments>``) on top."""
    from equibot.io import atomic_write_text

    print(table)
    if out:
        atomic_write_text(out, f"Command: `python benchmarks/{script} {shlex.join(sys.argv[1:])}`\n\n{table}\n")
