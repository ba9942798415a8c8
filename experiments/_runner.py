"""What the experiment scripts share: running a CLI step into a log, and the run_info.json record."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

#: ``python -m equibot.cli`` with this interpreter (the one that has the task's extras).
EQUIBOT = [sys.executable, "-m", "equibot.cli"]


def sh(cmd: list[str], log: Path) -> None:
    """Run ``cmd`` on one thread (several run side by side), appending its output to ``log``."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    if proc.returncode:
        raise SystemExit(f"command failed ({proc.returncode}): {' '.join(cmd)}; see {log}")


def train_overrides(args) -> list[str]:
    """``equibot train`` options for the ``--batch-size`` / ``--lr`` given to an experiment script (none: the task's)."""
    out = []
    if getattr(args, "batch_size", None):
        out += ["--batch-size", str(args.batch_size)]
    if getattr(args, "lr", None):
        out += ["--lr", str(args.lr)]
    return out


def load_run_info(path: Path, settings: dict) -> dict:
    """``run_info.json`` (the earlier invocations' durations kept) updated with this invocation."""
    info = json.loads(path.read_text()) if path.exists() else {}
    info.update({
        "command": "python " + " ".join(sys.argv),
        "machine": f"{platform.machine()} {platform.processor()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "settings": settings,
    })
    info.setdefault("durations_s", {})
    return info


def save_run_info(path: Path, info: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(info, indent=2) + "\n")
    tmp.replace(path)
