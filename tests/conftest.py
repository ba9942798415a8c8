"""Shared test helpers: random SIM(3) elements and relative errors (float64 where exactness is checked)."""

from __future__ import annotations

import os

# mujoco picks its GL backend when first imported, and the robomimic test modules import robosuite
# (hence mujoco) at collection time: headless offscreen rendering must be chosen before that.
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from equibot.geometry import SIM3  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| (b is the expected value)."""
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


@pytest.fixture
def sim3() -> SIM3:
    """A random element with full-SO(3) rotation, scale in [0.5, 2] and a translation."""
    return SIM3.random(rotation="so3", scale=(0.5, 2.0), translation=1.0, generator=np.random.default_rng(1234))


def rotate_channels(v: torch.Tensor, R: np.ndarray) -> torch.Tensor:
    """Rotate vector features [B, C, 3, ...] by R (xyz axis 2)."""
    Rt = torch.as_tensor(R, dtype=v.dtype)
    return torch.einsum("ij,bcj...->bci...", Rt, v)


def run_in_processes(fn, kwargs_list: list[dict], workers: int = 2) -> list:
    """``[fn(**kw) for kw in kwargs_list]``, computed in ``workers`` spawned processes.

    For the slow scripted-demonstrator checks: each is one simulator process's work on one core,
    and the suite itself runs in one process, so two at a time halve their wall time on the
    2-core CI machine. Spawned rather than forked: a parent that has rendered (MuJoCo's Mesa
    rasteriser) or started torch's thread pool does not survive fork. ``fn`` must be importable
    (a module-level function of the package).
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    workers = max(1, min(workers, len(kwargs_list), os.cpu_count() or 1))
    if workers == 1:
        return [fn(**kw) for kw in kwargs_list]
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        return [f.result() for f in [pool.submit(fn, **kw) for kw in kwargs_list]]


def selected(request, test_name: str) -> list:
    """The ``seed`` parameters of ``test_name``'s items that this session will run (so a module
    fixture computes only what the selected tests need)."""
    return [item.callspec.params["seed"] for item in request.session.items
            if item.originalname == test_name and item.module is request.module]
