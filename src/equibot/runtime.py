"""Process-wide settings, for entry points (the ``equibot`` command, experiment and benchmark
scripts) and programs that ask for them (importing equibot or building an environment applies
none), and loading a saved policy for inference (:func:`load_for_inference`).

``retain_freed_memory()`` asks glibc's ``malloc`` to keep freed memory for reuse. By default glibc
serves large blocks (above a threshold that adapts up to 32 MiB) with ``mmap`` and hands freed
memory at the top of the heap back to the kernel; a training step that allocates and frees
hundreds of MB of activations then touches fresh pages every step (measurements:
``benchmarks/README.md``). With the threshold pinned at its maximum and trimming effectively off,
the same step takes a few page faults; peak memory is unchanged, but the process does not shrink
between steps. ``equibot train`` and ``equibot quickstart`` apply it.

``cpu_has_native_bf16()`` tells whether bfloat16 training (``--mixed-precision bf16``) can be fast
on this CPU; the trainer warns where it cannot.

``use_offscreen_rendering()`` makes MuJoCo (the Robomimic tasks) render offscreen through EGL
unless ``MUJOCO_GL`` already names a backend. The ``equibot`` command applies it before any
command runs.
"""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt parameters (glibc's malloc.h) and glibc's ceiling for the mmap threshold on 64-bit.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MAX_MMAP_THRESHOLD = 32 * 2**20


def retain_freed_memory() -> bool:
    """Keep freed heap memory in the process (glibc on Linux); returns whether it was applied.

    A no-op elsewhere (macOS, musl), and when ``EQUIBOT_MALLOC=default`` is set.
    """
    if not sys.platform.startswith("linux") or os.environ.get("EQUIBOT_MALLOC") == "default":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MAX_MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def cpu_flags() -> frozenset[str] | None:
    """This CPU's feature flags (the ``flags`` line of Linux's ``/proc/cpuinfo``, e.g. ``avx2``);
    None where there is no such file."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "flags":
                    return frozenset(value.split())
    except OSError:
        pass
    return None


def cpu_has_native_bf16() -> bool | None:
    """Whether this CPU has bfloat16 arithmetic (``avx512_bf16`` or ``amx_bf16`` among its
    :func:`cpu_flags`), without which PyTorch emulates bfloat16 several times slower than float32;
    None where it cannot be told."""
    flags = cpu_flags()
    return None if flags is None else bool(flags & {"avx512_bf16", "amx_bf16"})


def use_offscreen_rendering(backend: str = "egl") -> str:
    """Set ``MUJOCO_GL`` to ``backend`` unless it is set already; return the backend in effect.

    MuJoCo chooses its GL backend when it is first imported, so call this before anything imports
    ``mujoco`` (robosuite included). Child processes started afterwards inherit the setting.
    """
    return os.environ.setdefault("MUJOCO_GL", backend)


def load_for_inference(directory, backend: str = "eager", map_location="cpu", **config_overrides):
    """A saved policy ready to act: loaded (:func:`equibot.policies.load_policy`, with the same
    sampling ``config_overrides``), in eval mode, its noise-prediction network on ``backend``
    (:meth:`~equibot.policies.base.DiffusionPolicyBase.optimize_for_inference`: ``"eager"``,
    ``"bf16"``, ``"compile"``, ``"onnxruntime"`` or ``"fewcol"``). What the evaluation (``equibot eval
    --backend``) and a robot's control loop load."""
    from .policies import load_policy

    policy = load_policy(directory, map_location, **config_overrides).eval()
    return policy.optimize_for_inference(backend)
