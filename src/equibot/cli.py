"""The ``equibot`` command line.

    equibot quickstart                      # Push T end to end on a laptop: demos, train, OOD eval, table, figure
    equibot demos --task pusht --num 200 --out data/pusht.zarr
    equibot train --task pusht --method equibot --data data/pusht.zarr --run runs/pusht/equibot_s0
    equibot eval  --run runs/pusht/equibot_s0 --setups original R S P RSP --episodes 50
    equibot eval  --policy pretrained:pusht/equibot --setups original RSP --episodes 20 --out runs/eval_pretrained
    equibot pretrained list                 # the pretrained policies; `pretrained pack` adds a run's checkpoint
    equibot report --runs runs/pusht/* --out experiments/pusht
    equibot import-reference CKPT OUT_DIR   # convert a checkpoint of the authors' code
    equibot serve --policy runs/pusht/equibot_s0   # serve predict_action_chunk to robots (localhost)
    equibot deploy --task pusht --policy runs/pusht/equibot_s0 --latency-periods 2   # the robot runtime, simulated
    equibot human-demos process recordings/ --task fold --out data/fold_human.zarr  # human videos -> demos

Every command has ``--help``. Heavy imports happen inside the commands so that ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from .envs.ood import OOD_SETUPS, PAPER_SETUPS

SETUP_CHOICES = list(OOD_SETUPS)
#: ``--policy pretrained:<name>`` names a pretrained policy (equibot.pretrained).
PRETRAINED_PREFIX = "pretrained:"

# What an interrupted command has kept, printed on Ctrl-C instead of a traceback.
INTERRUPT_HINTS = {
    "demos": "Every finished episode is in the store; the same command continues from there.",
    "train": "The last saved training state is kept; the same command with --resume continues from it.",
    "eval": "Every finished episode is kept (in the run's eval/ directory, or --out); the same command continues from them.",
}


TRAIN_DEFAULTS = """\
Train a policy (the task x method preset) into a run directory.

