"""MuJoCo locomotion (HalfCheetah, Hopper, Walker2d) as Gymnasium environments, ids
``mujoco:<halfcheetah|hopper|walker2d>``.

Version: Gymnasium's ``-v4`` environments, whose dynamics and observations are those of the
``-v3`` environments D4RL's ``-v2`` data sets were collected on (same XML models, same
observation layout: 17 / 11 / 17 dimensions, positions without the x coordinate, then
velocities). ``-v5`` changed models and defaults, so pebl uses ``-v4`` with the pinned
``mujoco``; it warns that it is deprecated, which is silenced here. Episodes last at most 1000
steps (a time limit, stored as a timeout, not a terminal); Hopper and Walker2d also end when
the body falls (a terminal).
"""

from __future__ import annotations

import warnings

import gymnasium as gym

from pebl.errors import PeblError

TASKS = {"halfcheetah": "HalfCheetah", "hopper": "Hopper", "walker2d": "Walker2d"}
VERSION = "v4"
MAX_EPISODE_STEPS = 1000


def gym_id(task: str) -> str:
    if task not in TASKS:
        raise PeblError(f"unknown locomotion task {task!r}; choose from {', '.join(TASKS)}")
    return f"{TASKS[task]}-{VERSION}"


def make_locomotion(task: str, max_episode_steps: int | None = None) -> gym.Env:
    """The Gymnasium environment of ``task`` with its 1000-step limit (or ``max_episode_steps``),
    which it also states as ``max_episode_steps`` like pebl's other environments."""
    limit = max_episode_steps or MAX_EPISODE_STEPS
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # -v4's deprecation notice: chosen on purpose, see above
        env = gym.make(gym_id(task), max_episode_steps=limit)
    env.max_episode_steps = limit
    return env
