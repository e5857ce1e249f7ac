"""The maths of the discrete algorithms, checked against hand computations."""

import math

import pytest
import torch
import torch.nn.functional as F

from pebl.algos.base import masked_ensemble_loss
from pebl.algos.bc import BC, BCConfig
from pebl.algos.bcq_discrete import DiscreteBCQ, DiscreteBCQConfig, filtered_argmax
from pebl.algos.ddqn import DDQN, DDQNConfig
from pebl.algos.pebl_ddqn import PeblDDQN, PeblDDQNConfig
from pebl.data import Batch

OBS = (4, 10, 10)


def make_batch(b=2, heads=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.rand(b, *OBS, generator=g) > 0.5,
        action=torch.randint(6, (b,), generator=g),
        reward=torch.tensor([1.0, -0.5])[:b],
        terminal=torch.tensor([0.0, 1.0])[:b],
        next_obs=torch.rand(b, *OBS, generator=g) > 0.5,
        mask=None if heads is None else torch.ones(b, heads, dtype=torch.bool),
    )


def terminal_batch(actions, heads=None):
    """Two transitions that end at once with reward 0, taking ``actions`` (what the learners
    that should come to prefer the data's action train on)."""
    base = make_batch(b=2)
    return Batch(
        obs=base.obs,
        action=torch.tensor(actions),
        reward=torch.zeros(2),
        terminal=torch.ones(2),
        next_obs=base.next_obs,
        mask=None if heads is None else torch.ones(2, heads, dtype=torch.bool),
    )


def random_transitions(n, g):
    """``n`` random MinAtar-shaped transitions drawn from the generator ``g``."""
    from pebl.data import Transitions

    return Transitions(
        observations=torch.rand(n, *OBS, generator=g) > 0.5,
        actions=torch.randint(6, (n,), generator=g),
        rewards=torch.rand(n, generator=g),
        terminals=torch.rand(n, generator=g) > 0.9,
        timeouts=torch.zeros(n, dtype=torch.bool),
        next_observations=torch.rand(n, *OBS, generator=g) > 0.5,
    )


class Fixed(torch.nn.Module):
    """A stand-in network returning fixed values, whatever the input."""

    def __init__(self, values):
        super().__init__()
        self.values = values

    def forward(self, obs, prior=None):
        return self.values

    def values_and_logits(self, obs, prior=None, logits=None):
        return self.values, None


def test_pebl_target_matches_hand_computation():
    algo = PeblDDQN(OBS, 3, PeblDDQNConfig(heads=3, hidden=(4,), c_pi=1.0, c_y=2.0, gamma=0.9))
    # online values [H=3, B=2, A=3]
    online = torch.tensor(
        [
            [[1.0, 2.0, 0.0], [0.0, 0.0, 5.0]],
            [[1.0, 4.0, 0.0], [0.0, 0.0, -5.0]],
            [[1.0, 6.0, 0.0], [0.0, 0.0, 0.0]],
        ]
    )
    target = torch.tensor(
        [
            [[0.0, 1.0, 9.0], [3.0, 0.0, 0.0]],
            [[2.0, 3.0, 9.0], [3.0, 0.0, 0.0]],
            [[4.0, 5.0, 9.0], [3.0, 0.0, 0.0]],
        ]
    )
    algo.q, algo.q_target = Fixed(online), Fixed(target)
    # Transition 0: mu-sigma over actions = [1-0, 4-2, 0-0] -> a* = 1 (optimistic argmax of mu
    # would also pick 1). Transition 1: mu = [0, 0, 0], sigma = [0, 0, 5] -> a* = 0 (the mean
    # alone ties, the penalty rules out action 2).
    # Target values at a*: transition 0 -> heads [1, 3, 5]: mu 3, sigma 2 -> 3 - 2*2 = -1.
    # Transition 1 -> heads [3, 3, 3] but it is terminal.
    y = algo.td_target(make_batch())
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.9 * (-1.0), -0.5]))


def test_pebl_target_on_real_network_equals_per_head_loop():
    torch.manual_seed(0)
    algo = PeblDDQN(OBS, 6, PeblDDQNConfig(heads=4, hidden=(8, 8), c_pi=0.5, c_y=1.5))
    with torch.no_grad():  # make target differ from online
        for p in algo.q_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = make_batch()
    y = algo.td_target(batch)
    # Hand loop over heads, each evaluated separately.
    feats_online = algo.q.torso(batch.next_obs)
    feats_target = algo.q_target.torso(batch.next_obs)

    def head_values(net, feats):
        outs = []
        for k in range(4):
            outs.append(
                _single_head(net.heads.trainable, feats, k)
                + 10.0 * _single_head(net.heads.prior, feats, k)
            )
        return torch.stack(outs)

    on = head_values(algo.q, feats_online)
    tg = head_values(algo.q_target, feats_target)
    a_star = (on.mean(0) - 0.5 * on.std(0)).argmax(-1)
    at = tg[:, torch.arange(2), a_star]
    expected = batch.reward + 0.99 * (1 - batch.terminal) * (at.mean(0) - 1.5 * at.std(0))
    torch.testing.assert_close(y, expected.detach(), rtol=1e-5, atol=1e-5)


