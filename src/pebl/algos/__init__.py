"""Algorithms, one file each; this registry maps CLI names to (class, config class)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import torch

from pebl.algos.base import Algorithm, ValueEstimate
from pebl.algos.bc import BC, BCConfig
from pebl.algos.bc_continuous import GaussianBC, GaussianBCConfig
from pebl.algos.bcq import BCQ, BCQConfig
from pebl.algos.bcq_discrete import DiscreteBCQ, DiscreteBCQConfig
from pebl.algos.cql import CQL, CQLConfig
from pebl.algos.cql_discrete import DiscreteCQL, DiscreteCQLConfig
from pebl.algos.ddqn import DDQN, DDQNConfig
from pebl.algos.pebl_ddqn import (
    PeblDDQN,
    PeblDDQNConfig,
    PeblDDQNFrozenPriorConfig,
    PeblDDQNSupportConfig,
)
from pebl.algos.pebl_sac import PeblSAC, PeblSACBCConfig, PeblSACConfig
from pebl.algos.sac import SAC, SACConfig
from pebl.data import Transitions
from pebl.errors import PeblError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


class AlgorithmClass(Protocol):
    """An algorithm class as the registry calls it: (obs shape, actions, config, device); its
    ``name`` is the class's own (a named variant's registry name differs, its class's not)."""

    name: str

    def __call__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        config: Any,
        /,
        device: str | torch.device = "cpu",
    ) -> Algorithm: ...


# name -> (algorithm class, config class, action kind)
REGISTRY: dict[str, tuple[AlgorithmClass, type[DataclassInstance], str]] = {
    "pebl_ddqn": (PeblDDQN, PeblDDQNConfig, "discrete"),
    "pebl_ddqn_frozen": (PeblDDQN, PeblDDQNFrozenPriorConfig, "discrete"),  # docs/method.md
    "pebl_ddqn_support": (PeblDDQN, PeblDDQNSupportConfig, "discrete"),  # support filter
    "ddqn": (DDQN, DDQNConfig, "discrete"),
    "bc": (BC, BCConfig, "discrete"),
    "bcq": (DiscreteBCQ, DiscreteBCQConfig, "discrete"),
    "cql_discrete": (DiscreteCQL, DiscreteCQLConfig, "discrete"),
    "pebl_sac": (PeblSAC, PeblSACConfig, "continuous"),
    "pebl_sac_bc": (PeblSAC, PeblSACBCConfig, "continuous"),  # TD3+BC's clone term
    "sac": (SAC, SACConfig, "continuous"),
    "bc_gaussian": (GaussianBC, GaussianBCConfig, "continuous"),
    "bcq_vae": (BCQ, BCQConfig, "continuous"),
    "cql": (CQL, CQLConfig, "continuous"),
}


def lookup(name: str) -> tuple[AlgorithmClass, type[DataclassInstance], str]:
    if name not in REGISTRY:
        raise PeblError(f"unknown algorithm {name!r}; choose from {', '.join(REGISTRY)}")
    return REGISTRY[name]


def check_kind(name: str, data: Transitions) -> None:
    """Refuse algorithm ``name`` for the other kind of actions than the data set's."""
    _, _, kind = lookup(name)
    if (kind == "discrete") != data.is_discrete:
        have = "discrete" if data.is_discrete else "continuous"
        raise PeblError(f"{name} is for {kind} actions but the data set's are {have}")


def build(
    name: str, obs_shape: tuple[int, ...], n_actions: int, config: Any, device: str = "cpu"
) -> Algorithm:
    cls, _, _ = lookup(name)
    return cls(tuple(obs_shape), n_actions, config, device=device)


__all__ = ["Algorithm", "ValueEstimate", "REGISTRY", "lookup", "check_kind", "build"]
