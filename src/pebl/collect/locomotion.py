"""D4RL-style MuJoCo locomotion data sets from pebl's own SAC runs (``pebl.collect.sac_online``).

Ids ``mujoco:<task>-<kind>``, task in halfcheetah / hopper / walker2d, kind:

* ``random``: a randomly initialised SAC actor (seeded), actions sampled from it;
* ``medium``: the medium policy (a snapshot at about a third of the expert's return), sampled;
* ``expert``: the chosen expert (the best of the run's late actors), sampled;
* ``medium-replay``: the SAC run's own transitions up to the medium snapshot, replayed from its
  committed action-log prefix (``medium_replay.npz``, with its ``.partNN.npz`` files where it is
  long; else the run's whole ``trajectory.npz``)
  in collection order, incomplete last episode dropped.

The sampled kinds roll 1M transitions (``size``) of complete episodes: episodes of at most 1000
steps from ``num_envs`` environments in lockstep, each reset with a seed drawn from the data
set's seed, actions ``tanh(mean + std * noise)`` from the stochastic policy (as D4RL's), and the
episodes kept whole, in the order they finish, until the next would pass ``size`` (so a data set
holds up to 999 transitions fewer than ``size``). A time-limit end is a timeout, a fall a
terminal (never both). Files use D4RL's key names; the metadata names the policy file (and its
SHA-256), the seed, the Gymnasium env id and the versions.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from tqdm import tqdm

from pebl.collect.sac_online import (
    ReplayBuffer,
    load_actor,
    read_action_log,
    rebuild_medium_replay_log,
    replay_trajectory,
)
from pebl.data import Transitions
from pebl.envs.locomotion import TASKS, gym_id, locomotion_dims, make_locomotion
from pebl.errors import PeblError
from pebl.nets.policies import SquashedGaussianActor

KINDS = ("random", "medium", "medium-replay", "expert")
DEFAULT_SIZE = 1_000_000


def parse_locomotion_name(name: str) -> tuple[str, str]:
    """``hopper-medium-replay`` -> ``("hopper", "medium-replay")``."""
    task, _, kind = name.partition("-")
    if task not in TASKS or kind not in KINDS:
        raise PeblError(
            f"unknown locomotion data set {name!r}; valid: <{'|'.join(TASKS)}>-<{'|'.join(KINDS)}>"
        )
    return task, kind


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@torch.no_grad()
def roll_episodes(
    actor: SquashedGaussianActor,
    task: str,
    size: int,
    seed: int,
    num_envs: int = 16,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Complete episodes of the stochastic ``actor`` until the next would pass ``size``."""
    envs = [make_locomotion(task) for _ in range(num_envs)]
    seeds = np.random.default_rng(seed)
    noise_gen = torch.Generator().manual_seed(seed)
    episodes: list[dict[str, list]] = []
    total = 0
    obs = np.stack([e.reset(seed=int(seeds.integers(2**31 - 1)))[0] for e in envs])
    running: list[dict[str, list]] = [
        {"o": [], "a": [], "r": [], "d": [], "t": [], "n": []} for _ in envs
    ]
    bar = tqdm(total=size, disable=not progress, desc=f"{task} data", mininterval=2.0)
    while True:
        mean, log_std = actor(torch.as_tensor(obs, dtype=torch.float32))
        noise = torch.randn(mean.shape, generator=noise_gen)
        actions = torch.tanh(mean + log_std.exp() * noise).numpy()
        for i, env in enumerate(envs):
            next_obs, reward, term, trunc, _ = env.step(actions[i])
            ep = running[i]
            ep["o"].append(obs[i].copy())  # obs[i] is overwritten below
            ep["a"].append(actions[i])
            ep["r"].append(reward)
            ep["d"].append(term)
            ep["t"].append(trunc and not term)
            ep["n"].append(next_obs)
            obs[i] = next_obs
            if term or trunc:
                if total + len(ep["r"]) > size:
                    bar.close()
                    return _stack(episodes)
                episodes.append(ep)
                total += len(ep["r"])
                bar.update(len(ep["r"]))
                running[i] = {"o": [], "a": [], "r": [], "d": [], "t": [], "n": []}
                obs[i] = env.reset(seed=int(seeds.integers(2**31 - 1)))[0]


def _stack(episodes: list[dict[str, list]]) -> dict[str, np.ndarray]:
    def cat(key: str, dtype) -> np.ndarray:
        return np.concatenate([np.asarray(ep[key], dtype=dtype) for ep in episodes])

    return {
        "observations": cat("o", np.float32),
        "actions": cat("a", np.float32),
        "rewards": cat("r", np.float32),
        "terminals": cat("d", bool),
        "timeouts": cat("t", bool),
        "next_observations": cat("n", np.float32),
    }


