"""Small file helpers shared across the package: atomic writes and integrity-checked safetensors I/O.

Every write goes to a temporary file in the same directory, is flushed to disk, and is renamed
over the target (``os.replace``), so readers see either the old or the new content, never a partial
file, and a crash leaves the previous version intact. The file gets the permissions a plain
``open(path, "w")`` would give it (``0o666`` less the process umask), not the temporary file's 0600,
so collaborators who may read the directory may read the outputs.

Every safetensors file written here records a SHA-256 of its tensors (names, dtypes, shapes and
bytes; :func:`tensor_digest`) in its metadata under ``"sha256"``, and :func:`load_safetensors`
recomputes it: a file whose bytes were changed, even at the same size, is refused with a
:class:`CheckpointError` instead of loading weights that would predict garbage (NaN actions). Files
without the entry (written before it existed) load unchecked.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import torch
from safetensors import SafetensorError
from safetensors import safe_open
from safetensors.torch import save_file

#: The safetensors metadata key that holds :func:`tensor_digest` of the file's tensors.
DIGEST_KEY = "sha256"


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


def tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) of a set of tensors: every name, dtype, shape and the raw bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy())  # a view: no copy of the weights
    return h.hexdigest()


def atomic_save_safetensors(tensors: dict[str, torch.Tensor], path: str | os.PathLike) -> None:
    """Write ``tensors`` to a safetensors file atomically, with their :func:`tensor_digest` as its
    only metadata entry (safetensors writes several entries in an arbitrary order, so equal
    tensors would not always give equal files)."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_target(path) as tmp:
        save_file(tensors, tmp, metadata={DIGEST_KEY: tensor_digest(tensors)})


def load_safetensors(path: Path, what: str = "weights") -> dict[str, torch.Tensor]:
    """Load a safetensors file on the CPU, checking its recorded digest.

    Raises:
        CheckpointError: the file is missing, truncated or unreadable, or its tensors do not match
            the digest recorded when it was written (corrupted or modified).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} file {path} does not exist; the checkpoint is incomplete (was saving interrupted?)")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            recorded = (f.metadata() or {}).get(DIGEST_KEY)
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{what} file {path} is truncated or corrupt ({e}); re-save or re-download it") from e
    if recorded is not None and tensor_digest(tensors) != recorded:
        raise CheckpointError(
            f"{what} file {path} is corrupt: its tensors do not match the SHA-256 recorded when it was saved "
            "(its bytes were changed after saving); re-save or re-download it, or use another checkpoint"
        )
    return tensors


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
