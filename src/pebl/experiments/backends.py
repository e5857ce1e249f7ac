"""Where a grid's runs execute: one after another, N local processes at once, or Ray tasks.

A grid (:class:`pebl.experiments.grid.Grid`) describes each run as a :class:`RunSpec`
(picklable: what to train on which data set, where its run directory and result file go) and
hands the list to :func:`execute_grid` (the demo, ``pebl.demo``, too). Every backend runs
:func:`execute_run` on each spec, so the run directory and the result file are the same
whichever backend ran them:

* ``local`` with ``--jobs 1`` (the default): in this process, in order;
* ``local`` with ``--jobs N``: N worker processes on this machine;
* ``ray``: one Ray task per run (``num_cpus=--cpus-per-run``, ``num_gpus=--gpus-per-run``) on
  the cluster at ``--address`` (or ``RAY_ADDRESS``), or on a local cluster started for the
  grid. Ray retries a task whose worker died (``max_retries``); the retry resumes from the
  run's checkpoint, so run directories must be on a path every worker can read and write.

Data sets are built by the driver before any run is dispatched, one at a time, so a data set
is built once and never by two tasks at the same time. Finished runs (their result file
exists at the grid's scale, ``grid.reuse_result``) are skipped, or only re-evaluated where
more final-evaluation episodes are asked and their policy is at hand; killed ones resume. A
failed run does not stop the others: its one-line error is printed and listed in the summary,
and the grid exits 1.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pebl.errors import PeblError

BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class RunSpec:
    """One run of a grid. ``build`` makes the run's data set (called by the driver, once)."""

    name: str
    algo: str
    dataset: Path
    build: Callable[[], Any] | None  # None: the data set must exist already
    run_dir: Path
    result: Path
    train_config: Any  # pebl.train.TrainConfig
    overrides: dict[str, str] = field(default_factory=dict)
    env: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # merged into the result file
    metrics_dir: Path | None = None  # where the run's metrics.csv is kept beside its result
    threads: int | None = None  # torch threads for the run (None: the process's default)


def add_backend_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="where runs execute: local processes or Ray tasks (pip install 'pebl[ray]')",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="local backend: runs at once on this machine",
    )
    p.add_argument(
        "--address",
        default=None,
        help="ray backend: the cluster's address (default: RAY_ADDRESS, else a local "
        "cluster started for the grid)",
    )
    p.add_argument(
        "--cpus-per-run",
        type=int,
        default=None,
        help="torch threads (and Ray CPUs) per run; default: 1 when runs go in "
        "parallel, torch's default (every core) for one run at a time. Results "
        "depend on it (float sums), and are identical across backends for the "
        "same value",
    )
    p.add_argument(
        "--gpus-per-run",
        type=float,
        default=0.0,
        help="ray backend: GPUs a run reserves (a fraction shares one)",
    )


def check_backend_arguments(args: argparse.Namespace) -> None:
    """Refuse bad backend settings or a missing Ray before any work (an unreachable Ray
    address is refused by :func:`connect_ray`, when a grid with runs to do starts)."""
    if getattr(args, "jobs", 1) < 1:
        raise PeblError(f"--jobs must be >= 1, got {args.jobs}")
    cpus = getattr(args, "cpus_per_run", None)
    gpus = getattr(args, "gpus_per_run", 0.0)
    if (cpus is not None and cpus < 1) or not 0.0 <= gpus < float("inf"):
        raise PeblError("--cpus-per-run must be >= 1 and --gpus-per-run >= 0")
    if getattr(args, "backend", "local") == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise PeblError("--backend ray needs Ray: pip install 'pebl[ray]'") from None


