"""pebl data files: HDF5 with D4RL key names.

Layout (all at the file root): ``observations``, ``actions``, ``rewards``, ``terminals``,
``timeouts``, ``next_observations``, ``infos/<name>`` for extra per-transition arrays, optional
``masks`` (bool ``[N, H]`` bootstrap masks), and the root attribute ``pebl_metadata`` holding
:attr:`Transitions.attrs` as a JSON string. Other root keys are ignored on load.

Loading reads plain HDF5 datasets only (no pickle, nothing is executed) and validates
everything; each problem raises :class:`PeblError` with one line naming the file and the key.
Sizes come from the headers first: a file declaring more data than memory can hold, or no
transition at all, is refused before its arrays are read.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal, overload

import h5py
import numpy as np
import torch
from torch import Tensor

from pebl.data.transitions import REQUIRED_KEYS, Transitions, _convert_flags, require_rows
from pebl.errors import PeblError, one_line
from pebl.io import atomic_path

METADATA_ATTR = "pebl_metadata"
FORMAT_ATTR = "pebl_format"
FORMAT_VERSION = 1


def _numpy(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def save_hdf5(
    transitions: Transitions,
    path: str | os.PathLike,
    compression: Literal["gzip"] | None = "gzip",
    masks: Tensor | None = None,
) -> None:
    """Write ``transitions`` (and optional bootstrap ``masks``) to ``path`` atomically.

    The file appears only once it is complete; a failure leaves any previous file untouched.
    """
    if compression not in ("gzip", None):
        raise PeblError(f"save {path}: compression must be 'gzip' or None (got {compression!r})")
    transitions.validate()
    n = len(transitions)
    if masks is not None and (masks.dim() != 2 or masks.shape[0] != n or masks.dtype != torch.bool):
        raise PeblError(f"masks: {masks.dtype} {tuple(masks.shape)}; expected bool [{n}, H]")

    arrays: dict[str, np.ndarray] = {k: _numpy(getattr(transitions, k)) for k in REQUIRED_KEYS}
    arrays.update({f"infos/{k}": _numpy(v) for k, v in transitions.infos.items()})
    if masks is not None:
        arrays["masks"] = _numpy(masks)
    metadata = json.dumps(transitions.attrs, allow_nan=False)

    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs[FORMAT_ATTR] = FORMAT_VERSION
        f.attrs[METADATA_ATTR] = metadata
        for key, arr in arrays.items():
            # HDF5 cannot chunk (hence compress) an empty dataset.
            comp = compression if arr.size else None
            f.create_dataset(key, data=arr, compression=comp)


# ---------------------------------------------------------------------------------------------


def _dataset(f: h5py.File, key: str, hint: str = "") -> h5py.Dataset:
    if key not in f:
        raise PeblError(f"missing required key {key!r}{hint}")
    obj = f[key]
    if not isinstance(obj, h5py.Dataset):
        raise PeblError(f"{key}: is a {type(obj).__name__}, expected a dataset")
    return obj


def _read(key: str, dset: h5py.Dataset, n: int) -> np.ndarray:
    """Check dtype and length from the header first, so bad data is never read in full."""
    if dset.dtype.kind not in "biuf":
        raise PeblError(f"{key}: non-numeric data (dtype {dset.dtype}); expected a numeric array")
    if dset.ndim == 0:
        raise PeblError(f"{key}: a scalar; expected an array with one row per transition")
    if dset.shape[0] != n:
        raise PeblError(f"{key} has {dset.shape[0]} rows but observations has {n}")
    return dset[()]


def _metadata(f: h5py.File) -> dict[str, Any]:
    if METADATA_ATTR not in f.attrs:
        return {}
    raw = f.attrs[METADATA_ATTR]
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise PeblError(f"attribute {METADATA_ATTR!r} is not UTF-8 text") from None
    if not isinstance(raw, str):
        raise PeblError(f"attribute {METADATA_ATTR!r} is not a JSON string")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise PeblError(f"attribute {METADATA_ATTR!r} is malformed JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise PeblError(f"attribute {METADATA_ATTR!r} must be a JSON object")
    return meta


def _load(f: h5py.File) -> tuple[Transitions, Tensor | None]:
    # A file written by another tool in D4RL's layout has no pebl_format and is read as such; a
    # pebl file of a format this pebl does not know is refused rather than misread.
    version = f.attrs.get(FORMAT_ATTR)
    if version is not None and (
        not isinstance(version, int | np.integer) or int(version) != FORMAT_VERSION
    ):
        raise PeblError(f"{FORMAT_ATTR} {version!r}: this pebl reads format {FORMAT_VERSION}")
    obs = _dataset(f, "observations")
    if obs.ndim == 0:
        raise PeblError("observations: a scalar; expected [N, *obs_shape]")
    n = obs.shape[0]
    hints = {
        "next_observations": " (pebl data files store it; a raw D4RL file without it needs the "
        "D4RL loader: pass the file as d4rl:<path>)"
    }
    # Open every required key first, so a missing key is reported before any data is read.
    dsets = {k: _dataset(f, k, hints.get(k, "")) for k in REQUIRED_KEYS}
    info_dsets: dict[str, h5py.Dataset] = {}
    if "infos" in f:
        group = f["infos"]
        if not isinstance(group, h5py.Group):
            raise PeblError("infos: expected a group of datasets")

        def visit(name: str, obj: Any) -> None:  # returning anything else stops visititems
            if isinstance(obj, h5py.Dataset):
                info_dsets[name] = obj

        group.visititems(visit)
    mask_dset = _dataset(f, "masks") if "masks" in f else None
    check_header_size([*dsets.values(), *info_dsets.values(), mask_dset])
    arrays = {k: _read(k, d, n) for k, d in dsets.items()}
    infos = {name: _read(f"infos/{name}", d, n) for name, d in info_dsets.items()}

    masks = None
    if mask_dset is not None:
        m = _read("masks", mask_dset, n)
        if m.ndim != 2:
            raise PeblError(f"masks: shape {m.shape}; expected [N, heads]")
        masks = _convert_flags("masks", m, ndim=None)

    data = Transitions.from_numpy(**arrays, infos=infos, attrs=_metadata(f))
    return require_rows(data), masks


def check_header_size(dsets: list[h5py.Dataset | None]) -> None:
    """Refuse, from the headers alone, datasets whose contents exceed the memory available:
    reading them would fail, or take the machine's memory, only after a long read."""
    from pebl.memory import check_fits

    nbytes = sum(int(d.size) * d.dtype.itemsize for d in dsets if d is not None)
    check_fits(nbytes, "reading its arrays")


