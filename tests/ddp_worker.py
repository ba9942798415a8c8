"""Run by test_training.py under `torch.distributed.run` (or alone): train a tiny EquiBot for a few
steps in float64 and save, per process, what the data-parallel test compares. Not a test module.

Writes ``OUT`` (the final weights, main process only), ``OUT.rank<r>.json`` (the dataset indices
this process fetched, step by step) and ``OUT.rank<r>.grads.safetensors`` (the gradients this
process's optimizer applied at the first step, i.e. after data-parallel averaging).
"""

import json
import sys

import torch
from safetensors.torch import save_file

from equibot import EquiBotConfig, EquiBotPolicy
from equibot.data.windows import WindowDataset
from equibot.training import TrainConfig, Trainer


class RecordingDataset:
    """Passes everything through to ``dataset`` and records the indices fetched."""

    def __init__(self, dataset):
        self._dataset, self.fetched = dataset, []

    def __getattr__(self, name):
        return getattr(self._dataset, name)

    def __len__(self):
        return len(self._dataset)

    def __getitem__(self, index):
        self.fetched.append(int(index))
        return self._dataset[index]


def main(store: str, out: str) -> None:
    cfg = EquiBotConfig.preset("tiny")
    torch.manual_seed(0)
    policy = EquiBotPolicy(cfg).double()
    ds = RecordingDataset(WindowDataset(store, cfg.obs_horizon, cfg.pred_horizon, num_points=32))
    trainer = Trainer(policy, ds, TrainConfig(steps=3, batch_size=8, warmup_steps=1, save_every=100), out + "_run", progress=False)
    first_grads = {}
    step = trainer.optimizer.step

    def recording_step(*args, **kwargs):
        if not first_grads:
            first_grads.update({k: p.grad.detach().clone() for k, p in trainer.policy.named_parameters() if p.grad is not None})
        return step(*args, **kwargs)

    trainer.optimizer.step = recording_step
    trainer.train()
    save_file(first_grads, f"{out}.rank{trainer.rank}.grads.safetensors")
    with open(f"{out}.rank{trainer.rank}.json", "w") as f:
        json.dump(ds.fetched, f)
    if trainer.is_main:
        save_file({k: v.contiguous() for k, v in trainer.policy.state_dict().items()}, out)
    print(f"world={trainer.world}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
