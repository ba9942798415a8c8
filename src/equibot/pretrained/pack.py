"""Packing a training run's EMA checkpoint as a named pretrained policy (``equibot pretrained pack``).

A run's ``checkpoints/step_<N>/`` directories hold the EMA weights, ready for inference (the live
weights and optimiser live in ``training_state/``, which is never packed; see
:mod:`equibot.training`). :func:`pack` copies one of them (by default the newest, the one
``checkpoints/latest`` names) to ``<root>/<task>/<method>/`` and writes beside it:

* ``card.json``: ``{"format": "equibot-pretrained", "version": 1, "name", "task", "method",
  "policy_type", "source": {"run", "checkpoint", "step", "weights": "ema"}, "training": {"command",
  "seed", "steps", "num_demos", "data", "batch_size", "lr", ...}, "commit" (the commit the run was
  trained with, if given), "packed_with" ({"equibot": version, "commit": the installed source's git
  commit or None}), "checkpoint_date" (when the checkpoint was written, UTC), "date" (packing, UTC),
  "evaluation" ({setup: summary + "seeds"} from the run's ``eval/<setup>.json`` records of this very
  checkpoint, SHA-256 checked; ``{}`` if it was not evaluated), "sha256" (of ``model.safetensors``),
  "size_bytes" (config + weights)}``;
* ``README.md``: the same, for people.

The new directory is assembled under a hidden temporary name in the same folder, its weights are
loaded once (which checks their SHA-256 and that the config builds the policy), and it is renamed
into place, so a reader never sees a half-copied policy; replacing one needs ``overwrite``.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from . import CARD_NAME, check_name, default_pack_root

__all__ = ["pack", "find_checkpoint", "total_size", "CARD_FORMAT"]

CARD_FORMAT = "equibot-pretrained"
CARD_VERSION = 1
_TRAIN_KEYS = ("steps", "batch_size", "lr", "weight_decay", "warmup_steps", "grad_clip_norm", "ema_power", "ema_max_decay",
               "mixed_precision", "compile")


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} ({what}) is unreadable or corrupt ({e})") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path} ({what}) is not a JSON object")
    return value


def find_checkpoint(run_dir: Path, checkpoint: str | int | None = None) -> Path:
    """The EMA checkpoint directory of ``run_dir`` to pack: ``checkpoint`` given as a directory
    name (``step_0030000``) or a step number (``30000``), else the newest (``checkpoints/latest``,
    or the last ``step_*`` in order).

    Raises:
        ValueError: ``run_dir`` is not a training run, has no checkpoints, or not the one asked for.
    """
    from ..evaluation.protocol import list_checkpoints

    run_dir = Path(run_dir)
    if not (run_dir / "run.json").is_file():
        raise ValueError(f"{run_dir} is not a training run (no run.json); give the --run directory `equibot train` wrote")
    ckpts = list_checkpoints(run_dir)
    if not ckpts:
        raise ValueError(f"run {run_dir} has no checkpoint yet (no checkpoints/step_*); train it first")
    if checkpoint is None:
        pointer = run_dir / "checkpoints" / "latest"
        name = pointer.read_text().strip() if pointer.is_file() else ""
        chosen = [c for c in ckpts if c.name == name] or ckpts[-1:]
        return chosen[0]
    text = str(checkpoint).strip()
    name = f"step_{int(text):07d}" if text.isdigit() else text
    for c in ckpts:
        if c.name == name:
            return c
    raise ValueError(f"run {run_dir} has no checkpoint {text!r}; it has {', '.join(c.name for c in ckpts)}")


def _git_commit(where: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


def _utc(ts: float | None = None) -> str:
    t = _dt.datetime.now(_dt.timezone.utc) if ts is None else _dt.datetime.fromtimestamp(ts, _dt.timezone.utc)
    return t.replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _portable(path: str | Path | None) -> str | None:
    """A path as a card records it: its last component only, since the packing machine's folders
    mean nothing on a user's (the card ships inside the package)."""
    return None if path is None else Path(path).name


def _train_command(run: dict[str, Any], train: dict[str, Any], run_dir: Path) -> str:
    parts = ["equibot train", f"--task {run.get('task')}", f"--method {run.get('method')}",
             f"--data {_portable(run.get('data'))}", f"--run {_portable(run_dir)}", f"--seed {run.get('seed', 0)}"]
    if run.get("num_demos") is not None:
        parts.append(f"--num-demos {run['num_demos']}")
    for key, flag in (("steps", "--steps"), ("batch_size", "--batch-size"), ("lr", "--lr")):
        if key in train:
            parts.append(f"{flag} {train[key]}")
    if train.get("compile"):
        parts.append("--compile")
    return " ".join(parts)


def _evaluation(run_dir: Path, ckpt: Path, sha: str) -> dict[str, Any]:
    """Summaries of the run's eval/<setup>.json episodes of exactly this checkpoint (same SHA-256)."""
    from ..evaluation.stats import summarize

    out: dict[str, Any] = {}
    for f in sorted((Path(run_dir) / "eval").glob("*.json")):
        try:
            rec = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(rec, dict) or rec.get("checkpoint_sha256", {}).get(ckpt.name) != sha:
            continue
        eps = [e for e in rec.get("episodes", []) if e.get("checkpoint") == ckpt.name]
        if eps:
            seeds = sorted(int(e["seed"]) for e in eps)
            out[str(rec.get("setup", f.stem))] = {**summarize(eps), "seeds": [seeds[0], seeds[-1]],
                                                  "noise": rec.get("noise"), "sample_seed": rec.get("sample_seed")}
    from ..evaluation.report import order_setups

    return {s: out[s] for s in order_setups(out)}


