"""``pebl queue FILE``: work through a committed list of long runs, several workers at a time.

A queue file has one job per line, ``RESULT :: COMMAND`` (blank lines and ``#`` comments are
skipped). A job is done when its ``RESULT`` file exists; the runner never decides that from
anything else, so the queue resumes across restarts and machines from the committed results
alone. Each worker takes the first job that is neither done nor held by another worker (an
exclusive ``fcntl`` lock on ``<state>/<job hash>.lock``, released by the kernel when a worker
dies, so a killed worker never blocks its job), runs it through ``bash -c`` and, with
``--commit``, commits the job's ``RESULT`` (and any further paths it lists after ``RESULT``,
comma-separated; paths git ignores, such as a data set under ``data/``, excepted) to git at
once. The commands themselves resume killed runs (every pebl
training and grid command does), so a job interrupted in one run of the queue continues in the next.

``--status`` prints what is done, running and next without running or locking anything.

Start two single-thread workers in the background on a 2-core machine::

    OMP_NUM_THREADS=1 pebl queue results/queue.txt --commit &
    OMP_NUM_THREADS=1 pebl queue results/queue.txt --commit &
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pebl.errors import PeblError


@dataclass(frozen=True)
class Job:
    line: int
    outputs: tuple[Path, ...]  # the first is the result that marks the job done
    command: str

    @property
    def key(self) -> str:
        return hashlib.sha256(self.command.encode()).hexdigest()[:16]

    def done(self) -> bool:
        return self.outputs[0].exists()


def parse_queue(path: Path) -> list[Job]:
    """The jobs of a queue file, in order; a malformed line is an error naming it."""
    if not path.is_file():
        raise PeblError(f"queue {path}: no such file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PeblError(f"queue {path}: not a readable text file ({type(exc).__name__})") from None
    jobs = []
    for number, raw in enumerate(text.splitlines(), start=1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        result, sep, command = text.partition(" :: ")
        if not sep or not result.strip() or not command.strip():
            raise PeblError(f"queue {path}, line {number}: expected 'RESULT :: COMMAND'")
        outputs = tuple(Path(p.strip()) for p in result.split(",") if p.strip())
        jobs.append(Job(number, outputs, command.strip()))
    return jobs


@contextlib.contextmanager
def try_lock(path: Path) -> Iterator[bool]:
    """Yield True while this process holds an exclusive lock on ``path``, False if another does."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            yield True
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def ignored_by_git(path: Path) -> bool:
    """Whether git ignores ``path`` (``.gitignore``: run data such as ``data/``, ``runs/``).
    Git looks at no path past a symbolic link (``data`` may link out of the work tree), so
    the first linked folder on the way is what is asked about; a path git cannot answer for
    counts as ignored (it could not be added either)."""
    probe = Path(path)
    for ancestor in reversed(probe.parents[:-1]):  # from the top, the path itself excluded
        if ancestor.is_symlink():
            probe = ancestor
            break
    asked = subprocess.run(["git", "check-ignore", "-q", "--", str(probe)], capture_output=True)
    return asked.returncode != 1


def commit(paths: tuple[Path, ...], message: str, attempts: int = 20) -> bool:
    """``git add`` + ``git commit`` of ``paths`` only (other staged work stays staged);
    retried while another git process holds the index lock. Paths git ignores are left out
    (a job whose result is a data set under ``data/`` marks itself done locally; the data set
    is regenerated, never committed), and so are ignored files inside a listed folder."""
    existing = [str(p) for p in paths if p.exists() and not ignored_by_git(p)]
    if not existing:
        return True
    for _ in range(attempts):
        add = subprocess.run(["git", "add", "--", *existing], capture_output=True)
        if add.returncode == 0:
            done = subprocess.run(
                ["git", "commit", "-q", "-m", message, "--", *existing], capture_output=True
            )
            if done.returncode == 0:
                return True
        time.sleep(3)
    return False


def job_env() -> dict[str, str]:
    """The worker's environment with its own interpreter's ``bin/`` first on PATH, so a job's
    ``pebl`` is the worker's (a virtual environment need not be activated)."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def exit_text(code: int) -> str:
    """A job's exit status for the log: ``exit 1``, or the signal that killed it (a negative
    code from ``subprocess``, or bash's 128 + N), with who sends a SIGKILL unasked."""
    import signal

    number = -code if code < 0 else code - 128 if code > 128 else 0
    try:
        name = signal.Signals(number).name if number else ""
    except ValueError:
        name = ""
    if not name:
        return f"exit {code}"
    why = " (the kernel's out-of-memory killer, or kill -9: dmesg tells which)"
    return f"exit {code}, killed by {name}{why if name == 'SIGKILL' else ''}"


def run_queue(path: Path, state: Path, do_commit: bool, once: bool = False) -> int:
    """Run jobs until none is left that this worker can take; returns the number of failures."""
    failures = 0
    failed: set[str] = set()
    while True:
        jobs = parse_queue(path)  # re-read: jobs may be appended while workers run
        ran = False
        for job in jobs:
            if job.done() or job.key in failed:
                continue
            with try_lock(state / f"{job.key}.lock") as held:
                if not held or job.done():
                    continue
                ran = True
                print(f"[queue] line {job.line}: {job.command}", flush=True)
                start = time.monotonic()
                code = subprocess.run(["bash", "-c", job.command], env=job_env()).returncode
                minutes = (time.monotonic() - start) / 60
                if code == 0 and job.done():
                    print(f"[queue] line {job.line} done in {minutes:.1f} min", flush=True)
                    if do_commit and not commit(job.outputs, f"result: {job.outputs[0]}"):
                        print(f"[queue] could not commit {job.outputs[0]}", flush=True)
                else:
                    failures += 1
                    failed.add(job.key)
                    print(
                        f"[queue] line {job.line} FAILED ({exit_text(code)}) after "
                        f"{minutes:.1f} min",
                        flush=True,
                    )
            break  # re-read the file and start from the top
        if not ran or once:
            return failures


