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


def _tiny_checkpoint(tmp_path):
    from equibot.tasks import build_policy, get_method, get_task

    policy = build_policy(get_task("pusht"), get_method("dp"), down_dims=(8, 16), diffusion_step_embed_dim=8)
    return policy, policy.save_pretrained(tmp_path / "ckpt")


def test_a_checkpoint_overwritten_at_the_same_size_is_refused_by_name(tmp_path):
    from equibot.policies import load_policy

    policy, ckpt = _tiny_checkpoint(tmp_path)
    weights = ckpt / "model.safetensors"
    data = bytearray(weights.read_bytes())
    header = 8 + int.from_bytes(data[:8], "little")
    data[header + 100 : header + 164] = b"\xff" * 64  # NaN bit patterns in the middle of a weight
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model\.safetensors is corrupt.*SHA-256"):
        load_policy(ckpt)


def test_files_without_a_digest_still_load(tmp_path):
    from safetensors.torch import save_file

    save_file({"w": torch.arange(3.0)}, str(tmp_path / "old.safetensors"), metadata={"format": "equibot-policy"})
    assert torch.equal(load_safetensors(tmp_path / "old.safetensors")["w"], torch.arange(3.0))


def test_digest_changes_with_any_tensor_byte_name_or_shape():
    from equibot.io import tensor_digest

    base = {"a": torch.zeros(4), "b": torch.ones(2, dtype=torch.bfloat16)}
    d = tensor_digest(base)
    assert d == tensor_digest({k: v.clone() for k, v in base.items()})
    assert d != tensor_digest({**base, "a": torch.tensor([0.0, 0.0, 0.0, 1e-30])})
    assert d != tensor_digest({"a2": base["a"], "b": base["b"]})
    assert d != tensor_digest({**base, "a": torch.zeros(2, 2)})
