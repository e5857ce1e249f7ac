"""The seam between algorithms and everything else (trainer, evaluation, experiments).

An algorithm owns its networks and optimizers. The trainer only calls :meth:`update` on batches,
:meth:`act` and :meth:`value` during evaluation, and :meth:`state_dict` for checkpoints.
``update`` returns *tensors* (detached scalars): converting them to floats forces a host sync,
so the trainer does that only when it logs.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from pebl.data import Batch, Transitions
from pebl.nets.ensemble import masked_ensemble_loss  # noqa: F401  (re-exported)
from pebl.speed import SpeedOptions, accelerate


@dataclass
class ValueEstimate:
    """Q(s, a) estimates: ``mean``; for ensembles also ``std`` and the pessimistic ``lower``."""

    mean: Tensor
    std: Tensor | None = None
    lower: Tensor | None = None


class Algorithm:
    """Base class: subclasses set ``self.checkpointed`` (name -> module/optimizer/tensor)."""

    name: ClassVar[str]
    #: the ``checkpointed`` entries acting and valuing read (what a policy file keeps); the
    #: rest (targets, optimizers, temperatures, counters, random streams) only trains. Empty:
    #: not declared, and ``pebl.policy`` keeps every module but targets and every float tensor.
    inference_state: ClassVar[tuple[str, ...]] = ()
    config: Any
    #: number of bootstrap heads the data sampler must draw masks for (0: no masks)
    mask_heads: int = 0
    mask_prob: float = 1.0

    def __init__(self) -> None:
        self.checkpointed: dict[str, Any] = {}
        self.device = torch.device("cpu")
        self.speed = SpeedOptions()
        self._fast: dict[Any, Any] = {}
        self._data: Transitions | None = None
        self._data_table: Any = None  # see data_table

    def set_speed(self, options: SpeedOptions) -> None:
        """Run the heavy maths of :meth:`update` compiled and/or in bf16 (``pebl.speed``)."""
        self.speed, self._fast = options, {}

    def __getstate__(self) -> dict[str, Any]:
        # Copies (deepcopy, pickle) rebuild their own wrappers: a cached one is bound to self.
        return {**self.__dict__, "_fast": {}}

    def fast(self, fn: Any) -> Any:
        """``fn`` (a method holding an update's forward maths) under the speed options.

        Cached per function: a bound method is equal to (and hashes like) every other binding of
        the same function to the same object, so two modules' ``forward``s stay apart. Pass a
        method or a module-level function, not a lambda made afresh at each call (each would
        be compiled anew)."""
        if fn not in self._fast:
            self._fast[fn] = accelerate(fn, self.speed, self.device)
        return self._fast[fn]

    def attach_data(self, data: Transitions) -> None:
        """Called by the trainer with the data set that every ``batch.index`` points into
        (after a checkpoint is loaded); kept for :meth:`data_table`."""
        self._data, self._data_table = data, None

    def data_table(self, build: Callable[[Transitions], Any]) -> Any:
        """Per-transition constants of the attached data set (e.g. frozen priors' values),
        ``build(data)`` on first use and kept until another data set is attached or a
        checkpoint is loaded (the networks they come from may change); None without data."""
        if self._data is None:
            return None
        if self._data_table is None:
            self._data_table = build(self._data)
        return self._data_table

    def update(self, batch: Batch) -> dict[str, Tensor]:
        raise NotImplementedError

    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        raise NotImplementedError

    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate | None:
        """Value estimates of (obs, action); ``None`` for algorithms without a critic (BC)."""
        return None

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, obj in self.checkpointed.items():
            if isinstance(obj, Tensor):
                out[key] = obj.detach().clone()
            elif isinstance(obj, torch.optim.Optimizer):
                # An optimizer's state_dict holds references to its live state tensors: copy,
                # or a second algorithm loading it would share (and double-update) them.
                out[key] = copy.deepcopy(obj.state_dict())
            else:
                out[key] = obj.state_dict()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = set(self.checkpointed) - set(state)
        if missing:
            raise KeyError(f"checkpoint lacks {sorted(missing)}")
        for key, obj in self.checkpointed.items():
            if isinstance(obj, Tensor):
                with torch.no_grad():
                    obj.copy_(state[key])
            else:
                obj.load_state_dict(state[key])
        self._data_table = None  # built from the networks just replaced

    def modules(self) -> list[nn.Module]:
        return [m for m in self.checkpointed.values() if isinstance(m, nn.Module)]

    def train_mode(self, training: bool) -> None:
        for m in self.modules():
            m.train(training)


def hard_update(target: nn.Module, source: nn.Module) -> None:
    target.load_state_dict(source.state_dict())


def adam(params: Iterable[Tensor], lr: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused kernel: one pass over parameters, gradients and moments
    instead of the ~8 passes of the per-tensor loop (about 4x faster on the critics' 2 M
    parameters here). The same update, rounded differently: parameters after 10 steps agree
    with the loop's to 2.4e-7, and runs stay reproducible (the kernel uses no atomics)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def clip_and_step(
    optimizer: torch.optim.Optimizer, params: Sequence[Tensor], max_norm: float
) -> Tensor:
    """Clip the gradient norm (returned, as a tensor: no host sync) and take the optimizer step."""
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    optimizer.step()
    return norm


def huber(pred: Tensor, target: Tensor, delta: float = 1.0) -> Tensor:
    """Elementwise Huber loss (no reduction)."""
    return torch.nn.functional.huber_loss(pred, target, reduction="none", delta=delta)
