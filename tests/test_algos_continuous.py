"""The maths of the continuous-action algorithms, checked against hand computations."""

import dataclasses
import io
import math

import pytest
import torch
from torch import nn

from pebl.algos import REGISTRY
from pebl.algos.bc_continuous import GaussianBC, GaussianBCConfig
from pebl.algos.bcq import BCQ, BCQConfig
from pebl.algos.cql import CQL, CQLConfig, cql_gap
from pebl.algos.pebl_sac import PeblSAC, PeblSACBCConfig, PeblSACConfig, behaviour_cloning_term
from pebl.algos.sac import SAC, SACConfig
from pebl.config import from_dict, to_dict, with_overrides
from pebl.data import Batch
from pebl.errors import PeblError
from pebl.nets.ensemble import EnsembleLinear
from pebl.nets.policies import (
    VAE,
    PerturbationActor,
    SquashedGaussianActor,
    squashed_gaussian_log_prob,
    squashed_gaussian_sample,
)

OBS, ACT = (3,), 2
TINY = {
    "pebl_sac": (
        PeblSAC,
        PeblSACConfig(heads=3, hidden=(16, 16), actor_hidden=(16,), batch_size=8),
    ),
    "sac": (SAC, SACConfig(hidden=(16, 16), actor_hidden=(16,), batch_size=8)),
    "bc_gaussian": (GaussianBC, GaussianBCConfig(hidden=(16,), batch_size=8)),
    "bcq_vae": (
        BCQ,
        BCQConfig(
            hidden=(16,),
            actor_hidden=(16,),
            vae_hidden=(16,),
            act_samples=5,
            target_samples=3,
            batch_size=8,
        ),
    ),
    "cql": (
        CQL,
        CQLConfig(hidden=(16, 16), actor_hidden=(16,), cql_samples=4, batch_size=8, lagrange=True),
    ),
}


def make_batch(b=8, heads=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(b, *OBS, generator=g),
        action=torch.rand(b, ACT, generator=g) * 2 - 1,
        reward=torch.randn(b, generator=g),
        terminal=(torch.arange(b) % 3 == 2).float(),
        next_obs=torch.randn(b, *OBS, generator=g),
        mask=None if not heads else torch.rand(b, heads, generator=g) < 0.8,
    )


def build(name, seed=0, **changes):
    cls, cfg = TINY[name]
    cfg = dataclasses.replace(cfg, **changes)
    torch.manual_seed(seed)
    return cls(OBS, ACT, cfg)


class Fixed(nn.Module):
    """A stand-in network returning fixed values, whatever the input."""

    def __init__(self, values):
        super().__init__()
        self.values = values

    def forward(self, *inputs):
        return self.values


def single_head(mlp, x, k):
    """Head k of an ``EnsembleMLP``, evaluated on its own from the stacked weights."""
    for layer in mlp.net:
        if isinstance(layer, EnsembleLinear):
            x = x @ layer.weight[k] + layer.bias[k, 0]
        else:
            x = layer(x)
    return x


# --- squashed Gaussian ------------------------------------------------------------------------


def test_squashed_log_prob_matches_torch_tanh_transform():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(64, 3, generator=g, dtype=torch.float64)
    log_std = torch.randn(64, 3, generator=g, dtype=torch.float64) * 0.5
    u = mean + log_std.exp() * torch.randn(64, 3, generator=g, dtype=torch.float64)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), torch.distributions.TanhTransform()
    )
    expected = dist.log_prob(torch.tanh(u)).sum(-1)
    torch.testing.assert_close(squashed_gaussian_log_prob(u, mean, log_std), expected)


