"""What the experiment scripts share: the sweep options and running a sweep (:mod:`equibot.sweep`,
Ray), running a single CLI step in the foreground into a log, and the run_info.json record."""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

#: ``python -m equibot.cli`` with this interpreter (the one that has the task's extras).
EQUIBOT = [sys.executable, "-m", "equibot.cli"]


_children: set[subprocess.Popen] = set()
_stop_signal: list[int] = []  # set once a stop was requested: no further step starts


def forward_stop_signals() -> None:
    """Pass SIGTERM on to the running CLI steps (call from the main thread): a training run then
    saves its state before it exits, no further step starts, and re-running the experiment's
    command resumes where it stopped."""

    def forward(signum, frame):
        _stop_signal.append(signum)
        if not _children:
            raise SystemExit(128 + signum)
        for child in list(_children):
            child.send_signal(signum)  # each exits non-zero, so the waiting sh() calls stop the script

    signal.signal(signal.SIGTERM, forward)


def sh(cmd: list[str], log: Path, threads: int = 1) -> None:
    """Run ``cmd`` here, in the foreground, on ``threads`` threads, appending its output to ``log``
    (the steps outside a sweep, e.g. the report)."""
    if _stop_signal:
        raise SystemExit(f"stopped before: {' '.join(cmd)} (re-run the same command to resume)")
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
        _children.add(proc)
        if _stop_signal:  # the stop came while this step was starting
            proc.send_signal(_stop_signal[0])
        try:
            returncode = proc.wait()
        finally:
            _children.discard(proc)
    if returncode:
        raise SystemExit(f"command failed ({returncode}): {' '.join(cmd)}; see {log} (re-run the same command to resume)")


def add_training_options(ap) -> None:
    """The ``equibot train`` options that the experiment scripts pass through to every run."""
    ap.add_argument("--batch-size", type=int, default=None, help="default: the task's")
    ap.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the task's)")
    ap.add_argument("--compile", nargs="+", default=[], metavar="METHOD",
                    help="train these methods with --compile (e.g. equibot: faster steps on long runs)")
    ap.add_argument("--state-every", type=int, default=None, metavar="N",
                    help="save each run's training state every N steps, so a killed run loses at most N steps")
    ap.add_argument("--mixed-precision", choices=["no", "bf16"], default=None,
                    help="every run's equibot train --mixed-precision (bf16: fast only on CPUs with native "
                         "bfloat16, avx512_bf16 or AMX); default: each run's own (no)")
    ap.add_argument("--set", dest="config_overrides", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of every run's policy config (equibot train --set), e.g. --set num_points=512")


def add_sweep_options(ap, jobs_default: int = 2) -> None:
    """Where and how big the sweep's jobs run: ``--address``, ``--jobs``, ``--cpus-per-job`` (alias
    ``--threads``), ``--gpus-per-job``."""
    g = ap.add_argument_group("sweep (Ray; needs the sweep extra: pip install \"equibot[sweep]\")")
    g.add_argument("--address", default=None,
                   help="run the jobs on this Ray cluster ('auto': the one this node belongs to, or host:port); "
                        "default: a local Ray instance of --jobs x --cpus-per-job CPUs. The --work folder must be on "
                        "a filesystem every node shares")
    g.add_argument("--jobs", type=int, default=jobs_default,
                   help="local instance only: jobs at a time (its CPUs are --jobs x --cpus-per-job); on a cluster "
                        "(--address) its CPUs and GPUs decide")
    g.add_argument("--cpus-per-job", "--threads", dest="cpus_per_job", type=int, default=1, metavar="N",
                   help="CPUs each training/evaluation job declares to Ray, and its torch threads (default 1). "
                        "With fewer runs left than cores, e.g. the last long run, --jobs 1 --cpus-per-job 2 uses both "
                        "cores; a resumed run continues the same schedule. Run nothing beside a multi-threaded job: "
                        "on a machine with as many threads as cores, one more busy process slows its steps many times over")
    g.add_argument("--gpus-per-job", type=float, default=0, metavar="G",
                   help="GPUs each training job declares (default 0: train on the CPU); `equibot train` uses the GPU "
                        "Ray assigns it. Demonstrations and evaluation run on CPUs")


def check_sweep_options(args) -> None:
    """Refuse impossible sweep options with a message naming the fix."""
    if args.jobs < 1:
        raise SystemExit(f"--jobs {args.jobs}: give at least 1")
    if args.cpus_per_job < 1:
        raise SystemExit(f"--cpus-per-job {args.cpus_per_job}: give at least 1 CPU per job")
    if args.gpus_per_job < 0:
        raise SystemExit(f"--gpus-per-job {args.gpus_per_job}: give 0 (CPU) or more")


def run_sweep(jobs, args, info: dict, info_path: Path) -> None:
    """Run ``jobs`` (:class:`equibot.sweep.Job`, named by their ``durations_s`` keys) with the sweep
    options of :func:`add_sweep_options`, adding each finished job's seconds to ``info`` and saving
    it. Exits with a clear message when Ray is missing, a job failed (each named with its log's
    tail) or the sweep was stopped (SIGINT/SIGTERM: the running jobs saved their state)."""
    from equibot.sweep import SweepStopped, SweepUnavailable, run_jobs

    durations = info["durations_s"]

    def on_result(job, res):
        if res.status in ("done", "stopped"):
            durations[job.name] = durations.get(job.name, 0) + res.seconds
            save_run_info(info_path, info)

    try:
        result = run_jobs(jobs, address=args.address, num_cpus=args.jobs * args.cpus_per_job, on_result=on_result)
    except SweepUnavailable as e:
        raise SystemExit(f"error: {e}") from None
    except SweepStopped as e:
        print(str(e), file=sys.stderr)
        raise SystemExit(128 + e.signum) from None
    if not result.ok:
        raise SystemExit(f"{len(result.by_status('failed'))} job(s) failed:\n{result.failure_report()}\n"
                         "The other jobs' results are kept: fix the cause and re-run the same command "
                         "(finished jobs are skipped)")


def job_log(work: Path, name: str) -> Path:
    """The log file of the sweep job ``name``: ``<work>/logs/<name>.log``."""
    return Path(work) / "logs" / f"{name}.log"


def resume_flag(run: Path) -> list[str]:
    """``["--resume"]`` when ``run`` already holds a run (continue it), else ``[]`` (start it):
    ``equibot train --resume`` refuses a directory without a run."""
    return ["--resume"] if (Path(run) / "run.json").is_file() else []


def train_overrides(args, method: str) -> list[str]:
    """``equibot train`` options for ``method`` from the options of :func:`add_training_options` (none: the task's)."""
    out = []
    if getattr(args, "batch_size", None):
        out += ["--batch-size", str(args.batch_size)]
    if getattr(args, "lr", None):
        out += ["--lr", str(args.lr)]
    if method in (getattr(args, "compile", None) or []):
        out += ["--compile"]
    if getattr(args, "state_every", None):
        out += ["--state-every", str(args.state_every)]
    if getattr(args, "mixed_precision", None):
        out += ["--mixed-precision", args.mixed_precision]
    for item in getattr(args, "config_overrides", None) or []:
        out += ["--set", item]
    return out


def git_commit() -> str | None:
    """The checkout's commit (with ``+dirty`` when it has uncommitted changes), or None outside git."""
    import subprocess

    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("+dirty" if dirty else "")


def load_run_info(path: Path, settings: dict) -> dict:
    """``run_info.json`` (the earlier invocations' durations kept) updated with this invocation."""
    info = json.loads(path.read_text()) if path.exists() else {}
    info.update({
        "command": "python " + " ".join(sys.argv),
        "machine": f"{platform.machine()} {platform.processor()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "git_commit": git_commit(),
        "settings": settings,
    })
    info.setdefault("durations_s", {})
    return info


def training_seconds(run_dir: Path) -> float | None:
    """Time a run spent training, from its own ``metrics.jsonl``, whichever processes trained it.

    The sum of the wall-clock gaps between consecutive logged steps; a gap much longer than its
    steps take at the logged rate (the run was stopped and resumed later) counts as those steps at
    that rate. Steps done after the last saved state of a killed process are not counted (they
    were not logged, or are logged again by the resumed one). None when the run has no metrics yet.
    """
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    total = 0.0
    for prev, row in zip(rows, rows[1:]):
        steps = row["step"] - prev["step"]
        if steps <= 0:
            continue
        expected = steps / max(row.get("steps_per_s") or 0.0, 1e-6)
        gap = row["time"] - prev["time"]
        total += gap if 0 <= gap <= 5 * expected + 30 else expected
    return total


def save_run_info(path: Path, info: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(info, indent=2) + "\n")
    tmp.replace(path)
