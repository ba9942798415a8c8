"""Save an untrained policy of the size the experiments train (the task's CPU preset) for timing:
``python experiments/deploy/untrained_policy.py TASK METHOD DIR``. Inference time depends on the
architecture, the point count and the denoising steps, not on the weights."""

import sys

import torch

from equibot.tasks import build_policy, get_method, get_task

if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit("usage: python experiments/deploy/untrained_policy.py TASK METHOD DIR")
    task, method, out = sys.argv[1:]
    torch.manual_seed(0)
    print(build_policy(get_task(task), get_method(method)).save_pretrained(out))
