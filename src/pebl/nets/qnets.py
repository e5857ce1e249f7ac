"""Q-networks for discrete actions built from the shared pieces (torso + MLP / ensemble)."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from pebl.nets.ensemble import RandomizedPriorEnsemble
from pebl.nets.torso import MinAtarTorso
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
    """MinAtar torso + MLP: ``[B, C, 10, 10] -> [B, n_out]`` (Q-values or logits)."""

    def __init__(self, obs_shape: tuple[int, ...], n_out: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.torso = MinAtarTorso(obs_shape)
        self.head = mlp(self.torso.out_features, hidden, n_out)

    def forward(self, obs: Tensor) -> Tensor:
        return self.head(self.torso(obs))


class EnsembleQNetwork(nn.Module):
    """Shared trainable torso + H heads with randomized priors: ``-> [H, B, |A|]``.

    As in the reference code the frozen priors read the same (trainable) torso features.
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        heads: int,
        hidden: Sequence[int],
        prior_scale: float,
    ) -> None:
        super().__init__()
        self.torso = MinAtarTorso(obs_shape)
        self.heads = RandomizedPriorEnsemble(
            heads, self.torso.out_features, hidden, n_actions, beta=prior_scale
        )

    def trainable_parameters(self) -> list[nn.Parameter]:
        return list(self.torso.parameters()) + self.heads.trainable_parameters()

    def forward(self, obs: Tensor) -> Tensor:
        return self.heads(self.torso(obs))