def _readme(card: dict[str, Any]) -> str:
    from ..evaluation.report import method_display_name, setup_display_name

    src, tr = card["source"], card["training"]
    lines = [f"# {card['name']}", "",
             f"{method_display_name(card['method'])} on `{card['task']}` (policy type `{card['policy_type']}`): the EMA weights "
             f"of checkpoint `{src['checkpoint']}` (step {src['step']}) of the run `{src['run']}`, "
             f"{card['size_bytes'] / 1e6:.1f} MB.", "",
             "```python", "import equibot.pretrained", "", f"policy = equibot.pretrained.load({card['name']!r})", "```", "",
             "Trained with", "", "```bash", tr["command"], "```", "",
             f"seed {tr.get('seed')}, {tr.get('steps')} steps; trained with commit {card.get('commit') or 'not recorded'}, "
             f"checkpoint written {card['checkpoint_date']}, packed {card['date']}. SHA-256 of `model.safetensors`: "
             f"`{card['sha256']}`.", ""]
    ev = card.get("evaluation") or {}
    if ev:
        lines += ["Evaluation of this checkpoint in its run (mean ± std of the episode score, success rate, episodes, seeds):", "",
                  "| Setup | Score | Success | n | Seeds |", "|---|---|---|---|---|"]
        for setup, c in ev.items():
            lines.append(f"| {setup_display_name(setup)} | {c['mean']:.3f} ± {c['std']:.3f} | {100 * c['success_rate']:.0f} % | "
                         f"{c['n']} | {c['seeds'][0]}–{c['seeds'][1]} |")
    else:
        lines.append("Not evaluated in its run; `equibot eval --policy pretrained:" + card["name"] + " --out DIR` evaluates it.")
    return "\n".join(lines) + "\n"


def _fsync_dir_files(d: Path) -> None:
    for f in d.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def total_size(root: Path) -> int:
    """Bytes of every pretrained policy's files under ``root``."""
    from . import available

    return sum(f.stat().st_size for n in available(root) for f in (Path(root) / n).iterdir() if f.is_file())


def pack(run_dir: str | os.PathLike, name: str, checkpoint: str | int | None = None, root: str | os.PathLike | None = None,
         overwrite: bool = False, commit: str | None = None) -> Path:
    """Copy an EMA checkpoint of ``run_dir`` to ``<root>/<name>/`` with its card (module docstring).

    Args:
        run_dir: a training run (``run.json``, ``checkpoints/step_*``).
        name: ``"<task>/<method>"``, e.g. ``"pusht/equibot"``.
        checkpoint: which checkpoint (:func:`find_checkpoint`; default the newest).
        root: where (default :func:`equibot.pretrained.default_pack_root`).
        overwrite: replace a policy of that name in ``root`` (otherwise refused).
        commit: the commit the run was trained with, recorded in the card.

    Returns:
        The new policy directory.

    Raises:
        ValueError: bad name, not a run, no such checkpoint, the name exists (without ``overwrite``).
        equibot.io.CheckpointError: the checkpoint is corrupt or incomplete.
    """
    from .. import __version__
    from ..evaluation.protocol import checkpoint_sha256
    from ..io import _umask
    from ..policies import load_policy
    from ..policies.base import CONFIG_NAME, WEIGHTS_NAME, read_checkpoint_config

    check_name(name)
    run_dir = Path(run_dir)
    ckpt = find_checkpoint(run_dir, checkpoint)
    root = Path(root) if root is not None else default_pack_root()
    target = root / name
    if target.exists() and not overwrite:
        raise ValueError(f"{target} already holds a pretrained policy {name!r}; pass --overwrite to replace it, or choose "
                         "another --name")
    run = _read_json(run_dir / "run.json", "the run's description")
    train = _read_json(run_dir / "train_config.json", "the training settings") if (run_dir / "train_config.json").is_file() else {}
    load_policy(ckpt)  # refuses a corrupt or incomplete checkpoint (SHA-256, config) before anything is written
    meta = read_checkpoint_config(ckpt)
    sha = checkpoint_sha256(ckpt)
    step = int(ckpt.name.rsplit("_", 1)[1]) if ckpt.name.rsplit("_", 1)[-1].isdigit() else None
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.packing-"))
    try:
        for f in (CONFIG_NAME, WEIGHTS_NAME):
            shutil.copyfile(ckpt / f, tmp / f)
        size = sum((tmp / f).stat().st_size for f in (CONFIG_NAME, WEIGHTS_NAME))
        card = {
            "format": CARD_FORMAT,
            "version": CARD_VERSION,
            "name": name,
            "task": run.get("task"),
            "method": run.get("method"),
            "policy_type": meta.get("policy_type"),
            "source": {"run": _portable(run_dir), "checkpoint": ckpt.name, "step": step, "weights": "ema"},
            "training": {"command": _train_command(run, train, run_dir), "seed": run.get("seed"),
                         "num_demos": run.get("num_demos"), "data": _portable(run.get("data")),
                         **{k: train[k] for k in _TRAIN_KEYS if k in train}},
            "commit": commit,
            "packed_with": {"equibot": __version__, "commit": _git_commit(Path(__file__).resolve().parent)},
            "checkpoint_date": _utc((ckpt / WEIGHTS_NAME).stat().st_mtime),
            "date": _utc(),
            "evaluation": _evaluation(run_dir, ckpt, sha),
            "sha256": sha,
            "size_bytes": size,
        }
        (tmp / CARD_NAME).write_text(json.dumps(card, indent=2) + "\n")
        (tmp / "README.md").write_text(_readme(card))
        _fsync_dir_files(tmp)
        load_policy(tmp)  # the copy loads (its digest checked again)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would hide it from other readers
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.replaced-"))
            os.replace(target, old / target.name)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target
