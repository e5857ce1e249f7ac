"""Execution options for the heavy part of an update: ``torch.compile`` and bfloat16 autocast.

Both change floating-point rounding, so both are options (off by default: the default update is
the exact float32 algorithm of docs/method.md). ``benchmarks/validate_speed.py`` measures how far
each option moves one update's numbers from the float32 eager reference, and
``results/speed`` records short training runs with each option.

* ``compile``: the algorithm's forward maths (networks, prior additions, activations, the
  ensemble statistics) goes through ``torch.compile``; autograd builds the backward from it,
  so it is compiled too. The optimizer steps stay eager. The first update pays the compilation
  (tens of seconds on CPU); later updates reuse it.
* ``precision="bf16"``: matmuls and activations run under ``torch.autocast`` in bfloat16 (fast
  on CPUs with AMX and on GPUs); the returned values are cast back to float32 before any
  target, loss or statistic that the optimizer sees, and the weights, gradients and optimizer
  state stay float32. On a CPU without native bfloat16 (no ``avx512_bf16`` / ``amx_bf16``)
  torch emulates it and bf16 is far *slower* (an AVX2-only AMD EPYC: 0.3 vs 16 GFLOP/s per
  512x512 matmul, PEBL DDQN 0.29 vs 8.3 updates/s). ``--precision auto``
  (:func:`resolve_precision`) picks bf16 only where the device has it natively; the run
  records the precision it used.

Process-wide settings. Three reach beyond pebl's own objects; none changes a number:

* :func:`keep_freed_memory` (glibc's malloc keeps freed blocks for reuse) is on the default
  path: ``pebl.train`` calls it for every run, because without it every eager float32 update
  of the larger networks faults its memory in again page by page (PEBL SAC: ~20 % of the
  update, ``results/speed/README.md``). It is a library-wide choice with a way out:
  ``PEBL_KEEP_FREED_MEMORY=0`` in the environment leaves glibc's defaults (for a process whose
  memory must shrink back after training, or whose own allocator settings pebl should not
  touch).
* With ``compile`` only: dynamo's recompile limit is raised to at least 256 (never lowered;
  :func:`accelerate`), and ``pebl.train`` clears every compiled function of the process
  (``torch.compiler.reset``) at the start of a compiled run. Both stay off the default path.
  The limit is not scoped to pebl's own calls: setting and restoring it around each call costs
  ~10 us (``torch._dynamo.config.patch``: ~40 us) per call on this project's CPU, too much for
  an option that exists for speed.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from pebl.errors import PeblError

PRECISIONS = ("float32", "bf16")
#: what ``--precision`` accepts: a precision, or ``auto`` (:func:`resolve_precision`)
PRECISION_CHOICES = (*PRECISIONS, "auto")


def native_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` computes bfloat16 natively: a CUDA GPU that supports it, or a CPU
    whose flags (Linux ``/proc/cpuinfo``) include ``avx512_bf16`` or ``amx_bf16``."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        pass
    return False


def resolve_precision(precision: str, device: str | torch.device = "cpu") -> str:
    """``auto`` -> ``bf16`` where :func:`native_bf16`, else ``float32``; others unchanged."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "float32"
    if precision not in PRECISIONS:
        raise PeblError(f"unknown precision {precision!r}; valid: {', '.join(PRECISION_CHOICES)}")
    return precision