Defaults: 1000 steps (a first look, far from what the committed results used), the task preset's
batch size and peak learning rate (pusht: batch 64, lr 1e-3; can, square: 32, 1e-4; fold, cover,
close: 16, 1e-4), 200 warm-up steps of a cosine schedule, five checkpoints, all demos, seed 0.
The committed results used (each experiment's README has the full commands):
  pusht         200 demos, --steps 30000 (lr 1e-3)                  experiments/pusht/README.md
  can, square   --num-demos 25/50/100, --steps 20000 --batch-size 16 --lr 1e-3
                                                                    experiments/robomimic/README.md
  fold, cover, close  10 demos, --steps 300 --lr 1e-3 (CPU-sized)   experiments/mobile/README.md
One seed fixes everything: the same command gives bit-identical checkpoints on the same machine.
Threads: run one process per core, e.g. two runs side by side on 2 cores with --threads 1 each
(oversubscribed cores slow training many times over)."""


# ------------------------------------------------------------------------------------- demos
def _demo_worker(args: tuple[str, int]) -> dict:
    from .tasks import get_task

    task_name, seed = args
    return get_task(task_name).generate_episode(seed)


def generate_demos(task_name: str, num: int, out: Path, workers: int = 2, seed_start: int = 0, max_attempts: int | None = None,
                   progress: bool = True) -> dict:
    """Generate ``num`` successful scripted demonstrations into an episode store (resumable).

    Episodes are produced by ``workers`` processes and written by this process alone, one atomic
    append per episode, so an interrupted run keeps every finished episode; running the same command
    again continues where it stopped (seeds continue after the largest one already stored).
    """
    import multiprocessing as mp

    import numpy as np
    from tqdm.auto import tqdm

    from .data.store import EpisodeStore
    from .tasks import get_task

    task = get_task(task_name)
    out = Path(out)
    if out.exists():
        # a damaged chunk is reported by name now, not as a codec error mid-append
        store = EpisodeStore.open_to_continue(out, task.state_layout, task.action_layout, "episode_seed", "equibot demos")
        made_by = store.generator.get("demonstrator")
        if task.demonstrator is not None and made_by != task.demonstrator:
            store.close()
            raise SystemExit(
                f"{out} was made by another version of the {task_name!r} demonstrator "
                f"({made_by or 'one that records the executed, noisy action'}; this one: {task.demonstrator}); "
                "continuing it would mix the two kinds of episodes. Generate into a new --out (the old store "
                "stays usable for training as it is).")
        done = store.num_episodes
        seeds_done = store.load(["episode_seed"])["episode_seed"] if done else np.zeros(0, dtype=np.int64)
        next_seed = int(seeds_done.max()) + 1 if len(seeds_done) else seed_start
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        store = EpisodeStore.create(
            out, task.state_layout, task.action_layout, num_points=task.num_points,
            generator={"task": task_name, "generator": "scripted expert", "seed_start": seed_start, "keep": "successful only",
                       **({"demonstrator": task.demonstrator} if task.demonstrator is not None else {})},
            extra_keys={"episode_seed": ((), np.int64)},
        )
        done, next_seed = 0, seed_start
    max_attempts = max_attempts or 3 * num + 10
    attempts = kept = 0
    t0 = time.perf_counter()
    if done >= num:  # already complete: start no worker (an extra attempt would append one more episode)
        store.close()
        return {"episodes": done, "attempts": 0, "kept": 0, "seconds": time.perf_counter() - t0}
    bar = tqdm(total=num, initial=done, desc=f"demos {task_name}", disable=not progress, dynamic_ncols=True)
    try:
        with mp.get_context("spawn").Pool(max(1, workers)) as pool:
            seeds = iter(range(next_seed, next_seed + max_attempts))
            for ep in pool.imap(_demo_worker, ((task_name, s) for s in seeds)):
                attempts += 1
                if ep["success"]:
                    t = len(ep["action"])
                    store.append_episode(ep["pc"], ep["state"], ep["action"], episode_seed=np.full(t, ep["seed"], dtype=np.int64))
                    done += 1
                    kept += 1
                    bar.update(1)
                bar.set_postfix(success_rate=f"{kept / attempts:.2f}", refresh=False)
                if done >= num or attempts >= max_attempts:
                    pool.terminate()
                    break
    finally:
        bar.close()
        store.close()
    if done < num:
        raise SystemExit(f"only {done} of {num} demonstrations succeeded in {attempts} attempts; raise --max-attempts")
    return {"episodes": done, "attempts": attempts, "kept": kept, "seconds": time.perf_counter() - t0}


def cmd_demos(a: argparse.Namespace) -> None:
    info = generate_demos(a.task, a.num, Path(a.out), a.workers, a.seed, a.max_attempts)
    print(f"{a.out}: {info['episodes']} episodes ({info['kept']} new of {info['attempts']} attempts, {info['seconds']:.0f} s)")


# ------------------------------------------------------------------------------------- train
def train_run(task_name: str, method_name: str, data: Path, run_dir: Path, seed: int | None = None, steps: int | None = None,
              num_demos: int | None = None, batch_size: int | None = None, resume: bool = False, lr: float | None = None,
              policy_overrides: dict | None = None, progress: bool = True, stop_after: int | None = None,
              compile: bool = False, state_every: int | None = None, overwrite: bool = False,
              mixed_precision: str | None = None) -> dict:
    """Train one task x method run into ``run_dir`` (see :mod:`equibot.training` for its layout).

    A new run needs an empty or absent ``run_dir``; ``resume`` continues the run there (settings
    left None are taken from it; a finished run returns at once with ``"finished": True``);
    ``overwrite`` first deletes the run there (see :mod:`equibot.rundir`). ``seed`` (default 0)
    fixes everything: initial weights, batches, noise, point subsampling and augmentation.
    ``mixed_precision`` (``"no"``, the default, or ``"bf16"``: autocast, see
    :class:`~equibot.training.TrainConfig`) is a setting of the run, kept by ``resume``.
    Returns the trainer's result (:meth:`Trainer.train`) plus ``"seconds"``, ``"finished"``
    (nothing was left to train) and ``"extended_from"`` (the finished run's steps when a resume
    trains it further, else None).
    """
    from .data.augment import AugmentationConfig, AugmentedWindows
    from .data.store import EpisodeStore
    from .data.windows import WindowDataset
    from .io import atomic_write_bytes
    from .rundir import check_new_run, check_resume, check_resume_settings, clear_for_overwrite
    from .tasks import build_policy, get_method, get_task
    from .training import TrainConfig, Trainer, seed_everything

    if resume and overwrite:
        raise ValueError("--resume and --overwrite contradict each other: continue the run, or replace it")
    run_dir = Path(run_dir)
    task, method = get_task(task_name), get_method(method_name)
    plan = None
    if resume:
        # Settings left out are the run's own, so the same command with --resume continues exactly.
        plan = check_resume(run_dir)
        seed = plan.run.get("seed", 0) if seed is None else seed
        num_demos = plan.run.get("num_demos") if num_demos is None else num_demos
        steps = plan.train.get("steps") if steps is None else steps
        batch_size = plan.train.get("batch_size") if batch_size is None else batch_size
        lr = plan.train.get("lr") if lr is None else lr
        mixed_precision = plan.train.get("mixed_precision") if mixed_precision is None else mixed_precision
    elif not overwrite:
        check_new_run(run_dir)
    seed = 0 if seed is None else seed
    policy_overrides = dict(policy_overrides or {})
    if plan is not None:
        saved = {k: tuple(v) if isinstance(v, list) else v for k, v in (plan.run.get("policy_overrides") or {}).items()}
        if policy_overrides and policy_overrides != saved:
            raise ValueError(f"{run_dir} was trained with policy overrides {saved or 'none'}; --resume keeps them (leave "
                             f"--set out, or start a new run)")
        policy_overrides = saved
    user_overrides = dict(policy_overrides)
    if plan is not None:
        # A run recorded before a config field existed ran with the value its absence means (the
        # config class's LEGACY): resume it with that value, not with a newer default.
        from .policies import POLICY_TYPES

        saved_cfg = plan.run.get("policy_config") or {}
        legacy = POLICY_TYPES[method.policy].config_class.LEGACY if saved_cfg else {}
        for key, value in legacy.items():
            if key not in saved_cfg:
                policy_overrides.setdefault(key, value)
    seed_everything(seed)  # before the policy exists: its initial weights come from this seed too
    policy = build_policy(task, method, **policy_overrides)
    cfg = policy.config
    meta = {"task": task_name, "method": method_name, "data": str(data), "num_demos": num_demos, "seed": seed,
            "augmentation": None, "policy_config": cfg.to_dict()}
    if user_overrides:
        meta["policy_overrides"] = user_overrides
    if plan is not None:
        check_resume(run_dir, json.loads(json.dumps(meta, default=list)))
    store = EpisodeStore.open(data)
    if num_demos is not None and not 1 <= num_demos <= store.num_episodes:
        more = f", or add more with `equibot demos --task {task_name} --num {num_demos} --out {data}`" if num_demos > 0 else ""
        raise ValueError(
            f"--num-demos {num_demos}, but the store {data} holds {store.num_episodes} demonstrations; ask for 1 to "
            f"{store.num_episodes}{more}"
        )
    episodes = list(range(num_demos)) if num_demos else None
    dataset = WindowDataset(store, cfg.obs_horizon, cfg.pred_horizon, num_points=cfg.num_points,
                            action_padding=task.action_padding, episodes=episodes, seed=seed)
    dataset.expect_layouts(task.state_layout, task.action_layout)
    aug = None
    if method.augment:
        aug = AugmentationConfig.for_workspace(task.workspace_center, task.workspace_size)
        dataset = AugmentedWindows(dataset, aug, seed=seed)
        meta["augmentation"] = aug.__dict__
    train_kw = dict(task.train_overrides)
    train_kw.update({k: v for k, v in dict(steps=steps, batch_size=batch_size, lr=lr,
                                           mixed_precision=mixed_precision).items() if v is not None})
    train_kw["seed"] = seed
    train_kw["compile"] = compile
    train_kw["save_every"] = max(1, train_kw.get("steps", 1000) // 5)
    train_kw["state_every"] = state_every
    tc = TrainConfig(**train_kw)
    extended_from = None
    if plan is not None:
        check_resume_settings(run_dir, plan, tc.to_dict())
        if plan.finished:
            if tc.steps <= plan.step:
                return {"step": plan.step, "losses": [], "last": {}, "stopped_by": None, "seconds": 0.0,
                        "finished": True, "extended_from": None}
            extended_from = int(plan.train["steps"])
    if overwrite:
        clear_for_overwrite(run_dir)
    trainer = Trainer(policy, dataset, tc, run_dir, resume=resume, progress=progress)  # checks before any file is written
    run_dir.mkdir(parents=True, exist_ok=True)
    if plan is None:
        atomic_write_bytes(run_dir / "run.json", json.dumps(meta, indent=2, default=list).encode())
    t0 = time.perf_counter()
    out = trainer.train(stop_after=stop_after)
    out["seconds"] = time.perf_counter() - t0
    out["finished"] = False
    out["extended_from"] = extended_from
    return out


def parse_config_overrides(items: list[str], method_name: str) -> dict:
    """``["num_points=512", "down_dims=[64,128]"]`` -> ``{"num_points": 512, "down_dims": (64, 128)}`` (values as
    JSON, else as strings; lists become tuples), checked against the fields of the method's config class."""
    import dataclasses

    from .policies import POLICY_TYPES
    from .tasks import get_method

    config_class = POLICY_TYPES[get_method(method_name).policy].config_class
    fields = {f.name for f in dataclasses.fields(config_class)}
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {item!r}: write FIELD=VALUE, e.g. --set num_points=512")
        if key in ("state_layout", "action_layout"):
            raise ValueError(f"--set {key}: the layouts come from the task; a new robot needs a new task (docs/tasks.md)")
        if key not in fields:
            raise ValueError(f"--set {key}: {config_class.__name__} has no field {key!r}; its fields: "
                             f"{', '.join(sorted(fields - {'state_layout', 'action_layout'}))}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


def cmd_train(a: argparse.Namespace) -> None:
    from .runtime import retain_freed_memory

    retain_freed_memory()  # reuse freed activations instead of page-faulting fresh memory every step
    _set_threads(a.threads)
    overrides = parse_config_overrides(a.config_overrides, a.method)
    out = train_run(a.task, a.method, Path(a.data), Path(a.run), a.seed, a.steps, a.num_demos, a.batch_size, a.resume, a.lr,
                    policy_overrides=overrides or None, compile=a.compile, state_every=a.state_every, overwrite=a.overwrite,
                    mixed_precision=a.mixed_precision)
    if out["finished"]:
        print(f"{a.run}: already finished (trained to step {out['step']}); nothing to do. To train it further, add "
              f"--steps N with N > {out['step']} to this command: it continues from step {out['step']} with the "
              "learning-rate schedule recomputed for N steps")
        return
    if out["extended_from"]:
        print(f"{a.run}: extended the finished {out['extended_from']}-step run (its learning-rate schedule was recomputed "
              f"for {out['step']} steps)", file=sys.stderr)
    if out["stopped_by"]:
        print(f"{a.run}: stopped by {out['stopped_by']} at step {out['step']}; its training state is saved, "
              "continue with the same command and --resume", file=sys.stderr)
        sys.exit(130 if out["stopped_by"] == "SIGINT" else 143)
    print(f"{a.run}: trained to step {out['step']} (last loss {out['last']['loss']:.4f}, {out['seconds']:.0f} s)")


def _set_threads(threads: int | None) -> None:
    """Use ``threads`` torch threads (None: torch's default, every core)."""
    if threads is not None:
        if threads < 1:
            raise ValueError(f"--threads {threads}: give a positive number of threads (one per core the process may use)")
        import torch

        torch.set_num_threads(threads)


# ------------------------------------------------------------------------------------- eval / report
def cmd_eval(a: argparse.Namespace) -> None:
    from .evaluation.protocol import evaluate_run
    from .evaluation.stats import summarize
    from .tasks import get_task

    import dataclasses

    _set_threads(a.threads)
    if a.policy is not None:
        return _eval_policy(a)
    for flag, value in (("--task", a.task), ("--out", a.out), ("--label", a.label)):
        if value is not None:
            raise ValueError(f"{flag} goes with --policy; a run is evaluated on its own task (run.json) into <run>/eval/")
    for run in a.run:
        meta_path = Path(run) / "run.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{run} is not a training run (no run.json); train one with `equibot train`")
        task = get_task(json.loads(meta_path.read_text())["task"])
        if a.max_steps:
            task = dataclasses.replace(task, max_episode_steps=a.max_steps)
        try:
            res = evaluate_run(Path(run), task, a.setups, a.episodes, 1 if a.checkpoints is None else a.checkpoints, num_workers=a.workers,
                               num_videos=a.videos, paired_noise=not a.independent_noise, step=a.step,
                               inference_backend=a.backend, seed_base=a.seed_start,
                               skip_unread_clouds=not a.every_cloud)
        except KeyboardInterrupt as e:
            e.hint = f"Every finished episode is kept under {Path(run) / 'eval'}; the same command continues from them."
            raise
        for setup, eps in res.items():
            s = summarize(eps)
            print(f"{run} {setup}: score {s['mean']:.3f} ± {s['std']:.3f}, success {s['success_rate']:.2f} (n={s['n']})")


def _policy_origin(spec: str) -> tuple[Path, str | None, str | None]:
    """``(policy directory, task, method)`` of an ``eval --policy`` SPEC: ``pretrained:<name>`` (task and
    method from its card), a policy directory (from run.json if it is a checkpoint of a run), or a run."""
    from . import pretrained

    if spec.startswith(PRETRAINED_PREFIX):
        name = spec[len(PRETRAINED_PREFIX):]
        directory, card = pretrained.path(name), pretrained.card(name)
        return directory, card.get("task") or name.split("/")[0], card.get("method") or name.split("/")[1]
    directory = resolve_policy_dir(spec)
    run_meta = directory.parent.parent / "run.json"
    if directory.parent.name == "checkpoints" and run_meta.is_file():
        meta = json.loads(run_meta.read_text())
        return directory, meta.get("task"), meta.get("method")
    return directory, None, None


def _eval_policy(a: argparse.Namespace) -> None:
    """`equibot eval --policy SPEC --out DIR`: one policy outside a run (equibot.evaluation.standalone)."""
    import dataclasses

    from .evaluation.standalone import evaluate_policy
    from .policies.base import read_checkpoint_config
    from .tasks import get_task

    if a.checkpoints is not None or a.step is not None:
        raise ValueError("--checkpoints and --step choose checkpoints of a --run; --policy evaluates one policy")
    if a.out is None:
        raise ValueError(f"--policy {a.policy} needs --out DIR, the directory for results.json and the episode records")
    directory, task_name, method = _policy_origin(a.policy)
    if a.task is not None and task_name is not None and a.task != task_name:
        raise ValueError(f"--policy {a.policy} was trained on task {task_name!r}, not {a.task!r}; drop --task or give "
                         f"--task {task_name}")
    task_name = a.task or task_name
    if task_name is None:
        raise ValueError(f"--policy {a.policy}: give --task, the task it was trained on (a bare policy directory does not say)")
    task = get_task(task_name)
    if a.max_steps:
        task = dataclasses.replace(task, max_episode_steps=a.max_steps)
    label = a.label or method or read_checkpoint_config(directory)["policy_type"]
    out = Path(a.out)
    try:
        table = evaluate_policy(directory, task, a.setups, a.episodes, out, label=label, spec=a.policy,
                                seed_start=a.seed_start, num_workers=a.workers, num_videos=a.videos,
                                paired_noise=not a.independent_noise, inference_backend=a.backend,
                                skip_unread_clouds=not a.every_cloud)
    except KeyboardInterrupt as e:
        e.hint = f"Every finished episode is kept under {out}; the same command continues from them."
        raise
    for setup, s in table[label].items():
        print(f"{a.policy} {setup}: score {s['mean']:.3f} ± {s['std']:.3f}, success {s['success_rate']:.2f} (n={s['n']})")
    print(f"results: {out / 'results.json'} (table: {out / 'results.md'}; episodes: {out}/<setup>.json)")


def _seed_start_arg(text: str) -> int:
    from .evaluation.seeds import parse_seed_start

    try:
        return parse_seed_start(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _group_runs(paths: list[str]) -> dict[str, list[Path]]:
    groups: dict[str, list[Path]] = {}
    for p in paths:
        p = Path(p)
        meta_path = p / "run.json"
        if not meta_path.is_file():
            continue
        groups.setdefault(json.loads(meta_path.read_text())["method"], []).append(p)
    if not groups:
        raise SystemExit(f"no training runs (directories with run.json) among {paths}")
    return groups


def cmd_report(a: argparse.Namespace) -> None:
    from .evaluation.protocol import aggregate
    from .evaluation.records import aggregate_records, read_records, records_from_runs, write_records
    from .evaluation.report import write_results

    a.setups_given = a.setups is not None
    if a.setups is None:
        a.setups = list(PAPER_SETUPS)
    if (a.runs is None) == (a.records is None):
        raise ValueError("give --runs RUN_DIR ... (evaluated training runs) or --records FILE (an experiment's "
                         "per-episode records), exactly one")
    if a.records is not None:
        if a.save_records:
            raise ValueError("--save-records exports the records of --runs; with --records they exist already")
        rows = [row for f in a.records for row in read_records(Path(f))]
        files = " ".join(a.records)
        if a.setups_given:
            if any(len(r["cell"]) != 2 for r in rows):
                raise ValueError(f"--setups picks the setups of [method, setup] cells; {files} has deeper cells "
                                 "(e.g. the deployment experiment's): leave --setups out")
            rows = [r for r in rows if r["cell"][-1] in a.setups]
            if not rows:
                raise ValueError(f"{files} holds no records for setups {a.setups}")
        results = aggregate_records(rows)
        if all(len(r["cell"]) == 2 for r in rows):
            print(write_results(results, Path(a.out), title=a.title))
        else:  # a deeper schema (e.g. the deployment experiment's): results.json only
            from .io import atomic_write_text

            Path(a.out).mkdir(parents=True, exist_ok=True)
            atomic_write_text(Path(a.out) / "results.json", json.dumps(results, indent=2) + "\n")
            print(f"{Path(a.out) / 'results.json'}: {len({tuple(r['cell']) for r in rows})} cells from {len(rows)} records")
        return
    groups = _group_runs(a.runs)
    results = aggregate(groups, a.setups)
    print(write_results(results, Path(a.out), title=a.title))
    if a.save_records:
        n = write_records(Path(a.save_records), records_from_runs(groups, a.setups))
        print(f"{a.save_records}: {n} episode records (`equibot report --records {a.save_records} --out DIR` recomputes the table)")


# ------------------------------------------------------------------------------------- pretrained
def cmd_pretrained(a: argparse.Namespace) -> None:
    """`equibot pretrained list | pack` (equibot.pretrained)."""
    from . import pretrained
    from .pretrained.pack import pack, total_size

    if a.pretrained_command == "list":
        names = pretrained.available(a.root)
        if not names:
            where = a.root or ", ".join(str(r) for r in pretrained.roots())
            print(f"no pretrained policies in {where}; pack one with `equibot pretrained pack --run RUN_DIR --name TASK/METHOD`")
            return
        for name in names:
            d, card = pretrained.path(name, a.root), pretrained.card(name, a.root)
            size = sum(f.stat().st_size for f in d.iterdir() if f.is_file())
            src = card.get("source", {})
            ev = card.get("evaluation", {})
            score = ", ".join(f"{k} {v['mean']:.3f}" for k, v in ev.items()) or "not evaluated"
            print(f"{name}: {size / 1e6:.1f} MB, {card.get('policy_type', '?')}, step {src.get('step', '?')} of "
                  f"{src.get('run', '?')}; {score}  ({d})")
        return
    root = Path(a.root) if a.root else pretrained.default_pack_root()
    target = pack(a.run, a.name, checkpoint=a.checkpoint, root=root, overwrite=a.overwrite, commit=a.commit)
    card = pretrained.card(a.name, root)
    print(f"packed {a.run}/checkpoints/{card['source']['checkpoint']} (EMA weights) as {a.name}: {target}, "
          f"{card['size_bytes'] / 1e6:.1f} MB; {root} holds {len(pretrained.available(root))} pretrained policies, "
          f"{total_size(root) / 1e6:.1f} MB in all")


# ------------------------------------------------------------------------------------- quickstart
def cmd_quickstart(a: argparse.Namespace) -> None:
    from .evaluation.protocol import aggregate, evaluate_run
    from .evaluation.report import write_results
    from .runtime import retain_freed_memory
    from .tasks import get_task

    retain_freed_memory()  # as `equibot train`
    out = Path(a.out)
    t0 = time.perf_counter()
    print(f"[quickstart] Push T: {a.demos} scripted demos, EquiBot and DP ({a.steps} steps each, CPU preset), "
          f"evaluation on Original and R+S+P ({a.episodes} episodes each). Output: {out}")
    data = out / "pusht_demos.zarr"
    generate_demos("pusht", a.demos, data, workers=a.workers)
    task = get_task("pusht")
    runs = {}
    for method in ("equibot", "dp"):
        run = out / f"{method}_s0"
        train_run("pusht", method, data, run, seed=0, steps=a.steps, resume=(run / "run.json").is_file())
        evaluate_run(run, task, ["original", "RSP"], a.episodes, 1, num_workers=a.workers, num_videos=1)
        runs[method] = [run]
    md = write_results(aggregate(runs, ["original", "RSP"]), out / "report", title="Push T quickstart (CPU)")
    print(md)
    print(f"[quickstart] done in {(time.perf_counter() - t0) / 60:.1f} min; table, figure and results.json in {out / 'report'}, "
          f"rollout GIFs in {out}/*/eval/videos")


# ------------------------------------------------------------------------------------- import
def cmd_import_reference(a: argparse.Namespace) -> None:
    from .reference_import import main_args

    overrides = {}
    if a.ddim is not None:
        overrides = {"noise_scheduler": "ddim", "num_inference_steps": a.ddim}
    sys.exit(main_args(a.ckpt, a.out_dir, a.policy_type, **overrides))


def resolve_policy_dir(path: str) -> Path:
    """A checkpoint directory (config.json + model.safetensors), a run directory (its latest checkpoint),
    or ``pretrained:<name>`` (:func:`equibot.pretrained.path`)."""
    if str(path).startswith(PRETRAINED_PREFIX):
        from . import pretrained

        return pretrained.path(str(path)[len(PRETRAINED_PREFIX):])
    p = Path(path)
    if (p / "config.json").is_file():
        return p
    from .evaluation.protocol import list_checkpoints

    if (p / "checkpoints").is_dir():
        checkpoints = list_checkpoints(p)
        if checkpoints:
            return checkpoints[-1]
        raise ValueError(f"run directory {p} has no checkpoint yet; train it longer or pass a checkpoint directory")
    raise ValueError(f"{p} is neither a checkpoint directory (config.json + model.safetensors) nor a run directory with checkpoints/")


def cmd_serve(a: argparse.Namespace) -> None:
    import torch

    from .deploy.server import PolicyServer, PolicyService
    from .policies import load_policy

    if a.threads is not None:
        torch.set_num_threads(a.threads)
    token = a.token or os.environ.get("EQUIBOT_SERVE_TOKEN") or None
    directory = resolve_policy_dir(a.policy)
    overrides = {"num_inference_steps": a.steps} if a.steps else {}
    policy = load_policy(directory, **overrides).eval()
    if a.backend != "eager":
        policy.optimize_for_inference(a.backend)
    service = PolicyService(policy, token=token, max_sessions=a.max_sessions)
    with PolicyServer(service, host=a.host, port=a.port, max_request_bytes=a.max_request_mb * 2**20) as server:
        cfg = policy.config

        # Ctrl-C (SIGINT) and SIGTERM (kill, systemd, docker stop) both stop it cleanly, also when it
        # was started as a background job, which a non-interactive shell starts with SIGINT ignored;
        # installed before the "serving" line, so a caller that signals once it reads it is covered.
        def _stop(signum, frame):
            raise KeyboardInterrupt
        previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            print(f"serving {policy.policy_type} from {directory} on {server.address} "
                  f"(Ho={cfg.obs_horizon}, Hp={cfg.pred_horizon}, Ha={cfg.action_horizon}, {cfg.num_points} points, "
                  f"{cfg.noise_scheduler}-{cfg.num_inference_steps}; token {'required' if token else 'not required'}); "
                  "Ctrl-C stops", flush=True)
            server.serve(duration_s=a.duration)
        except KeyboardInterrupt:
            pass
        finally:
            for sig, handler in previous.items():  # put back, for a caller that runs the command in-process
                signal.signal(sig, handler)
        print(f"stopped after {server.requests} requests", flush=True)


# ------------------------------------------------------------------------------------- human demos
def cmd_human_demos(a: argparse.Namespace) -> None:
    """`equibot human-demos process | check | synthesize` (docs/human-demos.md)."""
    if a.hd_command == "process":
        from .human_demos.alignment import AlignmentConfig
        from .human_demos.perception import DepthSegmenter, PrecomputedMasks
        from .human_demos.pipeline import ProcessConfig, process_recordings

        seg = PrecomputedMasks() if a.segmenter == "masks" else DepthSegmenter(min_height=a.min_height)
        cfg = ProcessConfig(control_hz=a.control_hz, bad_frames=a.bad_frames, max_gap_s=a.max_gap,
                            alignment=AlignmentConfig(mode=a.alignment, with_scale=not a.no_scale),
                            hand_radius=a.hand_radius)
        summary = process_recordings(a.recordings, a.task, Path(a.out), seg, config=cfg, progress=not a.quiet,
                                     log=None if a.quiet else (lambda m: print(m, flush=True)))
        tot = summary["totals"]
        res = tot["residual_rms_median"]
        print(f"{a.out}: {summary['episodes']} episodes ({len(summary['processed'])} new, {len(summary['skipped'])} "
              f"already there, {len(summary['failed'])} failed); new: {tot['frames_kept']}/{tot['frames']} frames "
              f"fitted, {tot['frames_interpolated']} interpolated, {tot['steps']} steps, median alignment residual "
              + (f"{1000 * res:.1f} mm" if res is not None else "n/a"))
        if a.summary:
            from .io import atomic_write_bytes

            atomic_write_bytes(Path(a.summary), json.dumps(summary, indent=2, default=str).encode())
        if summary["failed"]:
            for f in summary["failed"]:
                print(f"equibot human-demos: {f['recording']}: {f['error']}", file=sys.stderr)
            sys.exit(1)
    elif a.hd_command == "check":
        from .human_demos.visualize import check_picture, check_video

        out = check_picture(a.recording, a.out, frame=a.frame, segmenter=a.segmenter)
        print(f"wrote {out}")
        if a.video:
            print(f"wrote {check_video(a.recording, a.video, segmenter=a.segmenter)}")
    elif a.hd_command == "synthesize":
        import multiprocessing as mp

        from .human_demos.recording import is_recording
        from .human_demos.synthetic import synthesize_worker

        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        import shutil

        for stale in out.glob("*.tmp"):  # left by an interrupted run
            shutil.rmtree(stale, ignore_errors=True)
        have = sorted(p for p in out.iterdir() if is_recording(p) and not p.name.startswith("."))
        seeds = [int(p.name.rsplit("seed", 1)[1]) for p in have if "seed" in p.name]
        next_seed = max(seeds) + 1 if seeds else a.seed
        need = a.num - len(have)
        if need <= 0:
            print(f"{out}: {len(have)} recordings already; nothing to do")
            return
        attempts, made = 0, 0
        jobs = ((str(out / f"{a.task}_seed{s:04d}"), a.task, s, a.setup, a.horizon, a.keep_failed)
                for s in range(next_seed, next_seed + 3 * need + 5))
        with mp.get_context("spawn").Pool(max(1, a.workers)) as pool:
            for info in pool.imap(synthesize_worker, jobs):
                attempts += 1
                made += int(info["kept"])
                verdict = "kept" if info["success"] else ("failed, kept" if info["kept"] else "failed, dropped")
                print(f"seed {info['seed']}: {info['frames']} frames, score {info['score']:.3f}, {verdict} "
                      f"({info['seconds']:.0f} s)", flush=True)
                if made >= need:
                    pool.terminate()
                    break
        print(f"{out}: {len(have) + made} recordings ({made} new of {attempts} attempts)")
        if made < need:
            raise SystemExit(f"only {made} of {need} demonstrations succeeded; run the command again")


def cmd_deploy(a: argparse.Namespace) -> None:
    from .deploy.robot import SimRobot
    from .deploy.runtime import InferenceFailure, Runtime
    from .evaluation.stats import summarize
    from .tasks import get_task

    if (a.policy is None) == (a.server is None):
        raise ValueError("give --policy DIR (a local policy) or --server ADDR (equibot serve), exactly one")
    if a.latency_ms is not None and a.latency_periods is not None:
        raise ValueError("give --latency-ms (a real-time run) or --latency-periods (a lockstep run in simulated time), not both")
    if a.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {a.episodes}")
    task = get_task(a.task)
    task.check_setups([a.setup])
    realtime = a.latency_ms is not None
    policy = str(resolve_policy_dir(a.policy)) if a.policy else None
    token = a.token or os.environ.get("EQUIBOT_SERVE_TOKEN") or None
    overrides = {"num_inference_steps": a.steps} if a.steps else {}
    latency = dict(latency_ms=a.latency_ms) if realtime else dict(latency_periods=a.latency_periods or 0)
    mode = f"real time, {a.latency_ms:g} ms injected latency" if realtime else f"lockstep, {a.latency_periods or 0} periods injected latency"
    episodes = []
    try:
        with Runtime(policy=policy, server=a.server, token=token, sample_seed=a.sample_seed, overrides=overrides,
                     threads=a.threads, realtime=realtime, inference_backend=a.backend) as rt:
            info = rt.info
            print(f"deploying {info.get('policy_type')} from {a.server or policy} on {a.task} ({a.setup}); {mode}, latency rule "
                  f"{'off' if a.no_latency_rule else 'on'} (Ho={info['obs_horizon']}, Hp={info['pred_horizon']}, "
                  f"Ha={info['action_horizon']})", flush=True)
            for i, seed in enumerate(range(a.seed, a.seed + a.episodes)):
                robot = SimRobot(task, a.setup, seed, realtime=realtime)
                try:
                    r = rt.run_episode(robot, seed, latency_rule=not a.no_latency_rule, replan_at=a.replan_at,
                                       inference_timeout_s=a.timeout, max_steps=a.max_steps, **latency)
                finally:
                    robot.close()
                episodes.append(r)
                lat = r["first_action_latency_s"] or r["latency_s"]
                print(f"episode {i} (seed {seed}): score {r['score']:.3f}, success {r['success']}, {r['steps']} steps, "
                      f"{r['chunks']} chunks, skipped {r['skipped'][:1] and round(sum(r['skipped']) / len(r['skipped']), 2)} "
                      f"per chunk, held {r['held']}, latency {1000 * sum(lat) / max(1, len(lat)):.1f} ms"
                      + (f"; STOPPED: {r['error']}" if r["error"] else ""), flush=True)
    except InferenceFailure as e:
        print(f"equibot deploy: error: {e}", file=sys.stderr)
        sys.exit(1)
    summary = summarize([{"score": r["score"], "success": r["success"]} for r in episodes])
    out = Path(a.out or f"runs/deploy/{a.task}_{a.setup}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"task": a.task, "setup": a.setup, "policy": policy, "server": a.server, "mode": "realtime" if realtime else "lockstep",
              "latency_ms": a.latency_ms, "latency_periods": None if realtime else (a.latency_periods or 0),
              "latency_rule": not a.no_latency_rule, "summary": summary, "episodes": episodes}
    out.write_text(json.dumps(record, indent=2))
    print(f"mean score {summary['mean']:.3f} ± {summary['std']:.3f}, success rate {summary['success_rate']:.2f} "
          f"over {summary['n']} episodes; results in {out}", flush=True)
    if any(r["error"] for r in episodes):
        sys.exit(1)


# ------------------------------------------------------------------------------------- data
DATA_CONVERT_HELP = """\
Convert demonstrations between other projects' formats and this project's episode store
(docs/data-formats.md has every field mapping and what is lost).

  --from dp-zarr         Diffusion Policy's Push T replay buffer (pusht_cchi_v7_replay.zarr, or .zarr.zip)
                         -> a pusht store; clouds are the T's outline corners from the block pose
  --from robomimic-hdf5  robomimic dataset with depth images, camera_info and a segmentation
                         -> a can or square store (task read from env_args)
  --from lerobot         LeRobotDataset v3.0 directory with observation.pointcloud [N, 3],
                         observation.state and action -> a store (give --task unless equibot wrote it)
  --to lerobot           a store -> a LeRobotDataset v3.0 directory (pointcloud as observation.pointcloud)

Examples:
  equibot data convert pusht_cchi_v7_replay.zarr data/pusht_dp.zarr --from dp-zarr
  equibot data convert can_ph_depth.hdf5 data/can.zarr --from robomimic-hdf5 \\
      --segmentation element --segment-ids 124,125 21-38   # Can's geoms, then bin2's (robosuite 1.5.1)
  equibot data convert data/pusht.zarr exports/pusht_lerobot --to lerobot
  equibot data convert exports/pusht_lerobot data/pusht_back.zarr --from lerobot

The output is written all or nothing: an existing OUT is refused unless --overwrite, and a failed or
interrupted conversion leaves nothing behind. h5py (robomimic) and pyarrow + pandas (LeRobot) are
optional: pip install 'equibot[robomimic-data]' or 'equibot[lerobot]'."""


def _segment_groups(values: list[str] | None) -> list[list[int]] | None:
    """``["3", "124,125", "21-24"]`` -> ``[[3], [124, 125], [21, 22, 23, 24]]``."""
    if values is None:
        return None
    groups = []
    try:
        for v in values:
            ids: list[int] = []
            for part in (p.strip() for p in v.split(",") if p.strip()):
                lo, _, hi = part.partition("-") if not part.startswith("-") else (part, "", "")
                ids += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
            groups.append(ids)
    except ValueError:
        raise ValueError(f"--segment-ids {' '.join(values)}: give integer ids; a group's ids separated by commas, "
                         "ranges as A-B (e.g. 124,125 21-38)") from None
    return groups


def cmd_data(a: argparse.Namespace) -> None:
    """`equibot data convert` (docs/data-formats.md)."""
    from .data import convert as conv

    if (a.src_format == "store") == (a.dst_format == "store"):
        raise ValueError("give exactly one of --from FORMAT (into an episode store) or --to FORMAT (out of one); "
                         f"--from reads {list(conv.INPUT_FORMATS)}, --to writes {list(conv.OUTPUT_FORMATS)}")
    common = dict(overwrite=a.overwrite, progress=not a.quiet)
    try:
        if a.dst_format == "lerobot":
            info = conv.export_lerobot(a.src, a.out, fps=a.fps, task_text=a.task_text, robot_type=a.robot_type, **common)
        elif a.src_format == "dp-zarr":
            info = conv.convert_dp_zarr(a.src, a.out, task=a.task or "pusht", max_episodes=a.max_episodes, **common)
        elif a.src_format == "robomimic-hdf5":
            info = conv.convert_robomimic_hdf5(a.src, a.out, task=a.task, camera=a.camera,
                                               segment_ids=_segment_groups(a.segment_ids), segmentation=a.segmentation,
                                               filter_key=a.filter_key, seed=a.seed, max_episodes=a.max_episodes, **common)
        else:
            info = conv.import_lerobot(a.src, a.out, task=a.task, **common)
    except KeyboardInterrupt as e:
        e.hint = f"Nothing was written at {a.out}; run the command again to convert."
        raise
    except OSError as e:  # unreadable source, unwritable target, full disk: the message, not a traceback
        raise ValueError(f"{e}; nothing was written at {a.out}") from e
    print(f"{info['out']}: {info['episodes']} episodes, {info['frames']} frames (from {a.src})")


# ------------------------------------------------------------------------------------- parser
BACKEND_CHOICES = ["eager", "bf16", "compile", "onnxruntime", "fewcol"]
BACKEND_HELP = ("where the policies' noise-prediction network runs (policy.optimize_for_inference; onnxruntime needs "
                "the onnx extra; fewcol, the hand-written batch-1 CPU kernel, needs an x86-64 CPU with AVX2/FMA, a C "
                "compiler and one torch thread)")


def build_parser() -> argparse.ArgumentParser:
    from .evaluation.seeds import TEST_SEEDS, VALIDATION_SEEDS
    from .tasks import METHODS, task_names

    p = argparse.ArgumentParser(prog="equibot", description="SIM(3)-equivariant diffusion policies: demos, training, evaluation.",
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    from . import __version__

    p.add_argument("--version", action="version", version=f"equibot {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("quickstart", help="Push T end to end on a CPU: demos, training, OOD evaluation, table and figure")
    q.add_argument("--out", default="runs/quickstart", help="output directory (default: runs/quickstart)")
    q.add_argument("--demos", type=int, default=60, help="scripted demonstrations to generate (default 60)")
    q.add_argument("--steps", type=int, default=1500, help="training steps per method (default 1500)")
    q.add_argument("--episodes", type=int, default=20, help="evaluation episodes per setup (default 20)")
    q.add_argument("--workers", type=int, default=2, help="worker processes for demos and evaluation")
    q.set_defaults(func=cmd_quickstart)

    d = sub.add_parser("demos", help="generate scripted demonstrations into an episode store (resumable)")
    d.add_argument("--task", required=True, choices=task_names())
    d.add_argument("--num", type=int, default=200, help="successful demonstrations wanted (default 200)")
    d.add_argument("--out", required=True, help="episode store path (a .zarr directory)")
    d.add_argument("--workers", type=int, default=2, help="parallel worker processes (default 2)")
    d.add_argument("--seed", type=int, default=0, help="first environment seed (default 0)")
    d.add_argument("--max-attempts", type=int, default=None, help="give up after this many episodes (default 3·num+10)")
    d.set_defaults(func=cmd_demos)

    t = sub.add_parser("train", help="train a policy (task x method preset) into a run directory",
                       formatter_class=argparse.RawDescriptionHelpFormatter, description=TRAIN_DEFAULTS)
    t.add_argument("--task", required=True, choices=task_names())
    t.add_argument("--method", required=True, choices=sorted(METHODS), help="the method (tasks.METHODS): " + ", ".join(sorted(METHODS)))
    t.add_argument("--data", required=True, help="episode store made by `equibot demos`")
    t.add_argument("--run", required=True, help="run directory (config, metrics.jsonl, checkpoints)")
    t.add_argument("--seed", type=int, default=None,
                   help="fixes initial weights, batches, noise, point subsampling and augmentation (default 0; with "
                        "--resume, the run's)")
    t.add_argument("--steps", type=int, default=None, help="training steps (default 1000; see above)")
    t.add_argument("--batch-size", type=int, default=None, help="global batch (default: the task preset's)")
    t.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the task preset's)")
    t.add_argument("--num-demos", type=int, default=None, help="train on the first K demonstrations only (default: all)")
    runs = t.add_mutually_exclusive_group()
    runs.add_argument("--resume", action="store_true",
                      help="continue the run in --run exactly (settings left out are the run's); refused if it holds "
                           "no run or a run of another task, method, data or policy")
    runs.add_argument("--overwrite", action="store_true",
                      help="delete the run in --run first (checkpoints, metrics, eval/ results); without --resume "
                           "or --overwrite a non-empty --run is refused")
    t.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch threads (default: one per core). Give each process its own cores: N processes "
                        "side by side on C cores want --threads C/N each")
    t.add_argument("--state-every", type=int, default=None, metavar="N",
                   help="also save the training state (for --resume) every N steps; default: with each of the "
                        "5 checkpoints. Ctrl-C or SIGTERM always saves it before stopping")
    t.add_argument("--compile", action="store_true",
                   help="torch.compile the networks: faster steps on long runs (about 10-25 %% on CPU), after "
                        "minutes of compilation (needs a C++ compiler on CPU)")
    t.add_argument("--mixed-precision", choices=["no", "bf16"], default=None,
                   help="bf16: the noise-prediction network's products in bfloat16 under autocast (the encoder, "
                        "the weights and the optimiser stay float32); faster only on CPUs with native bfloat16 "
                        "(avx512_bf16 or AMX; elsewhere it is emulated and several times slower) and on GPUs. "
                        "Default no; with --resume, the run's. docs/training.md has the measured speed and "
                        "equivariance error")
    t.add_argument("--set", dest="config_overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a field of the method's policy config, the value as JSON (repeat: --set num_points=512 "
                        "--set 'down_dims=[64, 128, 256]'); recorded in run.json and kept by --resume")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate runs, or one policy, on OOD setups (fixed seeds, parallel episodes)",
                       description="Evaluate training runs (--run: their checkpoints, results in <run>/eval/) or one "
                                   "saved policy (--policy pretrained:<name> or a policy directory, results in "
                                   "--out DIR/results.json) on OOD setups, on fixed episode seeds. Resumable: the same "
                                   "command continues an interrupted evaluation.")
    what = e.add_mutually_exclusive_group(required=True)
    what.add_argument("--run", nargs="+", help="run directories")
    what.add_argument("--policy", default=None, metavar="SPEC",
                      help="one policy outside a run: pretrained:<name> (`equibot pretrained list`), a policy directory "
                           "(config.json + model.safetensors) or a run directory (its latest checkpoint); needs --out")
    e.add_argument("--task", default=None, choices=task_names(),
                   help="with --policy: the task it was trained on (default: the pretrained policy's or the run's)")
    e.add_argument("--out", default=None, metavar="DIR",
                   help="with --policy: directory for results.json, results.md and the per-episode records <setup>.json")
    e.add_argument("--label", default=None,
                   help="with --policy: the method key of results.json (default: the pretrained policy's method, the "
                        "run's, or the policy type)")
    e.add_argument("--setups", nargs="+", default=list(PAPER_SETUPS), choices=SETUP_CHOICES)
    e.add_argument("--episodes", type=int, default=50, help="episodes per setup and checkpoint (the paper: 10)")
    e.add_argument("--seed-start", type=_seed_start_arg, default=TEST_SEEDS.start, metavar="S",
                   help=f"episode seeds S, S+1, ... (default {TEST_SEEDS.start}, the test range, which every committed "
                        f"result used; 'validation' = {VALIDATION_SEEDS.start}, for tuning without the test scenes)")
    e.add_argument("--checkpoints", type=int, default=None, help="with --run: evaluate the last K checkpoints (default 1; the paper: 5)")
    e.add_argument("--step", type=int, default=None, metavar="N",
                   help="with --run: evaluate only the checkpoint of training step N, into <run>/eval/step_<N>/ (an intermediate "
                        "look, e.g. a learning curve; the run's own eval/ files are left as they are)")
    e.add_argument("--workers", type=int, default=2, help="environment worker processes (default 2; one per core)")
    e.add_argument("--threads", type=int, default=None, metavar="N", help="torch threads of the policy (default: one per core)")
    e.add_argument("--videos", type=int, default=2, help="GIF rollouts to save per setup")
    e.add_argument("--max-steps", type=int, default=None, help="cap episodes at this many steps (smoke tests)")
    e.add_argument("--independent-noise", action="store_true",
                   help="do not rotate the diffusion noise with a rotated scene (by default it is, which pairs each "
                        "rotated episode with the same seed's original one and changes no method's score distribution)")
    e.add_argument("--every-cloud", action="store_true",
                   help="render and subsample every step's cloud, also those no policy window reads (by default "
                        "the mobile tasks skip them, which takes nearly half the time off a Box Closing episode; "
                        "evaluation files without a 'clouds' entry observed every cloud, and this reproduces their episodes)")
    e.add_argument("--backend", default="eager", choices=BACKEND_CHOICES, help=BACKEND_HELP)
    e.set_defaults(func=cmd_eval)

    pt = sub.add_parser("pretrained", help="list pretrained policies, or pack a run's checkpoint as one",
                        description="Pretrained policies by name (equibot.pretrained.load('pusht/equibot'), "
                                    "`equibot eval --policy pretrained:pusht/equibot`). Searched in $EQUIBOT_PRETRAINED_PATH "
                                    "(directories separated by ':'), then in the ones that ship with equibot.")
    pts = pt.add_subparsers(dest="pretrained_command", required=True)
    pl = pts.add_parser("list", help="the available pretrained policies: name, size, source, evaluation")
    pl.add_argument("--root", default=None, help="list only this directory (default: every searched one)")
    pp = pts.add_parser("pack", help="copy a run's EMA checkpoint (default: the newest) as a named pretrained policy",
                        description="Copy a training run's EMA checkpoint into <root>/<task>/<method>/ with a card.json "
                                    "and README.md (source run, training command, seed, steps, commit, date, the run's "
                                    "evaluation of that checkpoint, size), atomically.")
    pp.add_argument("--run", required=True, help="the training run (run.json, checkpoints/step_*)")
    pp.add_argument("--name", required=True, help="<task>/<method>, e.g. pusht/equibot")
    pp.add_argument("--checkpoint", default=None, help="step_NNNNNNN or a step number (default: the newest checkpoint)")
    pp.add_argument("--root", default=None,
                    help="where to put it (default: the first $EQUIBOT_PRETRAINED_PATH directory, else the package's "
                         "pretrained/ folder, which in a clone is src/equibot/pretrained/)")
    pp.add_argument("--commit", default=None, help="the commit the run was trained with, recorded in the card")
    pp.add_argument("--overwrite", action="store_true", help="replace a policy of the same name")
    pt.set_defaults(func=cmd_pretrained)

    r = sub.add_parser("report", help="aggregate evaluated runs into results.json, a markdown table and a bar chart",
                       description="Aggregate evaluations into OUT/results.json ({method: {setup: {mean, std, "
                                   "success_rate, n, train_seeds, seed_mean, seed_std, ...}}}), OUT/results.md (the "
                                   "episode table and, for methods with several training seeds, the table across "
                                   "seeds) and OUT/results.png (the paper's bar chart). Sources: evaluated runs "
                                   "(--runs, after `equibot eval --run`) or committed per-episode records (--records), "
                                   "so that an experiment's tables are recomputed from the repository alone.",
                       epilog="example: equibot report --records experiments/pusht/records.jsonl --out /tmp/pusht "
                              "(the committed Push T comparison, recomputed)")
    r.add_argument("--runs", nargs="+", default=None, help="run directories (grouped by the method in run.json)")
    r.add_argument("--records", nargs="+", default=None, metavar="FILE",
                   help="an experiment's per-episode records (JSON lines, equibot.evaluation.records) instead of runs: "
                        "recomputes its results.json from the repository alone; several files are merged into one "
                        "table (e.g. training runs' records and `equibot eval --policy`'s records.jsonl)")
    r.add_argument("--save-records", default=None, metavar="FILE", help="with --runs: also write their per-episode records")
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--setups", nargs="+", default=None, choices=SETUP_CHOICES,
                   help=f"default: {' '.join(PAPER_SETUPS)} for --runs, every setup in the file for --records")
    r.add_argument("--title", default="OOD evaluation")
    r.set_defaults(func=cmd_report)

    i = sub.add_parser("import-reference", help="convert a checkpoint of the EquiBot reference code (weights_only load)")
    i.add_argument("ckpt", help="reference .pth checkpoint")
    i.add_argument("out_dir", help="output directory (config.json + model.safetensors)")
    i.add_argument("--policy-type", choices=["equibot", "dp"], default=None, help="default: detected from the keys")
    i.add_argument("--ddim", type=int, default=None, metavar="K", help="sample with DDIM-K instead of the reference's DDPM-100")
    i.set_defaults(func=cmd_import_reference)

    sv = sub.add_parser("serve", help="serve a policy's predict_action_chunk over ZeroMQ (localhost unless told otherwise)",
                        description="Serve a trained policy to robot computers (equibot.deploy.client.PolicyClient). "
                                    "Each client session keeps its own observation history. Binds to 127.0.0.1 by default; "
                                    "any other --host needs a token (--token or EQUIBOT_SERVE_TOKEN).")
    sv.add_argument("--policy", required=True, help="checkpoint directory, or a run directory (its latest checkpoint)")
    sv.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 needs a token)")
    sv.add_argument("--port", type=int, default=5555, help="TCP port (default 5555; 0 picks a free one)")
    sv.add_argument("--token", default=None, help="shared secret clients must send (default: $EQUIBOT_SERVE_TOKEN)")
    sv.add_argument("--steps", type=int, default=None, metavar="K", help="denoising steps (default: the checkpoint's)")
    sv.add_argument("--threads", type=int, default=None, help="torch threads for inference (default: torch's)")
    sv.add_argument("--backend", default="eager", choices=BACKEND_CHOICES, help=BACKEND_HELP)
    sv.add_argument("--max-sessions", type=int, default=64, help="open sessions at most (idle ones expire after 10 min)")
    sv.add_argument("--max-request-mb", type=int, default=16, help="largest request accepted, MiB (default 16)")
    sv.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    sv.set_defaults(func=cmd_serve)

    hd = sub.add_parser("human-demos", help="RGB-D recordings of human demonstrations -> training data (docs/human-demos.md)")
    hds = hd.add_subparsers(dest="hd_command", required=True)
    hp = hds.add_parser("process", help="process recordings into an episode store for a task (resumable)")
    hp.add_argument("recordings", nargs="+", help="recording directories, or folders of them")
    hp.add_argument("--task", required=True, choices=task_names(), help="the task whose layouts the demos fill (e.g. fold)")
    hp.add_argument("--out", required=True, help="episode store path (a .zarr directory); an existing one is continued")
    hp.add_argument("--segmenter", choices=["masks", "depth"], default="masks",
                    help="object pixels: the recordings' masks/ (default) or height above the floor from depth")
    hp.add_argument("--min-height", type=float, default=0.012, help="depth segmenter: metres above the floor (default 0.012)")
    hp.add_argument("--alignment", choices=["frame", "episode"], default="frame",
                    help="fit the hand detector's frame per frame (default) or once per recording")
    hp.add_argument("--no-scale", action="store_true", help="rigid alignment (the detector's keypoints are metric)")
    hp.add_argument("--bad-frames", choices=["interpolate", "drop"], default="interpolate",
                    help="frames without a good hand fit: interpolate (default) or drop their control steps")
    hp.add_argument("--max-gap", type=float, default=0.5, help="longest run of bad frames to interpolate, seconds (default 0.5)")
    hp.add_argument("--hand-radius", type=float, default=0.03, help="cloud points this close to the hand's bones are removed (m)")
    hp.add_argument("--control-hz", type=float, default=None, help="steps per second (default: the task's control rate)")
    hp.add_argument("--summary", default=None, help="also write the summary (per-recording reports) to this JSON file")
    hp.add_argument("--quiet", action="store_true", help="no progress bar or per-recording lines")
    hc = hds.add_parser("check", help="draw a recording's check picture: cloud, aligned hand, gripper frame")
    hc.add_argument("recording", help="recording directory")
    hc.add_argument("--out", required=True, help="PNG to write")
    hc.add_argument("--frame", type=int, default=None, help="frame to draw (default: the middle one)")
    hc.add_argument("--video", default=None, help="also write every frame's overlay as an animated GIF here")
    hc.add_argument("--segmenter", choices=["masks", "depth"], default="masks")
    hy = hds.add_parser("synthesize", help="film a kinematic hand performing scripted demonstrations in simulation")
    hy.add_argument("--task", default="fold", choices=["fold"], help="simulated task (fold: Cloth Folding)")
    hy.add_argument("--num", type=int, default=15, help="successful recordings wanted (default 15, the paper's per task)")
    hy.add_argument("--out", required=True, help="folder of recordings (continued if it has some)")
    hy.add_argument("--seed", type=int, default=0, help="first environment seed (default 0)")
    hy.add_argument("--setup", default=None, choices=SETUP_CHOICES, help="scene setup of the demonstrations (default original)")
    hy.add_argument("--horizon", type=int, default=None, help="control steps per demonstration (default: the task's)")
    hy.add_argument("--workers", type=int, default=2, help="parallel worker processes (default 2)")
    hy.add_argument("--keep-failed", action="store_true", help="keep demonstrations that did not succeed (short smoke tests)")
    hd.set_defaults(func=cmd_human_demos)


    dp = sub.add_parser("deploy", help="run a simulated task through the deployment runtime (the simulator as the robot)",
                        description="Run a policy on a simulated task through the whole robot stack: observation, "
                                    "inference and execution processes, the latency rule (skip the actions whose time has "
                                    "passed, then execute Ha), the safe hold. --latency-periods K runs in simulated time "
                                    "(the chunk predicted from step t's observation arrives at step t + K); --latency-ms X "
                                    "runs in real time, each chunk released X ms after its observation at the earliest.")
    dp.add_argument("--task", required=True, help="task name (pusht, fold, ...)")
    dp.add_argument("--policy", default=None, help="checkpoint directory, or a run directory (its latest checkpoint)")
    dp.add_argument("--server", default=None, metavar="ADDR", help="use equibot serve at ADDR (tcp://host:port) instead of --policy")
    dp.add_argument("--token", default=None, help="the server's token (default: $EQUIBOT_SERVE_TOKEN)")
    dp.add_argument("--setup", default="original", help="OOD setup of the scenes (default original)")
    dp.add_argument("--episodes", type=int, default=1, help="episodes, seeds --seed, --seed + 1, ... (default 1)")
    dp.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    dp.add_argument("--sample-seed", type=int, default=0, help="seeds downsampling and diffusion noise (default 0)")
    dp.add_argument("--latency-ms", type=float, default=None, metavar="X", help="real time, X ms injected inference latency")
    dp.add_argument("--latency-periods", type=int, default=None, metavar="K",
                    help="simulated time, K control periods injected inference latency (default 0)")
    dp.add_argument("--no-latency-rule", action="store_true", help="execute each chunk from its start (skip nothing)")
    dp.add_argument("--replan-at", type=int, default=None, metavar="N",
                    help="request the next chunk when N actions remain (default: the latency in periods)")
    dp.add_argument("--timeout", type=float, default=5.0, metavar="S", help="stop the robot if inference has not answered in S s")
    dp.add_argument("--max-steps", type=int, default=None, help="commands per episode at most (default: the task's horizon)")
    dp.add_argument("--steps", type=int, default=None, metavar="K", help="denoising steps (default: the checkpoint's)")
    dp.add_argument("--threads", type=int, default=None, help="torch threads for inference (default: torch's)")
    dp.add_argument("--backend", default="eager", choices=BACKEND_CHOICES, help=BACKEND_HELP)
    dp.add_argument("--out", default=None, help="results JSON (default runs/deploy/<task>_<setup>.json)")
    dp.set_defaults(func=cmd_deploy)

    da = sub.add_parser("data", help="convert datasets: Diffusion Policy zarr, robomimic HDF5, LeRobotDataset (docs/data-formats.md)")
    das = da.add_subparsers(dest="data_command", required=True)
    dc = das.add_parser("convert", help="convert demonstrations into or out of an episode store",
                        formatter_class=argparse.RawDescriptionHelpFormatter, description=DATA_CONVERT_HELP)
    dc.add_argument("src", help="the source: a file or directory in the --from format (an episode store with --to)")
    dc.add_argument("out", help="the output path (an episode store .zarr directory, or the --to format's directory)")
    dc.add_argument("--from", dest="src_format", default="store", choices=["store", "dp-zarr", "robomimic-hdf5", "lerobot"],
                    help="format of SRC (default store: this project's episode store, used with --to)")
    dc.add_argument("--to", dest="dst_format", default="store", choices=["store", "lerobot"],
                    help="format of OUT (default store)")
    dc.add_argument("--task", default=None, choices=task_names(),
                    help="the task whose layouts the data fill (dp-zarr: pusht; robomimic: read from the file; "
                         "lerobot: needed unless equibot wrote the dataset)")
    dc.add_argument("--overwrite", action="store_true", help="replace an existing OUT (after the conversion succeeds)")
    dc.add_argument("--max-episodes", type=int, default=None, metavar="K", help="convert the first K episodes only")
    dc.add_argument("--quiet", action="store_true", help="no progress bar")
    rg = dc.add_argument_group("robomimic-hdf5")
    rg.add_argument("--camera", default="agentview", help="the depth camera whose pixels become the cloud (default agentview)")
    rg.add_argument("--segment-ids", nargs="+", default=None, metavar="IDS",
                    help="the objects' ids in obs/<camera>_segmentation_<kind>, one cloud group per argument (an id "
                         "or comma-separated ids and A-B ranges, e.g. 124,125 21-38); default: a boolean obs/<camera>_mask")
    rg.add_argument("--segmentation", default="instance", choices=["instance", "element", "class"],
                    help="which robosuite segmentation the ids refer to (default instance; element = MuJoCo geom ids)")
    rg.add_argument("--filter-key", default=None, help="convert only the demos of this mask/<key> split (e.g. train)")
    rg.add_argument("--seed", type=int, default=0, help="seeds the resampling of each cloud to the task's N points")
    lg = dc.add_argument_group("--to lerobot")
    lg.add_argument("--fps", type=float, default=None, help="frames per second (default: the task's control rate)")
    lg.add_argument("--task-text", default=None, help="the episodes' natural-language task (default: the task name)")
    lg.add_argument("--robot-type", default=None, help="info.json robot_type (default none)")
    da.set_defaults(func=cmd_data)
    return p


def main(argv: list[str] | None = None) -> None:
    from .runtime import use_offscreen_rendering

    args = build_parser().parse_args(argv)
    use_offscreen_rendering()  # MuJoCo (Robomimic tasks) through EGL unless MUJOCO_GL says otherwise
    try:
        args.func(args)
    except (ValueError, FileNotFoundError) as e:
        # Bad input: a clear message, not a stack trace (set EQUIBOT_DEBUG=1 for the trace).
        if os.environ.get("EQUIBOT_DEBUG"):
            raise
        print(f"equibot {args.command}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt as e:
        # `train` turns the first Ctrl-C into a clean stop itself; this is any other command, a second
        # Ctrl-C, or `eval` stopped by SIGINT / SIGTERM (EvaluationInterrupted carries the signal).
        if os.environ.get("EQUIBOT_DEBUG"):
            raise
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"equibot {args.command}: interrupted by {signal.Signals(signum).name}. "
              f"{getattr(e, 'hint', INTERRUPT_HINTS.get(args.command, ''))}".rstrip(), file=sys.stderr)
        sys.exit(128 + signum)


if __name__ == "__main__":
    main()
