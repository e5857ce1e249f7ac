"""Epsilon-greedy MinAtar data sets from a DQN expert (docs/data.md, after Buckman et al. 2020).

One continuous stream of ``steps`` environment steps: at every step draw u ~ U[0, 1); a uniformly
random action when u <= epsilon (epsilon = 0 never acts randomly, epsilon = 1 always does), the
expert's greedy action otherwise. The environment's own episode end is stored as a terminal and
the true last observation as the next observation; episodes longer than ``step_cap`` are cut
and stored as timeouts. The stream is deterministic given ``seed``.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from pebl.collect.dqn_expert import ExpertQNetwork
from pebl.data import Transitions
from pebl.envs.minatar import DEFAULT_EVAL_STEP_CAP, make_minatar
from pebl.errors import PeblError


def generate_epsilon_greedy(
    expert: ExpertQNetwork,
    game: str,
    epsilon: float,
    steps: int = 50_000,
    seed: int = 0,
    sticky_action_prob: float = 0.1,
    step_cap: int = DEFAULT_EVAL_STEP_CAP,
    progress: bool = False,
) -> Transitions:
    if not 0.0 <= epsilon <= 1.0:
        raise PeblError(f"epsilon must be in [0, 1], got {epsilon}")
    if steps <= 0:
        raise PeblError(f"steps must be positive, got {steps}")
    env = make_minatar(game, sticky_action_prob, max_episode_steps=step_cap)
    rng = np.random.default_rng(seed)
    shape = env.observation_space.shape
    n_actions = int(env.action_space.n)
    observations = np.zeros((steps, *shape), dtype=bool)
    next_observations = np.zeros((steps, *shape), dtype=bool)
    actions = np.zeros(steps, dtype=np.int64)
    rewards = np.zeros(steps, dtype=np.float32)
    terminals = np.zeros(steps, dtype=bool)
    timeouts = np.zeros(steps, dtype=bool)
    episode_returns: list[float] = []
    ep_ret = 0.0
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    for t in tqdm(range(steps), disable=not progress, desc=f"{game} eps={epsilon}"):
        # Both draws happen every step so the random stream does not depend on the expert.
        u, random_action = rng.random(), int(rng.integers(n_actions))
        if u <= epsilon:
            action = random_action
        else:
            with torch.no_grad():
                action = int(expert(torch.as_tensor(obs).unsqueeze(0)).argmax(-1)[0])
        next_obs, reward, term, trunc, _ = env.step(action)
        observations[t], next_observations[t] = obs, next_obs
        actions[t], rewards[t], terminals[t], timeouts[t] = action, reward, term, trunc
        ep_ret += reward
        if term or trunc:
            episode_returns.append(ep_ret)
            ep_ret = 0.0
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
        else:
            obs = next_obs
    attrs = {
        "env": f"minatar:{game}",
        "epsilon": float(epsilon),
        "seed": int(seed),
        "steps": int(steps),
        "sticky_action_prob": float(sticky_action_prob),
        "step_cap": int(step_cap),
        "completed_episodes": len(episode_returns),
        "episode_return_mean": float(np.mean(episode_returns)) if episode_returns else None,
        "recipe": "pebl epsilon-greedy v1 (docs/data.md)",
    }
    return Transitions.from_numpy(
        observations=observations,
        actions=actions,
        rewards=rewards,
        terminals=terminals,
        timeouts=timeouts,
        next_observations=next_observations,
        attrs=attrs,
    )
