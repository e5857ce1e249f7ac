"""Policy evaluation on a batch of environments stepped in lockstep, with over-estimation.

Episode ``i`` always runs on an environment reset with seed ``seed + i``, whichever of the
``num_envs`` parallel environments it lands on, so results do not depend on ``num_envs``.
The policy is queried once per lockstep for all live environments (one batched forward).

Over-estimation (docs/results-layout.md): before each episode the agent's own estimate of
Q(s0, pi(s0)) is recorded (ensemble mean and lower bound for PEBL); after the episode its
discounted return G0 is computed; over-estimation = mean over episodes of (estimate - G0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from pebl.algos.base import Algorithm


class EpisodeSlots:
    """``episodes`` episodes run over a few environments in lockstep: episode ``i`` is reset
    with seed ``seed + i`` on whichever environment frees up first, so what an episode sees
    does not depend on how many environments there are. ``on_start(slot, episode)`` is called
    as each episode starts (the caller's per-episode state); the shared loop of
    :func:`evaluate` and ``pebl.ope.rollout_returns``."""

    def __init__(
        self,
        make_env: Callable[[], gym.Env],
        episodes: int,
        num_envs: int,
        seed: int,
        on_start: Callable[[int, int], None] | None = None,
    ) -> None:
        self.envs = [make_env() for _ in range(min(num_envs, episodes))]
        self.episodes, self.seed, self.on_start = episodes, seed, on_start
        self.episode: list[int | None] = [None] * len(self.envs)  # each slot's episode
        self.obs: list[Any] = [None] * len(self.envs)  # each slot's observation
        self.next_episode = 0
        for slot in range(len(self.envs)):
            self.start(slot)

    def start(self, slot: int) -> None:
        """Start the next episode on ``slot``, or leave it empty when none is left."""
        if self.next_episode >= self.episodes:
            self.episode[slot] = None
            return
        self.episode[slot] = ep = self.next_episode
        self.obs[slot], _ = self.envs[slot].reset(seed=self.seed + ep)
        self.next_episode += 1
        if self.on_start is not None:
            self.on_start(slot, ep)

    def live(self) -> list[tuple[int, int]]:
        """(slot, episode) of every slot with an episode running."""
        return [(s, e) for s, e in enumerate(self.episode) if e is not None]

    def observations(self, live: list[tuple[int, int]]) -> Tensor:
        return torch.as_tensor(np.stack([self.obs[s] for s, _ in live]))

    def step(self, slot: int, action: Any) -> tuple[float, bool, bool]:
        """Step ``slot``'s environment: (reward, terminated, truncated)."""
        self.obs[slot], reward, term, trunc, _ = self.envs[slot].step(action)
        return float(reward), bool(term), bool(trunc)

    def close(self) -> None:
        for env in self.envs:
            env.close()


@dataclass
class EvalResult:
    returns: list[float]
    lengths: list[int]
    discounted_returns: list[float]
    truncated: list[bool]
    value_mean: list[float] = field(default_factory=list)  # Q(s0, a0) or ensemble mean
    value_lower: list[float] = field(default_factory=list)  # ensemble lower bound (PEBL)

    @property
    def episodes(self) -> int:
        return len(self.returns)

    def summary(self) -> dict:
        g0 = np.asarray(self.discounted_returns)
        over: dict[str, float | None] | None = None
        if self.value_mean:
            gap = np.asarray(self.value_mean) - g0
            over = {"mean": float(gap.mean())}
            # over the episodes only: the spread across training seeds is the results' to show
            over["mean_stderr"] = (
                float(gap.std(ddof=1) / np.sqrt(len(gap))) if len(gap) > 1 else None
            )
            over["lower_bound"] = (
                float(np.mean(np.asarray(self.value_lower) - g0)) if self.value_lower else None
            )
            over["value_estimate_mean"] = float(np.mean(self.value_mean))
            over["discounted_return_mean"] = float(g0.mean())
        return {
            "episodes": self.episodes,
            "return_mean": float(np.mean(self.returns)),
            "return_std": float(np.std(self.returns)),
            "length_mean": float(np.mean(self.lengths)),
            "truncated_episodes": int(np.sum(self.truncated)),
            "overestimation": over,
        }


def evaluate(
    algo: Algorithm,
    make_env: Callable[[], gym.Env],
    episodes: int,
    seed: int,
    num_envs: int = 16,
    gamma: float = 0.99,
) -> EvalResult:
    """Run ``episodes`` deterministic-policy episodes; see the module docstring."""
    algo.train_mode(False)
    device = algo.device
    res = EvalResult([0.0] * episodes, [0] * episodes, [0.0] * episodes, [False] * episodes)
    want_values = True
    value_mean = [0.0] * episodes
    value_lower: list[float | None] = [None] * episodes
    slots_n = min(num_envs, episodes)
    discount = [1.0] * slots_n
    first_step = [False] * slots_n

    def on_start(slot: int, episode: int) -> None:
        discount[slot], first_step[slot] = 1.0, True

    slots = EpisodeSlots(make_env, episodes, num_envs, seed, on_start)
    while live := slots.live():
        batch = slots.observations(live).to(device)
        with torch.no_grad():
            actions = algo.act(batch, deterministic=True)
            firsts = [i for i, (s, _) in enumerate(live) if first_step[s]]
            if firsts and want_values:
                idx = torch.tensor(firsts, device=device)
                est = algo.value(batch[idx], actions[idx])
                if est is None:
                    want_values = False
                else:
                    for j, i in enumerate(firsts):
                        ep = live[i][1]
                        value_mean[ep] = float(est.mean[j])
                        if est.lower is not None:
                            value_lower[ep] = float(est.lower[j])
        actions_np = actions.cpu().numpy()
        for i, (s, ep) in enumerate(live):
            first_step[s] = False
            reward, term, trunc = slots.step(s, actions_np[i])
            res.returns[ep] += reward
            res.discounted_returns[ep] += discount[s] * reward
            res.lengths[ep] += 1
            discount[s] *= gamma
            if term or trunc:
                res.truncated[ep] = trunc and not term
                slots.start(s)
    slots.close()
    if want_values:
        res.value_mean = value_mean
        lowers = [v for v in value_lower if v is not None]
        if len(lowers) == len(value_lower):
            res.value_lower = lowers
    algo.train_mode(True)
    return res
