"""Evaluating one saved policy that is not in a run directory (``equibot eval --policy``).

The policy (a pretrained one, :mod:`equibot.pretrained`, or any directory holding ``config.json`` +
``model.safetensors``) plays ``episodes`` episodes per OOD setup on the seeds ``seed_start,
seed_start + 1, ...`` (by default the test range, :data:`~equibot.evaluation.seeds.TEST_SEEDS`: the
same scenes as every committed experiment), exactly as a run's checkpoint does in
:func:`~equibot.evaluation.protocol.evaluate_run` (same rollouts, noise pairing and sample seed), and
the results go to ``out_dir``:

* ``out_dir/results.json``: ``{label: {setup: cell}}``, cells from
  :func:`~equibot.evaluation.stats.summarize` (``mean``, ``std``, ``success_rate``, ``n``,
  ``success_ci95``, ``mean_ci95``), the schema of the experiments' ``results.json``, for the setups
  of this call; ``results.md`` (the table) and ``results.png`` beside it
  (:func:`~equibot.evaluation.report.write_results`);
* ``out_dir/<setup>.json``: the per-episode records, the run evaluation's format (``"format":
  "equibot-eval"``, ``task``, ``setup``, ``seeds``, ``sample_seed``, ``noise``, ``clouds``, ``episodes``: [{``seed``,
  ``score``, ``success``, ``steps``}, ...]) plus ``policy`` (what was evaluated, e.g.
  ``"pretrained:pusht/equibot"``), ``label``, ``policy_sha256`` (of its ``model.safetensors``) and
  ``max_episode_steps``;
* ``out_dir/records.jsonl``: the same episodes as records of this call's setups, with the
  training run and seed the policy comes from where its card or run says (:func:`training_origin`;
  :mod:`equibot.evaluation.records`; ``equibot report --records`` recomputes ``results.json``, and
  merges several such files into one table);
* ``out_dir/videos/<setup>_seed<seed>_score<score>.gif`` for the first ``num_videos`` seeds.

Resumable and interrupt-safe: every finished episode is kept in ``out_dir/.<setup>.partial.json``
(atomically) and a later call with the same settings continues from it; a setup whose record was
made with the same policy and settings is not played again. A directory holding another policy's
records (another SHA-256) is refused, so two policies' episodes never mix.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from ..io import atomic_write_text
from ..tasks import TaskSpec
from .protocol import EVAL_FORMAT, EVAL_VERSION, _read_partial, checkpoint_sha256
from .records import aggregate_records, write_records
from .rollout import cloud_schedule, evaluate
from .seeds import TEST_SEEDS, episode_seeds

__all__ = ["evaluate_policy", "RESULTS_NAME"]

RESULTS_NAME = "results.json"


def _check_layouts(policy_dir: Path, task: TaskSpec) -> None:
    from ..geometry import Layout
    from ..policies.base import read_checkpoint_config

    cfg = read_checkpoint_config(policy_dir).get("config", {})
    for key, want in (("state_layout", task.state_layout), ("action_layout", task.action_layout)):
        if key in cfg and Layout.from_dict(cfg[key]) != want:
            raise ValueError(
                f"the policy in {policy_dir} has the {key.replace('_', ' ')} {Layout.from_dict(cfg[key])!r}, task "
                f"{task.name!r} has {want!r}: it was trained for another task; evaluate it with the --task it was trained on"
            )


def _existing_records(out_dir: Path) -> dict[str, dict]:
    """The per-setup records already in ``out_dir`` (``{file name: record}``)."""
    found = {}
    for f in sorted(out_dir.glob("*.json")):
        if f.name == RESULTS_NAME:
            continue
        try:
            rec = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(rec, dict) and rec.get("format") == EVAL_FORMAT:
            found[f.name] = rec
    return found


def training_origin(policy_dir: Path) -> dict:
    """Which training run a saved policy comes from, as record keys: ``{"run", "train_seed"}``.

    Read from the policy's ``card.json`` (a pretrained policy: ``source.run`` and ``training.seed``,
    :mod:`equibot.pretrained`) or, for a run's checkpoint, from the run's ``run.json`` two folders up
    (``seed``); empty when neither says, and such records count as training seed ``null``. With it
    the records of a pretrained policy join those of training runs in one table with the spread
    across training seeds (:func:`~equibot.evaluation.records.aggregate_records`).
    """
    policy_dir = Path(policy_dir)
    card_path = policy_dir / "card.json"
    if card_path.is_file():
        card = json.loads(card_path.read_text())
        seed = card.get("training", {}).get("seed")
        run = card.get("source", {}).get("run")
        return {**({"run": str(run)} if run else {}), **({"train_seed": int(seed)} if seed is not None else {})}
    run_json = policy_dir.parent.parent / "run.json"  # <run>/checkpoints/step_N
    if policy_dir.parent.name == "checkpoints" and run_json.is_file():
        seed = json.loads(run_json.read_text()).get("seed")
        return {"run": policy_dir.parent.parent.name, **({"train_seed": int(seed)} if seed is not None else {})}
    return {}


def evaluate_policy(
    policy_dir: Path,
    task: TaskSpec,
    setups: Sequence[str],
    episodes: int,
    out_dir: Path,
    *,
    label: str,
    spec: str | None = None,
    seed_start: int = TEST_SEEDS.start,
    num_workers: int = 2,
    num_videos: int = 0,
    progress: bool = True,
    sample_seed: int = 0,
    paired_noise: bool = True,
    inference_backend: str = "eager",
    skip_unread_clouds: bool = True,
) -> dict:
    """Evaluate the policy in ``policy_dir`` on every setup into ``out_dir`` (see the module docstring).

    Args:
        policy_dir: a policy directory (``config.json`` + ``model.safetensors``).
        task: the task it was trained for (its layouts must match the policy's).
        setups / episodes / seed_start: the seeds are ``seed_start ... seed_start + episodes - 1``
            in every setup (:func:`~equibot.evaluation.seeds.episode_seeds`).
        out_dir: where the files go (created).
        label: the method key of ``results.json`` (e.g. ``"equibot"``).
        spec: how the policy was named (recorded; default ``str(policy_dir)``).
        num_workers, num_videos, progress, sample_seed, paired_noise, inference_backend,
            skip_unread_clouds: as in :func:`~equibot.evaluation.protocol.evaluate_run`.

    Returns:
        ``{label: {setup: summarize(episodes)}}``, what ``results.json`` holds.

    Raises:
        ValueError: an unknown setup, bad seeds, layouts that do not fit the task, or an
            ``out_dir`` holding another policy's evaluation.
    """
    from ..runtime import load_for_inference
    from .report import write_results

    policy_dir, out_dir = Path(policy_dir), Path(out_dir)
    task.check_setups(setups)
    seeds = episode_seeds(seed_start, episodes)
    _check_layouts(policy_dir, task)
    sha = checkpoint_sha256(policy_dir)
    spec = spec or str(policy_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file; give a directory for results.json and the episode records")
    existing = _existing_records(out_dir) if out_dir.is_dir() else {}
    for fname, rec in existing.items():
        if rec.get("policy_sha256") != sha:
            raise ValueError(
                f"{out_dir} already holds the evaluation of another policy ({fname}: {rec.get('policy', 'a run checkpoint')}); "
                "choose another --out directory (or delete that one)"
            )
    out_dir.mkdir(parents=True, exist_ok=True)
    video_dir = out_dir / "videos"
    clouds = cloud_schedule(task, skip_unread_clouds)
    policy = None
    results: dict[str, list[dict]] = {}  # setup -> episodes
    for setup in setups:
        settings = {"task": task.name, "setup": setup, "seeds": seeds, "policy_sha256": sha, "sample_seed": int(sample_seed),
                    "noise": "paired" if paired_noise else "independent", "max_episode_steps": int(task.max_episode_steps),
                    "clouds": clouds}
        done = existing.get(f"{setup}.json")
        # records written before the "clouds" key observed every step's cloud
        if done is not None and {k: done.get(k, "every step" if k == "clouds" else None) for k in settings} == settings:
            results[setup] = done["episodes"]  # already played with these settings
            continue
        progress_file = out_dir / f".{setup}.partial.json"
        kept = _read_partial(progress_file, settings).get("policy", {})

        def keep(result: dict) -> None:
            kept[str(result["seed"])] = result
            atomic_write_text(progress_file, json.dumps({"settings": settings, "episodes": {"policy": kept}}) + "\n")

        if policy is None:
            policy = load_for_inference(policy_dir, inference_backend)
        if num_videos > 0 and video_dir.is_dir():
            for old in video_dir.glob(f"{setup}_seed*.gif"):
                old.unlink(missing_ok=True)
        eps = evaluate(policy, task, setup, seeds, num_workers=num_workers,
                       video_dir=video_dir if num_videos > 0 else None, num_videos=num_videos, sample_seed=sample_seed,
                       paired_noise=paired_noise, skip_unread_clouds=skip_unread_clouds, progress=progress,
                       desc=f"{label} {setup}",
                       done={int(s): r for s, r in kept.items()}, on_result=keep)
        record = {"format": EVAL_FORMAT, "version": EVAL_VERSION, **settings, "policy": spec, "label": label,
                  "episodes": eps}
        atomic_write_text(out_dir / f"{setup}.json", json.dumps(record, indent=1) + "\n")
        progress_file.unlink(missing_ok=True)
        results[setup] = eps
    origin = training_origin(policy_dir)
    rows = [{"cell": [label, setup], "policy": spec, **origin, **ep} for setup, eps in results.items() for ep in eps]
    write_records(out_dir / "records.jsonl", rows)
    table = aggregate_records(rows)
    write_results(table, out_dir, title=f"{task.name}: {spec}", task_key=task.name)
    return table