def _single_head(mlp, x, k):
    from pebl.nets.ensemble import EnsembleLinear

    for layer in mlp.net:
        if isinstance(layer, EnsembleLinear):
            x = x @ layer.weight[k] + layer.bias[k, 0]
        else:
            x = layer(x)
    return x


def test_masked_loss_normalises_by_active_heads():
    per_head = torch.tensor([[1.0, 10.0], [3.0, 20.0], [5.0, 30.0]])  # [H=3, B=2]
    mask = torch.tensor([[True, False, True], [False, False, False]])  # [B, H]
    # transition 0: (1 + 5) / 2 = 3; transition 1: no active head -> 0 / 1e-7 * 0 = 0
    loss = masked_ensemble_loss(per_head, mask)
    assert math.isclose(loss.item(), (3.0 + 0.0) / 2, rel_tol=1e-6)
    full = masked_ensemble_loss(per_head, torch.ones(2, 3, dtype=torch.bool))
    assert math.isclose(full.item(), per_head.mean().item(), rel_tol=1e-6)


def test_pebl_update_ignores_masked_heads():
    torch.manual_seed(1)
    algo = PeblDDQN(OBS, 6, PeblDDQNConfig(heads=3, hidden=(8,), target_update_every=10**6))
    batch = make_batch(heads=3)
    batch.mask[:, 1] = False  # head 1 sees nothing
    before = algo.q.heads.trainable.net[0].weight.detach().clone()
    algo.update(batch)
    after = algo.q.heads.trainable.net[0].weight.detach()
    assert torch.equal(before[1], after[1])
    assert not torch.equal(before[0], after[0])


def test_pebl_act_uses_lower_bound():
    algo = PeblDDQN(OBS, 2, PeblDDQNConfig(heads=3, hidden=(4,), c_pi=1.0))
    algo.q = Fixed(torch.tensor([[[0.0, 10.0]], [[0.0, -6.0]], [[0.0, 2.0]]]))  # a1: mu 2, sd 8
    assert algo.act(torch.zeros(1, *OBS)).item() == 0
    est = algo.value(torch.zeros(1, *OBS), torch.tensor([1]))
    assert est.mean.item() == pytest.approx(2.0)
    assert est.lower.item() == pytest.approx(2.0 - 8.0)


@pytest.mark.parametrize("more_uncertain_policy", [True, False])
def test_auto_c_pi_direction(more_uncertain_policy):
    torch.manual_seed(2)
    algo = PeblDDQN(
        OBS,
        6,
        PeblDDQNConfig(
            heads=4, hidden=(8,), auto_c_pi=True, c_pi_learning_rate=0.05, learning_rate=0.0
        ),
    )
    batch = make_batch(heads=4)
    with torch.no_grad():
        q = algo.q(batch.obs)
        _, std = torch.std_mean(q, 0)
        pi = (q.mean(0) - std).argmax(-1)
        # choose data actions that are the most / least uncertain ones
        batch.action = std.argmin(-1) if more_uncertain_policy else std.argmax(-1)
        sigma_pi = std.gather(1, pi[:, None]).mean()
        sigma_data = std.gather(1, batch.action[:, None]).mean()
    assert (sigma_pi > sigma_data) == more_uncertain_policy
    before = algo.c_pi.item()
    algo.update(batch)
    assert (algo.c_pi.item() > before) == more_uncertain_policy


def test_ddqn_double_q_target():
    algo = DDQN(OBS, 3, DDQNConfig(hidden=(4,), gamma=0.5))
    algo.q = Fixed(torch.tensor([[0.0, 5.0, 1.0], [2.0, 0.0, 1.0]]))
    algo.q_target = Fixed(torch.tensor([[9.0, 3.0, 7.0], [4.0, 8.0, 6.0]]))
    # online argmax: [1, 0]; target at those: [3, 4]; second transition is terminal.
    y = algo.td_target(make_batch())
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.5 * 3.0, -0.5]))


