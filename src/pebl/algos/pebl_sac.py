"""PEBL SAC: soft actor-critic on the lower bound of a randomized-prior ensemble (docs/method.md).

Two critics Q^1, Q^2, each an ensemble of H heads on (s, a); head k of critic j is
``Q^j_k = f^j_k + beta * p^j_k`` with its own frozen random prior p^j_k (docs/method.md).
All 2H heads (and their priors) run as one vectorised ensemble. Per head take the min of the
two critics,

    m_k(s, a) = min(Q^1_k(s, a), Q^2_k(s, a)),
    mu(s, a) = mean_k m_k(s, a),      sigma(s, a) = std_k m_k(s, a)   (unbiased, H - 1),

and primes (mu', sigma') for the same with the target critics. Per gradient step on a batch
(s, a, r, d, s', m), with a~ ~ pi(.|s) reparameterised and a' ~ pi(.|s'), in this order:

    1. C_pi:    L = -C_pi * (mean_s sigma(s, a~) - mean_s sigma(s, a))     (log C_pi learnt)
                -> C_pi grows while the policy picks actions more uncertain than the data's.
    2. alpha:   L = -log alpha * (log pi(a~|s) + target_entropy)          target_entropy = -|A|
    3. actor:   L = mean_s [ alpha log pi(a~|s) - (mu(s, a~) - C_pi sigma(s, a~)) ]
                (online critics; alpha and C_pi detached)
    4. critics: y = r + gamma (1 - d) [ mu'(s', a') - C_y sigma'(s', a') - alpha log pi(a'|s') ]
                one target per transition, shared by every head of both critics, no gradient;
                L = mean_j  sum_k m_jk [ 0.5 Huber(Q^1_k(s_j, a_j), y_j)
                                        + 0.5 Huber(Q^2_k(s_j, a_j), y_j) ] / (sum_k m_jk + 1e-7)
    5. Polyak:  theta' <- (1 - tau) theta' + tau theta, every step (the priors are constants).

a~ and a' are drawn once, from the policy as it is at the start of the step (rlkit's SAC does
the same); the actor and the target use the alpha and C_pi of *after* steps 1-2. Acting:
tanh(mean) of the actor; ``value`` reports mu, sigma and mu - C_pi sigma.

``bc_weight`` w > 0 (the named variant ``pebl_sac_bc``; 0, the thesis's method, by default)
adds behaviour cloning to step 3, TD3+BC's regulariser (Fujimoto & Gu 2021) on the lower bound:

    3'. actor:  L = mean_s [ alpha log pi(a~|s) - lower(s, a~) ]
                    + w * mean_s |lower(s, a~)| * mean_{s, i} (tanh(mean_pi(s))_i - a_i)^2

with the scale ``mean |lower|`` detached, so that w is free of the reward's scale: TD3+BC's
``alpha_TD3BC = 2.5`` is w = 1 / 2.5 = 0.4. The clone term pulls the action the policy *acts
with* (tanh of its mean) toward the data's action; an expert data set's actions sit in a narrow
region where the ensemble's spread need not grow outside it (the MinAtar diagnosis,
results/minatar/ablation/), so the lower bound alone need not keep the actor there. The
critics' target and the pessimism are unchanged.

Defaults (docs/defaults.md): H = 15, beta = 10, mask probability 0.8, MLPs 256-256 ELU, log-std in
[-20, 2], C_y = 1, C_pi and alpha log-parameterised from 1 and learnt (``auto_c_pi`` /
``auto_alpha`` fix them), Adam lr 3e-4 everywhere, every gradient clipped to norm 10,
batch 256, gamma 0.99, tau 0.005. (Thesis Table A.2 says lr 2.5e-4 and tau 0.001; the
reference code uses 3e-4 and 0.005.)
Randomness: the algorithm's own checkpointed generator (``nets.policies.RandomStream``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from pebl.algos.base import ValueEstimate, adam, masked_ensemble_loss
from pebl.algos.sac import SAC, TD_LOSSES, SACConfig
from pebl.data import Batch
from pebl.errors import PeblError
from pebl.nets.ensemble import ensemble_mean_std
from pebl.nets.policies import (
    CriticEnsemble,
    LogScalar,
    flat_obs,
    optimize,
    polyak_update,
)


@dataclass(frozen=True)
class PeblSACConfig(SACConfig):
    """SAC's fields (networks, learning rates, tau, clip, alpha, ... with PEBL SAC's defaults)
    plus the ensemble and its pessimism."""

    heads: int = 15
    prior_scale: float = 10.0  # beta
    mask_prob: float = 0.8
    c_y: float = 1.0  # pessimism of the learning target (fixed)
    c_pi: float = 1.0  # pessimism of the actor (initial value when auto-tuned)
    auto_c_pi: bool = True  # dual gradient descent on C_pi
    c_pi_learning_rate: float = 3e-4
    # The priors' values at the data set's (s, a) are constants: compute them once per data
    # set (float32, 4 bytes x 2H per transition) and gather them per batch instead of running
    # the priors on (s, a) at every step. The same function; rounding may differ in the last
    # bit (another batch size). Off by default (the reference computes them every step).
    cache_data_priors: bool = False
    bc_weight: float = 0.0  # w of the behaviour-cloning term in the actor's loss (see above)


@dataclass(frozen=True)
class PeblSACBCConfig(PeblSACConfig):
    """The registry's ``pebl_sac_bc``: PEBL SAC with TD3+BC's behaviour-cloning term at its
    published weight (alpha_TD3BC = 2.5, i.e. w = 0.4), fixed before any run on pebl's
    locomotion data (a named algorithm, so tables keep it apart from ``pebl_sac``)."""

    bc_weight: float = 0.4


def behaviour_cloning_term(lower_pi: Tensor, mode: Tensor, action: Tensor) -> Tensor:
    """``mean |lower_pi| (detached) * mean (mode - action)^2``: step 3's clone term for w = 1
    (``lower_pi [B]``, ``mode`` and ``action [B, |A|]``)."""
    return lower_pi.detach().abs().mean() * (mode - action).pow(2).mean()


def per_head_min(q: Tensor) -> Tensor:
    """``[2, H, ...]`` values of the two critics -> ``[H, ...]`` per-head minimum m_k."""
    return q.min(0).values


class PeblSAC(SAC):
    name = "pebl_sac"
    inference_state = ("actor", "critic", "c_pi")
    config: PeblSACConfig

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        act_dim: int,
        config: PeblSACConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        if config.heads < 2:
            raise PeblError(
                f"pebl_sac: heads must be >= 2 for a standard deviation, got {config.heads}"
            )
        if config.bc_weight < 0:
            raise PeblError(f"pebl_sac: bc_weight must be >= 0, got {config.bc_weight}")
        super().__init__(obs_shape, act_dim, config, device)
        self.mask_heads, self.mask_prob = config.heads, config.mask_prob
        self.c_pi = LogScalar(config.c_pi).to(self.device)
        self.c_pi_opt = adam(self.c_pi.parameters(), lr=config.c_pi_learning_rate)
        self.checkpointed.update({"c_pi": self.c_pi, "c_pi_opt": self.c_pi_opt})

    def data_priors(self, index: Tensor | None) -> Tensor | None:
        """The critics' frozen priors at the batch's (s, a) ``[2H, B]``, from a table over the
        attached data set (``cache_data_priors``; ``Algorithm.data_table``); None where not
        cached (option off, no data attached, a hand-made batch): then the update runs them."""
        if not self.config.cache_data_priors or index is None:
            return None
        table = self.data_table(
            lambda data: self.critic.prior_table(
                flat_obs(data.observations), data.actions.to(torch.float32)
            )
        )
        return None if table is None else table[:, index]

    def build_critic(self) -> CriticEnsemble:
        cfg = self.config
        return CriticEnsemble(
            self.obs_dim,
            self.act_dim,
            cfg.hidden,
            critics=2,
            heads=cfg.heads,
            prior_scale=cfg.prior_scale,
            activation=cfg.activation,
        )

    @torch.no_grad()
    def td_target(
        self,
        reward: Tensor,
        terminal: Tensor,
        next_obs: Tensor,
        next_action: Tensor,
        next_log_pi: Tensor,
    ) -> Tensor:
        m_next = per_head_min(self.critic_target(next_obs, next_action))
        return self.target_from(reward, terminal, m_next, next_log_pi)

    @torch.no_grad()
    def target_from(
        self, reward: Tensor, terminal: Tensor, m_next: Tensor, next_log_pi: Tensor
    ) -> Tensor:
        """Step 4's target from the target critics' per-head minima ``m_next [H, B]``."""
        cfg = self.config
        mu, sigma = ensemble_mean_std(m_next)
        return self.soft_backup(reward, terminal, mu - cfg.c_y * sigma, next_log_pi)

    def update(self, batch: Batch) -> dict[str, Tensor]:
        cfg = self.config
        obs, next_obs = flat_obs(batch.obs), flat_obs(batch.next_obs)
        noise = self.rng.normal(2 * obs.shape[0], 1, self.act_dim)
        log_pi, next_log_pi, q_data, m_pi, m_next = self.fast(self.forward_terms)(
            obs, batch.action, next_obs, noise, self.data_priors(batch.index)
        )
        mu_pi, sigma_pi = ensemble_mean_std(m_pi)
        with torch.no_grad():
            mu_data, sigma_data = ensemble_mean_std(per_head_min(q_data))
        metrics: dict[str, Tensor] = {}

        # 1. C_pi by dual gradient descent.
        if cfg.auto_c_pi:
            c_pi_loss = -self.c_pi() * (sigma_pi.detach().mean() - sigma_data.mean())
            optimize(self.c_pi_opt, c_pi_loss, [self.c_pi.log_value], cfg.grad_clip)
            metrics["c_pi_loss"] = c_pi_loss.detach()
        c_pi = self.c_pi.value
        # 2. alpha.
        alpha = self.temperature_step(log_pi, metrics)
        # 3. actor on the pessimistic value.
        lower_pi = mu_pi - c_pi * sigma_pi
        actor_loss = (alpha * log_pi - lower_pi).mean()
        if cfg.bc_weight > 0:
            mode = self.actor.mode(obs)
            clone = behaviour_cloning_term(lower_pi, mode, batch.action)
            actor_loss = actor_loss + cfg.bc_weight * clone
            metrics["bc_term"] = clone.detach()
        else:
            with torch.no_grad():  # for the metric only (deterministic: no random draw)
                mode = self.actor.mode(obs)
        # How far the action the policy acts with is from the data's (the expert-data failure)
        metrics["action_gap"] = (mode.detach() - batch.action).pow(2).mean()
        # 4. critics: masked Huber of every head against the one shared pessimistic target.
        y = self.target_from(batch.reward, batch.terminal, m_next, next_log_pi)
        td = TD_LOSSES[cfg.td_loss]  # Huber (delta 1) by default
        per_head = td(q_data, y.expand_as(q_data)).mean(0)  # 0.5 / 0.5 over critics: [H, B]
        critic_loss = masked_ensemble_loss(per_head, batch.mask)
        # One backward serves both steps: the actor's loss reaches only the actor (critic
        # weights detached in m_pi) and the critics' loss only the critics.
        actor_norm, critic_norm = self.step_actor_and_critic(actor_loss, critic_loss)
        # 5. Polyak (trainable parts only: a prior averaged with its own copy stays the same).
        polyak_update(self.critic_target.trainable_parameters(), self.critic_params, cfg.tau)

        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "critic_grad_norm": critic_norm,
            "actor_grad_norm": actor_norm,
            "c_pi": c_pi,
            "sigma_data": sigma_data.mean(),
            "sigma_policy": sigma_pi.detach().mean(),
            "q_data_mean": mu_data.mean(),
            "q_policy_mean": mu_pi.detach().mean(),
            "lower_policy_mean": lower_pi.detach().mean(),
            "target_mean": y.mean(),
        } | metrics

    @torch.no_grad()
    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate:
        q = self.critic(flat_obs(obs), action.to(torch.float32))
        mean, std = ensemble_mean_std(per_head_min(q))
        return ValueEstimate(mean=mean, std=std, lower=mean - self.c_pi.value * std)
