"""Q-networks for discrete actions built from the shared pieces (torso + MLP / ensemble)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from pebl.errors import PeblError
from pebl.nets.ensemble import RandomizedPriorEnsemble
from pebl.nets.torso import make_torso
from pebl.speed import in_float32


class Float32OutputLinear(nn.Linear):
    """``nn.Linear`` (same parameters and state-dict keys) that runs in float32 even under
    bf16 autocast: output layers produce the values, logits and log-stds that targets, losses
    and log-probabilities are computed from (pebl.speed)."""

    def forward(self, x: Tensor) -> Tensor:
        return in_float32(super().forward, x)


def mlp(in_features: int, hidden: Sequence[int], out_features: int, activation=nn.ELU) -> nn.Module:
    sizes = [in_features, *hidden, out_features]
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        last = i == len(sizes) - 2
        layers.append((Float32OutputLinear if last else nn.Linear)(a, b))
        if not last:
            layers.append(activation())
    return nn.Sequential(*layers)


class QNetwork(nn.Module):
    """Torso (``make_torso``: conv for ``[C, 10, 10]`` grids, MLP for vectors) + MLP:
    ``[B, *obs_shape] -> [B, n_out]`` (Q-values or logits)."""

    def __init__(self, obs_shape: tuple[int, ...], n_out: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.torso = make_torso(obs_shape)
        self.head = mlp(self.torso.out_features, hidden, n_out)

    def forward(self, obs: Tensor) -> Tensor:
        return self.head(self.torso(obs))


class EnsembleQNetwork(nn.Module):
    """Trainable torso (``make_torso``) + H heads with randomized priors: ``-> [H, B, |A|]``.

    ``prior_torso="shared"`` (the reference code): the frozen priors read the same trainable
    torso features as the heads. ``"frozen"`` (a named variant, docs/method.md): the priors read the
    observation through their own frozen torso, so a prior's output is a fixed function of the
    observation: no gradient flows through it, and on data-set states it can be computed once.

    ``imitation`` adds logits of the behaviour policy (PEBL DDQN's support filter):
    ``imitation_torso="shared"`` reads them from the same torso features as the heads (one
    MLP); ``"own"`` gives them a network of their own (a torso and an MLP, ``QNetwork``), so
    the heads' torso never sees the imitation loss and the behaviour model can be stopped
    while the heads go on learning.
    """

    PRIOR_TORSOS = ("shared", "frozen")
    IMITATION_TORSOS = ("shared", "own")

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        heads: int,
        hidden: Sequence[int],
        prior_scale: float,
        prior_torso: str = "shared",
        imitation: bool = False,
        imitation_torso: str = "shared",
    ) -> None:
        super().__init__()
        if prior_torso not in self.PRIOR_TORSOS:
            raise PeblError(
                f"prior_torso: unknown value {prior_torso!r}; "
                f"choose from {', '.join(self.PRIOR_TORSOS)}"
            )
        if imitation_torso not in self.IMITATION_TORSOS:
            raise PeblError(
                f"imitation_torso: unknown value {imitation_torso!r}; "
                f"choose from {', '.join(self.IMITATION_TORSOS)}"
            )
        self.torso = make_torso(obs_shape)
        self.heads = RandomizedPriorEnsemble(
            heads, self.torso.out_features, hidden, n_actions, beta=prior_scale
        )
        self.prior_torso = None
        if prior_torso == "frozen":  # built last: the shared variant's initialisation is unchanged
            self.prior_torso = make_torso(obs_shape).requires_grad_(False)
        # The behaviour policy's logits (PEBL DDQN's support filter); built after everything
        # else, so the other weights are unchanged.
        self.own_imitation = imitation and imitation_torso == "own"
        self.imitation: nn.Module | None = None
        if self.own_imitation:
            self.imitation = QNetwork(obs_shape, n_actions, hidden)
        elif imitation:
            self.imitation = mlp(self.torso.out_features, hidden, n_actions)

    def trainable_parameters(self) -> list[nn.Parameter]:
        extra = list(self.imitation.parameters()) if self.imitation is not None else []
        return list(self.torso.parameters()) + self.heads.trainable_parameters() + extra

    @torch.no_grad()
    def prior_values(self, obs: Tensor) -> Tensor:
        """``beta * p_k(obs)`` ``[H, B, |A|]``; only for the frozen prior torso."""
        assert self.prior_torso is not None, "prior_values needs prior_torso='frozen'"
        return self.heads.beta * self.heads.prior(self.prior_torso(obs))

    def forward(self, obs: Tensor, prior: Tensor | None = None) -> Tensor:
        """``prior``: the frozen torso's ``prior_values(obs)``, when already known."""
        return self._values(self.torso(obs), obs, prior)

    def _values(self, features: Tensor, obs: Tensor, prior: Tensor | None) -> Tensor:
        if self.prior_torso is None:
            return self.heads(features)
        if prior is None:
            prior = self.prior_values(obs)
        return self.heads.trainable(features) + prior

    def logits(self, obs: Tensor, features: Tensor | None = None) -> Tensor | None:
        """The imitation logits ``[B, |A|]`` (None without the imitation head); ``features``:
        the torso's, when already computed (the shared imitation torso reads them)."""
        if self.imitation is None:
            return None
        if self.own_imitation:
            return self.imitation(obs)
        return self.imitation(self.torso(obs) if features is None else features)

    @torch.no_grad()
    def parts(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """The two terms of each head's values, ``f_k(obs)`` and ``beta * p_k(obs)``, each
        ``[H, B, |A|]`` (their sum is :meth:`forward`'s output; zeros for beta = 0)."""
        features = self.torso(obs)
        trainable = self.heads.trainable(features)
        if self.heads.beta == 0.0:
            return trainable, torch.zeros_like(trainable)
        if self.prior_torso is None:
            return trainable, self.heads.beta * self.heads.prior(features)
        return trainable, self.prior_values(obs)

    def values_and_logits(
        self, obs: Tensor, prior: Tensor | None = None, logits: Tensor | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """Q heads ``[H, B, |A|]`` and the imitation logits ``[B, |A|]`` (None without the
        imitation head) from one pass of the torso; ``logits``: the imitation logits at
        ``obs``, when already known (a stopped behaviour model's, from a table)."""
        features = self.torso(obs)
        if logits is None:
            logits = self.logits(obs, features)
        return self._values(features, obs, prior), logits
