"""What this machine can allocate now, and the refusal of work that needs more: the size check
every reader of large data (HDF5 files, generated data sets, training, policies) makes before
it allocates (one :class:`pebl.errors.PeblError` line, before any work)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from pebl.errors import PeblError


def available_bytes(device: str | torch.device = "cpu") -> int:
    """Memory an allocation can get now: on a CUDA device its free memory; else the kernel's
    ``MemAvailable`` plus free swap (``/proc/meminfo``), or all physical memory where that
    file does not exist."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[0])
    try:
        fields = {}
        for line in Path("/proc/meminfo").read_text().splitlines():
            key, _, rest = line.partition(":")
            fields[key] = int(rest.split()[0]) * 1024
        return fields["MemAvailable"] + fields.get("SwapFree", 0)
    except (OSError, KeyError, ValueError, IndexError):
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def gib(n: float) -> str:
    """``n`` bytes as ``1.5 GiB``."""
    return f"{n / 2**30:.3g} GiB"


def check_fits(nbytes: float, what: str, device: str | torch.device = "cpu") -> None:
    """Refuse, before allocating, work that needs more than :func:`available_bytes`."""
    have = available_bytes(device)
    if nbytes > have:
        raise PeblError(
            f"{what} needs at least {gib(nbytes)} of memory; {torch.device(device)} "
            f"has {gib(have)} available"
        )
