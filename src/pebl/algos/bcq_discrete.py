"""Discrete BCQ (Fujimoto, Conti, Ghavamzadeh & Pineau 2019), the policy-constrained family.

A generative model G(a|s) (imitation logits) filters actions: only actions with
G(a|s) / max_a' G(a'|s) > tau may be chosen, both for the target and when acting.

    allowed(s) = { a : G(a|s) / max G(.|s) > tau }
    a*  = argmax_{a in allowed(s')} Q_theta(s', a)
    y   = r + gamma (1 - d) Q_theta'(s', a*)
    L   = Huber(Q(s, a), y) + NLL(G(.|s), a) + lambda * mean(logits(s)^2)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pebl.algos.base import Algorithm, ValueEstimate, adam, clip_and_step, hard_update, huber
from pebl.data import Batch
from pebl.nets.qnets import mlp
from pebl.nets.torso import make_torso


@dataclass(frozen=True)
class DiscreteBCQConfig:
    hidden: tuple[int, ...] = (128, 128)
    learning_rate: float = 2.5e-4
    batch_size: int = 256
    gamma: float = 0.99
    grad_clip: float = 10.0
    target_update_every: int = 1000
    threshold: float = 0.3  # tau
    logit_regulariser: float = 0.01  # lambda


class BCQNetwork(nn.Module):
    """Shared torso with a Q head and an imitation-logit head (as in the authors' Atari code)."""

    def __init__(self, obs_shape: tuple[int, ...], n_actions: int, hidden: tuple[int, ...]):
        super().__init__()
        self.torso = make_torso(obs_shape)
        self.q_head = mlp(self.torso.out_features, hidden, n_actions)
        self.imitation_head = mlp(self.torso.out_features, hidden, n_actions)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        features = self.torso(obs)
        return self.q_head(features), self.imitation_head(features)


def filtered_argmax(q: Tensor, logits: Tensor, threshold: float) -> Tensor:
    """argmax of ``q`` over actions whose relative imitation probability exceeds ``threshold``."""
    probs = logits.softmax(-1)
    allowed = probs / probs.max(-1, keepdim=True).values > threshold
    return q.masked_fill(~allowed, float("-inf")).argmax(-1)


class DiscreteBCQ(Algorithm):
    name = "bcq"
    inference_state = ("net",)

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        config: DiscreteBCQConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.config = cfg = config
        self.device = torch.device(device)
        self.net = BCQNetwork(obs_shape, n_actions, cfg.hidden).to(self.device)
        self.net_target = copy.deepcopy(self.net).requires_grad_(False)
        self.params = list(self.net.parameters())
        self.opt = adam(self.params, lr=cfg.learning_rate)
        self.updates = torch.zeros((), dtype=torch.long)
        self.checkpointed = {
            "net": self.net,
            "net_target": self.net_target,
            "opt": self.opt,
            "updates": self.updates,
        }

    def forward_terms(
        self, obs: Tensor, next_obs: Tensor, action: Tensor, reward: Tensor, terminal: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The update's forward maths: the imitation logits at s ``[B, A]``, the data action's
        value ``[B]`` and the target y ``[B]`` (no gradient), in one function for
        ``--compile`` (``Algorithm.fast``)."""
        y = self.target(next_obs, reward, terminal)
        q_all, logits = self.net(obs)
        return logits, q_all.gather(1, action.unsqueeze(1)).squeeze(1), y

    @torch.no_grad()
    def target(self, next_obs: Tensor, reward: Tensor, terminal: Tensor) -> Tensor:
        q_next, logits_next = self.net(next_obs)
        next_action = filtered_argmax(q_next, logits_next, self.config.threshold)
        q_target, _ = self.net_target(next_obs)
        next_q = q_target.gather(1, next_action.unsqueeze(1)).squeeze(1)
        return reward + self.config.gamma * (1.0 - terminal) * next_q

    def td_target(self, batch: Batch) -> Tensor:
        return self.target(batch.next_obs, batch.reward, batch.terminal)

    def update(self, batch: Batch) -> dict[str, Tensor]:
        cfg = self.config
        logits, q, y = self.fast(self.forward_terms)(
            batch.obs, batch.next_obs, batch.action, batch.reward, batch.terminal
        )
        q_loss = huber(q, y).mean()
        imitation_loss = F.cross_entropy(logits, batch.action)
        loss = q_loss + imitation_loss + cfg.logit_regulariser * logits.pow(2).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_and_step(self.opt, self.params, cfg.grad_clip)
        self.updates += 1
        if int(self.updates) % cfg.target_update_every == 0:
            hard_update(self.net_target, self.net)
        return {
            "loss": loss.detach(),
            "q_loss": q_loss.detach(),
            "imitation_loss": imitation_loss.detach(),
            "grad_norm": grad_norm,
            "q_data_mean": q.detach().mean(),
            "target_mean": y.mean(),
        }

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        q, logits = self.net(obs)
        return filtered_argmax(q, logits, self.config.threshold)

    @torch.no_grad()
    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate:
        q, _ = self.net(obs)
        return ValueEstimate(mean=q.gather(1, action.unsqueeze(1)).squeeze(1))
