"""SAC, offline (the naive family): soft actor-critic with clipped double Q and no pessimism.

Haarnoja et al. 2018 (SAC with automatic entropy tuning), trained on the fixed data set exactly
as online SAC trains on its replay buffer. Two critics Q^1, Q^2 (one vectorised two-head
ensemble), target critics Q' kept by Polyak averaging, a tanh-squashed Gaussian actor.

Per gradient step on a batch (s, a, r, d, s'), with a~ ~ pi(.|s) reparameterised and
a' ~ pi(.|s'), both drawn from the policy as it is at the start of the step:

    1. alpha:   L = -log alpha * (log pi(a~|s) + target_entropy)          target_entropy = -|A|
    2. actor:   L = mean_s [ alpha log pi(a~|s) - min_j Q^j(s, a~) ]      (alpha detached)
    3. critics: y = r + gamma (1 - d) [ min_j Q'^j(s', a') - alpha log pi(a'|s') ]   (no grad)
                L = 0.5 l(Q^1(s, a), y) + 0.5 l(Q^2(s, a), y)             l: Huber (delta 1)
    4. Polyak:  theta' <- (1 - tau) theta' + tau theta                    every step

The actor and the target use the alpha of *after* step 1 (as rlkit's SAC). Evaluation acts with
tanh(mean). Randomness: the algorithm's own checkpointed generator (``nets.policies``).

Defaults are PEBL SAC's (docs/defaults.md), so that the
ensemble and its pessimism are the only difference: critics and actor MLP 256-256 ELU, log-std
clamped to [-20, 2], Adam lr 3e-4 for critics, actor and alpha, batch 256, gamma 0.99,
tau 0.005, every gradient clipped to norm 10, Huber TD loss, alpha learnt from 1.
This class is also the base of PEBL SAC and CQL, which override ``update``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from pebl.algos.base import Algorithm, ValueEstimate, adam, clip_and_step, huber
from pebl.data import Batch
from pebl.errors import PeblError
from pebl.nets.policies import (
    CriticEnsemble,
    LogScalar,
    RandomStream,
    SquashedGaussianActor,
    flat_obs,
    optimize,
    policy_samples_from_noise,
    polyak_update,
    temperature_loss,
)


@dataclass(frozen=True)
class SACConfig:
    """Defaults: PEBL SAC's (docs/defaults.md), see the module docstring."""

    hidden: tuple[int, ...] = (256, 256)  # critics
    actor_hidden: tuple[int, ...] = (256, 256)
    activation: str = "elu"
    critic_learning_rate: float = 3e-4
    actor_learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    grad_clip: float | None = 10.0  # None: no clipping
    alpha: float = 1.0  # initial entropy temperature (fixed when auto_alpha is off)
    auto_alpha: bool = True
    target_entropy: float | None = None  # None: -|A|
    backup_entropy: bool = True  # the -alpha log pi(a'|s') term of the target
    td_loss: str = "huber"  # or "mse"
    log_std_min: float = -20.0
    log_std_max: float = 2.0


def _squared(pred: Tensor, target: Tensor) -> Tensor:
    return (pred - target).pow(2)


TD_LOSSES = {"huber": huber, "mse": _squared}


