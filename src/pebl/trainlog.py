"""A training run's logs: ``metrics.csv`` and, optionally, TensorBoard (``tb/``); used by
``pebl train`` and the online SAC collector (``pebl train-expert --env mujoco:...``).

Both are resumed with the run: rows and events after the checkpoint's step are dropped, so a
run killed and resumed logs what an uninterrupted run logs. A ``metrics.csv`` that is not a
run's (no integer ``step`` column) is refused in one line.
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path
from typing import Any

from pebl.errors import PeblError
from pebl.io import atomic_path, writing


class CsvLog:
    """Append-only CSV whose rows after a given step are dropped on resume."""

    def __init__(self, path: Path, resume_step: int) -> None:
        self.path = path
        self.fields: list[str] | None = None
        if path.exists():
            try:
                with path.open() as f:
                    reader = csv.DictReader(f)
                    rows = list(reader)
                    fields = reader.fieldnames or []
                if fields and "step" not in fields or any(None in r for r in rows):
                    raise ValueError  # no step column, or a row longer than the header
                # A row cut short by a kill has missing fields: drop it with the rows after
                # resume.
                kept = [
                    r
                    for r in rows
                    if None not in r.values() and r["step"] and int(r["step"]) <= resume_step
                ]
            except (KeyError, TypeError, ValueError, UnicodeDecodeError, csv.Error):
                raise PeblError(f"{path}: not the run's metrics (a 'step' column)") from None
            self.fields = list(rows[0].keys()) if rows else None
            with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
                if self.fields:
                    w = csv.DictWriter(f, fieldnames=self.fields)
                    w.writeheader()
                    w.writerows(kept)

    def write(self, row: dict[str, Any]) -> None:
        new = self.fields is None
        if self.fields is None:
            self.fields = list(row.keys())
        with writing(self.path), self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


class TrainingLog:
    """A run's ``metrics.csv`` (training metrics, one row per logging window) and, with
    ``tensorboard``, its ``tb/`` events: ``train/<metric>``, ``eval/return_mean`` and
    ``offline/<metric>``. Opened at ``resume_step`` (0: a new run)."""

    def __init__(self, run_dir: Path, resume_step: int, tensorboard: bool) -> None:
        self.csv = CsvLog(run_dir / "metrics.csv", resume_step)
        self.writer: Any = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            purge = resume_step + 1 if resume_step else None
            # event files are named by the second; the suffix keeps a resume that starts
            # within the same second as the killed run from overwriting that run's file
            self.writer = SummaryWriter(
                str(run_dir / "tb"),
                purge_step=purge,
                filename_suffix=f".{os.getpid()}.{time.time_ns()}",
            )

    def train(self, step: int, row: dict[str, float]) -> None:
        """One window's mean training metrics."""
        self.csv.write({"step": step, **row})
        if self.writer is not None:
            for key, value in row.items():
                self.writer.add_scalar(f"train/{key}", value, step)

    def returns(self, step: int, return_mean: float) -> None:
        """An evaluation's mean return (TensorBoard only; evaluations go to the result)."""
        if self.writer is not None:
            self.writer.add_scalar("eval/return_mean", return_mean, step)

    def offline(self, step: int, metrics: dict[str, Any]) -> None:
        """The offline metrics of a run without an environment (its float ones)."""
        if self.writer is not None:
            for key, value in metrics.items():
                if isinstance(value, float):
                    self.writer.add_scalar(f"offline/{key}", value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
