"""What every converter shares: its error type, all-or-nothing output directories, resampling.

A converter never leaves a half-written output: it writes into a hidden staging directory next to
the target (``.<name>.converting-<pid>``), checks it, and only then renames it onto the target
(``os.replace``; an existing target is replaced only with ``overwrite``, and is moved aside before
the rename and deleted after it). Interrupted or failed conversions delete their staging
directory; one left by a killed process (no longer running) is removed by the next conversion to the
same target.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from equibot.data.store import EpisodeStore
from equibot.geometry import Layout

__all__ = ["ConversionError", "staged_dir", "staged_store", "require", "resample_points"]


class ConversionError(ValueError):
    """The source cannot be converted: the message names what is wrong and how to fix it."""


def require(module: str, extra: str, what: str):
    """Import ``module`` or raise a ConversionError naming the pip extra that installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConversionError(
            f"{what} needs the Python package {module!r}, which is not installed; "
            f"install it with `pip install 'equibot[{extra}]'` (or `pip install {module}`)"
        ) from None


def _check_target(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise ConversionError(f"{out} already exists; choose another output path, or pass --overwrite to replace it")


def _alive(pid: str) -> bool:
    """Whether process ``pid`` (a string from a staging directory's name) is running."""
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:  # someone else's process
        return True
    return True


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield an empty staging directory; on success it replaces ``out`` atomically, on failure it is removed.

    Raises:
        ConversionError: ``out`` exists and ``overwrite`` is False (checked before anything is written).
    """
    out = Path(out)
    _check_target(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.converting-{os.getpid()}"
    for stale in out.parent.glob(f".{out.name}.converting-*"):  # left by a killed conversion
        if not _alive(stale.name.rsplit("-", 1)[1]):
            shutil.rmtree(stale, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.replaced-{os.getpid()}"
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink()


@contextlib.contextmanager
def staged_store(
    out: str | os.PathLike,
    state_layout: Layout,
    action_layout: Layout,
    num_points: int,
    generator: Mapping[str, Any],
    extra_keys: Mapping[str, tuple] | None = None,
    overwrite: bool = False,
) -> Iterator[EpisodeStore]:
    """Yield a new :class:`EpisodeStore` (open for appending) that becomes ``out`` only if the block
    finishes and :meth:`EpisodeStore.verify` passes; otherwise nothing is left at ``out``."""
    with staged_dir(out, overwrite) as tmp:
        store = EpisodeStore.create(tmp, state_layout, action_layout, num_points,
                                    generator=generator, extra_keys=extra_keys)
        try:
            yield store
            if store.num_episodes == 0:
                raise ConversionError("the source holds no episodes; nothing was written")
            store.verify()
        finally:
            store.close()
        (tmp / ".writer.lock").unlink(missing_ok=True)


def resample_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``points`` [M, 3]: without replacement when M >= n, with replacement otherwise."""
    m = len(points)
    if m == 0:
        raise ConversionError("a frame's point cloud is empty")
    return points[rng.choice(m, size=n, replace=m < n)]