def test_squashed_density_integrates_to_one_and_matches_samples():
    mean = torch.tensor([0.7], dtype=torch.float64)
    log_std = torch.tensor([-0.3], dtype=torch.float64)
    a = torch.linspace(-1 + 1e-9, 1 - 1e-9, 400_001, dtype=torch.float64).unsqueeze(-1)
    density = squashed_gaussian_log_prob(torch.atanh(a), mean, log_std).exp()
    assert torch.trapezoid(density, a[:, 0]).item() == pytest.approx(1.0, abs=1e-6)
    # Monte Carlo: the sample mean of a = tanh(u) equals the density's first moment.
    noise = torch.randn(200_000, 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    samples, _ = squashed_gaussian_sample(mean, log_std, noise)
    first_moment = torch.trapezoid(density * a[:, 0], a[:, 0]).item()
    assert samples.mean().item() == pytest.approx(first_moment, abs=3e-3)


def test_actor_sample_and_log_prob_agree():
    torch.manual_seed(0)
    actor = SquashedGaussianActor(3, 2, (8,), log_std_max=0.0)
    obs = torch.randn(16, 3)
    action, log_pi = actor.sample(obs, torch.randn(16, 2))
    torch.testing.assert_close(actor.log_prob(obs, action), log_pi, rtol=1e-4, atol=1e-4)
    assert torch.equal(actor.act(obs), torch.tanh(actor(obs)[0]))


# --- PEBL SAC ---------------------------------------------------------------------------------


def test_pebl_target_matches_hand_computation():
    algo = PeblSAC(OBS, ACT, PeblSACConfig(heads=3, hidden=(4,), gamma=0.9, c_y=2.0, alpha=0.5))
    q1 = torch.tensor([[1.0, 0.0, 9.0], [4.0, 2.0, 9.0], [2.0, 5.0, 9.0]])  # [H=3, B=3]
    q2 = torch.tensor([[3.0, 1.0, 9.0], [0.0, 2.0, 9.0], [2.0, 7.0, 9.0]])
    algo.critic_target = Fixed(torch.stack([q1, q2]))
    reward, terminal = torch.tensor([1.0, -1.0, 0.5]), torch.tensor([0.0, 0.0, 1.0])
    log_pi = torch.tensor([-1.0, 0.5, 3.0])
    y = algo.td_target(reward, terminal, torch.zeros(3, 3), torch.zeros(3, 2), log_pi)
    # Per-head minima: transition 0 -> [1, 0, 2] (mu 1, sigma 1); transition 1 -> [0, 2, 5]
    # (mu 7/3, sigma^2 = (49 + 1 + 64) / 9 / 2). (Min of the critic means would give 5/3.)
    sigma1 = math.sqrt(114 / 18)
    expected = torch.tensor(
        [
            1.0 + 0.9 * (1.0 - 2.0 * 1.0 - 0.5 * -1.0),
            -1.0 + 0.9 * (7 / 3 - 2.0 * sigma1 - 0.5 * 0.5),
            0.5,  # terminal
        ]
    )
    torch.testing.assert_close(y, expected)


def test_pebl_target_on_real_network_equals_per_head_loop():
    torch.manual_seed(0)
    h, beta = 4, 3.0
    algo = PeblSAC(OBS, ACT, PeblSACConfig(heads=h, hidden=(8, 8), prior_scale=beta, c_y=1.5))
    with torch.no_grad():  # make the target differ from the online critics
        for p in algo.critic_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = make_batch()
    next_action, log_pi = torch.rand(8, ACT) * 2 - 1, torch.randn(8)
    y = algo.td_target(batch.reward, batch.terminal, batch.next_obs, next_action, log_pi)
    x = torch.cat([batch.next_obs, next_action], -1)
    net = algo.critic_target.net
    heads = torch.stack(
        [
            single_head(net.trainable, x, k) + beta * single_head(net.prior, x, k)
            for k in range(2 * h)
        ]
    )[..., 0]  # [2H, B]: critic 1's heads first
    m = torch.minimum(heads[:h], heads[h:])
    bound = m.mean(0) - 1.5 * m.std(0) - algo.alpha.value * log_pi
    expected = batch.reward + 0.99 * (1 - batch.terminal) * bound
    torch.testing.assert_close(y, expected, rtol=1e-5, atol=1e-5)


def test_pebl_value_reports_mean_std_and_lower_bound():
    algo = PeblSAC(OBS, ACT, PeblSACConfig(heads=3, hidden=(4,), c_pi=2.0))
    q1 = torch.tensor([[1.0], [3.0], [5.0]])
    algo.critic = Fixed(torch.stack([q1, q1 + 1.0]))  # the min is critic 1: mu 3, sigma 2
    est = algo.value(torch.zeros(1, 3), torch.zeros(1, 2))
    assert (est.mean.item(), est.std.item(), est.lower.item()) == pytest.approx((3, 2, -1))


@pytest.mark.parametrize("policy_more_uncertain", [True, False])
def test_c_pi_update_direction(policy_more_uncertain):
    algo = build("pebl_sac", seed=2, c_pi_learning_rate=0.1)
    batch = make_batch(heads=3)
    with torch.no_grad():  # data actions: the least / most uncertain of 64 candidates
        cand = torch.rand(64, 8, ACT, generator=torch.Generator().manual_seed(5)) * 2 - 1
        q = algo.critic(batch.obs.expand(64, -1, -1), cand)  # [2, H, 64, B]
        sigma = q.min(0).values.std(0)  # [64, B]
        pick = sigma.argmin(0) if policy_more_uncertain else sigma.argmax(0)
        batch.action = cand[pick, torch.arange(8)]
    before = algo.c_pi.value.item()
    metrics = algo.update(batch)
    assert (metrics["sigma_policy"] > metrics["sigma_data"]).item() == policy_more_uncertain
    assert (algo.c_pi.value.item() > before) == policy_more_uncertain
    # The reported C_pi is the one after this update's step (Adam's first step moves log C_pi
    # by the learning rate) and the one the actor's lower bound used.
    c_pi, step = metrics["c_pi"].item(), 0.1 if policy_more_uncertain else -0.1
    assert math.log(c_pi / before) == pytest.approx(step, rel=1e-3)
    lower = metrics["q_policy_mean"].item() - c_pi * metrics["sigma_policy"].item()
    assert metrics["lower_policy_mean"].item() == pytest.approx(lower, rel=1e-5, abs=1e-6)


def test_c_pi_and_alpha_stay_fixed_when_not_tuned():
    algo = build("pebl_sac", auto_c_pi=False, auto_alpha=False, c_pi=2.5, alpha=0.2)
    for seed in range(2):
        metrics = algo.update(make_batch(heads=3, seed=seed))
    assert metrics["c_pi"].item() == pytest.approx(2.5)
    assert metrics["alpha"].item() == pytest.approx(0.2)
    assert "c_pi_loss" not in metrics and "alpha_loss" not in metrics


@pytest.mark.parametrize("name", ["sac", "pebl_sac", "cql"])
@pytest.mark.parametrize("entropy_too_low", [True, False])
def test_alpha_update_direction(name, entropy_too_low):
    # The tiny policy's entropy is about 2 nats; a target far above / below it decides.
    algo = build(name, target_entropy=50.0 if entropy_too_low else -50.0, alpha_learning_rate=0.1)
    before = algo.alpha.value.item()
    algo.update(make_batch(heads=getattr(algo.config, "heads", 0)))
    assert (algo.alpha.value.item() > before) == entropy_too_low


def test_priors_frozen_and_shared_with_target_under_training():
    algo = build("pebl_sac")
    prior = [p.detach().clone() for p in algo.critic.net.prior.parameters()]
    trainable = [p.detach().clone() for p in algo.critic.net.trainable.parameters()]
    for seed in range(3):
        algo.update(make_batch(heads=3, seed=seed))
    for p, p0, pt in zip(
        algo.critic.net.prior.parameters(),
        prior,
        algo.critic_target.net.prior.parameters(),
        strict=True,
    ):
        assert not p.requires_grad and torch.equal(p, p0) and torch.equal(pt, p0)
    assert all(
        not torch.equal(p, p0)
        for p, p0 in zip(algo.critic.net.trainable.parameters(), trainable, strict=True)
    )


def test_masked_head_gets_no_critic_update():
    algo = build("pebl_sac")
    batch = make_batch(heads=3)
    batch.mask[:] = True
    batch.mask[:, 1] = False  # head 1 (of both critics) sees no transition
    before = [p.detach().clone() for p in algo.critic.net.trainable.parameters()]
    algo.update(batch)
    for p, p0 in zip(algo.critic.net.trainable.parameters(), before, strict=True):
        for k in (1, 4):  # critic 1's head 1 and critic 2's head 1 (= 3 + 1)
            assert torch.equal(p[k], p0[k])
        for k in (0, 2, 3, 5):
            assert not torch.equal(p[k], p0[k])


def test_pebl_sac_learns_a_contextual_bandit():
    # One-step episodes, r = -4 (a - s/2)^2, data actions uniform: the best action is s/2.
    torch.manual_seed(0)
    algo = PeblSAC(
        (1,),
        1,
        PeblSACConfig(
            heads=3,
            hidden=(32, 32),
            actor_hidden=(32,),
            critic_learning_rate=1e-3,
            actor_learning_rate=1e-3,
        ),
    )
    g = torch.Generator().manual_seed(0)
    for _ in range(300):
        obs, a = torch.rand(64, 1, generator=g) * 2 - 1, torch.rand(64, 1, generator=g) * 2 - 1
        r = -4 * (a[:, 0] - 0.5 * obs[:, 0]) ** 2
        algo.update(Batch(obs=obs, action=a, reward=r, terminal=torch.ones(64), next_obs=obs))
    s = torch.linspace(-1, 1, 5).unsqueeze(1)
    assert (algo.act(s) - 0.5 * s).abs().max().item() < 0.2


def test_behaviour_cloning_term_hand_case():
    lower = torch.tensor([2.0, -4.0], requires_grad=True)
    mode = torch.tensor([[0.5, 0.0], [0.0, 1.0]])
    action = torch.tensor([[0.0, 0.0], [0.0, -1.0]])
    term = behaviour_cloning_term(lower, mode, action)
    # mean |lower| = 3, mean squared error over the 4 elements = (0.25 + 4) / 4
    torch.testing.assert_close(term, torch.tensor(3.0 * 4.25 / 4))
    assert not term.requires_grad  # the scale is detached: no gradient into the lower bound


def bandit_policy(config, steps=300):
    """One-step episodes, r = -4 (a - s/2)^2; the data's actions are a = -s/2 plus small noise,
    so the reward's best action is far from the data's."""
    torch.manual_seed(0)
    algo = PeblSAC((1,), 1, config)
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        obs = torch.rand(64, 1, generator=g) * 2 - 1
        a = (-0.5 * obs + 0.05 * torch.randn(64, 1, generator=g)).clamp(-1, 1)
        r = -4 * (a[:, 0] - 0.5 * obs[:, 0]) ** 2
        metrics = algo.update(
            Batch(obs=obs, action=a, reward=r, terminal=torch.ones(64), next_obs=obs)
        )
    return algo, metrics


def test_pebl_sac_bc_keeps_the_actor_at_the_data_where_the_clone_term_is_large():
    base = dict(heads=3, hidden=(32, 32), actor_hidden=(32,), actor_learning_rate=1e-3)
    s = torch.linspace(-1, 1, 5).unsqueeze(1)
    cloned, metrics = bandit_policy(PeblSACBCConfig(**base, bc_weight=20.0))
    assert "bc_term" in metrics
    assert (cloned.act(s) + 0.5 * s).abs().max().item() < 0.15  # at the data's action
    cloned_gap = metrics["action_gap"].item()  # mean (tanh(mean_pi(s)) - a)^2 on the batch
    free, metrics = bandit_policy(PeblSACConfig(**base))
    assert "bc_term" not in metrics
    assert (free.act(s) + 0.5 * s).abs().max().item() > 0.3  # drawn off it by the reward
    assert cloned_gap < 0.01 < metrics["action_gap"].item()  # measured: 0.0023 and 0.044


def test_pebl_sac_bc_at_weight_zero_is_pebl_sac_and_negative_weights_are_refused():
    batch = make_batch(heads=3)
    runs = []
    for cfg in (TINY["pebl_sac"][1], PeblSACBCConfig(**dataclasses.asdict(TINY["pebl_sac"][1]))):
        torch.manual_seed(0)
        algo = PeblSAC(OBS, ACT, dataclasses.replace(cfg, bc_weight=0.0))
        runs.append(algo.update(batch)["actor_loss"])
    assert torch.equal(runs[0], runs[1])
    assert PeblSACBCConfig().bc_weight == 0.4 and REGISTRY["pebl_sac_bc"][1] is PeblSACBCConfig
    with pytest.raises(PeblError, match="bc_weight"):
        PeblSAC(OBS, ACT, dataclasses.replace(TINY["pebl_sac"][1], bc_weight=-1.0))


# --- SAC, CQL, BCQ, BC -------------------------------------------------------------------------


def test_sac_target_is_clipped_double_q_with_entropy():
    algo = SAC(OBS, ACT, SACConfig(hidden=(4,), gamma=0.5, alpha=0.1))
    algo.critic_target = Fixed(torch.tensor([[[2.0, 5.0]], [[3.0, -1.0]]]))  # [2, 1, B]
    y = algo.td_target(
        torch.tensor([1.0, 1.0]),
        torch.tensor([0.0, 0.0]),
        torch.zeros(2, 3),
        torch.zeros(2, 2),
        torch.tensor([-2.0, 0.0]),
    )
    torch.testing.assert_close(y, torch.tensor([1 + 0.5 * (2 + 0.2), 1 + 0.5 * -1.0]))


def test_cql_regulariser_hand_case():
    q_ood = torch.tensor([[[1.0, 2.0, 3.0]]])  # [critics=1, B=1, K=3]
    log_density = torch.tensor([[0.0, math.log(2.0), -1.0]])
    q_data = torch.tensor([[2.0]])
    lse = math.log(math.exp(1) + math.exp(2) / 2 + math.exp(4))
    assert cql_gap(q_ood, log_density, q_data, 1.0).item() == pytest.approx(lse - 2.0)
    lse2 = 2 * math.log(math.exp(0.5) + math.exp((2 - math.log(2)) / 2) + math.exp(2))
    assert cql_gap(q_ood, log_density, q_data, 2.0).item() == pytest.approx(lse2 - 2.0)


def test_cql_lagrange_multiplier_direction():
    # A huge target gap: the constraint w R <= tau is slack, so alpha' must shrink.
    algo = build("cql", target_action_gap=1e3, alpha_prime_learning_rate=0.1)
    algo.update(make_batch())
    assert algo.alpha_prime.value.item() < 1.0
    algo = build("cql", target_action_gap=-1e3, alpha_prime_learning_rate=0.1)
    algo.update(make_batch())
    assert algo.alpha_prime.value.item() > 1.0


def test_bcq_perturbation_bounded_and_actions_in_range():
    torch.manual_seed(0)
    actor = PerturbationActor(3, 2, (8,), phi=0.05)
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(100.0)  # saturate the tanh
    obs = torch.randn(300, 3)
    action = torch.cat(
        [torch.full((100, 2), 1.0), torch.full((100, 2), -1.0), torch.rand(100, 2) * 2 - 1]
    )
    xi = actor.perturbation(obs, action)
    assert xi.abs().max().item() <= 0.05 + 1e-7
    assert xi.abs().max().item() > 0.049  # saturation reaches the bound
    out = actor(obs, action)
    assert out.abs().max().item() <= 1.0
    assert (out - action).abs().max().item() <= 0.05 + 1e-6
    algo = build("bcq_vae")
    acted = algo.act(torch.randn(7, 3))
    assert acted.shape == (7, 2) and acted.abs().max().item() <= 1.0


def test_bcq_act_is_deterministic_and_vae_clips_latent():
    algo = build("bcq_vae")
    obs = torch.randn(5, 3)
    assert torch.equal(algo.act(obs), algo.act(obs))
    vae = VAE(3, 2, 4, (8,))
    noise = torch.randn(6, 4) * 10
    assert torch.equal(
        vae.sample(obs[:1].expand(6, -1), noise),
        vae.decode(obs[:1].expand(6, -1), noise.clamp(-0.5, 0.5)),
    )


def test_bcq_target_soft_clipped_double_q_max_over_samples():
    algo = build("bcq_vae", gamma=0.5, lmbda=0.75)  # target_samples = 3
    q1 = torch.tensor([0.0, 4.0, 1.0, 2.0, 2.0, 2.0])  # B = 2, n = 3
    q2 = torch.tensor([2.0, 0.0, 1.0, 2.0, 6.0, 2.0])
    algo.critic_target = Fixed(torch.stack([q1, q2]).unsqueeze(1))
    y = algo.td_target(torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0]), torch.zeros(2, 3))
    # soft values: [0.5, 1.0, 1.0 | 2.0, 3.0, 2.0]; max per state: 1.0 and 3.0 (terminal)
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.5 * 1.0, 1.0]))


