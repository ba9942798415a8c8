"""Small file helpers shared across the package: atomic writes and safetensors I/O.

Every write goes to a temporary file in the same directory, is flushed to disk, and is renamed
over the target (``os.replace``), so readers see either the old or the new content, never a partial
file, and a crash leaves the previous version intact. The file gets the permissions a plain
``open(path, "w")`` would give it (``0o666`` less the process umask), not the temporary file's 0600,
so collaborators who may read the directory may read the outputs.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file


class CheckpointError(ValueError):
    """A checkpoint directory is missing, truncated, corrupt, or does not match the policy."""


def _umask() -> int:
    """The process umask (read by setting and restoring it: POSIX has no read-only call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_target(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[str]:
    """Yield a temporary path next to ``path``; on success it is fsynced and renamed over ``path``,
    on failure removed. Writers write the whole file to the yielded path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        # after the writer: some writers (safetensors) replace the file and give it their own mode
        os.chmod(tmp, 0o666 & ~_umask())
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a file so that readers see either the old or the new content, never a partial one."""
    with atomic_target(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_save_safetensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike, metadata: dict[str, str] | None = None) -> None:
    with atomic_target(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata=metadata)


def load_safetensors(path: Path, what: str = "weights") -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} file {path} does not exist; the checkpoint is incomplete (was saving interrupted?)")
    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{what} file {path} is truncated or corrupt ({e}); re-save or re-download it") from e



def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def describe_weight_mismatch(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor]) -> str | None:
    """None if ``state`` has exactly the keys and shapes of ``own``, else a short description."""
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in own if k in state and state[k].shape != own[k].shape]
    parts = []
    if missing:
        parts.append(f"missing {len(missing)} tensors (e.g. {missing[:3]})")
    if unexpected:
        parts.append(f"unexpected {len(unexpected)} tensors (e.g. {unexpected[:3]})")
    if shapes:
        parts.append(f"shape mismatches ({'; '.join(shapes[:3])})")
    return ", ".join(parts) or None
