"""The paper's evaluation protocol for training runs, and the pooling of runs into result cells.

Protocol (the paper's: the last 5 checkpoints of each of 3 training seeds, 10 episodes each; here
with fixed episode seeds):

* a training run ``run_dir`` keeps its EMA checkpoints as ``run_dir/checkpoints/step_<7 digits>/``
  (each loadable by :func:`equibot.policies.load_policy`); the last ``num_checkpoints`` in sorted
  order are evaluated (the paper: 5);
* each checkpoint plays ``episodes`` episodes per OOD setup on the FIXED seed list
  ``range(seed_base, seed_base + episodes)`` (by default the test range's first seeds, 100000, ...:
  :mod:`equibot.evaluation.seeds`), the same for every checkpoint, run and method, so all
  methods see exactly the same scenes (the reference instead continues one RNG across checkpoints;
  fixed seeds make the comparison paired and the files reproducible);
* the reported number of a method in a setup is mean ± std of the episode score pooled over
  training seeds (runs) × checkpoints × episodes (3 × 5 × 10 = 150 rollouts in the paper), see
  :func:`aggregate` and :func:`equibot.evaluation.stats.summarize`.

Files: ``run_dir/eval/<setup>.json`` (written atomically) holds ``{"format": "equibot-eval",
"version": 1, "task", "setup", "seeds", "checkpoints", "sample_seed", "noise" ("paired" or
"independent", see :func:`~equibot.evaluation.rollout.evaluate`), "clouds" ("read only" or "every
step", :func:`~equibot.evaluation.rollout.cloud_schedule`), "checkpoint_sha256" ({name: SHA-256
of its ``model.safetensors``}), "episodes": [{"seed", "score", "success", "steps", "checkpoint"},
...]}``. :func:`aggregate` refuses a file whose checkpoints no longer exist in the run or were
replaced (another SHA-256): its scores belong to a model that is gone; GIFs of the first ``num_videos`` seeds of the
newest evaluated checkpoint go to ``run_dir/eval/videos/<setup>_seed<seed>_score<score>.gif``.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Sequence

from ..tasks import TaskSpec
from ..io import atomic_write_text, file_sha256
from .rollout import cloud_schedule, evaluate
from .seeds import TEST_SEEDS, episode_seeds
from .stats import summarize

__all__ = ["evaluate_run", "aggregate", "read_run_episodes", "list_checkpoints", "eval_file", "EVAL_FORMAT"]

EVAL_FORMAT = "equibot-eval"
EVAL_VERSION = 1


def list_checkpoints(run_dir: Path) -> list[Path]:
    """All EMA checkpoint directories ``run_dir/checkpoints/step_*``, oldest first (sorted by name;
    the step is zero-padded, so name order is step order)."""
    root = Path(run_dir) / "checkpoints"
    return sorted(p for p in root.glob("step_*") if p.is_dir())


def checkpoint_sha256(ckpt: Path) -> str:
    """The SHA-256 of a checkpoint's weights file, what an evaluation record names it by."""
    from ..policies.base import WEIGHTS_NAME

    return file_sha256(Path(ckpt) / WEIGHTS_NAME)


def eval_file(run_dir: Path, setup: str) -> Path:
    """Where the per-episode results of ``run_dir`` in ``setup`` are stored."""
    return Path(run_dir) / "eval" / f"{setup}.json"