class SAC(Algorithm):
    name = "sac"
    inference_state: ClassVar[tuple[str, ...]] = ("actor", "critic")  # PEBL SAC adds C_pi

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        act_dim: int,
        config: SACConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.config = cfg = config
        self.device = torch.device(device)
        if cfg.td_loss not in TD_LOSSES:
            raise PeblError(f"td_loss {cfg.td_loss!r}: choose from {', '.join(TD_LOSSES)}")
        self.obs_dim, self.act_dim = math.prod(obs_shape), int(act_dim)
        self.target_entropy = (
            -float(act_dim) if cfg.target_entropy is None else float(cfg.target_entropy)
        )
        self.actor = SquashedGaussianActor(
            self.obs_dim,
            self.act_dim,
            cfg.actor_hidden,
            cfg.activation,
            cfg.log_std_min,
            cfg.log_std_max,
        ).to(self.device)
        self.critic = self.build_critic().to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = self.critic.trainable_parameters()
        self.actor_opt = adam(self.actor_params, lr=cfg.actor_learning_rate)
        self.critic_opt = adam(self.critic_params, lr=cfg.critic_learning_rate)
        self.alpha = LogScalar(cfg.alpha).to(self.device)
        self.alpha_opt = adam(self.alpha.parameters(), lr=cfg.alpha_learning_rate)
        self.rng = RandomStream(self.device)
        self.checkpointed = {
            "actor": self.actor,
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor_opt": self.actor_opt,
            "critic_opt": self.critic_opt,
            "alpha": self.alpha,
            "alpha_opt": self.alpha_opt,
            "rng": self.rng,
        }

    def build_critic(self) -> CriticEnsemble:
        cfg = self.config
        return CriticEnsemble(
            self.obs_dim, self.act_dim, cfg.hidden, critics=2, heads=1, activation=cfg.activation
        )

    # --- pieces shared with PEBL SAC and CQL ---------------------------------------------

    def temperature_step(self, log_pi: Tensor, metrics: dict[str, Tensor]) -> Tensor:
        """Step 1 (when ``auto_alpha``); returns the new alpha, detached."""
        if self.config.auto_alpha:
            loss = temperature_loss(self.alpha, log_pi, self.target_entropy)
            optimize(self.alpha_opt, loss, [self.alpha.log_value], self.config.grad_clip)
            metrics["alpha_loss"] = loss.detach()
        alpha = self.alpha.value
        metrics["alpha"] = alpha
        metrics["entropy"] = -log_pi.detach().mean()
        return alpha

    def step_actor_and_critic(
        self, actor_loss: Tensor, critic_loss: Tensor
    ) -> tuple[Tensor, Tensor]:
        """One backward of both losses, then each optimizer's clipped step; returns the two
        gradient norms. The caller guarantees each loss reaches only its own parameters."""
        clip = math.inf if self.config.grad_clip is None else self.config.grad_clip
        self.actor_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        (actor_loss + critic_loss).backward(inputs=self.actor_params + self.critic_params)
        return (
            clip_and_step(self.actor_opt, self.actor_params, clip),
            clip_and_step(self.critic_opt, self.critic_params, clip),
        )

    def td_losses(self, q_data: Tensor, y: Tensor) -> Tensor:
        """Per-critic TD losses ``[2]`` of ``q_data [2, B]`` against the shared target ``y [B]``."""
        return TD_LOSSES[self.config.td_loss](q_data, y.expand_as(q_data)).mean(-1)

    @torch.no_grad()
    def td_target(
        self,
        reward: Tensor,
        terminal: Tensor,
        next_obs: Tensor,
        next_action: Tensor,
        next_log_pi: Tensor,
    ) -> Tensor:
        q_next = self.critic_target(next_obs, next_action).min(0).values[0]  # [B]
        return self.soft_backup(reward, terminal, q_next, next_log_pi)

    @torch.no_grad()
    def soft_backup(
        self, reward: Tensor, terminal: Tensor, value_next: Tensor, next_log_pi: Tensor
    ) -> Tensor:
        """``y = r + gamma (1 - d) [V(s', a') - alpha log pi(a'|s')]`` from the target critics'
        value at (s', a') ``[B]`` (the entropy term only with ``backup_entropy``)."""
        if self.config.backup_entropy:
            value_next = value_next - self.alpha.value * next_log_pi
        return reward + self.config.gamma * (1.0 - terminal) * value_next

    # --- the step --------------------------------------------------------------------------

    def forward_terms(
        self,
        obs: Tensor,
        action: Tensor,
        next_obs: Tensor,
        noise: Tensor,
        prior_data: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Every network evaluation of one step (no random draws, no optimizer: compilable).

        Returns log pi(a~|s), log pi(a'|s'), Q(s, a) ``[2, H, B]`` with its graph to the critics'
        weights, the per-head minimum over the two critics m(s, a~) ``[H, B]`` with its graph
        to the actor only (critic weights detached), and the target critics' m'(s', a')
        ``[H, B]`` without graph. (SAC: H = 1; PEBL SAC: the ensemble's H.) ``prior_data``:
        the critics' frozen priors at (s, a) ``[2H, B]`` when known (PEBL SAC's cache).
        """
        pi, log_pi, next_pi, next_log_pi = (
            t[:, 0] for t in policy_samples_from_noise(self.actor, noise, obs, next_obs)
        )
        q_data = self.critic(obs, action, prior_values=prior_data)
        m_pi = self.critic(obs, pi, detach_weights=True).min(0).values
        with torch.no_grad():
            m_next = self.critic_target(next_obs, next_pi).min(0).values
        return log_pi, next_log_pi, q_data, m_pi, m_next

    def update(self, batch: Batch) -> dict[str, Tensor]:
        cfg = self.config
        obs, next_obs = flat_obs(batch.obs), flat_obs(batch.next_obs)
        noise = self.rng.normal(2 * obs.shape[0], 1, self.act_dim)
        log_pi, next_log_pi, q_data, m_pi, m_next = self.fast(self.forward_terms)(
            obs, batch.action, next_obs, noise
        )
        q_data, q_pi, q_next = q_data[:, 0], m_pi[0], m_next[0]  # one head: [2, B], [B], [B]
        metrics: dict[str, Tensor] = {}
        alpha = self.temperature_step(log_pi, metrics)
        actor_loss = (alpha * log_pi - q_pi).mean()
        y = self.soft_backup(batch.reward, batch.terminal, q_next, next_log_pi)
        critic_loss = self.td_losses(q_data, y).mean()  # 0.5 / 0.5 over the two critics
        actor_norm, critic_norm = self.step_actor_and_critic(actor_loss, critic_loss)
        polyak_update(self.critic_target.trainable_parameters(), self.critic_params, cfg.tau)

        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "critic_grad_norm": critic_norm,
            "actor_grad_norm": actor_norm,
            "q_data_mean": q_data.detach().min(0).values.mean(),
            "q_policy_mean": q_pi.detach().mean(),
            "target_mean": y.mean(),
        } | metrics

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        return self.actor.act(flat_obs(obs), deterministic)

    @torch.no_grad()
    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate:
        """``min(Q^1, Q^2)(s, a)``: the estimate SAC's own targets and actor use."""
        q = self.critic(flat_obs(obs), action.to(torch.float32))
        return ValueEstimate(mean=q.min(0).values[0])
