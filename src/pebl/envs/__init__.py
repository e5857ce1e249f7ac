"""Environments: MinAtar (discrete), maze2d and MuJoCo locomotion (continuous)."""

from pebl.envs.minatar import DEFAULT_EVAL_STEP_CAP, GAMES, MinAtarEnv, make_minatar

__all__ = ["GAMES", "MinAtarEnv", "make_minatar", "make_env", "env_spaces"]


def make_env(env_id: str, max_episode_steps: int | None = None):
    """Make an evaluation environment from a pebl id: ``minatar:<game>``,
    ``maze2d:<umaze|medium|large>[-dense]`` or ``mujoco:<halfcheetah|hopper|walker2d>``.

    ``max_episode_steps=None`` takes the family's evaluation limit: 10 000 steps for MinAtar
    (which has none of its own), D4RL's 300 / 600 / 800 for maze2d, 1000 for locomotion.
    """
    from pebl.errors import PeblError

    family, _, name = env_id.partition(":")
    if family == "minatar":
        cap = DEFAULT_EVAL_STEP_CAP if max_episode_steps is None else max_episode_steps
        return make_minatar(name, max_episode_steps=cap)
    if family == "maze2d":
        from pebl.envs.maze2d import make_maze2d_from_id

        return make_maze2d_from_id(name, max_episode_steps)
    if family == "mujoco":
        from pebl.envs.locomotion import make_locomotion

        return make_locomotion(name, max_episode_steps)
    raise PeblError(
        f"unknown environment {env_id!r}; valid: minatar:<{'|'.join(GAMES)}>, "
        "maze2d:<umaze|medium|large>[-dense], mujoco:<halfcheetah|hopper|walker2d>"
    )


def env_spaces(env_id: str) -> tuple[tuple[int, ...], int]:
    """Observation shape and action size: the number of actions (discrete) or the action
    dimension (continuous, actions in [-1, 1])."""
    import gymnasium as gym

    env = make_env(env_id)
    space = env.action_space
    size = int(space.n) if isinstance(space, gym.spaces.Discrete) else int(space.shape[0])
    env.close()
    return tuple(env.observation_space.shape), size
