"""A training run's directory: who the run is, resuming it, and finishing it.

A run directory holds ``checkpoint.pt`` while the run trains, then ``result.json`` and
``policy.pt`` once it is finished (the checkpoint is removed then); ``metrics.csv`` and ``tb/``
(:mod:`pebl.trainlog`) and ``.lock`` (:func:`pebl.io.run_lock`, the one writer at a time) sit
beside them.

Every checkpoint, policy file and result records the run's identity: the algorithm, its
config, the training settings that change the numbers, the data set's content fingerprint
(:func:`fingerprint`) and the environment. A directory that holds another run (by identity) is
refused in one line, so a rerun of the same command resumes or returns the finished result and
nothing else ever does.

Identities written before the fingerprint covered every byte carry a 16-hex-digit hash of a
strided sample of rows instead. A finished run's ``result.json`` with one is accepted as it is
(its other fields still have to match; its data set is not checked). A checkpoint with one is
refused: resuming it would finish on data this version cannot check.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pebl.config import to_dict
from pebl.data import Sampler, Transitions
from pebl.errors import PeblError, one_line
from pebl.io import load_torch_dict, read_json, run_lock, save_torch, write_json
from pebl.validate import check_state, json_object

CHECKPOINT_FORMAT = "pebl-checkpoint-v1"

# Training settings that do not change the numbers: never in an identity, and ignored in
# identities written before they were moved out. The final evaluation's episode count is one: a
# finished run asked for more episodes re-evaluates its saved final policy instead of training.
# How often a checkpoint is written is another (resuming is exact: tests/test_train.py), so a
# run may resume under a denser schedule than it started with.
NOT_IN_IDENTITY = ("progress", "eval_episodes", "checkpoint_every")
# Training settings named in an identity only when set away from their defaults, so runs made
# before the settings existed still resume and match.
IN_IDENTITY_WHEN_SET = ("compile", "precision", "holdout_fraction")


def run_identity_config(cfg: Any) -> dict[str, Any]:
    """The part of a training config (a :class:`pebl.train.TrainConfig`) in a run's identity."""
    defaults = to_dict(type(cfg)())
    return {
        k: v
        for k, v in to_dict(cfg).items()
        if k not in NOT_IN_IDENTITY and not (k in IN_IDENTITY_WHEN_SET and v == defaults[k])
    }


def identity_differences(
    stored: object, current: dict[str, Any], config_defaults: dict[str, Any] | None = None
) -> list[str]:
    """The entries in which a stored run identity differs from this run's (empty: the same
    run), e.g. ``["dataset_fingerprint", "train_config.steps"]``; ``["identity"]`` when
    ``stored`` is no identity at all. Settings later moved out of the identity
    (``NOT_IN_IDENTITY``) are ignored in identities written before the move, and algorithm
    config fields added since (absent from the stored config) count as their defaults
    (``config_defaults``: the config class's defaults, ``to_dict``-ed)."""
    if not isinstance(stored, dict) or not isinstance(stored.get("train_config"), dict):
        return ["identity"]
    tc = {k: v for k, v in stored["train_config"].items() if k not in NOT_IN_IDENTITY}
    stored = {**stored, "train_config": tc}
    if config_defaults and isinstance(stored.get("config"), dict):
        added = {k: v for k, v in config_defaults.items() if k not in stored["config"]}
        stored["config"] = {**added, **stored["config"]}
    out = []
    for key in sorted(set(stored) | set(current)):
        a, b = stored.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{key}.{k}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            out.append(key)
    return out


def same_identity(
    stored: object, current: dict[str, Any], config_defaults: dict[str, Any] | None = None
) -> bool:
    """Whether a stored run identity is this run's (:func:`identity_differences` is empty)."""
    return not identity_differences(stored, current, config_defaults)


@dataclass(frozen=True)
class RunIdentity:
    """A run's identity (``fields``: what checkpoints, policy files and results record) and the
    algorithm config's defaults that stand in for config fields a stored identity predates."""

    fields: dict[str, Any]
    config_defaults: dict[str, Any]

    def differences(self, stored: object) -> list[str]:
        return identity_differences(stored, self.fields, self.config_defaults)


#: the arrays of a data set in the order :func:`fingerprint` hashes them
_FINGERPRINT_ARRAYS = (
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
)
_FINGERPRINT_PREFIX = "sha256:"
# what fingerprints looked like before they covered every byte (16 hex digits)
_SAMPLED_FINGERPRINT = re.compile(r"[0-9a-f]{16}")