def evaluate_run(
    run_dir: Path,
    task: TaskSpec,
    setups: Sequence[str],
    episodes: int,
    num_checkpoints: int = 1,
    seed_base: int = TEST_SEEDS.start,
    num_workers: int = 2,
    num_videos: int = 0,
    progress: bool = True,
    *,
    sample_seed: int = 0,
    paired_noise: bool = True,
    step: int | None = None,
    inference_backend: str = "eager",
    skip_unread_clouds: bool = True,
) -> dict:
    """Evaluate the last ``num_checkpoints`` checkpoints of a run on every setup.

    Every checkpoint plays the seeds ``range(seed_base, seed_base + episodes)`` in every setup (by
    default the first of :data:`~equibot.evaluation.seeds.TEST_SEEDS`)
    (:func:`~equibot.evaluation.rollout.evaluate` with ``sample_seed`` and ``paired_noise``: by
    default the noise of a rotated scene is rotated with it). The per-episode results
    of a setup (all checkpoints) are written to ``run_dir/eval/<setup>.json`` as soon as the setup
    is done, replacing an older file; videos of the first ``num_videos`` seeds of the newest
    checkpoint go to ``run_dir/eval/videos/`` (older GIFs of the same setup are removed first).

    Returns:
        ``{setup: [episode dict, ...]}``, each episode ``{"seed", "score", "success", "steps",
        "checkpoint"}`` (checkpoint: the directory name, e.g. ``"step_0020000"``), ordered by
        checkpoint, then seed.

    Interrupted (Ctrl-C, SIGTERM: :class:`~equibot.evaluation.rollout.EvaluationInterrupted`), it
    keeps every finished episode in ``eval/.<setup>.partial.json``; the same call continues from
    them (a partial file made with other settings or checkpoints is ignored).

    ``inference_backend`` is where the policies' noise-prediction network runs
    (:func:`equibot.runtime.load_for_inference`). ``skip_unread_clouds`` is
    :func:`~equibot.evaluation.rollout.evaluate`'s (recorded in each file as ``"clouds"``,
    :func:`~equibot.evaluation.rollout.cloud_schedule`).

    With ``step``, only the checkpoint of that training step is evaluated (``num_checkpoints`` is
    ignored) and everything goes to ``run_dir/eval/step_<step>/`` instead, so an intermediate
    checkpoint can be looked at (a learning curve) without replacing the run's evaluation.
    """
    run_dir = Path(run_dir)
    task.check_setups(setups)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if num_checkpoints < 1:
        raise ValueError(f"num_checkpoints must be >= 1, got {num_checkpoints}")
    ckpts = list_checkpoints(run_dir)
    if not ckpts:
        raise FileNotFoundError(
            f"no checkpoints under {run_dir / 'checkpoints'} (expected step_* directories); train the run first "
            f"with `equibot train --run {run_dir} ...`"
        )
    if len(ckpts) < num_checkpoints:
        warnings.warn(
            f"{run_dir} has {len(ckpts)} checkpoints, fewer than the {num_checkpoints} requested; evaluating all of them",
            stacklevel=2,
        )
    eval_dir = run_dir / "eval"
    if step is not None:
        chosen = [c for c in ckpts if c.name == f"step_{int(step):07d}"]
        if not chosen:
            raise FileNotFoundError(
                f"{run_dir} has no checkpoint of step {step}; it has "
                f"{', '.join(c.name for c in ckpts)} (`equibot train` saves five, one every fifth of its steps)"
            )
        ckpts, eval_dir = chosen, eval_dir / chosen[0].name
    else:
        ckpts = ckpts[-num_checkpoints:]
    seeds = episode_seeds(seed_base, episodes)
    video_dir = eval_dir / "videos"
    eval_dir.mkdir(parents=True, exist_ok=True)

    from ..runtime import load_for_inference

    policies = {}
    hashes = {c.name: checkpoint_sha256(c) for c in ckpts}
    clouds = cloud_schedule(task, skip_unread_clouds)
    out: dict[str, list[dict]] = {}
    for setup in setups:
        if num_videos > 0 and video_dir.is_dir():
            for old in video_dir.glob(f"{setup}_seed*.gif"):
                old.unlink(missing_ok=True)
        eps: list[dict] = []
        progress_file = eval_dir / f".{setup}.partial.json"
        settings = {"task": task.name, "setup": setup, "seeds": seeds, "checkpoint_sha256": hashes,
                    "sample_seed": int(sample_seed), "noise": "paired" if paired_noise else "independent",
                    "max_episode_steps": int(task.max_episode_steps), "clouds": clouds}
        kept = _read_partial(progress_file, settings)
        for ci, ckpt in enumerate(ckpts):
            if ckpt.name not in policies:
                policies[ckpt.name] = load_for_inference(ckpt, inference_backend)
            newest = ci == len(ckpts) - 1
            finished = kept.setdefault(ckpt.name, {})

            def keep(result: dict, finished: dict = finished) -> None:
                finished[str(result["seed"])] = result
                atomic_write_text(progress_file, json.dumps({"settings": settings, "episodes": kept}) + "\n")

            res = evaluate(
                policies[ckpt.name],
                task,
                setup,
                seeds,
                num_workers=num_workers,
                video_dir=video_dir if newest and num_videos > 0 else None,
                num_videos=num_videos if newest else 0,
                sample_seed=sample_seed,
                paired_noise=paired_noise,
                skip_unread_clouds=skip_unread_clouds,
                progress=progress,
                desc=f"{run_dir.name} {ckpt.name} {setup}",
                done={int(seed): r for seed, r in finished.items()},
                on_result=keep,
            )
            eps.extend({**r, "checkpoint": ckpt.name} for r in res)
        record = {
            "format": EVAL_FORMAT,
            "version": EVAL_VERSION,
            "task": task.name,
            "setup": setup,
            "seeds": seeds,
            "checkpoints": [c.name for c in ckpts],
            "checkpoint_sha256": hashes,
            "sample_seed": int(sample_seed),
            "noise": "paired" if paired_noise else "independent",
            "clouds": clouds,
            "episodes": eps,
        }
        atomic_write_text(eval_dir / f"{setup}.json", json.dumps(record, indent=1) + "\n")
        progress_file.unlink(missing_ok=True)
        out[setup] = eps
    return out


