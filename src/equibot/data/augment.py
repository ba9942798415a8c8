"""SIM(3) data augmentation through the layouts (the DP+Aug baseline, paper §4.1 "Augmentations").

Each training sample gets one random similarity transform g, applied consistently to all of its
frames: the cloud as points, the state and the action through their layouts (points move, vectors
rotate and scale, directions rotate, scalars stay). The paper's settings: rotation about the
vertical axis U(0, 2π), uniform scale U(0.5, 1.5), Gaussian offset σ = 0.1 × the workspace size.
Rotation and scale act about the task's workspace centre, so the augmented scenes stay around it.
A fresh transform is drawn per sample (the reference draws from a fixed pool of transforms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from ..geometry import SIM3, Layout


@dataclass(frozen=True)
class AugmentationConfig:
    """Random SIM(3) transform parameters: ``rotation`` ("z", "so3" or "none"), scale range,
    offset standard deviation (world units, per axis in ``offset_axes``) and the centre."""

    rotation: str = "z"
    scale: tuple[float, float] = (0.5, 1.5)
    offset_std: float = 0.1
    offset_axes: tuple[int, ...] = (0, 1)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def sample(self, rng: np.random.Generator) -> SIM3:
        base = SIM3.random(rotation=self.rotation, scale=self.scale, translation=0.0, generator=rng)
        offset = np.zeros(3)
        offset[list(self.offset_axes)] = rng.normal(0.0, self.offset_std, size=len(self.offset_axes))
        c = np.asarray(self.center, dtype=np.float64)
        # x -> s R (x - c) + c + offset
        return SIM3(base.rotation, c - base.scale * base.rotation @ c + offset, base.scale)

    @classmethod
    def for_workspace(cls, center, size: float) -> "AugmentationConfig":
        """The paper's DP+Aug settings for a scene of the given centre and extent."""
        return cls(center=tuple(float(v) for v in center), offset_std=0.1 * float(size))


def transform_sample(g: SIM3, sample: dict, state_layout: Layout, action_layout: Layout) -> dict:
    """Apply g to a sample's ``pc`` (points), ``state`` and ``action`` (layouts)."""
    out = dict(sample)
    out["pc"] = g.apply_points(sample["pc"])
    out["state"] = g.apply(state_layout, sample["state"])
    if "action" in sample:
        out["action"] = g.apply(action_layout, sample["action"])
    return out


class AugmentedWindows(Dataset):
    """A :class:`~equibot.data.windows.WindowDataset` whose samples are randomly transformed.

    Same interface as the wrapped dataset (horizons, layouts, ``reseed``, ``all_frames``), so the
    trainer uses it unchanged. ``all_frames()`` returns ``copies`` randomly transformed copies of the
    training frames, so normalisation statistics cover the augmented range.
    """

    def __init__(self, base, config: AugmentationConfig, seed: int = 0, copies: int = 4):
        self.base, self.config, self.copies = base, config, copies
        self.obs_horizon, self.pred_horizon = base.obs_horizon, base.pred_horizon
        self.state_layout, self.action_layout = base.state_layout, base.action_layout
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.base)

    def reseed(self, seed: int | None = None) -> None:
        self.base.reseed(seed)
        self._rng = np.random.default_rng(None if seed is None else [seed, 0xA06])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        g = self.config.sample(self._rng)
        return transform_sample(g, self.base[index], self.state_layout, self.action_layout)

    def all_frames(self) -> dict[str, np.ndarray]:
        frames = self.base.all_frames()
        rng = np.random.default_rng(12345)
        out: dict[str, list] = {"pc": [], "state": [], "action": []}
        for _ in range(self.copies):
            for i in range(len(frames["pc"])):
                g = self.config.sample(rng)
                t = transform_sample(g, {k: frames[k][i].astype(np.float64) for k in out}, self.state_layout, self.action_layout)
                for k in out:
                    out[k].append(t[k])
        return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


__all__ = ["AugmentationConfig", "AugmentedWindows", "transform_sample"]