@dataclass(frozen=True)
class SpeedOptions:
    compile: bool = False
    precision: str = "float32"

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise PeblError(f"unknown precision {self.precision!r}; valid: {', '.join(PRECISIONS)}")


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20  # bytes; see keep_freed_memory
_allocator_tuned = False
#: environment variable: ``0`` leaves glibc's allocator settings alone (``1`` or unset: tune)
KEEP_FREED_MEMORY_ENV = "PEBL_KEEP_FREED_MEMORY"


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed blocks below 32 MB for reuse instead of handing them back.

    An update allocates and frees tens of 4-8 MB tensors (activations, gradients). By default
    glibc serves such blocks with mmap and returns them with munmap, so every update faults
    its memory in again page by page: 8 500-15 400 minor page faults per eager
    float32 PEBL SAC update on the project's machine, and a ~20 % slower maze2d update
    (``results/speed/allocator/``). Raising the mmap and trim thresholds keeps the pages. It
    changes no number, only where memory comes from; the process's resident memory stays at
    its peak. Process-wide and idempotent; returns whether the setting is in effect: False
    where glibc is absent, or where ``PEBL_KEEP_FREED_MEMORY=0`` turns it off (module
    docstring). Any other value of the variable than ``0`` or ``1`` is an error."""
    global _allocator_tuned
    if _allocator_tuned:
        return True
    wanted = os.environ.get(KEEP_FREED_MEMORY_ENV, "1").strip()
    if wanted not in ("0", "1"):
        raise PeblError(f"{KEEP_FREED_MEMORY_ENV}={wanted!r}: expected 0 (off) or 1 (on)")
    if wanted == "0":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        # MMAP_THRESHOLD = 32 MB: glibc's own ceiling for its dynamic threshold. Higher (256 MB
        # was tried), the heap serves 100 MB+ blocks too, and a loop of them (PEBL SAC's prior
        # table over 1M transitions: 125 MB activations a chunk) grew the process past 20 GB
        # by fragmentation (tests/test_speed.py keeps it from coming back).
        ok = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30) == 1 and ok
    except (OSError, AttributeError):
        return False
    _allocator_tuned = ok
    return ok


def chunked_table(compute: Callable[[slice], Tensor], rows: int, chunk: int) -> Tensor:
    """A per-transition table ``[K, rows, ...]`` from ``compute(rows slice) -> [K, n, ...]``,
    chunk by chunk, each chunk written into a table allocated at the first one.

    Not a list of chunks concatenated at the end: with freed memory kept for reuse
    (:func:`keep_freed_memory`), each kept chunk is carved from a hole a freed activation left,
    which then no longer fits the next chunk's activation, so the heap grows by about an
    activation a chunk. PEBL SAC's prior table over 1M transitions (16 MB activations a
    512-row chunk) grew a process to 23 GB that way (100 000 rows: 3.4 GB peak concatenated,
    0.41 GB written in place).
    The values are those of the chunks, bit for bit."""
    table: Tensor | None = None
    for start in range(0, rows, chunk):
        part = slice(start, min(start + chunk, rows))
        values = compute(part)
        if table is None:
            table = values.new_empty(values.shape[0], rows, *values.shape[2:])
        table[:, part] = values
    if table is None:
        raise ValueError("chunked_table: no rows")
    return table


def in_float32(forward: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``forward(x)`` in float32 even under bf16 autocast: for output layers, whose values,
    logits and log-stds feed targets, losses and log-probabilities. Q-values are a head plus
    beta times its prior, and bf16's 8-bit mantissa would round them by ~0.4 %, about the size
    of the TD errors and of the heads' spread."""
    if torch.is_autocast_enabled(x.device.type):
        with torch.autocast(x.device.type, enabled=False):
            return forward(x.float())
    return forward(x)


def _to_float32(out: Any) -> Any:
    if isinstance(out, Tensor):
        return out.float() if out.is_floating_point() else out
    if isinstance(out, tuple):
        return tuple(_to_float32(o) for o in out)
    if isinstance(out, dict):
        return {k: _to_float32(v) for k, v in out.items()}
    return out


def accelerate(fn: Callable[..., Any], options: SpeedOptions, device: torch.device) -> Callable:
    """``fn`` under ``options``: compiled, run inside autocast (outputs back in float32).

    ``fn`` itself is compiled (not a wrapper around it): dynamo caches compiled code per code
    object, so each of an algorithm's functions keeps its own cache (a shared wrapper's cache
    holds 8 entries, and the ninth function would silently run eager). The autocast state
    around the call is part of what dynamo traces and guards on. With ``compile``, dynamo's
    recompile limit is raised process-wide to at least 256 (module docstring)."""
    if options.precision == "float32" and not options.compile:
        return fn
    bf16 = options.precision == "bf16"
    if options.compile:
        # Each algorithm object adds its own compiled entry for a shared function (guards on
        # self); past dynamo's default of 8 the next one would silently run eager (seen with
        # 10 compiled algorithms in one benchmark process). pebl.train also resets the
        # compiler at the start of each compiled run, freeing earlier runs' entries.
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 256)
    inner = torch.compile(fn, dynamic=False) if options.compile else fn

    def run(*args: Any) -> Any:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = inner(*args)
        return _to_float32(out)

    return run


# --------------------------------------------------------------------------- validation helpers
def last_gradients(algo: Any) -> list[Tensor]:
    """The gradients an algorithm's last update stepped on (each optimizer's, after clipping),
    in module order: what the agreement checks compare between a reference and an option."""
    return [
        p.grad.detach().clone()
        for m in algo.modules()
        for p in m.parameters()
        if p.grad is not None
    ]


def relative_difference(a: list[Tensor], b: list[Tensor]) -> float:
    """``||a - b|| / ||b||`` over all tensors together (``b`` is the reference)."""
    num = sum(float((x - y).double().pow(2).sum()) for x, y in zip(a, b, strict=True))
    den = sum(float(y.double().pow(2).sum()) for y in b)
    return (num / den) ** 0.5
