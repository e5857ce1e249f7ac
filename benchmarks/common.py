"""Shared benchmark helpers: the machine's measured matmul rate and FLOP counting."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence

import torch
from torch.utils.flop_counter import FlopCounterMode

from pebl.speed import keep_freed_memory

# Benchmarks measure what training does: pebl.train keeps freed memory in the heap
# (pebl.speed.keep_freed_memory). PEBL_DEFAULT_MALLOC=1 measures glibc's default instead.
ALLOCATOR_TUNED = os.environ.get("PEBL_DEFAULT_MALLOC") != "1" and keep_freed_memory()


def add_pause_argument(parser: argparse.ArgumentParser, during: str) -> None:
    """``--pause PID,...``: the processes :func:`paused` stops ``during`` the named part."""
    parser.add_argument(
        "--pause",
        type=lambda text: [int(pid) for pid in text.split(",") if pid],
        default=[],
        metavar="PID,...",
        help=f"processes (training jobs) to stop with SIGSTOP {during}",
    )


@contextlib.contextmanager
def paused(pids: Sequence[int]) -> Iterator[None]:
    """Other processes (this machine's training jobs) stopped with SIGSTOP for the block and
    continued after it, also when the block fails: the timed part of a benchmark runs alone,
    while its building and compiling run beside them."""
    stopped = []
    try:
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGSTOP)
                stopped.append(pid)
        yield
    finally:
        for pid in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)


def matmul_rate(
    dtype: torch.dtype = torch.float32, n: int = 1024, seconds: float = 1.0, device: str = "cpu"
) -> float:
    """Measured dense matmul rate in GFLOP/s (n x n by n x n, best of repeated timings)."""
    a = torch.randn(n, n, dtype=dtype, device=device)
    b = torch.randn(n, n, dtype=dtype, device=device)

    def four() -> None:
        for _ in range(4):
            a @ b

    return 2 * n**3 / (min_time(four, seconds, warmup=1, device=device) / 4) / 1e9


def min_time(
    fn: Callable[[], object], seconds: float, warmup: int = 2, device: str = "cpu"
) -> float:
    """Fastest of repeated calls of ``fn`` (at least 3) over ``seconds``: for rates and floors,
    which want the best case."""
    for _ in range(warmup):
        fn()
    best, end, n = float("inf"), time.perf_counter() + seconds, 0
    while time.perf_counter() < end or n < 3:
        t = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best, n = min(best, time.perf_counter() - t), n + 1
    return best


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of matmuls and convolutions (forward and backward) in one call of ``fn``."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def time_per_call(
    fn: Callable[[], object], warmup: int = 5, seconds: float = 5.0, device: str = "cpu"
) -> float:
    """Median seconds per call of ``fn`` over ``seconds`` of repeated calls."""
    for _ in range(warmup):
        fn()
    times, end = [], time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < 5:
        t = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]
