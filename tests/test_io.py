"""File helpers: atomic writes keep the user's permissions; safetensors files carry a content hash."""

import os
import stat

import pytest
import torch

from equibot.io import CheckpointError, atomic_save_safetensors, atomic_write_bytes, load_safetensors


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_atomic_writes_follow_the_umask_not_0600(tmp_path, umask):
    old = os.umask(umask)
    try:
        atomic_write_bytes(tmp_path / "a.json", b"{}")
        atomic_save_safetensors({"w": torch.ones(2)}, tmp_path / "w.safetensors")
    finally:
        os.umask(old)
    for name in ("a.json", "w.safetensors"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask
