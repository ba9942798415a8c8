"""Experiment sweeps on Ray: a graph of ``equibot`` commands run as Ray tasks with declared resources.

A sweep is a list of :class:`Job` s: each is one command line (normally an ``equibot demos`` /
``train`` / ``eval`` command, so the CLI stays the one entry point and every job is resumable by
itself), the jobs it waits for (``after``), the CPUs and GPUs it declares, its log file, and a
``done`` check that reads what the job leaves behind. :func:`run_jobs` runs the graph:

* a job whose ``done`` check holds (checked when it could start) is skipped, so re-running the same
  sweep redoes nothing that is finished; when every job is done, Ray is not even started;
* the others run as Ray tasks (``ray.remote`` with ``num_cpus`` / ``num_gpus``), on a local Ray
  instance by default (``ray.init()``; ``num_cpus`` caps it) or on a running cluster
  (``address="auto"`` or ``"host:port"``). A job starts as soon as the jobs it waits for are done;
  among the jobs ready at once, the one listed first goes first, and no more are handed to Ray than
  the cluster's CPUs and GPUs hold, so an evaluation listed right after its training starts as soon
  as that training ends instead of queueing behind every other training;
* each job runs in a subprocess with ``OMP_NUM_THREADS`` = ``MKL_NUM_THREADS`` = its CPUs (torch's
  threads) and, when it declares no GPU, ``CUDA_VISIBLE_DEVICES=""`` (Ray sets the variable to the
  GPUs it assigned otherwise); its output goes to its log file (appended, after a ``$ command``
  line). A command whose first word is ``equibot`` runs as ``python -m equibot.cli`` with the
  worker's own interpreter;
* a failed job (non-zero exit, or its worker died) is reported by name with the tail of its log;
  the jobs that wait for it are not run; every other job goes on;
* stopping the driver (Ctrl-C, or SIGTERM) cancels the running tasks: each sends SIGTERM to its
  command and waits for it to exit (``equibot train`` saves its training state, ``equibot eval``
  keeps its finished episodes), so the same sweep then resumes. :func:`run_jobs` then raises
  :class:`SweepStopped`.

Requires the ``sweep`` extra (``pip install "equibot[sweep]"``, which installs ``ray``); this module
imports without it and raises :class:`SweepUnavailable` when a sweep has something to run. On a
cluster every node needs equibot installed the same way, and the paths in the commands (the work
folder) must be on a filesystem shared by all nodes.

The done checks of the standard jobs: :func:`demos_done`, :func:`training_done` and :func:`evaluation_todo`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "Job", "JobResult", "SweepResult", "SweepUnavailable", "SweepStopped", "run_jobs", "job_env", "log_tail",
    "demos_done", "training_done", "evaluation_todo", "INSTALL_HINT",
]

INSTALL_HINT = 'install the sweep extra: pip install "equibot[sweep]" (it installs ray)'

#: Seconds a stopped job's command gets to exit after SIGTERM (a training run finishes its step and
#: saves its state) before it is killed.
STOP_GRACE_S = 120.0


class SweepUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached; the message says what to do."""


class SweepStopped(RuntimeError):
    """The sweep was stopped by a signal; the running jobs were stopped and the same sweep resumes."""

    def __init__(self, signum: int, stopped: Sequence[str]):
        self.signum = signum
        self.stopped = list(stopped)
        names = ", ".join(self.stopped) or "none"
        super().__init__(f"stopped by {signal.Signals(signum).name}; jobs stopped: {names}. "
                         "Re-run the same command to resume (finished jobs are skipped)")


@dataclass
class Job:
    """One command of a sweep.

    Attributes:
        name: unique within the sweep (reports and progress lines use it).
        cmd: the argv, or a callable returning it, called when the job starts (so it can depend on
            what earlier jobs left, e.g. ``--resume`` for a run that exists by then). A first word
            ``"equibot"`` runs ``python -m equibot.cli`` with the worker's interpreter.
        log: the job's log file (appended to; its folder is created).
        done: returns True when the job's outputs are complete; checked when the job could start.
            None: never done (always run).
        after: names of the jobs that must be done (finished or skipped) before this one starts.
        cpus: CPUs declared to Ray, and the job's ``OMP_NUM_THREADS``.
        gpus: GPUs declared to Ray (0: ``CUDA_VISIBLE_DEVICES=""``).
    """

    name: str
    cmd: Sequence[str] | Callable[[], Sequence[str]]
    log: Path
    done: Callable[[], bool] | None = None
    after: Sequence[str] = ()
    cpus: float = 1
    gpus: float = 0


@dataclass
class JobResult:
    """What became of a job: ``status`` is ``"done"`` (ran and exited 0), ``"skipped"`` (its done
    check held), ``"failed"`` (``message`` has the exit status or error and the log's tail),
    ``"blocked"`` (a job it waits for failed) or ``"stopped"`` (the sweep was stopped while it ran).
    ``seconds``: the wall time of its command (0 unless it ran); ``message``: why a job failed (its
    exit status, or the error of its Ray task); ``log_tail``: the last lines of a failed job's log."""

    name: str
    status: str
    seconds: float = 0.0
    message: str = ""
    log_tail: str = ""


@dataclass
class SweepResult:
    """:func:`run_jobs`' outcome: one :class:`JobResult` per job, in the jobs' order."""

    results: list[JobResult] = field(default_factory=list)

    def by_status(self, status: str) -> list[JobResult]:
        return [r for r in self.results if r.status == status]

    @property
    def ok(self) -> bool:
        return not self.by_status("failed") and not self.by_status("blocked")

    def failure_report(self) -> str:
        """The failed jobs with their messages, and the jobs they blocked (empty when none failed)."""
        lines = []
        for r in self.by_status("failed"):
            lines.append(f"{r.name} failed: {r.message}")
            lines += ["    " + x for x in (r.log_tail or "(its log is empty)").splitlines()]
        blocked = self.by_status("blocked")
        if blocked:
            lines.append("not run, as a job they wait for failed: " + ", ".join(r.name for r in blocked))
        return "\n".join(lines)


def job_env(cpus: float, gpus: float, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a job's command: ``base`` (default: this process's) with the thread
    variables set to ``cpus`` (at least 1) and, for a job without GPUs, ``CUDA_VISIBLE_DEVICES=""``."""
    env = dict(os.environ if base is None else base)
    threads = str(max(1, int(cpus)))
    env.update(OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    if not gpus:
        env["CUDA_VISIBLE_DEVICES"] = ""
    return env


def log_tail(log: Path, lines: int = 20) -> str:
    """The last ``lines`` lines of ``log`` ("" when it does not exist), each as a terminal shows it:
    a progress bar redrawn with carriage returns is its last state."""
    try:
        text = Path(log).read_bytes().decode(errors="replace")  # bytes: read_text would turn each \r into a line
    except OSError:
        return ""
    shown = [line.rstrip("\r").rsplit("\r", 1)[-1] for line in text.split("\n")]
    return "\n".join([x for x in shown if x.strip()][-lines:])


def _argv(cmd: Sequence[str]) -> list[str]:
    cmd = [str(c) for c in cmd]
    if cmd and cmd[0] == "equibot":
        return [sys.executable, "-m", "equibot.cli", *cmd[1:]]
    return cmd


def _run_command(cmd: Sequence[str], log: str, cpus: float, gpus: float) -> tuple[int, float]:
    """Run ``cmd`` into ``log`` (the body of every sweep task); returns (exit status, seconds).

    A cancelled task (Ray raises KeyboardInterrupt in it) sends SIGTERM to the command and waits up to
    :data:`STOP_GRACE_S` for it to exit, so a training run saves its state first."""
    argv = _argv(cmd)
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {' '.join(argv)}\n")
        f.flush()
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=job_env(cpus, gpus),
                                stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_term_with_parent)
        try:
            while True:  # in short waits: Ray's cancel arrives between Python instructions, not during one
                try:
                    rc = proc.wait(timeout=0.5)
                    break
                except subprocess.TimeoutExpired:
                    continue
        except BaseException:  # KeyboardInterrupt from ray.cancel, or the worker exiting
            proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE_S
            while proc.poll() is None and time.monotonic() < deadline:
                try:  # a repeated cancel must not cut short the command's saving
                    proc.wait(timeout=0.5)
                except (subprocess.TimeoutExpired, KeyboardInterrupt):
                    pass
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            raise
    return rc, time.perf_counter() - t0


def _term_with_parent() -> None:
    """In the job's command (Linux): SIGTERM when the Ray worker that started it dies, so a killed
    sweep leaves no command running on a run that the next sweep would start again."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise SweepUnavailable(f"running a sweep needs Ray, which is not installed; {INSTALL_HINT}") from None
    return ray


class _Stop(BaseException):
    def __init__(self, signum: int):
        self.signum = signum


def _check_graph(jobs: Sequence[Job]) -> None:
    names = [j.name for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"job names must be unique; repeated: {', '.join(dup)}")
    known = set(names)
    for j in jobs:
        missing = [a for a in j.after if a not in known]
        if missing:
            raise ValueError(f"job {j.name!r} waits for unknown job(s) {', '.join(missing)}")
    # a cycle leaves jobs that never become ready; find it up front
    left, ready = {j.name: set(j.after) for j in jobs}, True
    while ready:
        ready = [n for n, deps in left.items() if not deps]
        for n in ready:
            del left[n]
        for deps in left.values():
            deps.difference_update(ready)
    if left:
        raise ValueError(f"jobs wait for each other in a cycle: {', '.join(sorted(left))}")


def run_jobs(jobs: Sequence[Job], *, address: str | None = None, num_cpus: int | None = None,
             progress: Callable[[str], None] | None = print,
             on_result: Callable[[Job, JobResult], None] | None = None) -> SweepResult:
    """Run the job graph ``jobs`` (see the module docstring) and return what became of each job.

    Args:
        address: a running Ray cluster (``"auto"``, ``"host:port"``, ``"ray://host:10001"``); None
            starts a local instance for this sweep (or uses the one this process already started).
        num_cpus: CPUs of the local instance (None: Ray's default, every core); ignored with ``address``.
        progress: called with one line per job started, finished, skipped or failed (None: silent).
        on_result: called in the driver with each job's :class:`JobResult` as it is known.

    Raises:
        ValueError: repeated job names, an unknown name in ``after``, or a cycle.
        SweepUnavailable: some job is not done and Ray is not installed, or the cluster at
            ``address`` cannot be reached.
        SweepStopped: SIGINT or SIGTERM arrived; the running jobs were stopped (after their commands exited).
    """
    _check_graph(jobs)
    say = progress or (lambda line: None)
    by_name = {j.name: j for j in jobs}
    results: dict[str, JobResult] = {}
    checked: set[str] = set()  # jobs whose done check ran (once: when they could first start)
    total = len(jobs)

    def record(res: JobResult) -> None:
        results[res.name] = res
        if on_result is not None:
            on_result(by_name[res.name], res)

    def settle_without_running() -> list[Job]:
        """Skip done jobs and block those behind failures; return the jobs ready to run."""
        changed = True
        while changed:
            changed = False
            for j in jobs:
                if j.name in results:
                    continue
                deps = [results.get(a) for a in j.after]
                if any(d is not None and d.status in ("failed", "blocked") for d in deps):
                    record(JobResult(j.name, "blocked"))
                    changed = True
                elif all(d is not None and d.status in ("done", "skipped") for d in deps) and j.name not in checked:
                    checked.add(j.name)
                    if j.done and j.done():
                        record(JobResult(j.name, "skipped"))
                        say(f"[sweep {len(results)}/{total}] {j.name}: already done, skipped")
                        changed = True
        return [j for j in jobs if j.name not in results
                and all(results.get(a) is not None and results[a].status in ("done", "skipped") for a in j.after)]

    ready = settle_without_running()
    if not ready:
        return SweepResult([results[j.name] for j in jobs])

    ray = _import_ray()
    started_here = not ray.is_initialized()
    running: dict = {}  # ObjectRef -> (job, start time)
    on_main = threading.current_thread() is threading.main_thread()

    stop_requests: list[int] = []

    def stop(signum, frame):  # only noted: raising inside Ray's calls would corrupt them
        stop_requests.append(signum)

    # before ray.init (a stop while Ray starts) and again after it (Ray's core installs its own)
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)} if on_main else None
    try:
        if started_here:
            try:
                if address is not None:
                    ray.init(address=address, include_dashboard=False, log_to_driver=False)
                else:  # "local": a new instance even where RAY_ADDRESS names a cluster
                    ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
            except Exception as e:  # Ray raises ConnectionError, RuntimeError or a bare Exception
                where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
                hint = ("start the cluster first (`ray start --head` on its head node) or leave --address out "
                        "for a local instance") if address else ("Ray allows its processes 30 s to start, which an "
                                                                 "overloaded machine can miss: run it again when the machine is less busy")
                raise SweepUnavailable(f"could not start or reach {where}: {e}; {hint}") from None
        if on_main:
            for s in (signal.SIGINT, signal.SIGTERM):
                signal.signal(s, stop)
        task = ray.remote(max_retries=0)(_run_command)
        while True:
            if stop_requests:
                raise _Stop(stop_requests[0])
            capacity = ray.cluster_resources()
            used_cpus = sum(j.cpus for j, _ in running.values())
            used_gpus = sum(j.gpus for j, _ in running.values())
            for j in ready:
                if j.name in results or any(j is r for r, _ in running.values()):
                    continue
                fits = (used_cpus + j.cpus <= capacity.get("CPU", 0) + 1e-9
                        and used_gpus + j.gpus <= capacity.get("GPU", 0) + 1e-9)
                if running and not fits:
                    continue  # a later (smaller) job may still fit; this one waits for room
                cmd = j.cmd() if callable(j.cmd) else j.cmd
                ref = task.options(num_cpus=j.cpus, num_gpus=j.gpus, name=j.name).remote(
                    list(cmd), str(j.log), j.cpus, j.gpus)
                running[ref] = (j, time.perf_counter())
                used_cpus += j.cpus
                used_gpus += j.gpus
                say(f"[sweep] {j.name}: started ({j.cpus:g} CPU{', %g GPU' % j.gpus if j.gpus else ''}; log {j.log})")
            if not running:
                ready = settle_without_running()
                if not ready:
                    break
                continue
            finished, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
            for ref in finished:
                j, t0 = running.pop(ref)
                try:
                    rc, seconds = ray.get(ref)
                except Exception as e:  # the worker died, the node was lost, ...
                    why = next((x for x in str(e).splitlines()[::-1] if x.strip()), "")
                    res = JobResult(j.name, "failed", time.perf_counter() - t0, f"{type(e).__name__}: {why}",
                                    log_tail(j.log))
                else:
                    res = (JobResult(j.name, "done", seconds) if rc == 0 else
                           JobResult(j.name, "failed", seconds, f"exit status {rc}", log_tail(j.log)))
                record(res)
                if res.status == "done":
                    say(f"[sweep {len(results)}/{total}] {j.name}: done in {_minutes(res.seconds)}")
                else:
                    say(f"[sweep {len(results)}/{total}] {j.name}: FAILED ({res.message}; log {j.log})")
            ready = settle_without_running()
    except _Stop as e:
        stopped = []
        for (j, t0), outcome in zip(running.values(), _stop_running(ray, running)):
            if outcome == 0:  # it finished before the stop reached it
                record(JobResult(j.name, "done", time.perf_counter() - t0))
            else:
                record(JobResult(j.name, "stopped", time.perf_counter() - t0))
                stopped.append(j.name)
        raise SweepStopped(e.signum, stopped) from None
    finally:
        if previous is not None:
            for s, h in previous.items():
                signal.signal(s, h)
        if started_here:
            ray.shutdown()
    return SweepResult([results[j.name] for j in jobs])