@contextlib.contextmanager
def dataset_lock(dataset: Path) -> Iterator[None]:
    """Hold an exclusive lock beside ``dataset`` (blocking): the worker that gets it first
    builds the file, the others wait and then find it built."""
    lock = dataset.with_name(dataset.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with lock.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def keep_metrics(metrics_csv: Path, results: Path, name: str) -> None:
    """Commit-sized copy of a run's training metrics (~4 kB a MinAtar small run) beside its
    result file, so the value curves can be redrawn from ``results/`` alone."""
    from pebl.io import atomic_path

    if metrics_csv.exists():
        (results / "metrics").mkdir(parents=True, exist_ok=True)
        with atomic_path(results / "metrics" / f"{name}.csv") as tmp:
            tmp.write_bytes(metrics_csv.read_bytes())


def execute_run(spec: RunSpec) -> dict[str, Any]:
    """Train one run (resuming its run directory) and write its result file; returns it."""
    from pebl.io import write_json
    from pebl.runs import run_training

    if spec.threads is not None:
        import torch

        torch.set_num_threads(spec.threads)
    result = run_training(
        spec.algo, spec.dataset, spec.run_dir, spec.train_config, dict(spec.overrides), spec.env
    )
    result.update(spec.extra)
    if spec.metrics_dir is not None:
        keep_metrics(spec.run_dir / "metrics.csv", spec.metrics_dir, spec.result.stem)
    write_json(spec.result, result)
    return result


#: what a worker hands back: the run's name, its result or its one-line error
Outcome = tuple[str, dict[str, Any] | None, str | None]


def _run_in_worker(spec: RunSpec) -> Outcome:
    """A worker's call: the result, or the run's one-line error (never an exception)."""
    try:
        return spec.name, execute_run(spec), None
    except PeblError as exc:
        return spec.name, None, str(exc)
    except Exception as exc:  # a run's bug must not stop the grid: report it in one line
        text = str(exc).strip().splitlines()
        return spec.name, None, f"{type(exc).__name__}: {text[0] if text else ''}"[:300]


def describe_result(result: dict[str, Any]) -> str:
    """``return 3.10 ± 1.20 over 100 episodes, over-estimation +0.52`` (what a run ended with)."""
    if result.get("return_mean") is None:
        return "finished (not evaluated)"
    text = (
        f"return {result['return_mean']:.2f} ± {result.get('return_std') or 0:.2f} over "
        f"{result.get('episodes')} episodes"
    )
    over = result.get("overestimation") or {}
    if over.get("mean") is not None:
        text += f", over-estimation {over['mean']:+.2f}"
    return text


class Progress:
    """One line per finished run, and a summary line (done / running / failed / left, ETA)."""

    def __init__(self, total: int, skipped: int) -> None:
        self.total, self.done = total, skipped
        self.failed: list[tuple[str, str]] = []
        self.start, self.finished_here = time.monotonic(), 0

    def finished(
        self, name: str, result: dict[str, Any] | None, error: str | None, running: int
    ) -> None:
        if error is None:
            self.done += 1
            self.finished_here += 1
            print(f"[{self.done}/{self.total}] {name}: {describe_result(result or {})}", flush=True)
        else:
            self.failed.append((name, error))
            print(f"[failed] {name}: {error}", flush=True)
        print(self.summary(running), flush=True)

    def summary(self, running: int) -> str:
        left = self.total - self.done - len(self.failed)
        eta = ""
        if self.finished_here and left:
            per_run = (time.monotonic() - self.start) / self.finished_here
            eta = f", about {per_run * left / 3600:.1f} h left at this pace"
        return (
            f"grid: {self.done} done, {running} running, {len(self.failed)} failed, "
            f"{left - running} waiting{eta}"
        )


def execute_grid(
    specs: list[RunSpec], args: argparse.Namespace, finished: Callable[[RunSpec], bool]
) -> int:
    """Build the data sets, then run every unfinished spec on the chosen backend; returns the
    number of failed runs (their errors are printed and summarised)."""
    check_backend_arguments(args)
    todo = [s for s in specs if not finished(s)]
    started_ray = bool(todo) and getattr(args, "backend", "local") == "ray" and connect_ray(args)
    progress = Progress(len(specs), len(specs) - len(todo))
    for spec in todo:  # the driver builds each data set once, before any run starts
        with dataset_lock(spec.dataset):
            if not spec.dataset.exists():
                if spec.build is None:
                    raise PeblError(f"{spec.dataset}: no such data set")
                spec.build()
    backend = getattr(args, "backend", "local")
    jobs = getattr(args, "jobs", 1)
    threads = getattr(args, "cpus_per_run", None)
    if threads is None and (backend != "local" or jobs > 1):
        threads = 1
    todo = [replace(s, threads=threads) for s in todo]
    for spec in todo:
        spec.result.parent.mkdir(parents=True, exist_ok=True)
    if backend == "ray":
        _run_ray(todo, args, progress, started_ray)
    elif jobs > 1:
        _run_pool(todo, jobs, progress)
    else:
        for spec in todo:
            # A lone run raises its error as is (exit 2 for bad input); in a longer grid a
            # failed run is reported and the others go on.
            outcome = (
                _run_in_worker(spec) if len(todo) > 1 else (spec.name, execute_run(spec), None)
            )
            progress.finished(*outcome, running=0)
    if progress.failed:
        print("failed runs:", flush=True)
        for name, error in progress.failed:
            print(f"  {name}: {error}", flush=True)
    return len(progress.failed)


def _run_pool(todo: list[RunSpec], jobs: int, progress: Progress) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a fresh interpreter per worker (torch and fork do not mix)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        names = {pool.submit(_run_in_worker, s): s.name for s in todo}
        pending = set(names)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                try:
                    outcome = future.result()
                except Exception as exc:  # the worker process died (killed, out of memory)
                    outcome = (names[future], None, f"worker process lost: {type(exc).__name__}")
                progress.finished(*outcome, running=min(jobs, len(pending)))


def _reachable(address: str, timeout: float = 5.0) -> str | None:
    """None if a TCP connection to ``address`` (``host:port`` or ``ray://host:port``) opens
    within ``timeout`` seconds, else why not (Ray itself retries an unreachable address for
    minutes)."""
    import socket

    if address in ("auto", "local"):
        return None
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return "not host:port"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return None
    except OSError as exc:
        return exc.strerror or type(exc).__name__


def connect_ray(args: argparse.Namespace) -> bool:
    """Connect to (or start) the Ray cluster before any work; True if this call started it."""
    import ray

    if ray.is_initialized():
        return False
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        why = _reachable(address)
        if why is not None:
            raise PeblError(f"cannot reach the Ray cluster at {address}: {why}")
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(log_to_driver=False, include_dashboard=False)
    except Exception as exc:  # ConnectionError and Ray's own types
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise PeblError(
            f"cannot reach the Ray cluster at {address or 'local'}: {first[:200]}"
        ) from None
    return True


def _run_ray(
    todo: list[RunSpec], args: argparse.Namespace, progress: Progress, started_here: bool
) -> None:
    import ray

    remote = ray.remote(
        num_cpus=todo[0].threads or 1,
        num_gpus=args.gpus_per_run,
        max_retries=3,
        retry_exceptions=False,
    )(_run_in_worker)
    try:
        names = {remote.remote(s): s.name for s in todo}
        pending = list(names)
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                outcome: Outcome
                try:
                    outcome = ray.get(ref)
                except Exception as exc:  # the task's worker died beyond its retries
                    outcome = (names[ref], None, f"Ray task lost: {type(exc).__name__}")
                progress.finished(*outcome, running=len(pending))
    finally:
        if started_here:
            ray.shutdown()
