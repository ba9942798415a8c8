"""Per-episode records: the small, committed evidence from which an experiment's tables are recomputed.

A training run's ``eval/<setup>.json`` files need the run's checkpoints beside them (their
scores are checked against the checkpoints' SHA-256, :mod:`equibot.evaluation.protocol`), and
runs are far too large to commit. A *records file* keeps what the tables need and nothing more:
one JSON object a line, one line an episode::

    {"cell": ["equibot", "original"], "run": "equibot_s0", "train_seed": 0,
     "checkpoint": "step_0030000", "seed": 100000, "score": 0.92, "success": false, "steps": 300}

* ``cell`` is the path of keys under which the episode's cell sits in the experiment's
  ``results.json``: ``[method, setup]`` for the OOD experiments, ``[task, method, setup,
  "latency_1", "rule"]`` for the deployment experiment, ``[label, setup]`` for the human
  demonstrations;
* ``run`` (the run directory's name) and ``train_seed`` say which training run played it, so
  uncertainty across training seeds can be reported, not only across episodes; a record without a
  run (e.g. a policy evaluated outside a run directory) counts as training seed ``null``;
* ``seed`` (the episode seed), ``score`` and ``success`` are the episode's; other keys are kept
  and ignored.

:func:`aggregate_records` turns records into the nested results dict, each cell
:func:`~equibot.evaluation.stats.summarize` of its episodes plus, per training seed, the seed's
mean and success rate (``train_seeds``) and ``seed_mean`` / ``seed_std`` over the seeds' means
(population std, ``ddof=0``, like the episode std). ``equibot report --records FILE`` recomputes an
experiment's ``results.json`` (and, for ``[method, setup]`` cells, its table and figure) from the
repository alone.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..io import atomic_write_text
from .stats import summarize

__all__ = ["records_from_runs", "write_records", "read_records", "aggregate_records", "RECORD_KEYS"]

RECORD_KEYS = ("cell", "seed", "score", "success")  # what every record must have


def records_from_runs(runs: dict[str, Sequence[Path]], setups: Sequence[str], prefix: Sequence[str] = ()) -> list[dict]:
    """The records of evaluated runs: every stored episode of ``runs`` on ``setups``.

    Args:
        runs: ``{method or label: [run_dir, ...]}``; each run must have ``eval/<setup>.json`` for
            every setup (checked against its checkpoints, as :func:`equibot.evaluation.protocol.aggregate` does).
        setups: the setups to export.
        prefix: keys put before ``[method, setup]`` in each record's ``cell`` (e.g. ``["pusht"]``).

    Returns:
        records in the order method, run, setup, stored episode.
    """
    from .protocol import read_run_episodes

    rows: list[dict] = []
    for method, dirs in runs.items():
        for run_dir in dirs:
            run_dir = Path(run_dir)
            train_seed = _run_seed(run_dir)
            for setup in setups:
                eps, _ = read_run_episodes(run_dir, setup)
                for ep in eps:
                    rows.append({"cell": [*prefix, method, setup], "run": run_dir.name, "train_seed": train_seed, **ep})
    return rows


def _run_seed(run_dir: Path) -> int | None:
    meta = run_dir / "run.json"
    if not meta.is_file():
        return None
    seed = json.loads(meta.read_text()).get("seed")
    return None if seed is None else int(seed)


def write_records(path: Path, rows: Iterable[dict]) -> int:
    """Write ``rows`` to ``path`` as JSON lines, atomically; return how many were written."""
    rows = list(rows)
    for i, row in enumerate(rows):
        _check_row(row, f"record {i}")
    text = "".join(json.dumps(row, separators=(",", ":"), sort_keys=False) + "\n" for row in rows)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(path), text)
    return len(rows)


def read_records(path: Path) -> list[dict]:
    """Read a records file; raises ``FileNotFoundError`` or ``ValueError`` naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: a records file is written by the experiment scripts "
                                f"or by `equibot report --runs ... --save-records {path}`")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}, line {n}: not JSON ({e}); the file is corrupt, re-export it") from None
        _check_row(row, f"{path}, line {n}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path} holds no records")
    return rows


def _check_row(row: Any, where: str) -> None:
    if not isinstance(row, dict):
        raise ValueError(f"{where}: a record must be a JSON object, got {type(row).__name__}")
    missing = [k for k in RECORD_KEYS if k not in row]
    if missing:
        raise ValueError(f"{where}: a record needs {list(RECORD_KEYS)}; this one lacks {missing}")
    cell = row["cell"]
    if not isinstance(cell, list) or not cell or not all(isinstance(k, str) and k for k in cell):
        raise ValueError(f"{where}: 'cell' must be a non-empty list of key strings, got {cell!r}")
    if not np.isfinite(float(row["score"])):
        raise ValueError(f"{where}: score {row['score']!r} is not finite")


def aggregate_records(rows: Sequence[dict]) -> dict:
    """The nested results dict of ``rows``: ``results[k1][k2]...[kn]`` is the cell of the records
    whose ``cell`` is ``[k1, ..., kn]`` (keys in order of first appearance).

    Each cell is :func:`~equibot.evaluation.stats.summarize` of its episodes plus
    ``train_seeds`` (``{seed: {"mean", "success_rate", "n"}}``, the key ``"none"`` for records without a
    training seed), ``seed_mean`` and ``seed_std`` (over the per-seed means, ``ddof=0``).

    Raises:
        ValueError: if one key path is both a cell and a prefix of another cell (the nesting
            would be ambiguous), or if an episode seed repeats within one training run and checkpoint.
    """
    groups: dict[tuple[str, ...], list[dict]] = {}
    for row in rows:
        groups.setdefault(tuple(row["cell"]), []).append(row)
    out: dict = {}
    for key, eps in groups.items():
        seen: set = set()
        for ep in eps:
            ident = (ep.get("run"), ep.get("train_seed"), ep.get("checkpoint"), ep["seed"])
            if ident in seen:
                raise ValueError(f"cell {list(key)}: episode seed {ep['seed']} appears twice for run {ep.get('run')!r} "
                                 f"checkpoint {ep.get('checkpoint')!r}; were the records exported twice?")
            seen.add(ident)
        node = out
        for k in key[:-1]:
            node = node.setdefault(k, {})
            if "mean" in node and "n" in node:
                raise ValueError(f"cell {list(key)} lies under the cell {list(key[:key.index(k) + 1])}")
        if key[-1] in node:
            raise ValueError(f"cell {list(key)} is also a prefix of other cells")
        node[key[-1]] = _cell(eps)
    return out


def _cell(eps: list[dict]) -> dict:
    cell = summarize(eps)
    by_seed: dict[str, list[dict]] = {}
    for ep in eps:
        s = ep.get("train_seed")
        by_seed.setdefault("none" if s is None else str(s), []).append(ep)
    per_seed = {s: summarize(v) for s, v in sorted(by_seed.items(), key=lambda kv: (kv[0] == "none", kv[0].zfill(12)))}
    means = np.array([c["mean"] for c in per_seed.values()], dtype=np.float64)
    cell["train_seeds"] = {s: {"mean": c["mean"], "success_rate": c["success_rate"], "n": c["n"]} for s, c in per_seed.items()}
    cell["seed_mean"] = float(means.mean())
    cell["seed_std"] = float(means.std(ddof=0))
    return cell
