"""ensemble_stats: the spread of a value ensemble on data, policy and other actions."""

import pytest
import torch

from pebl.algos.base import ValueEstimate
from pebl.data import Transitions
from pebl.diagnostics import ensemble_stats
from pebl.errors import PeblError


class Stub:
    """std(s, a) = 0.1 * (a + 1), mean(s, a) = a; the policy always takes action 2."""

    name = "stub"

    def value(self, obs, action):
        a = action.float()
        return ValueEstimate(mean=a, std=0.1 * (a + 1), lower=a - 0.1 * (a + 1))

    def act(self, obs, deterministic=True):
        return torch.full((obs.shape[0],), 2, dtype=torch.long)


def data_with_actions(actions):
    n = len(actions)
    return Transitions(
        observations=torch.zeros(n, 3),
        actions=torch.tensor(actions),
        rewards=torch.zeros(n),
        terminals=torch.zeros(n, dtype=torch.bool),
        timeouts=torch.zeros(n, dtype=torch.bool),
        next_observations=torch.zeros(n, 3),
    )


def test_discrete_stats_match_a_hand_computation():
    data = data_with_actions([0, 2, 2, 3])
    stats = ensemble_stats(Stub(), data, n_actions=4, states=10_000, chunk=7)
    # The draws are uniform over the 4 rows; recompute the same draws by hand.
    index = torch.randint(4, (4,), generator=torch.Generator().manual_seed(0))
    acts = torch.tensor([0, 2, 2, 3])[index]
    assert stats["states"] == 4
    assert stats["sigma_data_actions"] == pytest.approx((0.1 * (acts + 1)).mean().item())
    assert stats["sigma_policy_actions"] == pytest.approx(0.3)
    assert stats["policy_matches_data"] == pytest.approx((acts == 2).float().mean().item())
    others = [0.1 * (a + 1) for x in acts.tolist() for a in range(4) if a != x]
    assert stats["sigma_other_actions"] == pytest.approx(sum(others) / len(others))
    assert stats["mean_other_actions"] == pytest.approx(
        sum(a for x in acts.tolist() for a in range(4) if a != x) / len(others)
    )


def test_the_support_filters_behaviour_model_is_measured_at_the_datas_actions():
    class Filtered(Stub):
        """G(.|s) = [0.5, 0.3, 0.1, 0.1] everywhere; the filter allows actions 0 and 1."""

        def behaviour(self, obs):
            probs = torch.tensor([[0.5, 0.3, 0.1, 0.1]]).expand(obs.shape[0], -1)
            return probs, probs >= 0.3

    data = data_with_actions([0, 1, 2, 3])
    stats = ensemble_stats(Filtered(), data, n_actions=4, states=10_000)
    index = torch.randint(4, (4,), generator=torch.Generator().manual_seed(0))
    acts = torch.tensor([0, 1, 2, 3])[index]
    assert stats["filter_allowed_actions"] == pytest.approx(2.0)
    assert stats["filter_allows_data_action"] == pytest.approx((acts <= 1).float().mean().item())
    g = torch.tensor([0.5, 0.3, 0.1, 0.1])
    assert stats["behaviour_data_action_probability"] == pytest.approx(g[acts].mean().item())
    assert "filter_allowed_actions" not in ensemble_stats(Stub(), data, n_actions=4)


def test_an_algorithm_without_an_ensemble_is_a_clear_error():
    class NoEnsemble(Stub):
        name = "ddqn"

        def value(self, obs, action):
            return ValueEstimate(mean=action.float())

    with pytest.raises(PeblError, match="ddqn: has no value ensemble"):
        ensemble_stats(NoEnsemble(), data_with_actions([0, 1]), n_actions=2)


def test_continuous_stats_probe_uniform_actions_in_the_box():
    """std(s, a) = |a|_1 summed over dimensions: data actions at 0 have none, a uniform action
    in [-1, 1]^2 has E|a_1| + E|a_2| = 1; the policy acts at (0.5, 0.5)."""

    class Continuous:
        name = "stub"

        def value(self, obs, action):
            s = action.abs().sum(-1)
            return ValueEstimate(mean=-s, std=s, lower=-2 * s)

        def act(self, obs, deterministic=True):
            return torch.full((obs.shape[0], 2), 0.5)

    n = 20_000
    data = Transitions(
        observations=torch.zeros(n, 3),
        actions=torch.zeros(n, 2),
        rewards=torch.zeros(n),
        terminals=torch.zeros(n, dtype=torch.bool),
        timeouts=torch.zeros(n, dtype=torch.bool),
        next_observations=torch.zeros(n, 3),
    )
    stats = ensemble_stats(Continuous(), data, states=n, chunk=4096)
    assert stats["sigma_data_actions"] == 0.0 and stats["sigma_policy_actions"] == 1.0
    assert stats["sigma_random_actions"] == pytest.approx(1.0, abs=0.02)
    assert stats["mean_random_actions"] == pytest.approx(-1.0, abs=0.02)
    assert stats["policy_data_distance"] == pytest.approx(0.25)  # per dimension
    again = ensemble_stats(Continuous(), data, states=n, chunk=4096)
    assert again == stats  # seeded
    assert "sigma_other_actions" not in stats


@pytest.mark.parametrize("prior_torso, beta", [("shared", 3.0), ("frozen", 3.0), ("shared", 0.0)])
def test_pebl_ddqn_spread_splits_into_its_heads_and_its_priors(prior_torso, beta):
    from pebl.algos.pebl_ddqn import PeblDDQN, PeblDDQNConfig

    torch.manual_seed(0)
    config = PeblDDQNConfig(heads=4, hidden=(16,), prior_scale=beta, prior_torso=prior_torso)
    algo = PeblDDQN((4, 10, 10), 3, config)
    obs = torch.rand(64, 4, 10, 10)
    action = torch.randint(3, (64,))
    heads, priors = algo.value_parts(obs, action)
    # the two terms add up to each head's value
    q = algo.q(obs).gather(2, action.view(1, -1, 1).expand(4, -1, 1)).squeeze(2)
    torch.testing.assert_close(heads + priors, q)
    data = Transitions(
        observations=obs,
        actions=action,
        rewards=torch.zeros(64),
        terminals=torch.zeros(64, dtype=torch.bool),
        timeouts=torch.zeros(64, dtype=torch.bool),
        next_observations=obs,
    )
    stats = ensemble_stats(algo, data, n_actions=3, states=64)
    assert stats["sigma_data_actions_heads"] > 0
    if beta == 0.0:
        assert stats["sigma_data_actions_priors"] == 0.0
        assert stats["sigma_data_actions_heads"] == pytest.approx(stats["sigma_data_actions"])
    else:
        assert stats["sigma_data_actions_priors"] > 0