def _read_partial(path: Path, settings: dict) -> dict[str, dict[str, dict]]:
    """The episodes an interrupted evaluation with the same ``settings`` finished, ``{checkpoint:
    {seed: result}}`` (empty when there is none, or it was made with other settings)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("settings") != settings or not isinstance(data.get("episodes"), dict):
        return {}
    return data["episodes"]


def read_run_episodes(run_dir: Path, setup: str) -> tuple[list[dict], list[int]]:
    """The stored episodes of ``run_dir`` on ``setup`` and the episode seeds it was evaluated on.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file and the ``equibot eval`` command that
    (re)produces it, also when a checkpoint it scored is gone or was replaced."""
    path = eval_file(run_dir, setup)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: run {run_dir} has not been evaluated on setup {setup!r}; produce it with "
            f"`equibot eval --run {run_dir} --setups {setup}`"
        )
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is corrupt ({e}); re-run `equibot eval --run {run_dir} --setups {setup}`") from e
    eps = data.get("episodes") if isinstance(data, dict) else data
    if not isinstance(eps, list) or not eps:
        raise ValueError(f"{path} holds no episodes; re-run `equibot eval --run {run_dir} --setups {setup}`")
    _check_scored_checkpoints(run_dir, path, data, eps, setup)
    seeds = data.get("seeds") if isinstance(data, dict) else None
    if seeds is None:
        seeds = sorted({int(e["seed"]) for e in eps})
    return eps, [int(s) for s in seeds]


def _check_scored_checkpoints(run_dir: Path, path: Path, data, eps: list[dict], setup: str) -> None:
    """Raise unless every checkpoint that ``path`` scored is still in the run, unchanged."""
    recorded = data.get("checkpoint_sha256", {}) if isinstance(data, dict) else {}
    names = sorted({e["checkpoint"] for e in eps if "checkpoint" in e} | set(recorded))
    for name in names:
        ckpt = Path(run_dir) / "checkpoints" / name
        problem = None
        if not ckpt.is_dir():
            problem = "no longer exists"
        elif name in recorded and checkpoint_sha256(ckpt) != recorded[name]:
            problem = "has been replaced since (its weights' SHA-256 differs)"
        if problem:
            raise ValueError(
                f"{path} scored checkpoint {name} of {run_dir}, which {problem}: these scores belong to another "
                f"model; re-run `equibot eval --run {run_dir} --setups {setup}`"
            )


def aggregate(runs: dict[str, Sequence[Path]], setups: Sequence[str]) -> dict:
    """Pool the stored episodes of each method's runs (training seeds) × checkpoints per setup.

    Args:
        runs: ``{method: [run_dir, ...]}``; each run must have ``eval/<setup>.json`` for every setup.
        setups: the setups to aggregate.

    Returns:
        ``{method: {setup: cell}}``, each cell :func:`~equibot.evaluation.stats.summarize` of all
        episodes of all its runs plus the per-training-seed numbers of
        :func:`equibot.evaluation.records.aggregate_records` (``train_seeds``, ``seed_mean``, ``seed_std``).

    Raises:
        FileNotFoundError: naming the missing ``eval/<setup>.json`` and the ``equibot eval`` command
        that produces it. A warning is issued when runs were evaluated on different seed lists
        (then methods did not see the same scenes).
    """
    from .records import aggregate_records, records_from_runs

    seed_lists: dict[str, dict[tuple[int, ...], list[str]]] = {}
    for method, dirs in runs.items():
        if not list(dirs):
            raise ValueError(f"method {method!r} has no runs to aggregate")
        for run_dir in dirs:
            for setup in setups:
                _, seeds = read_run_episodes(Path(run_dir), setup)
                seed_lists.setdefault(setup, {}).setdefault(tuple(seeds), []).append(str(run_dir))
    results = aggregate_records(records_from_runs(runs, setups))
    for setup, lists in seed_lists.items():
        if len(lists) > 1:
            desc = "; ".join(f"{len(v)} run(s) with {len(k)} seeds from {k[0] if k else '-'} (e.g. {v[0]})" for k, v in lists.items())
            warnings.warn(
                f"setup {setup!r}: runs were evaluated on different seed lists, so methods did not all see the same "
                f"scenes ({desc}); re-run `equibot eval` with the same --episodes for every run",
                stacklevel=2,
            )
    return results
