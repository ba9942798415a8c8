"""Write the stored observations and expected action chunks of the shipped pretrained policies.

For every pretrained policy in ``--root`` (default: the package's, ``src/equibot/pretrained/``) this
plays its task's environment to a fixed scene (original setup, episode seed :data:`OBS_SEED`),
stacks the first observation ``obs_horizon`` times (as a rollout's history starts), draws the
initial diffusion noise (and DDPM's per-step noise) from ``torch.Generator().manual_seed(0)`` and
stores the chunk the policy predicts from them, in ``--out`` (default
``tests/data/pretrained_obs.npz``), one set of arrays per policy, keyed ``<task>__<method>__<what>``:
``pc`` [1, Ho, N, 3], ``state`` [1, Ho, S], ``initial_noise`` [1, Hp, A], ``step_noise``
[K, 1, Hp, A] (DDPM only), ``chunk`` [1, Hp, A] (all float32), ``sha256`` (of the weights the chunk
came from) and ``task``. ``tests/test_pretrained.py`` checks that every shipped policy still
predicts its chunk. Run it after adding or replacing pretrained weights:

    python tools/make_pretrained_fixture.py

It rewrites the whole file (atomically) and prints what it stored.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "tests" / "data" / "pretrained_obs.npz"
#: The episode seed of the stored scene (the first test seed, :data:`equibot.evaluation.seeds.TEST_SEEDS`).
OBS_SEED = 100_000
NOISE_SEED = 0


def fixture_key(name: str, what: str) -> str:
    """The npz key of array ``what`` of pretrained policy ``name`` ("pusht/equibot" -> "pusht__equibot__what")."""
    return f"{name.replace('/', '__')}__{what}"


def observation(task, num_points: int, obs_horizon: int) -> dict[str, np.ndarray]:
    """The first observation of ``task`` at seed :data:`OBS_SEED`, original scene, as a batch-1
    history of ``obs_horizon`` equal frames: ``{"pc": [1, Ho, num_points, 3], "state": [1, Ho, S]}`` float32."""
    from equibot.evaluation.rollout import subsample_cloud

    env = task.make_env(scene="original")
    try:
        obs, _ = env.reset(seed=OBS_SEED)
    finally:
        env.close()
    pc = subsample_cloud(np.asarray(obs["pc"], dtype=np.float32), num_points, np.random.default_rng(OBS_SEED))
    state = np.asarray(obs["state"], dtype=np.float32)
    return {"pc": np.repeat(pc[None, None], obs_horizon, axis=1), "state": np.repeat(state[None, None], obs_horizon, axis=1)}


def policy_arrays(policy, task) -> dict[str, np.ndarray]:
    """The stored inputs and the predicted chunk of one policy (see the module docstring)."""
    cfg = policy.config
    obs = observation(task, cfg.num_points, cfg.obs_horizon)
    g = torch.Generator().manual_seed(NOISE_SEED)
    noise = torch.randn(1, cfg.pred_horizon, cfg.action_layout.size, generator=g)
    out = {**obs, "initial_noise": noise.numpy()}
    kw = {"initial_noise": noise}
    if cfg.noise_scheduler == "ddpm":
        step = torch.randn(cfg.num_inference_steps, 1, cfg.pred_horizon, cfg.action_layout.size, generator=g)
        out["step_noise"], kw["step_noise"] = step.numpy(), step
    chunk = policy.predict_action_chunk({k: torch.from_numpy(v) for k, v in obs.items()}, **kw)
    out["chunk"] = chunk.detach().float().numpy()
    return out


def make_fixture(root: Path | None = None, out: Path = DEFAULT_OUT) -> list[str]:
    """Write ``out`` for every pretrained policy in ``root`` (default: the shipped ones); return their names."""
    import equibot.pretrained as pretrained
    from equibot.evaluation.protocol import checkpoint_sha256
    from equibot.io import atomic_write_bytes
    from equibot.tasks import get_task

    root = Path(root) if root is not None else pretrained.SHIPPED_ROOT
    names = pretrained.available(root)
    if not names:
        print(f"no pretrained policies in {root}; pack them first (`equibot pretrained pack`); {out} left as it is")
        return []
    arrays: dict[str, np.ndarray] = {}
    for name in names:
        directory = pretrained.path(name, root)
        card = pretrained.card(name, root)
        task = get_task(card.get("task") or name.split("/")[0])
        policy = pretrained.load(name, root)
        for what, value in policy_arrays(policy, task).items():
            arrays[fixture_key(name, what)] = value
        arrays[fixture_key(name, "sha256")] = np.array(checkpoint_sha256(directory))
        arrays[fixture_key(name, "task")] = np.array(task.name)
        print(f"{name}: chunk {list(arrays[fixture_key(name, 'chunk')].shape)} from {directory}")
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(out, buf.getvalue())
    print(f"wrote {out} ({len(names)} policies)")
    return names


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default=None, help="pretrained root (default: the package's shipped policies)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help=f"the npz to write (default {DEFAULT_OUT.relative_to(ROOT)})")
    a = p.parse_args(argv)
    make_fixture(a.root, Path(a.out))


if __name__ == "__main__":
    main()