def episode_returns(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Undiscounted return of each episode (``ends``: terminal or timeout flags)."""
    bounds = np.flatnonzero(ends) + 1
    return np.array(
        [seg.sum(dtype=np.float64) for seg in np.split(rewards, bounds) if len(seg)],
        dtype=np.float64,
    )[: len(bounds)]


def discounted_returns_to_go(rewards: np.ndarray, ends: np.ndarray, gamma: float) -> np.ndarray:
    """Each transition's discounted return to the end of its episode, ``G_t = r_t + gamma
    G_{t+1}`` (float64), the data in file order, episodes ending at ``ends`` (terminal or
    timeout flags; a final episode without one ends with the data). At a timeout the episode
    was cut, so there ``G`` is a lower bound of the return the policy would have gone on to.
    The recursion itself, row by row (0.7 s over hopper-medium's 1M rows here; once per data
    set): exact for episodes of any length, where a cumulative sum rescaled by gamma^-t loses
    its digits past ~1 000 steps."""
    returns, acc = [], 0.0
    flags = np.asarray(ends, dtype=bool).tolist()
    for r, end in zip(
        reversed(np.asarray(rewards, np.float64).tolist()), reversed(flags), strict=True
    ):
        acc = r + (0.0 if end else gamma * acc)
        returns.append(acc)
    return np.array(returns[::-1], dtype=np.float64)


def medium_replay(run_dir: Path, task: str, medium_step: int) -> dict[str, np.ndarray]:
    """The SAC run's first ``medium_step`` transitions, replayed from its action log
    (``medium_replay.npz``, the committed prefix, else the run's whole ``trajectory.npz``); the
    incomplete last episode is dropped. With the run's logged episode returns (in
    ``medium_replay.npz``) every replayed episode must score what training did, or the replay
    is refused (another MuJoCo build, a damaged log)."""

    log_path = run_dir / "medium_replay.npz"
    if not log_path.is_file():
        log_path = run_dir / "trajectory.npz"
    if not log_path.is_file() and (run_dir / "state.pt").is_file():
        log_path = rebuild_medium_replay_log(run_dir)  # rerun the run's start (hours)
    if not log_path.is_file():
        raise PeblError(
            f"{run_dir}: no medium_replay.npz, trajectory.npz or state.pt (the SAC run's "
            "action log, which medium-replay is replayed from, or its checkpoint)"
        )
    actions, arrays = read_action_log(log_path)
    seeds, logged = arrays["seeds"], arrays.get("episode_returns")
    if len(actions) < medium_step:
        raise PeblError(
            f"{log_path}: {len(actions)} logged steps, fewer than the medium "
            f"snapshot's {medium_step}"
        )
    env = make_locomotion(task)
    obs_dim, act_dim = locomotion_dims(env)
    buffer = ReplayBuffer(medium_step, obs_dim, act_dim)
    try:
        _, returns = replay_trajectory(task, actions[:medium_step], seeds, buffer)
    except IndexError:
        raise PeblError(f"{log_path}: fewer episode seeds than the logged episodes") from None
    if logged is not None and not np.array_equal(returns, logged[: len(returns)]):
        raise PeblError(
            f"{log_path}: the replayed episodes do not score what training logged; another "
            "MuJoCo build or a damaged log"
        )
    ends = (buffer.terminals + buffer.timeouts).numpy() > 0
    keep = int(np.flatnonzero(ends)[-1]) + 1 if ends.any() else 0
    return {
        "observations": buffer.observations[:keep].numpy(),
        "actions": buffer.actions[:keep].numpy(),
        "rewards": buffer.rewards[:keep].numpy(),
        "terminals": buffer.terminals[:keep].numpy() > 0,
        "timeouts": buffer.timeouts[:keep].numpy() > 0,
        "next_observations": buffer.next_observations[:keep].numpy(),
    }


def generate_locomotion(
    name: str, seed: int, policy_dir: str | Path, size: int = DEFAULT_SIZE, progress: bool = True
) -> Transitions:
    """The data set ``mujoco:<name>`` from the policies in ``policy_dir`` (``expert.pt``,
    ``medium.pt``; medium-replay: the run's action log, ``medium_replay.npz``)."""
    import gymnasium
    import mujoco

    from pebl.envs.scores import normalized_score

    task, kind = parse_locomotion_name(name)
    policy_dir = Path(policy_dir)
    start = time.time()
    policy_file: Path | None = None
    meta: dict = {}
    if kind == "medium-replay":
        policy_file = policy_dir / "medium.pt"
        _, meta = load_actor(policy_file)
        arrays = medium_replay(policy_dir, task, int(meta["step"]))
    else:
        if kind == "random":
            env = make_locomotion(task)
            torch.manual_seed(seed)
            actor = SquashedGaussianActor(*locomotion_dims(env), (256, 256), "relu").eval()
        else:
            policy_file = policy_dir / f"{kind}.pt"
            actor, meta = load_actor(policy_file)
        arrays = roll_episodes(actor, task, size, seed, progress=progress)
    returns = episode_returns(arrays["rewards"], arrays["terminals"] | arrays["timeouts"])
    mean_return = float(returns.mean()) if len(returns) else None
    attrs = {
        "env": f"mujoco:{task}",
        "env_version": gym_id(task),
        "dataset": f"{task}-{kind}",
        "kind": kind,
        "seed": seed,
        "recipe": "D4RL locomotion (pebl.collect.locomotion)",
        "policy": None if policy_file is None else str(policy_file),
        "policy_sha256": None if policy_file is None else file_sha256(policy_file),
        "policy_step": meta.get("step"),
        "episodes": len(returns),
        "episode_return_mean": mean_return,
        "normalized_score": (
            None if mean_return is None else normalized_score(f"mujoco:{task}", mean_return)
        ),
        "gymnasium_version": gymnasium.__version__,
        "mujoco_version": mujoco.__version__,
        "generation_seconds": round(time.time() - start, 1),
    }
    # Any: the arrays are only Transitions' fields, none of its infos or attrs
    return Transitions.from_numpy(**cast(dict[str, Any], arrays), attrs=attrs)