def test_bc_learns_the_data_action():
    algo = build("bc_gaussian", learning_rate=1e-2)
    batch = make_batch()
    batch.action = torch.tensor([[0.5, -0.3]]).expand(8, -1)
    for _ in range(150):
        metrics = algo.update(batch)
    assert metrics["mse"].item() < 1e-3
    torch.testing.assert_close(algo.act(batch.obs), batch.action, atol=0.05, rtol=0)


def test_bc_likelihood_loss_handles_clipped_actions():
    algo = build("bc_gaussian", loss="nll")
    batch = make_batch()
    batch.action[:4] = 1.0  # clipped data actions
    metrics = algo.update(batch)
    assert all(torch.isfinite(v) for v in metrics.values())


# --- every algorithm ---------------------------------------------------------------------------


def test_registry_lists_the_continuous_algorithms():
    for name in TINY:
        cls, config_cls, kind = REGISTRY[name]
        assert kind == "continuous" and cls is TINY[name][0] and cls.name == name
        cfg = config_cls()
        assert from_dict(config_cls, to_dict(cfg)) == cfg
    cfg = with_overrides(
        PeblSACConfig(),
        {"grad_clip": "none", "heads": "3", "hidden": "16,16", "auto_c_pi": "false"},
    )
    assert (cfg.grad_clip, cfg.heads, cfg.hidden, cfg.auto_c_pi) == (None, 3, (16, 16), False)


