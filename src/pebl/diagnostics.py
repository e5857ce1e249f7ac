"""What a trained agent's value ensemble knows about a data set: its spread on the data's own
actions against the actions it would take, and (discrete) against every other action.

PEBL's pessimism is only as strong as this spread: ``mu - C_pi * sigma`` differs from the mean
where sigma is large, so ``sigma_other_actions`` ≫ ``sigma_data_actions`` is what lets the lower
bound steer a policy back toward the data. ``pebl ensemble-stats`` prints it as JSON.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from pebl.data import Transitions
from pebl.errors import PeblError


def _mean(t: Tensor) -> float:
    return float(t.float().mean())


@torch.no_grad()
def ensemble_stats(
    algo: Any,
    data: Transitions,
    n_actions: int | None = None,
    states: int = 4096,
    seed: int = 0,
    chunk: int = 1024,
) -> dict[str, float | int]:
    """Ensemble statistics over ``states`` transitions drawn uniformly (seeded) from ``data``;
    ``n_actions``: the size of a discrete action set (unused for continuous actions).

    Keys: ``sigma_data_actions`` / ``mean_data_actions`` (at the data's action),
    ``sigma_policy_actions`` / ``mean_policy_actions`` (at the agent's greedy action), and for
    discrete actions ``sigma_other_actions`` / ``mean_other_actions`` (every action but the
    data's, averaged) and ``policy_matches_data`` (fraction of states where they agree); for
    continuous actions ``sigma_random_actions`` / ``mean_random_actions`` (at an action drawn
    uniformly from [-1, 1]^d a state, seeded: the box pebl's continuous policies act in, far
    from the data's actions on narrow data) and ``policy_data_distance`` (the squared
    difference between the agent's and the data's action, averaged over the action's
    dimensions and the states: PEBL SAC's training metric ``action_gap``). Where the
    algorithm splits each head's value into its trained head and its randomized prior
    (``value_parts``: PEBL DDQN), ``sigma_data_actions_heads`` and ``sigma_data_actions_priors``
    are the spreads over heads of those two terms at the data's actions: a spread that is
    mostly the priors' is noise the training never shaped, one that is the heads' is
    disagreement the data left open. Where the algorithm has a support filter (``behaviour``:
    PEBL DDQN with ``support_threshold`` > 0), ``filter_allowed_actions`` is the mean number
    of actions it allows, ``filter_allows_data_action`` the share of states where it allows
    the data's action, and ``behaviour_data_action_probability`` the behaviour model's mean
    probability of the data's action: near 1 on data with random actions, the model has
    memorised the logged draws (an epsilon-greedy policy over A actions gives its own
    actions (1 - eps + eps/A)^2 + (A - 1)(eps/A)^2 on average).
    """
    probe = algo.value(data.observations[:1], data.actions[:1])
    if probe is None or probe.std is None:
        raise PeblError(
            f"{getattr(algo, 'name', 'this algorithm')}: has no value ensemble "
            "(ensemble-stats needs pebl_ddqn, pebl_ddqn_frozen or pebl_sac)"
        )
    g = torch.Generator().manual_seed(seed)
    index = torch.randint(len(data), (min(states, len(data)),), generator=g)
    discrete = not data.actions.is_floating_point()
    if discrete and not n_actions:
        raise PeblError("ensemble-stats: discrete actions need the action-set size")
    sums: dict[str, list[Tensor]] = {}

    def add(key: str, value: Tensor) -> None:
        sums.setdefault(key, []).append(value.reshape(-1))

    parts = getattr(algo, "value_parts", None)
    behaviour = getattr(algo, "behaviour", None)
    for rows in index.split(chunk):
        obs, action = data.observations[rows], data.actions[rows]
        at_data = algo.value(obs, action)
        if parts is not None:
            heads, priors = parts(obs, action)
            add("sigma_data_actions_heads", heads.std(0))
            add("sigma_data_actions_priors", priors.std(0))
        policy = algo.act(obs, deterministic=True)
        at_policy = algo.value(obs, policy)
        add("sigma_data_actions", at_data.std)
        add("mean_data_actions", at_data.mean)
        add("sigma_policy_actions", at_policy.std)
        add("mean_policy_actions", at_policy.mean)
        if discrete and n_actions:  # n_actions is set for discrete actions (checked above)
            for a in range(n_actions):
                other = action != a
                n_other = int(other.sum())
                est = algo.value(
                    obs[other], torch.full((n_other,), a, dtype=action.dtype, device=action.device)
                )
                add("sigma_other_actions", est.std)
                add("mean_other_actions", est.mean)
            add("policy_matches_data", (policy == action).float())
            model = behaviour(obs) if behaviour is not None else None
            if model is not None:
                probs, allowed = model
                at = action.view(-1, 1)
                add("filter_allowed_actions", allowed.float().sum(-1))
                add("filter_allows_data_action", allowed.gather(1, at).float())
                add("behaviour_data_action_probability", probs.gather(1, at))
        if not discrete:
            uniform = torch.rand(action.shape, generator=g, dtype=torch.float32) * 2 - 1
            at_random = algo.value(obs, uniform.to(action.device, action.dtype))
            add("sigma_random_actions", at_random.std)
            add("mean_random_actions", at_random.mean)
            add("policy_data_distance", ((policy - action) ** 2).mean(-1))
    out: dict[str, float | int] = {"states": len(index)}
    out.update({key: _mean(torch.cat(values)) for key, values in sums.items()})
    return out
