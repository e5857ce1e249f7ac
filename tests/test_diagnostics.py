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