@overload
def load_hdf5(path: str | os.PathLike, with_masks: Literal[False] = False) -> Transitions: ...
@overload
def load_hdf5(
    path: str | os.PathLike, with_masks: Literal[True]
) -> tuple[Transitions, Tensor | None]: ...


def load_hdf5(
    path: str | os.PathLike, with_masks: bool = False
) -> Transitions | tuple[Transitions, Tensor | None]:
    """Load and validate a pebl data file.

    Returns the :class:`Transitions`, or with ``with_masks=True`` the pair
    ``(transitions, masks)`` where ``masks`` is the stored bool ``[N, H]`` tensor or None.
    Every problem raises :class:`PeblError` with one line naming the file.
    """
    data, masks = read_hdf5(path, _load)
    return (data, masks) if with_masks else data


def read_hdf5(path: str | os.PathLike, reader: Any) -> Any:
    """Open ``path`` read-only and return ``reader(h5py.File)``; every failure (missing file,
    not HDF5, truncated, a reader's PeblError) becomes one PeblError line naming the file."""
    path = Path(path)
    if not path.exists():
        raise PeblError(f"data set {path}: no such file")
    if not path.is_file():
        raise PeblError(f"data set {path}: not a file")
    try:
        with h5py.File(path, "r") as f:
            return reader(f)
    except PeblError as exc:
        raise PeblError(f"data set {path}: {one_line(str(exc))}") from None
    except OSError as exc:
        # h5py raises OSError for files that are not HDF5, truncated, or corrupt.
        raise PeblError(
            f"data set {path}: not a readable HDF5 file (truncated or corrupt?): "
            f"{one_line(str(exc), 200)}"
        ) from None
    except (KeyError, ValueError, RuntimeError, TypeError) as exc:
        # Damaged internals surface as assorted h5py errors; the user needs the file name.
        raise PeblError(
            f"data set {path}: cannot be read ({type(exc).__name__}: {one_line(str(exc), 200)})"
        ) from None


