"""Plumbing shared by the experiment grids."""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
from collections.abc import Callable, Iterator
from pathlib import Path

from pebl.errors import PeblError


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


def schedule(every: int, log_every: int, steps: int) -> int:
    """``every`` capped at ``steps`` and rounded down to a multiple of ``log_every``."""
    return max(log_every, min(every, steps) // log_every * log_every)


def reuse_result(path: Path, steps: int, episodes: int) -> bool:
    """True if ``path`` holds a finished run at this scale. A run with another final-evaluation
    episode count is not reused (training returns it re-evaluated, see ``pebl.train``); a run
    with another step count is an error (it would silently mix into the aggregate)."""
    if not path.exists():
        return False
    stored = json.loads(path.read_text())
    if stored.get("gradient_steps") != steps:
        raise PeblError(
            f"{path} holds a run at another scale ({stored.get('gradient_steps')} steps, "
            f"{stored.get('episodes')} episodes; profile {stored.get('profile')}); use another "
            "--results directory"
        )
    return stored.get("episodes") == episodes


def keep_metrics(metrics_csv: Path, results: Path, name: str) -> None:
    """Commit-sized copy of a run's training metrics (~4 kB a MinAtar small run) beside its
    result file, so the value curves can be redrawn from ``results/`` alone."""
    from pebl.io import atomic_path

    if metrics_csv.exists():
        (results / "metrics").mkdir(parents=True, exist_ok=True)
        with atomic_path(results / "metrics" / f"{name}.csv") as tmp:
            tmp.write_bytes(metrics_csv.read_bytes())


def speed_label(result: dict) -> str:
    """How a run's updates were computed: ``float32`` (the reference), ``compile``, ``bf16``..."""
    tc = result.get("train_config") or {}
    parts = (["compile"] if tc.get("compile") else []) + (
        ["bf16"] if tc.get("precision", "float32") != "float32" else [])
    return "+".join(parts) or "float32"


def _list_of(kind: Callable[[str], object], what: str) -> Callable[[str], tuple]:
    def parse(text: str) -> tuple:
        try:
            return tuple(kind(v.strip()) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"not a comma-separated list of {what}: {text!r}") from None

    return parse


#: argparse ``type=`` parsers for comma-separated options (``--epsilons 0,0.2``, ``--seeds 0,1``)
float_list = _list_of(float, "numbers")
int_list = _list_of(int, "integers")
name_list = _list_of(str, "names")
