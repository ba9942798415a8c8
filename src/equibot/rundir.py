"""What may happen to a training run's directory before training starts.

A run directory belongs to one run (``run.json`` names its task, method, data and policy;
``train_config.json`` its training settings; see :mod:`equibot.training` for the rest). These
checks keep one run's files from being mixed with another's:

* a new run needs an empty (or absent) directory; a non-empty one is refused unless the caller
  asks to continue it (:func:`check_resume`) or to replace it (:func:`clear_for_overwrite`, which
  deletes everything in it, ``eval/`` included, and only in a directory that holds a run);
* a resume needs a run there, of the same task, method, data, demonstrations and policy, trained
  with the same settings; what differs is named. Settings left unset on the command line are
  taken from the run, so the same command with ``--resume`` continues exactly. A finished run is
  reported as finished; training it further needs an explicit larger ``--steps``.

Every refusal is a :class:`RunDirError` (a ``ValueError``) whose message names the problem and the
fix; nothing is deleted or written before the checks pass.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["RunDirError", "ResumePlan", "check_new_run", "clear_for_overwrite", "check_resume", "RUN_FILE"]

RUN_FILE = "run.json"
TRAIN_CONFIG_FILE = "train_config.json"

# run.json entries that must agree for a resume, with the command-line flag that sets each.
_RUN_FIELDS = {"task": "--task", "method": "--method", "num_demos": "--num-demos", "seed": "--seed"}
# train_config.json entries that must agree (steps is handled on its own; compile, state_every,
# save_every and log_every do not change what is computed).
_TRAIN_FIELDS = ("batch_size", "lr", "weight_decay", "warmup_steps", "grad_clip_norm", "ema_power", "ema_max_decay",
                 "seed", "mixed_precision", "keep_checkpoints")


class RunDirError(ValueError):
    """A run directory cannot be used as asked (the message says why and what to do)."""


@dataclass
class ResumePlan:
    """What a resume will do: the saved run's settings and where it stands.

    Attributes:
        run: the saved ``run.json``; train: the saved ``train_config.json`` (``{}`` if none).
        step: the step of the saved training state (0: none saved yet, the run starts over).
        finished: the saved state is at (or past) the run's ``steps``.
    """

    run: dict[str, Any]
    train: dict[str, Any]
    step: int

    @property
    def finished(self) -> bool:
        return bool(self.train) and self.step >= int(self.train.get("steps", 0))


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise RunDirError(f"{path} ({what}) is unreadable or corrupt ({e}); start a new run with --overwrite "
                          "or in another --run directory") from None
    if not isinstance(value, dict):
        raise RunDirError(f"{path} ({what}) is not a JSON object; start a new run with --overwrite or in another --run directory")
    return value


def check_new_run(run_dir: Path) -> None:
    """Refuse to start a new run in a directory that already holds files."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is a file, not a run directory; choose another --run")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        what = "a training run" if (run_dir / RUN_FILE).is_file() else "files"
        raise RunDirError(
            f"{run_dir} already holds {what}; continue it with --resume, replace it with --overwrite (deletes its "
            "checkpoints, metrics and eval/ results), or choose another --run"
        )


