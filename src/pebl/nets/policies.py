"""Networks and small training helpers shared by the continuous-action algorithms.

Used by PEBL SAC, SAC, CQL (squashed Gaussian actor, critic ensembles, temperature), BC (the
actor), and BCQ (VAE, perturbation actor, critics). Actions live in ``[-1, 1]^|A|``.

Squashed Gaussian policy. With ``u ~ N(mu(s), sigma(s)^2)`` per dimension and ``a = tanh(u)``,
the change of variables ``u = atanh(a)`` gives

    log pi(a|s) = sum_i [ log N(u_i; mu_i, sigma_i^2) - log(1 - tanh(u_i)^2) ]
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))        (exact, and stable for large |u|)

Samples are reparameterised, ``u = mu + sigma * eps`` with ``eps ~ N(0, I)`` drawn by the caller,
so gradients reach the actor through ``a``.

Critics: ``CriticEnsemble`` holds ``critics x heads`` Q-functions on ``(s, a)`` as *one*
vectorised ensemble (``nets.ensemble``), optionally each with a frozen randomized prior
(``Q = f + beta * p``). SAC, CQL and BCQ use 2 x 1 without priors, PEBL SAC 2 x H with priors.

Randomness inside ``update``: every algorithm here owns a :class:`RandomStream` (a
``torch.Generator`` seeded from the global torch RNG when the algorithm is built, its state saved
in the algorithm's checkpoint), so a killed-and-resumed run draws exactly the same samples.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pebl.errors import PeblError
from pebl.nets.ensemble import EnsembleMLP, RandomizedPriorEnsemble
from pebl.nets.qnets import mlp
from pebl.speed import chunked_table


class ReLU(nn.Module):
    """``max(x, 0)``. Under ``torch.compile`` written ``0.5 * (x + |x|)``: the same values, and
    the same gradient except at exactly 0 (g / 2 instead of 0). Compiled, ``torch.relu``'s
    backward saves a bool mask, and inductor's CPU kernels read bool masks slowly: 4.5-18 ms per
    pass over a PEBL SAC activation here, against ~1-3 ms for ELU's, which makes compiled
    ``torch.relu`` slower than compiled ELU (``benchmarks/README.md``)."""

    def forward(self, x: Tensor) -> Tensor:
        if torch.compiler.is_compiling():
            return 0.5 * (x + x.abs())
        return torch.relu(x)


ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "relu": ReLU, "tanh": nn.Tanh}
LOG_2 = math.log(2.0)
LOG_2PI = math.log(2.0 * math.pi)


def activation_class(name: str) -> type[nn.Module]:
    if name not in ACTIVATIONS:
        raise PeblError(f"unknown activation {name!r}; valid: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def flat_obs(obs: Tensor) -> Tensor:
    """``[B, *obs_shape]`` (any dtype) -> float32 ``[B, obs_dim]`` (a view for float32 data)."""
    return obs.reshape(obs.shape[0], -1).to(torch.float32)


# ---------------------------------------------------------------------------------------------
# Squashed Gaussian policy


def tanh_log_abs_det(u: Tensor) -> Tensor:
    """``log(1 - tanh(u)^2) = log |d tanh(u) / du|``, elementwise, without cancellation."""
    return 2.0 * (LOG_2 - u - F.softplus(-2.0 * u))


def squashed_gaussian_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """``log pi(tanh(u))`` for pre-squash values ``u``; sums the last (action) axis."""
    z = (u - mean) * torch.exp(-log_std)
    log_normal = -0.5 * z.pow(2) - log_std - 0.5 * LOG_2PI
    return (log_normal - tanh_log_abs_det(u)).sum(-1)


def squashed_gaussian_log_prob_of_action(
    action: Tensor, mean: Tensor, log_std: Tensor, eps: float = 1e-6
) -> Tensor:
    """``log pi(a)`` of given actions in [-1, 1]; actions at +-1 are pulled in to +-(1 - eps),
    where the density is finite (it diverges at the boundary)."""
    u = torch.atanh(action.clamp(-1.0 + eps, 1.0 - eps))
    return squashed_gaussian_log_prob(u, mean, log_std)


def squashed_gaussian_sample(mean: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """Reparameterised sample ``a = tanh(mean + std * noise)`` and its ``log pi(a)``.

    ``noise`` may carry extra sample axes that broadcast against ``mean`` / ``log_std``.
    """
    u = mean + log_std.exp() * noise
    return torch.tanh(u), squashed_gaussian_log_prob(u, mean, log_std)


class SquashedGaussianActor(nn.Module):
    """MLP ``obs -> hidden... -> 2|A|`` (mean, log-std), log-std clamped; tanh-squashed."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (256, 256),
        activation: str = "elu",
        log_std_min: float = -20.0,
        log_std_max: float = 2.0,
    ) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.net = mlp(obs_dim, hidden, 2 * act_dim, activation_class(activation))

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(self.log_std_min, self.log_std_max)

    def sample(self, obs: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self(obs)
        return squashed_gaussian_sample(mean, log_std, noise)

    def log_prob(self, obs: Tensor, action: Tensor, eps: float = 1e-6) -> Tensor:
        """``log pi(a|s)`` of given actions (data actions at +-1 are pulled in by ``eps``)."""
        mean, log_std = self(obs)
        return squashed_gaussian_log_prob_of_action(action, mean, log_std, eps)

    def mode(self, obs: Tensor) -> Tensor:
        """The evaluation action ``tanh(mean)``."""
        return torch.tanh(self(obs)[0])

    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        """``tanh(mean)``, or a sample drawn with the *global* torch RNG (never in training)."""
        if deterministic:
            return self.mode(obs)
        mean, log_std = self(obs)
        return squashed_gaussian_sample(mean, log_std, torch.randn_like(mean))[0]


# ---------------------------------------------------------------------------------------------
# Critics


class CriticEnsemble(nn.Module):
    """``critics x heads`` Q-functions on ``(s, a)``, evaluated as one vectorised ensemble.

    ``forward(obs [..., obs_dim], action [..., act_dim])`` returns ``[critics, heads, ...]``.
    With ``prior_scale = beta > 0`` each head has its own frozen random prior of the same shape
    (docs/method.md); the prior's weights are excluded from :meth:`trainable_parameters` but
    gradients still flow through it to the action (the actor's loss needs them).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (256, 256),
        critics: int = 2,
        heads: int = 1,
        prior_scale: float = 0.0,
        activation: str = "elu",
    ) -> None:
        super().__init__()
        self.critics, self.heads = critics, heads
        n, act = critics * heads, activation_class(activation)
        if prior_scale:
            self.net: nn.Module = RandomizedPriorEnsemble(
                n, obs_dim + act_dim, hidden, 1, beta=prior_scale, activation=act
            )
        else:
            self.net = EnsembleMLP(n, obs_dim + act_dim, hidden, 1, activation=act)

    def trainable_parameters(self) -> list[nn.Parameter]:
        if isinstance(self.net, RandomizedPriorEnsemble):
            return self.net.trainable_parameters()
        return list(self.net.parameters())

    def forward(
        self,
        obs: Tensor,
        action: Tensor,
        detach_weights: bool = False,
        prior_values: Tensor | None = None,
    ) -> Tensor:
        """``detach_weights``: gradients flow to the inputs (the actor's actions) only.
        ``prior_values``: the priors' outputs at these inputs, ``[critics * heads, B]``, when
        known (see :meth:`prior_table`); only for a batch of B pairs (no extra lead axes)."""
        lead = action.shape[:-1]
        x = torch.cat([obs, action], dim=-1).reshape(-1, obs.shape[-1] + action.shape[-1])
        if prior_values is None:
            out = self.net(x, detach_weights)
        else:
            out = self.net(x, detach_weights, prior_values=prior_values.unsqueeze(-1))
        return out.view(self.critics, self.heads, *lead)

    @torch.no_grad()
    def prior_table(self, obs: Tensor, action: Tensor, chunk: int = 512) -> Tensor:
        """The frozen priors' outputs at N pairs ``(obs, action)``, ``[critics * heads, N]``
        float32 (autocast off), computed in chunks: constants of a data set, computed once.

        512 rows a chunk keep PEBL SAC's activations (30 x 512 x 256 floats, 16 MB) below
        glibc's 32 MB mmap threshold, so their memory is reused (``pebl.speed.keep_freed_memory``);
        4096-row chunks (126 MB) were mapped and faulted in afresh each time, twice as slow.
        The chunks are written into one table (``pebl.speed.chunked_table``: concatenated at
        the end they fragmented the heap, 23 GB over 1M rows). Each row's values do not depend
        on the chunk (equal bit for bit from 7 to 4096 rows here)."""
        if not isinstance(self.net, RandomizedPriorEnsemble):
            raise ValueError("prior_table: this critic has no priors")
        prior = self.net.prior

        def compute(rows: slice) -> Tensor:
            return prior(torch.cat([obs[rows], action[rows]], dim=-1).float())[..., 0]

        with torch.autocast(obs.device.type, enabled=False):
            return chunked_table(compute, obs.shape[0], chunk)


# ---------------------------------------------------------------------------------------------
# BCQ's generator and perturbation actor (Fujimoto, Meger & Precup 2019)


class VAE(nn.Module):
    """Conditional VAE of data actions: encoder ``(s, a) -> (mu_z, log sigma_z)``, decoder
    ``(s, z) -> tanh(.)``. Sampling clips the latent to ``[-clip, clip]`` (BCQ: 0.5), which keeps
    generated actions near the data's modes."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        latent_dim: int,
        hidden: Sequence[int] = (750, 750),
        activation: str = "relu",
        latent_clip: float = 0.5,
    ) -> None:
        super().__init__()
        act = activation_class(activation)
        self.latent_dim, self.latent_clip = latent_dim, float(latent_clip)
        self.encoder = mlp(obs_dim + act_dim, hidden, 2 * latent_dim, act)
        self.decoder = mlp(obs_dim + latent_dim, hidden, act_dim, act)

    def encode(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.encoder(torch.cat([obs, action], -1)).chunk(2, dim=-1)
        return mean, log_std.clamp(-4.0, 15.0)  # the BCQ code's clamp, for stability

    def decode(self, obs: Tensor, z: Tensor) -> Tensor:
        return torch.tanh(self.decoder(torch.cat([obs, z], -1)))

    def forward(self, obs: Tensor, action: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Reconstruction with ``z = mu + sigma * noise``; returns ``(recon, mu_z, sigma_z)``."""
        mean, log_std = self.encode(obs, action)
        std = log_std.exp()
        return self.decode(obs, mean + std * noise), mean, std

    def sample(self, obs: Tensor, noise: Tensor) -> Tensor:
        """Generated actions with the clipped latent ``z = clip(noise, -c, c)``."""
        return self.decode(obs, noise.clamp(-self.latent_clip, self.latent_clip))


class PerturbationActor(nn.Module):
    """BCQ's deterministic actor: ``clip(a + Phi * max_action * tanh(f(s, a)), -1, 1)``.

    The perturbation ``xi`` satisfies ``|xi| <= Phi * max_action`` by construction.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int] = (400, 300),
        phi: float = 0.05,
        max_action: float = 1.0,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.phi, self.max_action = float(phi), float(max_action)
        self.net = mlp(obs_dim + act_dim, hidden, act_dim, activation_class(activation))

    def perturbation(self, obs: Tensor, action: Tensor) -> Tensor:
        return self.phi * self.max_action * torch.tanh(self.net(torch.cat([obs, action], -1)))

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        xi = self.perturbation(obs, action)
        return (action + xi).clamp(-self.max_action, self.max_action)


# ---------------------------------------------------------------------------------------------
# Training helpers


class LogScalar(nn.Module):
    """A positive scalar ``exp(log_value)`` learnt by dual gradient descent (alpha, C_pi, ...)."""

    def __init__(self, initial: float) -> None:
        super().__init__()
        if not initial > 0:
            raise PeblError(
                f"a log-parameterised multiplier needs a positive initial value, got {initial}"
            )
        self.log_value = nn.Parameter(torch.tensor(math.log(initial), dtype=torch.float32))

    def forward(self) -> Tensor:
        return self.log_value.exp()

    @property
    def value(self) -> Tensor:
        """The current value, detached (for losses that must not move it)."""
        return self.log_value.detach().exp()


def temperature_loss(alpha: LogScalar, log_pi: Tensor, target_entropy: float) -> Tensor:
    """SAC's automatic entropy tuning: ``-log alpha * (log pi(a~|s) + target_entropy)``.

    alpha grows while the policy's entropy ``-E log pi`` is below the target, shrinks above it.
    """
    return -(alpha.log_value * (log_pi.detach() + target_entropy)).mean()


def optimize(
    optimizer: torch.optim.Optimizer,
    loss: Tensor,
    params: Sequence[Tensor],
    max_norm: float | None,
) -> Tensor:
    """One step on ``loss`` for ``params`` only; returns the gradient norm before clipping.

    ``backward(inputs=params)`` computes no gradients for anything else, e.g. the critics'
    weights under the actor's loss (less work, and nothing stale left in their ``.grad``).
    """
    optimizer.zero_grad(set_to_none=True)
    loss.backward(inputs=params)
    norm = torch.nn.utils.clip_grad_norm_(params, math.inf if max_norm is None else max_norm)
    optimizer.step()
    return norm


@torch.no_grad()
def polyak_update(target: Iterable[Tensor], source: Iterable[Tensor], tau: float) -> None:
    """``theta' <- (1 - tau) theta' + tau theta`` for matching parameter lists (one foreach
    call: bit-identical to a ``lerp_`` per tensor)."""
    target, source = list(target), list(source)
    if len(target) != len(source):
        raise ValueError(f"polyak_update: {len(target)} target tensors, {len(source)} sources")
    torch._foreach_lerp_(target, source, tau)


class RandomStream:
    """A ``torch.Generator`` owned by an algorithm, checkpointed with it.

    Seeded from the global torch RNG at construction (so ``torch.manual_seed`` before building
    the algorithm fixes it); ``state_dict`` holds the generator state as a ``uint8`` tensor.
    Only the training update draws from it; acting with ``deterministic=False`` uses the global
    RNG, so evaluation never shifts the training stream.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = torch.device(device)
        seed = int(torch.randint(0, 2**62, (1,)))
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    def normal(self, *shape: int) -> Tensor:
        return torch.randn(shape, generator=self.generator, device=self.device)

    def uniform(self, *shape: int, low: float = -1.0, high: float = 1.0) -> Tensor:
        u = torch.rand(shape, generator=self.generator, device=self.device)
        return low + (high - low) * u

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.generator.set_state(state["generator"].cpu())


def policy_samples(
    actor: SquashedGaussianActor,
    rng: RandomStream,
    obs: Tensor,
    next_obs: Tensor,
    extra: int = 0,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One actor forward on ``[s; s']``, then ``1 + extra`` reparameterised samples per state.

    Returns ``(a [B, 1+extra, A], log_pi [B, 1+extra], a' [B, 1+extra, A], log_pi' ...)``; the
    samples at ``s`` keep their graph (for the actor's loss), those at ``s'`` are detached.
    """
    noise = rng.normal(2 * obs.shape[0], 1 + extra, actor.act_dim)
    return policy_samples_from_noise(actor, noise, obs, next_obs)


def policy_samples_from_noise(
    actor: SquashedGaussianActor, noise: Tensor, obs: Tensor, next_obs: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`policy_samples` with the standard-normal ``noise [2B, n, A]`` given (rows ``:B``
    for ``s``, ``B:`` for ``s'``): no random draws inside, so it can be compiled."""
    b = obs.shape[0]
    mean, log_std = actor(torch.cat([obs, next_obs]))
    action, log_pi = squashed_gaussian_sample(mean.unsqueeze(1), log_std.unsqueeze(1), noise)
    return action[:b], log_pi[:b], action[b:].detach(), log_pi[b:].detach()
