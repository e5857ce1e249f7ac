"""Behaviour cloning for continuous actions (the imitation family).

The policy is the same network as SAC's actor: an MLP ``obs -> 256 -> 256 -> 2|A|`` (mean,
log-std) with ELU, squashed by tanh. Two losses (``loss``):

    "mse" (default):  L = mean_j || tanh(mu(s_j)) - a_j ||^2 / |A|
    "nll":            L = -mean_j log pi(a_j|s_j)     (tanh-squashed Gaussian likelihood)

The default is MSE on tanh(mean), i.e. maximum likelihood under a fixed-variance Gaussian
around the squashed mean. Why not the squashed likelihood: data sets often hold actions clipped
to exactly +-1 (the maze2d recipe clips its noisy PD actions), where the tanh density needs
atanh(+-1) = +-inf; clamping them to +-(1 - 1e-6) rewards an ever-larger mean and smaller std
without bound. "nll" is offered for data sets without clipped actions.

Acting: tanh(mu(s)) (deterministic), whatever the loss. Defaults: Adam lr 3e-4, batch 256,
gradient-norm clip 10 (the SAC actor's settings, docs/defaults.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from pebl.algos.base import Algorithm, adam
from pebl.data import Batch
from pebl.errors import PeblError
from pebl.nets.policies import (
    SquashedGaussianActor,
    flat_obs,
    optimize,
    squashed_gaussian_log_prob_of_action,
)

BC_LOSSES = ("mse", "nll")


@dataclass(frozen=True)
class GaussianBCConfig:
    hidden: tuple[int, ...] = (256, 256)
    activation: str = "elu"
    loss: str = "mse"  # or "nll"
    learning_rate: float = 3e-4
    batch_size: int = 256
    grad_clip: float | None = 10.0
    log_std_min: float = -20.0
    log_std_max: float = 2.0


class GaussianBC(Algorithm):
    name = "bc_gaussian"
    inference_state = ("actor",)

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        act_dim: int,
        config: GaussianBCConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.config = cfg = config
        self.device = torch.device(device)
        if cfg.loss not in BC_LOSSES:
            raise PeblError(f"bc loss {cfg.loss!r}: choose from {', '.join(BC_LOSSES)}")
        self.actor = SquashedGaussianActor(
            math.prod(obs_shape),
            int(act_dim),
            cfg.hidden,
            cfg.activation,
            cfg.log_std_min,
            cfg.log_std_max,
        ).to(self.device)
        self.params = list(self.actor.parameters())
        self.opt = adam(self.params, lr=cfg.learning_rate)
        self.checkpointed = {"actor": self.actor, "opt": self.opt}

    def update(self, batch: Batch) -> dict[str, Tensor]:
        obs = flat_obs(batch.obs)
        mean, log_std = self.actor(obs)
        mse = F.mse_loss(torch.tanh(mean), batch.action)
        if self.config.loss == "mse":
            loss = mse
        else:  # the likelihood needs no second forward: reuse (mean, log_std)
            loss = -squashed_gaussian_log_prob_of_action(batch.action, mean, log_std).mean()
        grad_norm = optimize(self.opt, loss, self.params, self.config.grad_clip)
        return {
            "loss": loss.detach(),
            "mse": mse.detach(),
            "grad_norm": grad_norm,
            "log_std_mean": log_std.detach().mean(),
        }

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        return self.actor.act(flat_obs(obs), deterministic)