def fingerprint(data: Transitions) -> str:
    """The content hash that identifies a data set in a run's identity: ``sha256:`` and the
    first 32 hex digits of a SHA-256 over, in a fixed order, each array's name, dtype, shape
    and raw bytes (the six transition arrays, then ``infos`` by name) and then the metadata
    as canonical JSON. So every byte counts: a data set changed anywhere is another data set.

    Speed (every :func:`pebl.train.train` call hashes its data once): 0.36-0.38 s for 4M
    maze2d-sized transitions (float32 observations [4], actions [2] and the three 2-wide infos
    of pebl's maze2d files: 280 MB) on this project's 2-core CPU with two trainings running
    beside it, about 0.75 GB/s.
    """
    h = hashlib.sha256()
    arrays = [(k, getattr(data, k)) for k in _FINGERPRINT_ARRAYS]
    arrays += [(f"infos/{k}", data.infos[k]) for k in sorted(data.infos)]
    for name, t in arrays:
        t = t.detach().cpu().contiguous()
        h.update(f"{name} {t.dtype} {tuple(t.shape)}\n".encode())
        h.update(t.numpy())  # bool, integer and float arrays all expose their buffer
    h.update(json.dumps(data.attrs, sort_keys=True, allow_nan=False).encode())
    return _FINGERPRINT_PREFIX + h.hexdigest()[:32]


def _sampled_fingerprint(identity: object) -> bool:
    """Whether a stored identity carries a fingerprint of the earlier sampled kind."""
    fp = identity.get("dataset_fingerprint") if isinstance(identity, dict) else None
    return isinstance(fp, str) and _SAMPLED_FINGERPRINT.fullmatch(fp) is not None


@dataclass
class Progress:
    """Where a run's training stands: ``step`` updates done, the evaluations so far
    (``history``), and the wall time: ``wall_before`` seconds in earlier processes (from the
    checkpoint) plus the time since ``started``."""

    step: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    wall_before: float = 0.0
    started: float = field(default_factory=time.time)

    def wall_time(self) -> float:
        return self.wall_before + (time.time() - self.started)


#: what a training checkpoint must hold besides its format (``policy_json`` came later)
_CHECKPOINT_KEYS = (
    "identity_json",
    "step",
    "algorithm",
    "sampler",
    "torch_rng",
    "history_json",
    "wall_time_s",
)


def checkpoint_step(run_dir: str | Path, name: str = "checkpoint.pt") -> int:
    """The ``step`` of the checkpoint ``name`` in ``run_dir`` (0 without one, or with one that
    cannot be read): how far a rerun would resume from, for a grid's time estimate and ``pebl
    queue --status`` (the expert collectors' checkpoints hold a ``step`` too). Reads the file
    memory-mapped, without checking the run's identity (the run itself does that)."""
    path = Path(run_dir) / name
    if not path.is_file():
        return 0
    try:
        step = torch.load(path, map_location="cpu", weights_only=True, mmap=True).get("step")
    except Exception:  # an estimate only: an unreadable checkpoint counts as no progress
        return 0
    return step if isinstance(step, int) and not isinstance(step, bool) and step > 0 else 0


def started_precision(run_dir: str | Path) -> str | None:
    """The precision (``float32``, ``bf16``) the run whose checkpoint is in ``run_dir`` trains
    in, by its identity; None without a readable checkpoint. Read memory-mapped, like
    :func:`checkpoint_step`; the run itself checks the rest of its identity."""
    path = Path(run_dir) / "checkpoint.pt"
    if not path.is_file():
        return None
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        train_config = json.loads(ck["identity_json"])["train_config"]
    except Exception:  # not readable here: the run itself says what is wrong with it
        return None
    precision = train_config.get("precision", "float32") if isinstance(train_config, dict) else None
    return precision if isinstance(precision, str) else None