@pytest.mark.parametrize("name", list(TINY))
def test_update_returns_finite_detached_scalars_and_acts_in_range(name):
    algo = build(name)
    rng_before = torch.get_rng_state()
    metrics = algo.update(make_batch(heads=algo.mask_heads))
    # training draws only from the algorithm's own (checkpointed) generator
    assert torch.equal(torch.get_rng_state(), rng_before)
    for key, value in metrics.items():
        assert isinstance(value, torch.Tensor) and value.dim() == 0, key
        assert not value.requires_grad and torch.isfinite(value), key
    obs = torch.randn(5, *OBS, dtype=torch.float64)  # env observations may be float64
    for deterministic in (True, False):
        action = algo.act(obs, deterministic=deterministic)
        assert action.shape == (5, ACT) and action.dtype == torch.float32
        assert action.abs().max().item() <= 1.0
    est = algo.value(obs, algo.act(obs))
    if name == "bc_gaussian":
        assert est is None
    else:
        assert est.mean.shape == (5,)
        assert (est.lower is not None) == (name == "pebl_sac")


@pytest.mark.parametrize("name", list(TINY))
def test_state_dict_round_trip_gives_the_same_next_update(name):
    a = build(name, seed=0)
    a.update(make_batch(heads=a.mask_heads, seed=1))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = build(name, seed=7)
    b.load_state_dict(torch.load(buf, weights_only=True))  # the trainer's safe loader
    batch = make_batch(heads=a.mask_heads, seed=2)
    ma, mb = a.update(batch), b.update(batch)
    assert ma.keys() == mb.keys()
    for key in ma:
        assert torch.equal(ma[key], mb[key]), key
    obs = torch.randn(4, *OBS)
    assert torch.equal(a.act(obs), b.act(obs))