def clear_for_overwrite(run_dir: Path) -> None:
    """Delete everything in ``run_dir`` if it holds a training run (``run.json``); an empty or absent
    directory is left as it is; any other non-empty directory is refused (it is not ours to delete)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or not any(run_dir.iterdir()):
        return
    if not (run_dir / RUN_FILE).is_file():
        raise RunDirError(
            f"{run_dir} holds files but no training run ({RUN_FILE}); --overwrite only replaces run directories, "
            "so choose an empty or new --run"
        )
    for child in run_dir.iterdir():
        shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()


def _saved_step(run_dir: Path) -> int:
    pointer = run_dir / "training_state" / "latest"
    if not pointer.is_file():
        return 0
    state = run_dir / "training_state" / pointer.read_text().strip() / "trainer.json"
    if not state.is_file():
        return 0
    return int(_read_json(state, "training state").get("step", 0))


def check_resume(run_dir: Path, run_meta: dict[str, Any] | None = None) -> ResumePlan:
    """Check that ``run_dir`` holds a run that ``run_meta`` (the new ``run.json``, JSON-normalised;
    None: only that there is a run) continues.

    Raises:
        RunDirError: there is no run, or it was trained with another task, method, data,
            number of demonstrations, seed or policy (the first difference is named with its flag).
    """
    run_dir = Path(run_dir)
    if not (run_dir / RUN_FILE).is_file():
        where = "does not exist" if not run_dir.exists() else f"holds no training run (no {RUN_FILE})"
        raise RunDirError(f"cannot resume {run_dir}: it {where}; check the path, or drop --resume to start a new run there")
    saved = _read_json(run_dir / RUN_FILE, "the run's description")
    train = _read_json(run_dir / TRAIN_CONFIG_FILE, "the training settings") if (run_dir / TRAIN_CONFIG_FILE).is_file() else {}
    plan = ResumePlan(run=saved, train=train, step=_saved_step(run_dir))
    if run_meta is None:
        return plan
    for key, flag in _RUN_FIELDS.items():
        if key in saved and saved[key] != run_meta.get(key):
            raise RunDirError(
                f"cannot resume {run_dir}: it is a run with {flag} {saved[key]}, not {run_meta.get(key)}; resume it with "
                f"{flag} {saved[key]}, or start the new run in another --run directory"
            )
    # A relative path is compared from here; one that does not exist from here was given elsewhere.
    if "data" in saved and Path(saved["data"]).exists() and Path(saved["data"]).resolve() != Path(run_meta["data"]).resolve():
        raise RunDirError(
            f"cannot resume {run_dir}: it was trained on --data {saved['data']}, not {run_meta['data']}; resume it with "
            f"--data {saved['data']}, or start the new run in another --run directory"
        )
    old_cfg, new_cfg = saved.get("policy_config") or {}, run_meta.get("policy_config") or {}
    diff = sorted(k for k in set(old_cfg) | set(new_cfg) if old_cfg.get(k) != new_cfg.get(k))
    if old_cfg and diff:
        key = diff[0]
        what = "layout" if key.endswith("layout") else "policy setting"
        raise RunDirError(
            f"cannot resume {run_dir}: its policy has a different {what} {key!r} ({old_cfg.get(key)} vs "
            f"{new_cfg.get(key)} now); resume it with the equibot version and settings that started it, or start a new run"
        )
    return plan


def check_resume_settings(run_dir: Path, plan: ResumePlan, train_cfg: dict[str, Any]) -> None:
    """Refuse a resume whose training settings differ from the saved run's (steps: see the module docstring)."""
    for key in _TRAIN_FIELDS:
        if key in plan.train and plan.train[key] != train_cfg.get(key):
            flag = {"batch_size": " (--batch-size)", "lr": " (--lr)"}.get(key, "")
            raise RunDirError(
                f"cannot resume {run_dir}: it was trained with {key}={plan.train[key]}{flag}, not {train_cfg.get(key)}; "
                "resume it with the same settings (leave them out to take the run's), or start a new run"
            )
    old_steps, new_steps = int(plan.train.get("steps", train_cfg["steps"])), int(train_cfg["steps"])
    if new_steps != old_steps and not plan.finished:
        raise RunDirError(
            f"cannot resume {run_dir}: it is a {old_steps}-step run (at step {plan.step}), and its learning-rate schedule "
            f"depends on that; resume it with --steps {old_steps} (or leave --steps out), then extend it once it is finished"
        )
    if new_steps < plan.step:
        raise RunDirError(f"cannot resume {run_dir} to --steps {new_steps}: it is already at step {plan.step}")