class RunDir:
    """One run's directory (module docstring); its other methods run inside :meth:`locked`.

    ``saved_step`` is the step of the checkpoint on disk, once this process has read or
    written one (None before): what a rerun would resume from."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.checkpoint_path = self.path / "checkpoint.pt"
        self.result_path = self.path / "result.json"
        self.policy_path = self.path / "policy.pt"
        self.saved_step: int | None = None

    def locked(self) -> contextlib.AbstractContextManager[Path]:
        """The directory's exclusive lock for the block (:func:`pebl.io.run_lock`: created if
        missing, a second holder refused in one line, leftover temporary files cleared)."""
        return run_lock(self.path)

    # ----------------------------------------------------------------------- a finished run
    def finished_result(self, identity: RunIdentity) -> dict[str, Any] | None:
        """The stored result of this run if it is finished (None: not finished). A finished
        run of another identity is refused."""
        if not self.result_path.exists():
            return None
        stored = read_json(self.result_path, "result file")
        if not isinstance(stored, dict):
            raise PeblError(
                f"result file {self.result_path}: a JSON {type(stored).__name__}, not a pebl "
                "result; move it away to train again"
            )
        differences = identity.differences(stored.get("identity"))
        if _sampled_fingerprint(stored.get("identity")):
            # finished before fingerprints covered every byte: accepted as it is
            differences = [d for d in differences if d != "dataset_fingerprint"]
        if differences:
            raise self._other_run("a finished run", differences)
        return stored

    def write_result(self, result: dict[str, Any]) -> None:
        write_json(self.result_path, result)

    def finish(self, result: dict[str, Any]) -> None:
        """Write the result; the run is complete, so its checkpoint goes (policy.pt stays)."""
        self.write_result(result)
        if self.checkpoint_path.exists():
            self.checkpoint_path.unlink()

    # ----------------------------------------------------------------------- checkpoints
    def resume(self, identity: RunIdentity, algo: Any, sampler: Sampler, steps: int) -> Progress:
        """Where to train from: step 0 without a checkpoint; otherwise the checkpoint's step,
        history and wall time, with ``algo``, ``sampler`` and the global torch RNG restored to
        their state there (so the run goes on exactly as if it had never stopped)."""
        if not self.checkpoint_path.exists():
            return Progress()
        path = self.checkpoint_path
        ck = self._read_checkpoint(identity, steps)
        try:
            check_state(algo.state_dict(), ck["algorithm"], "algorithm")
            algo.load_state_dict(ck["algorithm"])
            sampler.load_state_dict(ck["sampler"])
            torch.set_rng_state(ck["torch_rng"])
        except PeblError as exc:
            raise PeblError(f"checkpoint {path}: does not match this run ({exc})") from None
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise PeblError(
                f"checkpoint {path}: does not match the algorithm ({one_line(exc, 200)})"
            ) from None
        self.saved_step = ck["step"]
        return Progress(ck["step"], ck["history"], float(ck["wall_time_s"]))

    def save_checkpoint(
        self,
        identity: RunIdentity,
        progress: Progress,
        algo: Any,
        sampler: Sampler,
        policy_json: str,
    ) -> None:
        """Write the checkpoint (atomically) of the run at ``progress``: everything
        :meth:`resume` restores, and the policy's spaces (``policy_json``), so
        ``pebl.load_policy`` reads a checkpoint even without an environment."""
        save_torch(
            self.checkpoint_path,
            {
                "format": CHECKPOINT_FORMAT,
                "identity_json": json.dumps(identity.fields),
                "policy_json": policy_json,
                "step": progress.step,
                "algorithm": algo.state_dict(),
                "sampler": sampler.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "history_json": json.dumps(progress.history),
                "wall_time_s": progress.wall_time(),
            },
        )
        self.saved_step = progress.step

    def _read_checkpoint(self, identity: RunIdentity, steps: int) -> dict[str, Any]:
        """This run's checkpoint, its fields checked (format, identity, a step in
        0..``steps``, a JSON list of history, a finite wall time >= 0, a torch RNG state) and
        its history parsed (``history``); the algorithm and sampler states are checked where
        they are loaded."""
        path = self.checkpoint_path
        ck = load_torch_dict(path, "checkpoint")
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise PeblError(f"checkpoint {path}: not a pebl training checkpoint")
        missing = [k for k in _CHECKPOINT_KEYS if k not in ck]
        if missing:
            raise PeblError(f"checkpoint {path}: lacks {', '.join(missing)}")
        stored = json_object(ck["identity_json"], f"checkpoint {path}: identity_json")
        if _sampled_fingerprint(stored):
            raise PeblError(
                f"checkpoint {path}: written before data fingerprints covered every byte, so "
                "this version cannot check its data set; move it away to train from step 0"
            )
        differences = identity.differences(stored)
        if differences:
            raise self._other_run("a run", differences)
        step, wall, rng = ck["step"], ck["wall_time_s"], ck["torch_rng"]
        if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step <= steps:
            raise PeblError(f"checkpoint {path}: step {step!r} is not in 0..{steps}")
        if isinstance(wall, bool) or not isinstance(wall, int | float) or not 0 <= wall < math.inf:
            raise PeblError(f"checkpoint {path}: wall_time_s {wall!r} is not a time")
        if not isinstance(rng, torch.Tensor) or rng.dtype != torch.uint8 or rng.dim() != 1:
            raise PeblError(f"checkpoint {path}: torch_rng is not a random generator state")
        try:
            history = json.loads(ck["history_json"])
        except (TypeError, json.JSONDecodeError):
            history = None
        if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
            raise PeblError(f"checkpoint {path}: history_json is not a JSON list of objects")
        return {**ck, "history": history}

    def _other_run(self, what: str, differences: list[str]) -> PeblError:
        if differences == ["dataset_fingerprint"]:
            return PeblError(
                f"{self.path} holds {what} on another data set (its fingerprint "
                "differs: the data changed); use a new --run-dir"
            )
        shown = ", ".join(differences[:4]) + (", ..." if len(differences) > 4 else "")
        return PeblError(
            f"{self.path} holds {what} with other settings ({shown} differ); use a new --run-dir"
        )
