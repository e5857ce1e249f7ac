"""Atomic file writes, safe checkpoint loading, and the lock that gives a run directory one
writer.

Every write failure (a full disk, a read-only directory, a path through a file) becomes one
:class:`PeblError` line naming the file (:func:`writing`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import torch

from pebl.errors import PeblError, one_line

#: the lock file of a run directory (:func:`run_lock`)
LOCK_NAME = ".lock"
# What atomic_path's mkstemp names look like: "." + the file's name + "." + 8 characters of
# [a-z0-9_] + ".tmp". Only these are removed as leftovers of interrupted writes.
_TEMPORARY = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")


@contextlib.contextmanager
def writing(path: str | os.PathLike) -> Iterator[None]:
    """Turn an ``OSError`` raised in the block (while writing ``path``) into one PeblError
    line: ``cannot write PATH: No space left on device``."""
    try:
        yield
    except OSError as exc:
        reason = exc.strerror or one_line(exc, 200) or type(exc).__name__
        raise PeblError(f"cannot write {exc.filename or path}: {reason}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    A crash or an exception leaves ``path`` untouched (the old file, or nothing); an exception
    also removes the temporary file, and a kill leaves it behind (``.NAME.XXXXXXXX.tmp``:
    :func:`remove_stale_temporaries` clears those). OSErrors become PeblErrors (:func:`writing`).
    """
    path = Path(path)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            yield tmp_path
            if path.is_dir():  # os.replace would raise IsADirectoryError after the work
                raise PeblError(f"cannot write {path}: is a directory")
            # mkstemp creates 0600 files; give the result the permissions a plain open() would.
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp_path, 0o666 & ~umask)
            os.replace(tmp_path, path)
        finally:
            if tmp_path.exists():
                tmp_path.unlink()


def remove_stale_temporaries(directory: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that interrupted :func:`atomic_path` writes left in
    ``directory`` (not below it); returns them. Call it only while no other process writes
    there (under :func:`run_lock`)."""
    removed = []
    for p in Path(directory).iterdir():
        if _TEMPORARY.match(p.name) and p.is_file():
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            removed.append(p)
    return removed


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of ``run_dir`` for the block, creating the directory, and clear
    the temporary files that interrupted writes left there.

    The lock is ``fcntl.flock`` on ``run_dir/.lock``: a second holder is refused in one line
    while the first lives, and the kernel releases it when its process ends in any way (a
    SIGKILL included), so a lock file left behind never blocks a resume. Opening the lock file
    for writing is also the first write into the directory: a read-only or full one fails
    here, before any work.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise PeblError(f"run directory {run_dir}: is not a directory")
    lock_path = run_dir / LOCK_NAME
    with writing(lock_path):
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            by = f" (pid {holder})" if holder.isdigit() else ""
            raise PeblError(
                f"run directory {run_dir} is in use by another pebl process{by}; "
                "wait for it to finish or use another --run-dir"
            ) from None
        with writing(lock_path):
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)  # who holds it, for the message above
            remove_stale_temporaries(run_dir)
        yield run_dir
    finally:
        os.close(fd)  # releases the lock


def read_json(path: str | os.PathLike, what: str) -> Any:
    """The JSON content of ``path``; a missing, unreadable or malformed file is one PeblError
    line naming ``what``."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else one_line(exc, 120)
        raise PeblError(f"{what} {path}: not readable JSON ({reason})") from None


def write_json(path: str | os.PathLike, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_lines(path: str | os.PathLike, lines: Iterable[str]) -> None:
    """A text file (a Markdown table, a summary) of ``lines``, each ended by a newline,
    written atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text("".join(f"{line}\n" for line in lines))


def save_torch(path: str | os.PathLike, obj: Any) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_torch(path: str | os.PathLike, what: str = "checkpoint") -> Any:
    """Load a file written by :func:`save_torch` without executing code (``weights_only=True``)."""
    path = Path(path)
    if not path.is_file():
        raise PeblError(f"{what} {path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or unsafe files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PeblError(f"{what} {path}: cannot be loaded safely ({first[:200]})") from None


def load_torch_dict(path: str | os.PathLike, what: str = "checkpoint") -> dict[str, Any]:
    """:func:`load_torch` of a file that must hold a dict (every pebl checkpoint and policy)."""
    blob = load_torch(path, what)
    if not isinstance(blob, dict):
        raise PeblError(f"{what} {path}: holds a {type(blob).__name__}, not a pebl {what}")
    return blob
