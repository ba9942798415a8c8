"""Pretrained policies by name: ``load("pusht/equibot")``.

A pretrained policy is a policy directory (``config.json`` + ``model.safetensors``, what
:meth:`~equibot.policies.base.DiffusionPolicyBase.save_pretrained` writes; the weights' SHA-256 is
checked on load) stored as ``<root>/<task>/<method>/`` with a ``card.json`` beside it (where it
came from: source run and checkpoint, training command, seed, steps, commit, date, its evaluation,
size; written by :func:`equibot.pretrained.pack.pack`) and a ``README.md`` made from the card.

Roots, searched in order (the first that holds a name wins):

1. every directory in the environment variable ``EQUIBOT_PRETRAINED_PATH`` (``os.pathsep``-separated),
   for policies of your own;
2. :data:`SHIPPED_ROOT`, this package's folder: the policies that come with equibot (in a clone,
   ``src/equibot/pretrained/``; they are package data, so they are in the wheel too).

Functions taking ``root`` search only that directory instead.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

__all__ = ["SHIPPED_ROOT", "PATH_ENV", "CARD_NAME", "PretrainedNotFoundError", "roots", "available", "path", "load",
           "card", "check_name", "default_pack_root"]

#: The folder of the policies that ship with the package.
SHIPPED_ROOT = Path(__file__).resolve().parent
#: Environment variable with extra roots, searched before :data:`SHIPPED_ROOT`.
PATH_ENV = "EQUIBOT_PRETRAINED_PATH"
CARD_NAME = "card.json"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*/[A-Za-z0-9][A-Za-z0-9_.-]*$")


class PretrainedNotFoundError(ValueError):
    """No pretrained policy of that name (the message lists the available ones)."""


def check_name(name: str) -> str:
    """Return ``name`` if it has the form ``<task>/<method>`` (letters, digits, ``_ . -``), else raise ValueError."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"pretrained policy name {name!r} is not of the form <task>/<method> (e.g. 'pusht/equibot'; "
                         "letters, digits, '_', '.' and '-')")
    return name


def roots() -> list[Path]:
    """The directories searched for pretrained policies, in order (see the module docstring)."""
    extra = [Path(p).expanduser() for p in os.environ.get(PATH_ENV, "").split(os.pathsep) if p.strip()]
    return [*extra, SHIPPED_ROOT]


def default_pack_root() -> Path:
    """Where ``equibot pretrained pack`` writes unless told: the first ``EQUIBOT_PRETRAINED_PATH``
    directory if the variable is set, else :data:`SHIPPED_ROOT`."""
    return roots()[0]


def _is_policy_dir(d: Path) -> bool:
    from ..policies.base import CONFIG_NAME, WEIGHTS_NAME

    return (d / CONFIG_NAME).is_file() and (d / WEIGHTS_NAME).is_file()


def _names_in(root: Path) -> list[str]:
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(f"{d.parent.name}/{d.name}" for d in root.glob("*/*")
                  if d.is_dir() and _NAME.match(f"{d.parent.name}/{d.name}") and _is_policy_dir(d))


def available(root: str | os.PathLike | None = None) -> list[str]:
    """The names of the pretrained policies (``"<task>/<method>"``, sorted) in ``root``, or in every
    root of :func:`roots` when ``root`` is None."""
    if root is not None:
        return _names_in(Path(root))
    return sorted({n for r in roots() for n in _names_in(r)})


def path(name: str, root: str | os.PathLike | None = None) -> Path:
    """The policy directory of the pretrained policy ``name``.

    Raises:
        PretrainedNotFoundError: no root holds a complete policy of that name; the message lists
            the available names and how to add one.
        ValueError: ``name`` is not of the form ``<task>/<method>``.
    """
    check_name(name)
    searched = roots() if root is None else [Path(root)]
    for r in searched:
        if _is_policy_dir(r / name):
            return r / name
    names = available(root)
    where = ", ".join(str(r) for r in searched)
    have = f"available: {', '.join(names)}" if names else "none are installed"
    incomplete = [str(r / name) for r in searched if (r / name).is_dir()]
    why = f" ({incomplete[0]} exists but lacks config.json or model.safetensors)" if incomplete else ""
    raise PretrainedNotFoundError(
        f"no pretrained policy {name!r}{why}; {have} (searched {where}). Pack one from a training run with "
        f"`equibot pretrained pack --run RUN_DIR --name {name}`"
    )


def load(name: str, root: str | os.PathLike | None = None, map_location: Any = "cpu", **config_overrides: Any):
    """Load the pretrained policy ``name`` (e.g. ``"pusht/equibot"``) in eval mode.

    ``config_overrides`` change sampling settings as in :func:`equibot.policies.load_policy` (e.g.
    ``num_inference_steps``). Raises :class:`PretrainedNotFoundError` for an unknown name and
    :class:`equibot.io.CheckpointError` for a corrupt or incomplete one.
    """
    from ..policies import load_policy

    return load_policy(path(name, root), map_location, **config_overrides).eval()


def card(name: str, root: str | os.PathLike | None = None) -> dict[str, Any]:
    """The policy's ``card.json`` (``{}`` if it has none): task, method, source run, training
    command, seed, steps, commit, date, evaluation, size (see :func:`equibot.pretrained.pack.pack`)."""
    f = path(name, root) / CARD_NAME
    if not f.is_file():
        return {}
    try:
        value = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{f} is unreadable or corrupt ({e}); re-pack the policy with `equibot pretrained pack`") from None
    return value if isinstance(value, dict) else {}
