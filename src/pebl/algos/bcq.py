"""BCQ for continuous actions (Fujimoto, Meger & Precup 2019): the policy-constrained family.

A conditional VAE G(a|s) models the data's actions; a perturbation actor xi(s, a) nudges a
generated action by at most Phi in each coordinate; two critics are trained with soft clipped
double Q-learning; the policy picks the best of n perturbed generated actions:

    pi(s) = argmax_{a_i} Q^1(s, a_i),   a_i = clip(g_i + xi(s, g_i), -1, 1),   g_i ~ G(.|s)

with |xi| <= Phi (actions in [-1, 1], so max_action = 1) and generated actions decoded from a
latent z ~ N(0, I) clipped to [-0.5, 0.5]. Per gradient step on (s, a, r, d, s'):

    1. VAE:     (mu_z, sigma_z) = E(s, a), z = mu_z + sigma_z eps,  a^ = D(s, z)
                L = mean ||a^ - a||^2 / |A| + 0.5 * KL,  KL = -0.5 mean(1 + log sigma_z^2
                                                                    - mu_z^2 - sigma_z^2)
    2. critics: for n generated actions a'_i at s' (perturbed by the *target* actor),
                Q~_i = lambda min_j Q'^j(s', a'_i) + (1 - lambda) max_j Q'^j(s', a'_i)
                y = r + gamma (1 - d) max_i Q~_i                                  (no grad)
                L = MSE(Q^1(s, a), y) + MSE(Q^2(s, a), y)
    3. actor:   L = -mean_s Q^1(s, clip(g + xi(s, g), -1, 1)),  g ~ G(.|s)   (G fixed here)
    4. Polyak:  critics' and actor's targets, tau = 0.005, every step.

Defaults follow the authors' code (github.com/sfujim/BCQ, continuous_BCQ): VAE 750-750 with
latent size 2|A| and log-std clamped to [-4, 15], actor and critics 400-300, all ReLU, Phi 0.05,
lambda 0.75, n = 10 target samples and 100 samples when acting, Adam lr 1e-3 for all three
networks, batch 100, gamma 0.99, tau 0.005, no gradient clipping.

Randomness: training draws from the algorithm's own checkpointed generator; ``act`` with
``deterministic=True`` draws its 100 latents from a generator reseeded on every call (so the
policy is a fixed function of the state and evaluation never touches a training stream);
``deterministic=False`` uses the global RNG. ``value`` reports Q^1, the critic the policy
maximises.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from pebl.algos.base import Algorithm, ValueEstimate, adam
from pebl.data import Batch
from pebl.nets.policies import (
    VAE,
    CriticEnsemble,
    PerturbationActor,
    RandomStream,
    flat_obs,
    optimize,
    polyak_update,
)

ACT_SEED = 0x5EED  # the per-call seed of deterministic acting


@dataclass(frozen=True)
class BCQConfig:
    hidden: tuple[int, ...] = (400, 300)  # critics
    actor_hidden: tuple[int, ...] = (400, 300)
    vae_hidden: tuple[int, ...] = (750, 750)
    latent_dim: int | None = None  # None: 2 |A|
    latent_clip: float = 0.5
    activation: str = "relu"
    phi: float = 0.05
    lmbda: float = 0.75
    target_samples: int = 10
    act_samples: int = 100
    critic_learning_rate: float = 1e-3
    actor_learning_rate: float = 1e-3
    vae_learning_rate: float = 1e-3
    kl_weight: float = 0.5
    batch_size: int = 100
    gamma: float = 0.99
    tau: float = 0.005
    grad_clip: float | None = None


class BCQ(Algorithm):
    name = "bcq_vae"
    inference_state = ("vae", "actor", "critic")

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        act_dim: int,
        config: BCQConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        self.config = cfg = config
        self.device = dev = torch.device(device)
        obs_dim, self.act_dim = math.prod(obs_shape), int(act_dim)
        latent = cfg.latent_dim or 2 * self.act_dim
        self.vae = VAE(
            obs_dim, self.act_dim, latent, cfg.vae_hidden, cfg.activation, cfg.latent_clip
        ).to(dev)
        self.actor = PerturbationActor(
            obs_dim, self.act_dim, cfg.actor_hidden, cfg.phi, activation=cfg.activation
        ).to(dev)
        self.critic = CriticEnsemble(
            obs_dim, self.act_dim, cfg.hidden, critics=2, heads=1, activation=cfg.activation
        ).to(dev)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.vae_params = list(self.vae.parameters())
        self.actor_params = list(self.actor.parameters())
        self.critic_params = self.critic.trainable_parameters()
        self.vae_opt = adam(self.vae_params, lr=cfg.vae_learning_rate)
        self.actor_opt = adam(self.actor_params, lr=cfg.actor_learning_rate)
        self.critic_opt = adam(self.critic_params, lr=cfg.critic_learning_rate)
        self.rng = RandomStream(dev)
        self.checkpointed = {
            "vae": self.vae,
            "actor": self.actor,
            "critic": self.critic,
            "actor_target": self.actor_target,
            "critic_target": self.critic_target,
            "vae_opt": self.vae_opt,
            "actor_opt": self.actor_opt,
            "critic_opt": self.critic_opt,
            "rng": self.rng,
        }

    @torch.no_grad()
    def td_target(self, reward: Tensor, terminal: Tensor, next_obs: Tensor) -> Tensor:
        n, b = self.config.target_samples, next_obs.shape[0]
        noise = self.rng.normal(b * n, self.vae.latent_dim)
        best = self.fast(self.best_target_value)(next_obs, noise)
        return reward + self.config.gamma * (1.0 - terminal) * best

    # --- the network evaluations of a step (no random draws, no optimizer: compilable) ---------
    # Each runs under the speed options (``pebl.speed``); the three steps stay separate because
    # each network's step changes what the next one sees (the actor's critic is the new one).

    def vae_terms(self, obs: Tensor, action: Tensor, noise: Tensor) -> tuple[Tensor, ...]:
        return self.vae(obs, action, noise)

    @torch.no_grad()
    def best_target_value(self, next_obs: Tensor, noise: Tensor) -> Tensor:
        """``max_i Q~_i`` over the ``n`` perturbed generated actions at each s' ``[B]``."""
        cfg = self.config
        n = cfg.target_samples
        s = next_obs.repeat_interleave(n, 0)  # [B * n, obs]: n copies of each state in a row
        q = self.critic_target(s, self.actor_target(s, self.vae.sample(s, noise)))[:, 0]
        soft = cfg.lmbda * q.min(0).values + (1.0 - cfg.lmbda) * q.max(0).values  # [B * n]
        return soft.view(-1, n).max(1).values

    def critic_values(self, obs: Tensor, action: Tensor) -> Tensor:
        return self.critic(obs, action)[:, 0]  # [2, B]

    def actor_terms(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Generated actions g (no graph), their perturbations and ``Q^1`` at them (graph to
        the actor only)."""
        with torch.no_grad():
            g = self.vae.sample(obs, noise)
        perturbed = self.actor(obs, g)
        return g, perturbed, self.critic(obs, perturbed, detach_weights=True)[0, 0]

    def update(self, batch: Batch) -> dict[str, Tensor]:
        cfg = self.config
        obs, next_obs, action = flat_obs(batch.obs), flat_obs(batch.next_obs), batch.action
        b = obs.shape[0]
        # 1. generative model of the data's actions
        recon, mu_z, std_z = self.fast(self.vae_terms)(
            obs, action, self.rng.normal(b, self.vae.latent_dim)
        )
        recon_loss = F.mse_loss(recon, action)
        kl = -0.5 * (1.0 + torch.log(std_z.pow(2)) - mu_z.pow(2) - std_z.pow(2)).mean()
        vae_loss = recon_loss + cfg.kl_weight * kl
        optimize(self.vae_opt, vae_loss, self.vae_params, cfg.grad_clip)
        # 2. critics
        y = self.td_target(batch.reward, batch.terminal, next_obs)
        q_data = self.fast(self.critic_values)(obs, action)
        critic_loss = (q_data - y).pow(2).mean(-1).sum()
        critic_norm = optimize(self.critic_opt, critic_loss, self.critic_params, cfg.grad_clip)
        # 3. perturbation actor by the deterministic policy gradient through Q^1 (G fixed here)
        g, perturbed, q1 = self.fast(self.actor_terms)(obs, self.rng.normal(b, self.vae.latent_dim))
        actor_loss = -q1.mean()
        actor_norm = optimize(self.actor_opt, actor_loss, self.actor_params, cfg.grad_clip)
        # 4. targets
        polyak_update(self.critic_target.trainable_parameters(), self.critic_params, cfg.tau)
        polyak_update(self.actor_target.parameters(), self.actor_params, cfg.tau)
        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "vae_loss": vae_loss.detach(),
            "recon_loss": recon_loss.detach(),
            "kl": kl.detach(),
            "critic_grad_norm": critic_norm,
            "actor_grad_norm": actor_norm,
            "q_data_mean": q_data.detach()[0].mean(),
            "target_mean": y.mean(),
            "perturbation_abs_mean": (perturbed.detach() - g).abs().mean(),
        }

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        n = self.config.act_samples
        s = flat_obs(obs).repeat_interleave(n, 0)
        shape = (s.shape[0], self.vae.latent_dim)
        if deterministic:
            # The same n latent draws for every state, so a state's action does not depend on
            # its row in the batch (or on how many evaluation envs are still running).
            gen = torch.Generator(device=s.device).manual_seed(ACT_SEED)
            noise = torch.randn((n, shape[1]), generator=gen, device=s.device)
            noise = noise.repeat(obs.shape[0], 1)
        else:
            noise = torch.randn(shape, device=s.device)
        candidates = self.actor(s, self.vae.sample(s, noise))  # [B * n, A]
        q1 = self.critic(s, candidates)[0, 0].view(-1, n)
        best = q1.argmax(1) + torch.arange(q1.shape[0], device=s.device) * n
        return candidates[best]

    @torch.no_grad()
    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate:
        return ValueEstimate(mean=self.critic(flat_obs(obs), action.to(torch.float32))[0, 0])