def test_bcq_filter_excludes_rare_actions():
    q = torch.tensor([[10.0, 1.0, 5.0]])
    logits = torch.log(torch.tensor([[0.05, 0.6, 0.35]]))
    # relative probabilities: [0.083, 1, 0.58] -> with tau 0.3, action 0 is filtered out
    assert filtered_argmax(q, logits, 0.3).item() == 2
    assert filtered_argmax(q, logits, 0.0).item() == 0
    assert filtered_argmax(q, logits, 0.99).item() == 1


def test_bcq_target_uses_filtered_action():
    algo = DiscreteBCQ(OBS, 3, DiscreteBCQConfig(hidden=(4,), gamma=1.0, threshold=0.3))
    q_online = torch.tensor([[10.0, 1.0, 5.0], [0.0, 0.0, 0.0]])
    logits = torch.log(torch.tensor([[0.05, 0.6, 0.35], [1 / 3, 1 / 3, 1 / 3]]))
    q_target = torch.tensor([[100.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    algo.net = Fixed((q_online, logits))
    algo.net_target = Fixed((q_target, logits))
    y = algo.td_target(make_batch())
    torch.testing.assert_close(y, torch.tensor([1.0 + 3.0, -0.5]))


def test_bc_learns_the_data_action():
    torch.manual_seed(3)
    algo = BC(OBS, 6, BCConfig(hidden=(16,), learning_rate=1e-2))
    batch = make_batch(b=2)
    batch.action = torch.tensor([4, 4])
    for _ in range(50):
        metrics = algo.update(batch)
    assert metrics["accuracy"].item() == 1.0
    assert (algo.act(batch.obs) == 4).all()


@pytest.mark.parametrize(
    "cls,cfg",
    [
        (PeblDDQN, PeblDDQNConfig(heads=2, hidden=(4,), auto_c_pi=True)),
        (DDQN, DDQNConfig(hidden=(4,))),
        (BC, BCConfig(hidden=(4,))),
        (DiscreteBCQ, DiscreteBCQConfig(hidden=(4,))),
    ],
)
def test_state_dict_round_trip(cls, cfg):
    torch.manual_seed(4)
    a = cls(OBS, 6, cfg)
    batch = make_batch(heads=getattr(cfg, "heads", None))
    a.update(batch)
    b = cls(OBS, 6, cfg)
    b.load_state_dict(a.state_dict())
    obs = torch.rand(5, *OBS) > 0.5
    assert torch.equal(a.act(obs), b.act(obs))
    ma, mb = a.update(batch), b.update(batch)
    for key in ma:
        torch.testing.assert_close(ma[key], mb[key], rtol=0, atol=0)


def _frozen(heads=3, **kw):
    return PeblDDQNConfig(
        heads=heads, hidden=(8,), prior_torso="frozen", target_update_every=10**6, **kw
    )


def test_frozen_prior_torso_stays_constant_and_keeps_the_shared_initialisation():
    torch.manual_seed(5)
    shared = PeblDDQN(OBS, 6, PeblDDQNConfig(heads=3, hidden=(8,)))
    torch.manual_seed(5)
    algo = PeblDDQN(OBS, 6, _frozen())
    # Built last: every parameter the two variants share starts identical.
    frozen_state = algo.q.state_dict()
    for key, value in shared.q.state_dict().items():
        assert torch.equal(frozen_state[key], value), key
    obs = torch.rand(7, *OBS) > 0.5
    prior_before = algo.q.prior_values(obs).clone()
    torso_before = algo.q.prior_torso.conv.weight.clone()
    for seed in range(3):
        algo.update(make_batch(heads=3, seed=seed))
    assert torch.equal(algo.q.prior_torso.conv.weight, torso_before)
    assert torch.equal(algo.q.prior_values(obs), prior_before)
    assert not torch.equal(algo.q.torso.conv.weight, shared.q.torso.conv.weight)


def test_frozen_prior_cache_matches_the_online_priors():
    from pebl.data import Sampler

    g = torch.Generator().manual_seed(6)
    n = 50
    data = random_transitions(n, g)
    masks = torch.rand(n, 3, generator=g) > 0.2
    torch.manual_seed(7)
    cached = PeblDDQN(OBS, 6, _frozen(batch_size=16))
    online = PeblDDQN(OBS, 6, _frozen(batch_size=16))
    online.load_state_dict(cached.state_dict())
    cached.attach_data(data)
    sampler = Sampler(data, 16, seed=0, masks=masks)
    for _ in range(4):
        batch = sampler.sample()
        prior, _ = cached.cached_priors(batch.index)
        torch.testing.assert_close(prior, cached.q.prior_values(batch.obs), rtol=1e-5, atol=1e-5)
        m_cached = cached.update(batch)
        batch.index = None  # the same batch without the table: priors evaluated online
        m_online = online.update(batch)
        torch.testing.assert_close(m_cached["loss"], m_online["loss"], rtol=1e-5, atol=1e-6)
    for a, b in zip(cached.params, online.params, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def cached_and_plain(cached_config, plain_config, data, seed):
    """Two PEBL DDQNs with the same weights (the first's, from ``seed``), one with a cache
    setting and one without, on the same attached data set."""
    torch.manual_seed(seed)
    cached = PeblDDQN(OBS, 6, cached_config)
    plain = PeblDDQN(OBS, 6, plain_config)
    plain.load_state_dict(cached.state_dict())
    cached.attach_data(data)
    plain.attach_data(data)
    return cached, plain


@pytest.mark.parametrize("variant", [{}, {"prior_torso": "frozen"}, {"support_threshold": 0.3}])
def test_target_cache_gives_the_uncached_updates_across_target_updates(variant):
    """cache_target: the target net's values at s' from a table rebuilt after every target
    update give the updates the target forward pass gives, through several target updates
    and a checkpoint reload (the table of another target network is not reused)."""
    from pebl.data import Sampler

    g = torch.Generator().manual_seed(6)
    n = 60
    data = random_transitions(n, g)
    masks = torch.rand(n, 3, generator=g) > 0.2
    kw = {"heads": 3, "hidden": (8,), "batch_size": 16, "target_update_every": 3, **variant}
    cached, plain = cached_and_plain(
        PeblDDQNConfig(cache_target=True, **kw), PeblDDQNConfig(**kw), data, seed=7
    )
    sampler = Sampler(data, 16, seed=0, masks=masks)
    for step in range(10):
        if step == 5:  # another run's checkpoint at the same update count: other target net
            torch.manual_seed(8)
            other = PeblDDQN(OBS, 6, PeblDDQNConfig(**kw))
            other.updates.fill_(int(cached.updates))
            cached.load_state_dict(other.state_dict())
            plain.load_state_dict(other.state_dict())
        batch = sampler.sample()
        table = cached.cached_target(batch.index)
        torch.testing.assert_close(table, cached.q_target(batch.next_obs), rtol=1e-5, atol=1e-6)
        m_cached, m_plain = cached.update(batch), plain.update(batch)
        for key in ("loss", "target_mean"):
            torch.testing.assert_close(m_cached[key], m_plain[key], rtol=1e-5, atol=1e-6)
    for a, b in zip(cached.params, plain.params, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert cached._target_version == 10 // 3


def test_unknown_prior_torso_is_a_clear_error():
    from pebl.errors import PeblError

    with pytest.raises(PeblError, match="prior_torso.*shared, frozen"):
        PeblDDQN(OBS, 6, PeblDDQNConfig(heads=2, hidden=(4,), prior_torso="own"))


# --------------------------------------------------------------------------- discrete CQL
def test_cql_regulariser_matches_hand_computation():
    from pebl.algos.cql_discrete import cql_regulariser

    q = torch.tensor([[0.0, math.log(3.0), 0.0], [1.0, 1.0, 1.0]])
    action = torch.tensor([1, 2])
    # state 0: logsumexp(0, ln 3, 0) = ln(1 + 3 + 1) = ln 5; minus Q(s, a=1) = ln 3 -> ln(5/3)
    # state 1: logsumexp(1, 1, 1) = 1 + ln 3; minus Q(s, a=2) = 1 -> ln 3
    expected = (math.log(5.0 / 3.0) + math.log(3.0)) / 2
    assert cql_regulariser(q, action).item() == pytest.approx(expected, rel=1e-6)


def test_cql_loss_is_ddqn_td_loss_plus_alpha_times_regulariser():
    from pebl.algos.cql_discrete import DiscreteCQL, DiscreteCQLConfig, cql_regulariser

    torch.manual_seed(0)
    cql = DiscreteCQL(OBS, 6, DiscreteCQLConfig(alpha=2.5, hidden=(8,)))
    ddqn = DDQN(OBS, 6, DDQNConfig(hidden=(8,)))
    ddqn.load_state_dict(cql.state_dict())  # the same networks and optimizer state
    batch = make_batch()
    q_all = cql.q(batch.obs).detach()
    regulariser = cql_regulariser(q_all, batch.action).item()
    m_cql, m_ddqn = cql.update(batch), ddqn.update(batch)
    assert m_cql["td_loss"].item() == pytest.approx(m_ddqn["loss"].item(), rel=1e-6)
    assert m_cql["cql_regulariser"].item() == pytest.approx(regulariser, rel=1e-6)
    assert m_cql["loss"].item() == pytest.approx(
        m_ddqn["loss"].item() + 2.5 * regulariser, rel=1e-6
    )


def test_cql_pushes_down_actions_the_data_does_not_take():
    from pebl.algos.cql_discrete import DiscreteCQL, DiscreteCQLConfig

    torch.manual_seed(0)
    algo = DiscreteCQL(OBS, 6, DiscreteCQLConfig(alpha=5.0, hidden=(16,), learning_rate=1e-2))
    batch = terminal_batch([3, 3])
    for _ in range(200):
        algo.update(batch)
    q = algo.q(batch.obs)
    others = torch.cat([q[:, :3], q[:, 4:]], dim=1)
    assert (q[:, 3:4] > others).all()  # the data's action ends up valued above every other


def test_cql_refuses_negative_alpha():
    from pebl.algos.cql_discrete import DiscreteCQL, DiscreteCQLConfig
    from pebl.errors import PeblError

    with pytest.raises(PeblError, match="alpha"):
        DiscreteCQL(OBS, 6, DiscreteCQLConfig(alpha=-1.0))


# --------------------------------------------------------------------------- PEBL DDQN support
class FixedWithLogits(torch.nn.Module):
    """A stand-in ensemble returning fixed Q heads and fixed imitation logits."""

    def __init__(self, values, logits):
        super().__init__()
        self.values, self.logits = values, logits

    def values_and_logits(self, obs, prior=None, logits=None):
        return self.values, self.logits if logits is None else logits

    def forward(self, obs, prior=None):
        return self.values


def test_support_filter_matches_hand_computation():
    from pebl.algos.pebl_ddqn import supported

    # probabilities [0.5, 0.3, 0.2] -> ratios to the max [1, 0.6, 0.4]
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.2]]))
    assert supported(logits, 0.5).tolist() == [[True, True, False]]
    assert supported(logits, 0.3).tolist() == [[True, True, True]]
    assert supported(logits, 0.61).tolist() == [[True, False, False]]


def test_support_filter_restricts_the_targets_argmax_to_supported_actions():
    from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig

    algo = PeblDDQN(
        OBS, 3, PeblDDQNSupportConfig(heads=2, hidden=(4,), c_pi=0.0, c_y=0.0, gamma=0.5)
    )
    online = torch.tensor([[[5.0, 1.0, 2.0]], [[5.0, 1.0, 2.0]]])  # [H=2, B=1, A=3]
    target = torch.tensor([[[7.0, 3.0, 4.0]], [[7.0, 3.0, 4.0]]])
    # behaviour: action 0 never taken (logit -inf), actions 1 and 2 equally likely
    logits = torch.tensor([[-1e9, 0.0, 0.0]])
    algo.q, algo.q_target = FixedWithLogits(online, logits), Fixed(target)
    batch = Batch(
        obs=torch.zeros(1, *OBS, dtype=torch.bool),
        action=torch.tensor([1]),
        reward=torch.tensor([1.0]),
        terminal=torch.tensor([0.0]),
        next_obs=torch.zeros(1, *OBS, dtype=torch.bool),
        mask=None,
    )
    # unfiltered a* would be 0 (Q 5); among the supported {1, 2} it is 2: y = 1 + 0.5 * 4
    torch.testing.assert_close(algo.td_target(batch), torch.tensor([3.0]))
    assert algo.act(batch.obs).tolist() == [2]


def test_support_variant_learns_the_behaviour_and_acts_inside_it():
    from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig

    torch.manual_seed(0)
    algo = PeblDDQN(OBS, 6, PeblDDQNSupportConfig(heads=3, hidden=(16,), learning_rate=1e-2))
    batch = terminal_batch([4, 4], heads=3)
    for _ in range(100):
        metrics = algo.update(batch)
    assert metrics["imitation_loss"] < 0.1
    assert algo.act(batch.obs).tolist() == [4, 4]  # the only supported action


def test_support_threshold_out_of_range_is_refused():
    from pebl.errors import PeblError

    with pytest.raises(PeblError, match="support_threshold"):
        PeblDDQN(OBS, 6, PeblDDQNConfig(support_threshold=1.0))


def test_thesis_pebl_ddqn_is_unchanged_by_the_support_option():
    torch.manual_seed(0)
    a = PeblDDQN(OBS, 6, PeblDDQNConfig(heads=3, hidden=(8,)))
    torch.manual_seed(0)
    b = PeblDDQN(OBS, 6, PeblDDQNConfig(heads=3, hidden=(8,), support_threshold=0.0))
    assert a.q.imitation is None and b.q.imitation is None
    for (k, va), (_, vb) in zip(a.q.state_dict().items(), b.q.state_dict().items(), strict=True):
        assert torch.equal(va, vb), k


# --------------------------------------------------------------------------- PEBL DDQN + CQL
def test_pebl_cql_regulariser_is_masked_per_head_like_the_td_loss():
    """``cql_alpha``: each head's logsumexp minus its value at the data's action, averaged over
    the heads each transition's bootstrap mask keeps, then over the batch (by hand)."""
    from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig

    torch.manual_seed(0)
    cfg = PeblDDQNSupportConfig(heads=2, hidden=(8,), cql_alpha=0.5)
    algo = PeblDDQN(OBS, 3, cfg)
    batch = make_batch(b=2)
    batch.action = torch.tensor([1, 2])
    batch.mask = torch.tensor([[True, False], [True, True]])
    q = algo.q(batch.obs).detach()  # [H=2, B=2, A=3]
    per = [
        [
            math.log(sum(math.exp(v) for v in q[k, j].tolist())) - q[k, j, batch.action[j]].item()
            for j in range(2)
        ]
        for k in range(2)
    ]
    # transition 0: head 0 only; transition 1: the mean of both heads
    expected = (per[0][0] + (per[0][1] + per[1][1]) / 2) / 2
    metrics = algo.update(batch)
    assert metrics["cql_regulariser"].item() == pytest.approx(expected, rel=1e-5)


def test_pebl_cql_loss_is_the_support_variants_loss_plus_alpha_times_regulariser():
    from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig

    torch.manual_seed(0)
    with_cql = PeblDDQN(OBS, 6, PeblDDQNSupportConfig(heads=3, hidden=(8,), cql_alpha=2.0))
    plain = PeblDDQN(OBS, 6, PeblDDQNSupportConfig(heads=3, hidden=(8,)))
    plain.load_state_dict(with_cql.state_dict())  # the same networks and optimizer state
    batch = make_batch(heads=3)
    m_cql, m_plain = with_cql.update(batch), plain.update(batch)
    assert "cql_regulariser" not in m_plain
    assert m_cql["cql_regulariser"].item() >= 0.0
    assert m_cql["loss"].item() == pytest.approx(
        m_plain["loss"].item() + 2.0 * m_cql["cql_regulariser"].item(), rel=1e-6
    )


def test_pebl_cql_values_the_datas_action_above_the_others():
    from pebl.algos.pebl_ddqn import PeblDDQNConfig

    torch.manual_seed(0)
    cfg = PeblDDQNConfig(heads=3, hidden=(16,), learning_rate=1e-2, cql_alpha=5.0)
    algo = PeblDDQN(OBS, 6, cfg)
    batch = terminal_batch([3, 3], heads=3)
    for _ in range(200):
        algo.update(batch)
    q = algo.q(batch.obs)  # [H, B, A]
    others = torch.cat([q[..., :3], q[..., 4:]], dim=-1)
    assert (q[..., 3:4] > others).all()  # in every head
    assert algo.act(batch.obs).tolist() == [3, 3]


def test_pebl_cql_refuses_a_negative_weight():
    from pebl.errors import PeblError

    with pytest.raises(PeblError, match="cql_alpha"):
        PeblDDQN(OBS, 6, PeblDDQNConfig(cql_alpha=-0.1))


# ------------------------------------------------------- PEBL DDQN: G on its own, stopped early
def _own(**kw):
    from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig

    base = {"heads": 3, "hidden": (16,), "batch_size": 16, "imitation_torso": "own"}
    return PeblDDQNSupportConfig(**{**base, **kw})


def _transitions(n=60, seed=6):
    return random_transitions(n, torch.Generator().manual_seed(seed))


def test_own_imitation_network_keeps_the_heads_torso_out_of_its_loss():
    torch.manual_seed(0)
    algo = PeblDDQN(OBS, 6, _own())
    assert algo.q.imitation is not None
    own = {id(p) for p in algo.q.imitation.parameters()}
    assert own and not own & {id(p) for p in algo.params}  # two optimizers, disjoint
    assert not own & {id(p) for p in algo.q.torso.parameters()}
    batch = make_batch(b=2, heads=3)
    # G's loss alone moves G, and never the Q torso: its gradient there is exactly zero
    logits = algo.q.logits(batch.obs)
    ce, _ = algo.imitation_terms(logits, batch)
    grads = torch.autograd.grad(ce, list(algo.q.torso.parameters()), allow_unused=True)
    assert all(g is None for g in grads)


def test_own_imitation_loss_leaves_out_the_held_out_rows():
    data = _transitions()
    algo = PeblDDQN(OBS, 6, _own(imitation_holdout=0.25))
    algo.attach_data(data)
    held = algo._imitation_heldout
    assert held is not None and len(held) == 15  # round(0.25 * 60)
    again = PeblDDQN(OBS, 6, _own(imitation_holdout=0.25))
    again.attach_data(data)
    assert torch.equal(held, again._imitation_heldout)  # a fixed split
    index = torch.cat([held[:3], torch.tensor([i for i in range(60) if i not in held][:2])])
    batch = Batch(
        obs=data.observations[index],
        action=data.actions[index],
        reward=data.rewards[index],
        terminal=data.terminals[index].float(),
        next_obs=data.next_observations[index],
        mask=None,
        index=index,
    )
    logits = torch.randn(5, 6)
    ce, reg = algo.imitation_terms(logits, batch)
    by_hand = F.cross_entropy(logits[3:], batch.action[3:])  # only the two training rows
    torch.testing.assert_close(ce, by_hand)
    torch.testing.assert_close(reg, 0.01 * logits[3:].pow(2).mean())


def test_own_imitation_stops_after_patience_checks_and_restores_its_best_weights():
    algo = PeblDDQN(OBS, 6, _own(imitation_check_every=1, imitation_patience=2))
    algo.attach_data(_transitions())
    assert algo.q.imitation is not None
    losses = iter([1.0, 0.9, 0.95, 0.97])  # best at the second check, then two worse
    snapshots = []

    def fake_loss():
        snapshots.append({k: v.clone() for k, v in algo.q.imitation.state_dict().items()})
        return torch.tensor(next(losses))

    algo.heldout_imitation_loss = fake_loss  # type: ignore[method-assign]
    algo.check_imitation()
    algo.check_imitation()
    best = snapshots[-1]
    with torch.no_grad():
        for p in algo.q.imitation.parameters():
            p.add_(1.0)  # G moves on after its best
    algo.check_imitation()
    assert not bool(algo.imitation_stopped) and int(algo.imitation_bad_checks) == 1
    algo.check_imitation()
    assert bool(algo.imitation_stopped) and float(algo.imitation_best_loss) == pytest.approx(0.9)
    for k, v in algo.q.imitation.state_dict().items():
        assert torch.equal(v, best[k]), k
    assert not any(p.requires_grad for p in algo.q.imitation.parameters())


def test_a_stopped_imitation_network_no_longer_changes_while_the_heads_learn():
    from pebl.data import Sampler

    data = _transitions()
    torch.manual_seed(1)
    algo = PeblDDQN(OBS, 6, _own(imitation_check_every=2, imitation_patience=1, learning_rate=1e-2))
    algo.attach_data(data)
    sampler = Sampler(data, 16, seed=0, masks=torch.ones(60, 3, dtype=torch.bool))
    for _ in range(40):
        metrics = algo.update(sampler.sample())
        if bool(algo.imitation_stopped):
            break
    assert bool(algo.imitation_stopped), "a patience of one check stops at the first non-gain"
    assert algo.q.imitation is not None
    frozen = {k: v.clone() for k, v in algo.q.imitation.state_dict().items()}
    heads = [p.detach().clone() for p in algo.params]
    for _ in range(5):
        metrics = algo.update(sampler.sample())
    for k, v in algo.q.imitation.state_dict().items():
        assert torch.equal(v, frozen[k]), k
    assert any(not torch.equal(a, b) for a, b in zip(heads, algo.params, strict=True))
    assert torch.isfinite(metrics["imitation_loss"])  # still reported
    assert metrics["imitation_stopped"] == 1.0


def test_a_stopped_imitation_networks_logits_come_from_a_table_with_cache_target():
    """cache_target with G on its own network: once G has stopped, its logits at the data's s
    and s' are gathered from a table built once, and the updates are the ones G run every
    step gives, through a reload (which builds the table again); while G learns, none."""
    from pebl.data import Sampler

    data = _transitions()
    cfg = {"imitation_check_every": 2, "imitation_patience": 1, "learning_rate": 1e-2}
    cached, plain = cached_and_plain(_own(cache_target=True, **cfg), _own(**cfg), data, seed=3)
    sampler = Sampler(data, 16, seed=0, masks=torch.ones(60, 3, dtype=torch.bool))
    tabled = 0
    for step in range(40):
        batch = sampler.sample()
        logits, logits_next = cached.cached_logits(batch.index)
        if bool(cached.imitation_stopped):
            assert cached.q.imitation is not None and logits is not None
            torch.testing.assert_close(logits, cached.q.imitation(batch.obs))
            torch.testing.assert_close(logits_next, cached.q.imitation(batch.next_obs))
            tabled += 1
        else:
            assert logits is None and logits_next is None and cached._logits_table is None
        if step == 30:  # a resumed process: the table is built again from the loaded G
            again = PeblDDQN(OBS, 6, _own(cache_target=True, **cfg))
            again.load_state_dict(cached.state_dict())
            again.attach_data(data)
            assert again._logits_table is None
            cached = again
        m_cached, m_plain = cached.update(batch), plain.update(batch)
        for key in ("loss", "target_mean", "imitation_loss"):
            torch.testing.assert_close(m_cached[key], m_plain[key], rtol=1e-5, atol=1e-6)
    assert tabled >= 10, "the test should run past G's stop"
    for a, b in zip(cached.q.parameters(), plain.q.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # a hand-made batch (no rows of the data set): G runs
    assert cached.cached_logits(None) == (None, None)


def test_own_imitation_resumes_exactly_from_a_state_dict():
    from pebl.data import Sampler

    data = _transitions()
    cfg = _own(imitation_check_every=3, imitation_patience=2, learning_rate=1e-2)
    masks = torch.ones(60, 3, dtype=torch.bool)
    torch.manual_seed(2)
    straight = PeblDDQN(OBS, 6, cfg)
    resumed = PeblDDQN(OBS, 6, cfg)
    resumed.load_state_dict(straight.state_dict())
    straight.attach_data(data)
    sampler = Sampler(data, 16, seed=0, masks=masks)
    batches = [sampler.sample() for _ in range(30)]
    for batch in batches:
        straight.update(batch)
    resumed.attach_data(data)
    for batch in batches[:13]:
        resumed.update(batch)
    again = PeblDDQN(OBS, 6, cfg)  # a fresh process: built, loaded, data attached
    again.load_state_dict(resumed.state_dict())
    again.attach_data(data)
    for batch in batches[13:]:
        again.update(batch)
    assert bool(straight.imitation_stopped), "the test should cross the stop"
    for (k, a), b in zip(straight.state_dict().items(), again.state_dict().values(), strict=True):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), k
    for a, b in zip(straight.q.parameters(), again.q.parameters(), strict=True):
        assert torch.equal(a, b)


def test_own_imitation_settings_that_make_no_sense_are_refused():
    from pebl.errors import PeblError

    with pytest.raises(PeblError, match="needs support_threshold"):
        PeblDDQN(OBS, 6, PeblDDQNConfig(imitation_torso="own"))
    with pytest.raises(PeblError, match="imitation_holdout"):
        PeblDDQN(OBS, 6, _own(imitation_holdout=0.0))
    with pytest.raises(PeblError, match="imitation_check_every"):
        PeblDDQN(OBS, 6, _own(imitation_check_every=0))
    with pytest.raises(PeblError, match="imitation_torso"):
        PeblDDQN(OBS, 6, _own(imitation_torso="twin"))


def test_own_imitation_with_no_patience_tracks_its_held_out_loss_and_never_stops():
    algo = PeblDDQN(OBS, 6, _own(imitation_check_every=1, imitation_patience=0))
    algo.attach_data(_transitions())
    losses = iter([1.0, 1.1, 1.2, 1.3, 0.5])
    algo.heldout_imitation_loss = lambda: torch.tensor(next(losses))  # type: ignore[method-assign]
    for _ in range(5):
        algo.check_imitation()
    assert not bool(algo.imitation_stopped)
    assert float(algo.imitation_best_loss) == pytest.approx(0.5)


@pytest.mark.parametrize("imitation_torso", ["shared", "own"])
def test_behaviour_gives_the_filters_model_and_the_actions_it_allows(imitation_torso):
    from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig, supported

    torch.manual_seed(0)
    algo = PeblDDQN(
        OBS, 6, PeblDDQNSupportConfig(heads=3, hidden=(8,), imitation_torso=imitation_torso)
    )
    obs = make_batch(b=2).obs
    probs, allowed = algo.behaviour(obs)
    logits = algo.q.logits(obs)
    torch.testing.assert_close(probs, logits.softmax(-1))
    assert torch.equal(allowed, supported(logits, 0.3))
    assert PeblDDQN(OBS, 6, PeblDDQNConfig(heads=3, hidden=(8,))).behaviour(obs) is None
