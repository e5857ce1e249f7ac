"""Double DQN, offline (the naive family): no pessimism, one head (van Hasselt et al. 2016).

a* = argmax_a Q_theta(s', a)
y  = r + gamma (1 - d) Q_theta'(s', a*)
L  = mean Huber(Q_theta(s, a), y)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from pebl.algos.base import Algorithm, ValueEstimate, adam, clip_and_step, hard_update, huber
from pebl.data import Batch
from pebl.nets.qnets import QNetwork


@dataclass(frozen=True)
class DDQNConfig:
    hidden: tuple[int, ...] = (128, 128)
    learning_rate: float = 2.5e-4
    batch_size: int = 256
    gamma: float = 0.99
    grad_clip: float = 10.0
    target_update_every: int = 1000


class DDQNSettings(Protocol):
    """The fields DDQN reads from its config: DDQNConfig's (discrete CQL's config has them)."""

    @property
    def hidden(self) -> tuple[int, ...]: ...
    @property
    def learning_rate(self) -> float: ...
    @property
    def gamma(self) -> float: ...
    @property
    def grad_clip(self) -> float: ...
    @property
    def target_update_every(self) -> int: ...


class DDQN(Algorithm):
    name = "ddqn"
    inference_state = ("q",)

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        config: DDQNSettings,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.config = cfg = config
        self.device = torch.device(device)
        self.q = QNetwork(obs_shape, n_actions, cfg.hidden).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.params = list(self.q.parameters())
        self.opt = adam(self.params, lr=cfg.learning_rate)
        self.updates = torch.zeros((), dtype=torch.long)
        self.checkpointed = {
            "q": self.q,
            "q_target": self.q_target,
            "opt": self.opt,
            "updates": self.updates,
        }

    def forward_terms(
        self, obs: Tensor, next_obs: Tensor, action: Tensor, reward: Tensor, terminal: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The update's forward maths: every action's value at s ``[B, A]``, the data
        action's ``[B]`` and the target y ``[B]`` (no gradient). One function, so that
        ``--compile`` compiles it whole (``Algorithm.fast``)."""
        y = self.target(next_obs, reward, terminal)
        q_all = self.q(obs)
        return q_all, q_all.gather(1, action.unsqueeze(1)).squeeze(1), y

    @torch.no_grad()
    def target(self, next_obs: Tensor, reward: Tensor, terminal: Tensor) -> Tensor:
        next_action = self.q(next_obs).argmax(-1, keepdim=True)
        next_q = self.q_target(next_obs).gather(1, next_action).squeeze(1)
        return reward + self.config.gamma * (1.0 - terminal) * next_q

    def td_target(self, batch: Batch) -> Tensor:
        return self.target(batch.next_obs, batch.reward, batch.terminal)

    def extra_loss(self, q_all: Tensor, batch: Batch) -> tuple[Tensor | None, dict[str, Tensor]]:
        """A term added to the TD loss (None: none) and its metrics; discrete CQL's regulariser."""
        return None, {}

    def update(self, batch: Batch) -> dict[str, Tensor]:
        q_all, q, y = self.fast(self.forward_terms)(
            batch.obs, batch.next_obs, batch.action, batch.reward, batch.terminal
        )
        td_loss = huber(q, y).mean()
        extra, extra_metrics = self.extra_loss(q_all, batch)
        loss = td_loss if extra is None else td_loss + extra
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_and_step(self.opt, self.params, self.config.grad_clip)
        self.updates += 1
        if int(self.updates) % self.config.target_update_every == 0:
            hard_update(self.q_target, self.q)
        metrics = {
            "loss": loss.detach(),
            "grad_norm": grad_norm,
            "q_data_mean": q.detach().mean(),
            "target_mean": y.mean(),
        }
        if extra is not None:
            metrics["td_loss"] = td_loss.detach()
        return metrics | extra_metrics

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        return self.q(obs).argmax(-1)

    @torch.no_grad()
    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate:
        return ValueEstimate(mean=self.q(obs).gather(1, action.unsqueeze(1)).squeeze(1))