@pytest.mark.parametrize("name", list(TINY))
def test_same_seed_same_numbers(name):
    runs = []
    for _ in range(2):
        algo = build(name, seed=3)
        runs.append([algo.update(make_batch(heads=algo.mask_heads, seed=s)) for s in range(2)])
    for ma, mb in zip(*runs, strict=True):
        for key in ma:
            assert torch.equal(ma[key], mb[key]), key
    other = build(name, seed=4)
    mo = other.update(make_batch(heads=other.mask_heads, seed=0))
    assert any(not torch.equal(mo[k], runs[0][0][k]) for k in mo)


def test_bcq_deterministic_action_does_not_depend_on_batch_position():
    from pebl.algos.bcq import BCQ, BCQConfig

    torch.manual_seed(0)
    algo = BCQ((4,), 2, BCQConfig())
    s = torch.randn(1, 4)
    alone = algo.act(s)
    in_batch = algo.act(torch.cat([torch.randn(3, 4), s]))[-1:]
    torch.testing.assert_close(alone, in_batch)


def test_pebl_sac_data_prior_cache_matches_the_online_priors():
    """cache_data_priors: the priors at the data's (s, a) come from a table built once; the
    updates are those of the priors run on each batch (and it is rebuilt after a load)."""
    from pebl.data import Sampler, Transitions

    g = torch.Generator().manual_seed(6)
    n = 40
    data = Transitions(
        observations=torch.randn(n, *OBS, generator=g),
        actions=torch.rand(n, ACT, generator=g) * 2 - 1,
        rewards=torch.rand(n, generator=g),
        terminals=torch.rand(n, generator=g) > 0.9,
        timeouts=torch.zeros(n, dtype=torch.bool),
        next_observations=torch.randn(n, *OBS, generator=g),
    )
    masks = torch.rand(n, 3, generator=g) > 0.2
    cached = build("pebl_sac", seed=3, cache_data_priors=True)
    online = build("pebl_sac", seed=3)
    assert online.data_priors(torch.arange(4)) is None  # option off: the update runs them
    cached.attach_data(data)
    sampler = Sampler(data, 8, seed=0, masks=masks)
    for _ in range(3):
        batch = sampler.sample()
        prior = cached.data_priors(batch.index)
        x = torch.cat([batch.obs, batch.action], dim=-1)
        torch.testing.assert_close(prior, cached.critic.net.prior(x)[..., 0])
        m_cached = cached.update(batch)
        batch.index = None  # the same batch without the table
        m_online = online.update(batch)
        torch.testing.assert_close(m_cached["critic_loss"], m_online["critic_loss"])
    for a, b in zip(cached.critic_params, online.critic_params, strict=True):
        torch.testing.assert_close(a, b)
    cached.load_state_dict(online.state_dict())
    assert cached._data_table is None  # rebuilt from the loaded priors