def _stop_running(ray, running: dict) -> list[int | None]:
    """Cancel the running tasks (each stops its command with SIGTERM), wait for them to end, and
    return each one's exit status (None: cancelled). Further signals meanwhile are ignored: the
    commands are saving their state."""
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
    refs = list(running)
    for ref in refs:
        ray.cancel(ref, force=False)
    if refs:
        ray.wait(refs, num_returns=len(refs), timeout=STOP_GRACE_S + 30)
    outcomes: list[int | None] = []
    for ref in refs:
        try:
            outcomes.append(ray.get(ref, timeout=0)[0])
        except Exception:  # cancelled, or still going after the grace period
            outcomes.append(None)
    return outcomes


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


# --------------------------------------------------------------------------------- done checks
def demos_done(store: Path, num: int) -> bool:
    """The episode store at ``store`` holds at least ``num`` episodes (what ``equibot demos --num`` makes)."""
    store = Path(store)
    if not (store / "zarr.json").is_file():
        return False
    from .data.store import EpisodeStore, StoreError

    try:
        with EpisodeStore.open(store) as s:
            return s.num_episodes >= num
    except (StoreError, OSError, ValueError):
        return False


def training_done(run: Path, steps: int) -> bool:
    """The run at ``run`` has saved its training state at step ``steps`` or later (the state
    ``equibot train`` saves at the end), and has its final checkpoint."""
    run = Path(run)
    if not (run / "run.json").is_file():
        return False
    from .evaluation.protocol import list_checkpoints
    from .rundir import RunDirError, check_resume

    try:
        plan = check_resume(run)
    except RunDirError:
        return False
    ckpts = list_checkpoints(run)
    return plan.step >= steps and bool(ckpts) and int(ckpts[-1].name.split("_")[-1]) >= steps


def evaluation_todo(run: Path, setups: Sequence[str], episodes: int, checkpoints: int = 1) -> list[str]:
    """The setups of ``setups`` that still need ``equibot eval --episodes episodes --checkpoints
    checkpoints`` on ``run`` ([] when every one is done): a setup is done when ``eval/<setup>.json``
    reads as an evaluation of ``episodes`` seeds of the run's current last ``checkpoints`` checkpoints."""
    import json

    from .evaluation.protocol import eval_file, list_checkpoints

    wanted = [c.name for c in list_checkpoints(run)[-checkpoints:]]
    todo = []
    for setup in setups:
        try:
            rec = json.loads(eval_file(run, setup).read_text())
            ok = len(rec["seeds"]) == episodes and list(rec["checkpoints"]) == wanted and bool(rec["episodes"])
        except (OSError, ValueError, KeyError, TypeError):
            ok = False
        if not ok:
            todo.append(setup)
    return todo