def held_locks() -> set[tuple[int, int, int]]:
    """(device major, minor, inode) of the files some process holds an ``flock`` on (Linux
    ``/proc/locks``: ``MAJ:MIN:INODE``, the device in hex), read without touching the locks:
    probing them would make a worker skip the job it was about to take."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return set()
    held = set()
    for line in text.splitlines():
        fields = line.split()
        if len(fields) > 5 and fields[1] == "FLOCK":
            major, minor, inode = fields[5].split(":")
            held.add((int(major, 16), int(minor, 16), int(inode)))
    return held


def is_held(lock: Path, held: set[tuple[int, int, int]]) -> bool:
    try:
        st = lock.stat()
    except OSError:
        return False
    return (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino) in held


def progress(job: Job) -> str:
    """``" (step 38000 of 75000, ~1.9 h left ...)"`` for a running job that trains pebl runs
    (from their checkpoints; for grid jobs the hours of their plan estimate, whose assumed
    rates ``pebl experiment --dry-run`` names), else ``""``."""
    from pebl.experiments.runner import command_progress

    steps = command_progress(job.command)
    if steps is None:
        return ""
    done, total, hours = steps
    left = "" if hours is None else f", ~{hours:.1f} h left one run after another"
    return f" (step {done} of {total}{left})"


def queue_status(path: Path, state: Path, waiting_shown: int = 5) -> str:
    """What a queue stands at, without running anything: the counts of done, running (a live
    worker holds its lock) and waiting jobs, the running jobs (with their steps trained, where
    the command trains pebl runs), and the next waiting ones."""
    done, running, waiting = [], [], []
    held = held_locks()
    for job in parse_queue(path):
        lock = state / f"{job.key}.lock"
        if job.done():
            done.append(job)
        elif is_held(lock, held):
            running.append(job)
        else:
            waiting.append(job)
    lines = [f"{path}: {len(done)} done, {len(running)} running, {len(waiting)} waiting"]
    lines += [f"  running  line {j.line}: {j.outputs[0]}{progress(j)}" for j in running]
    lines += [f"  next     line {j.line}: {j.outputs[0]}" for j in waiting[:waiting_shown]]
    if len(waiting) > waiting_shown:
        lines.append(f"  ... and {len(waiting) - waiting_shown} more")
    return "\n".join(lines)


def hours_left(path: Path) -> str:
    """One line: the hours the queue's unfinished jobs need where
    :func:`pebl.experiments.runner.command_progress` estimates them (grid jobs by their plan
    estimates, from the committed runs' wall times, measured beside the other workers' jobs;
    SAC collector runs by their logged wall times), and how many other unfinished jobs that
    leaves unestimated, by command."""
    from pebl.experiments.runner import command_progress

    hours, estimated = 0.0, 0
    others: dict[str, int] = {}
    for job in parse_queue(path):
        if job.done():
            continue
        steps = command_progress(job.command)
        if steps is not None and steps[2] is not None:
            hours += steps[2]
            estimated += 1
            continue
        words = job.command.split()
        name = words[1] if len(words) > 1 and words[0] == "pebl" else "other"
        others[name] = others.get(name, 0) + 1
    rest = ", ".join(f"{n} {name}" for name, n in sorted(others.items()))
    return f"  left: ~{hours:.1f} job-hours in {estimated} jobs by their estimates" + (
        f"; not estimated: {rest}" if rest else ""
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("queue", help="queue file: one 'RESULT :: COMMAND' per line")
    p.add_argument("--state", default="runs/queue", help="where the workers' lock files live")
    p.add_argument(
        "--commit",
        action="store_true",
        help="git-commit each finished job's result file(s) at once",
    )
    p.add_argument("--once", action="store_true", help="run one job, then stop")
    p.add_argument(
        "--status",
        action="store_true",
        help="print what is done, running and next, and run nothing",
    )
    p.add_argument(
        "--hours",
        action="store_true",
        help="with --status: also the job-hours the unfinished grid jobs need by their plan "
        "estimates (reads every result file: some seconds)",
    )


def main(args: argparse.Namespace) -> int:
    state = Path(args.state)
    if state.exists() and not state.is_dir():
        raise PeblError(f"--state {state}: not a directory")
    parse_queue(Path(args.queue))  # a malformed queue is refused before any job
    if args.hours and not args.status:
        raise PeblError("--hours goes with --status")
    if args.status:
        print(queue_status(Path(args.queue), state))
        if args.hours:
            print(hours_left(Path(args.queue)))
        return 0
    failures = run_queue(Path(args.queue), Path(args.state), args.commit, args.once)
    print(f"[queue] nothing left to take ({failures} failed)", file=sys.stderr)
    return 1 if failures else 0
