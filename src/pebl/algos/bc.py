"""Behaviour cloning for discrete actions (the imitation family): cross-entropy on data actions.

L = mean_j -log softmax(f(s_j))[a_j];   pi(s) = argmax_a f(s)_a
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from pebl.algos.base import Algorithm, adam, clip_and_step
from pebl.data import Batch
from pebl.nets.qnets import QNetwork


@dataclass(frozen=True)
class BCConfig:
    hidden: tuple[int, ...] = (128, 128)
    learning_rate: float = 2.5e-4
    batch_size: int = 256
    grad_clip: float = 10.0


class BC(Algorithm):
    name = "bc"
    inference_state = ("policy",)

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        config: BCConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.config = cfg = config
        self.device = torch.device(device)
        self.policy = QNetwork(obs_shape, n_actions, cfg.hidden).to(self.device)
        self.params = list(self.policy.parameters())
        self.opt = adam(self.params, lr=cfg.learning_rate)
        self.checkpointed = {"policy": self.policy, "opt": self.opt}

    def update(self, batch: Batch) -> dict[str, Tensor]:
        logits = self.fast(self.policy.forward)(batch.obs)
        loss = F.cross_entropy(logits, batch.action)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_and_step(self.opt, self.params, self.config.grad_clip)
        accuracy = (logits.detach().argmax(-1) == batch.action).float().mean()
        return {"loss": loss.detach(), "grad_norm": grad_norm, "accuracy": accuracy}

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        return self.policy(obs).argmax(-1)