# ---------------------------------------------------------------------------------------------


def _stats(x: Tensor) -> dict[str, float]:
    x = x.double()
    return {
        "mean": float(x.mean()),
        "std": float(x.std(unbiased=False)),
        "min": float(x.min()),
        "max": float(x.max()),
    }


def describe(
    path: str | os.PathLike, loaded: tuple[Transitions, Tensor | None] | None = None
) -> dict[str, Any]:
    """A JSON-able summary of a data file (for ``pebl inspect``); ``loaded``: the file's
    ``load_hdf5(path, with_masks=True)`` when the caller has read it already.

    Episodes end at a terminal or a timeout; ``episodes`` counts complete ones and
    ``trailing_steps`` the steps after the last end (an unfinished episode).
    """
    data, masks = loaded if loaded is not None else load_hdf5(path, with_masks=True)
    n = len(data)
    out: dict[str, Any] = {
        "path": str(path),
        "file_size_bytes": os.path.getsize(path),
        "n": n,
        "obs_shape": list(data.obs_shape),
        "obs_dtype": str(data.observations.dtype).removeprefix("torch."),
    }
    a = data.actions
    if data.is_discrete:
        # unique, not bincount: a stray huge action index must not allocate a huge array.
        values, counts = torch.unique(a, return_counts=True)
        out["action"] = {
            "kind": "discrete",
            "distinct": int(values.numel()),
            "min": int(values[0]) if n else None,
            "max": int(values[-1]) if n else None,
            "counts": dict(zip(values.tolist(), counts.tolist(), strict=True)),
        }
    else:
        out["action"] = {
            "kind": "continuous",
            "dim": a.shape[1],
            "min": a.min(0).values.tolist() if n else None,
            "max": a.max(0).values.tolist() if n else None,
        }
    out["reward"] = (
        {**_stats(data.rewards), "sum": float(data.rewards.double().sum())} if n else None
    )
    out["terminals"] = int(data.terminals.sum())
    out["timeouts"] = int(data.timeouts.sum())

    ends = data.terminals | data.timeouts
    n_ends = int(ends.sum())
    out["episodes"] = n_ends
    last_end = int(torch.nonzero(ends)[-1, 0]) if n_ends else -1
    out["trailing_steps"] = n - 1 - last_end
    if n_ends:
        # Episode id of each step = number of ends strictly before it.
        ep = torch.cumsum(ends.long(), 0) - ends.long()
        done = ep < n_ends
        returns = torch.zeros(n_ends, dtype=torch.float64).index_add_(
            0, ep[done], data.rewards[done].double()
        )
        lengths = torch.bincount(ep[done], minlength=n_ends)
        out["episode_return"] = _stats(returns)
        out["episode_length"] = _stats(lengths)
    else:
        out["episode_return"] = out["episode_length"] = None
    out["infos"] = {
        k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype).removeprefix("torch.")}
        for k, v in data.infos.items()
    }
    out["masks"] = (
        None
        if masks is None
        else {"heads": masks.shape[1], "rate": float(masks.float().mean()) if n else None}
    )
    out["metadata"] = data.attrs
    return out
