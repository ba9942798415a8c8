"""Run by test_training.py under `torch.distributed.run` (or alone): train a tiny EquiBot for a few
steps in float64 and save the final weights. Not a test module itself."""

import sys

import torch
from safetensors.torch import save_file

from equibot import EquiBotConfig, EquiBotPolicy
from equibot.data.windows import WindowDataset
from equibot.training import TrainConfig, Trainer


def main(store: str, out: str) -> None:
    cfg = EquiBotConfig.preset("tiny")
    torch.manual_seed(0)
    policy = EquiBotPolicy(cfg).double()
    ds = WindowDataset(store, cfg.obs_horizon, cfg.pred_horizon, num_points=32)
    trainer = Trainer(policy, ds, TrainConfig(steps=3, batch_size=8, warmup_steps=1, save_every=100), out + "_run", progress=False)
    trainer.train()
    if trainer.is_main:
        save_file({k: v.contiguous() for k, v in trainer.policy.state_dict().items()}, out)
    print(f"world={trainer.world}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
