"""Online SAC on MuJoCo locomotion: the expert and medium policies of pebl's D4RL-style data sets.

D4RL's locomotion data came from SAC agents (rlkit) trained online: "expert" is the trained
agent, "medium" a snapshot at about a third of the expert's return, "medium-replay" the replay
buffer of the medium agent's own training run, everything it collected until that snapshot.
pebl regenerates that recipe with pebl's own SAC (``pebl.algos.sac``, the same maths), in its
online configuration:

* networks: tanh-Gaussian actor and twin critics, MLP 256-256 ReLU (rlkit's and D4RL's);
* Adam 3e-4 for actor, critics and temperature; batch 256; gamma 0.99; Polyak tau 0.005;
  squared TD error; no gradient clipping; temperature learnt from 1 towards entropy -|A|;
* ``random_steps`` (10 000) uniform random actions first, then one update per environment step
  on a batch drawn uniformly from everything collected so far (the buffer keeps every
  transition: 1M steps fit, and medium-replay needs them all);
* every ``eval_every`` steps (10 000): the deterministic policy ``tanh(mean)`` is evaluated
  over ``eval_episodes`` episodes (10); its actor is saved as a snapshot while its return is
  inside ``snapshot_window`` (the medium candidates) and from ``CANDIDATES_FROM`` of the run on
  (the expert's candidates), so both can be chosen once the run ends.

Exact resume: the run directory holds ``state.pt`` (networks, optimizers, random streams,
counters, the learning curve: ~3 MB) and ``trajectory.npz``, the actions taken and each
episode's reset seed (4 bytes per action dimension per step: 12-24 MB at 1M steps; the actions
in part files of at most 3 MiB beside it, :func:`save_action_log`, so that the whole
checkpoint can be committed and a run resumes from a clean checkout). Written at
the first episode end after every ``checkpoint_every`` steps, the log first (a run killed
between the two writes resumes from the log's head up to ``state.pt``'s step); on resume the
buffer is rebuilt by replaying the logged actions through the environment (MuJoCo is
deterministic: the replayed rewards must match the logged ones, or the resume is refused), so
the run continues bit for bit as if never stopped. The same replay regenerates medium-replay,
from ``medium_replay.npz``: the log's prefix up to the medium snapshot, written when the run
ends and committed (in parts under 4 MiB where it is longer: :func:`save_action_log`).
``history.json`` is the learning curve; ``metrics.csv`` and ``tb/`` (TensorBoard) the training
metrics (``pebl.trainlog``, as ``pebl train`` writes them); ``snapshots/`` the actors evaluated
inside ``snapshot_window`` (fractions of D4RL's expert reference return), where the medium
policy is chosen from, and every actor evaluated in the last
``1 - CANDIDATES_FROM`` of the run (the expert's candidates).

The expert is chosen, not just the last actor. Online SAC's 10-episode evaluations swing by a
third from one evaluation to the next late in training (hopper: 2 392 to 3 342 between 420k and
490k steps), so the final actor can be one of the poor ones. When the run ends, every candidate
(the late snapshots and the final actor) is evaluated anew over ``SELECT_EPISODES`` episodes
whose reset seeds no training evaluation used, and the best mean becomes ``expert.pt``
(``expert.json`` lists every candidate; ``final.pt`` is the last actor). The choice uses the
simulator only, as D4RL's online agents did; the data set's own return, measured afterwards on
1M fresh transitions, is the unbiased number. The medium snapshot is then the one nearest a
third of the chosen expert's re-evaluated return.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from pebl.algos.sac import SAC, SACConfig
from pebl.data import Batch
from pebl.envs.locomotion import TASKS, gym_id, locomotion_dims, make_locomotion
from pebl.errors import PeblError
from pebl.io import atomic_path, load_torch, save_torch, write_json
from pebl.nets.policies import SquashedGaussianActor
from pebl.speed import SpeedOptions
from pebl.trainlog import TrainingLog

KIND = "pebl-sac-online"
CANDIDATES_FROM = 0.8  # the actors evaluated in the last 20 % of the run are expert candidates
SELECT_EPISODES = 50  # fresh evaluation episodes per candidate when choosing the expert
SELECT_SEED = 2_000_000_000  # their reset seeds (training evaluations use 1_000_000 + step)
# An action log (the run's whole log or the medium-replay prefix) whose actions take more raw
# bytes than this is stored in parts: every committed file stays under 4 MiB, which public
# repository snapshots still carry.
LOG_PART_BYTES = 3 * 1024 * 1024


@dataclass(frozen=True)
class OnlineSACConfig:
    task: str = "hopper"
    total_steps: int = 1_000_000
    random_steps: int = 10_000
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    eval_every: int = 10_000
    eval_episodes: int = 10
    checkpoint_every: int = 5_000  # not compared on resume: any schedule resumes exactly
    log_every: int = 1_000
    snapshot_window: tuple[float, float] = (0.15, 0.6)
    seed: int = 0

    def validate(self) -> None:
        if self.task not in TASKS:
            raise PeblError(
                f"unknown locomotion task {self.task!r}; choose from {', '.join(TASKS)}"
            )
        for name in (
            "total_steps",
            "batch_size",
            "eval_every",
            "eval_episodes",
            "checkpoint_every",
            "log_every",
        ):
            if getattr(self, name) <= 0:
                raise PeblError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.random_steps < 0 or not 0 < self.learning_rate < 1:
            raise PeblError("random_steps must be >= 0 and learning_rate in (0, 1)")
        if not 0 < self.gamma <= 1 or not 0 < self.tau <= 1:
            raise PeblError("gamma and tau must be in (0, 1]")

    def to_json(self) -> str:
        """The configuration a checkpoint stores and a resume compares."""
        return json.dumps(asdict(self), sort_keys=True)

    def sac_config(self) -> SACConfig:
        return SACConfig(
            hidden=self.hidden,
            actor_hidden=self.hidden,
            activation="relu",
            critic_learning_rate=self.learning_rate,
            actor_learning_rate=self.learning_rate,
            alpha_learning_rate=self.learning_rate,
            batch_size=self.batch_size,
            gamma=self.gamma,
            tau=self.tau,
            grad_clip=None,
            td_loss="mse",
        )


class ReplayBuffer:
    """Every transition in collection order, as preallocated float32 tensors (never
    overwritten: medium-replay is its prefix). Not checkpointed: rebuilt from the action log."""

    FIELDS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.size = 0
        self.observations = torch.zeros(capacity, obs_dim)
        self.next_observations = torch.zeros(capacity, obs_dim)
        self.actions = torch.zeros(capacity, act_dim)
        self.rewards = torch.zeros(capacity)
        self.terminals = torch.zeros(capacity)
        self.timeouts = torch.zeros(capacity)

    def add(self, obs, action, reward, terminal, timeout, next_obs) -> None:
        i = self.size
        self.observations[i] = torch.as_tensor(obs)
        self.actions[i] = action
        self.rewards[i], self.terminals[i], self.timeouts[i] = reward, terminal, timeout
        self.next_observations[i] = torch.as_tensor(next_obs)
        self.size += 1

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        idx = torch.randint(self.size, (batch_size,), generator=generator)
        return Batch(
            obs=self.observations[idx],
            action=self.actions[idx],
            reward=self.rewards[idx],
            terminal=self.terminals[idx],
            next_obs=self.next_observations[idx],
        )


def save_policy(path: Path, actor_state: dict, cfg: OnlineSACConfig, meta: dict) -> None:
    """A locomotion policy file: the actor only (what acting needs), with its provenance."""
    save_torch(
        path,
        {
            "kind": KIND,
            "task": cfg.task,
            "env": gym_id(cfg.task),
            "hidden": list(cfg.hidden),
            "actor": actor_state,
            "meta_json": json.dumps({"config": asdict(cfg), **meta}),
        },
    )


def load_actor(path: str | Path) -> tuple[SquashedGaussianActor, dict]:
    """A policy file written by the collector (``expert.pt``, ``medium.pt``, snapshots)."""
    blob = load_torch(path, "policy")
    if not isinstance(blob, dict) or blob.get("kind") != KIND:
        raise PeblError(f"policy {path}: not a locomotion policy file of pebl's SAC collector")
    state = blob["actor"]
    weights = [v for k, v in state.items() if k.endswith("weight")]
    obs_dim, act_dim = weights[0].shape[1], weights[-1].shape[0] // 2
    actor = SquashedGaussianActor(obs_dim, act_dim, tuple(blob["hidden"]), "relu")
    actor.load_state_dict(state)
    return actor.eval(), json.loads(blob["meta_json"])


def _history_rate(run_dir: Path) -> float | None:
    try:
        history = json.loads((run_dir / "history.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(history, list):
        return None
    rates = []
    for a, b in zip(history[:-1], history[1:], strict=True):
        try:
            dt = float(b["elapsed_s"]) - float(a["elapsed_s"])
            ds = int(b["step"]) - int(a["step"])
        except (KeyError, TypeError, ValueError):
            continue
        if dt > 0 and ds > 0:  # one process's consecutive evaluations (a resume restarts at 0)
            rates.append(dt / ds)
    return float(np.median(rates[-20:])) if rates else None


def seconds_per_step(run_dir: str | Path) -> float | None:
    """Wall seconds per environment step of a collector run (``pebl queue --status --hours``),
    from its ``history.json``: the median over the last 20 pairs of consecutive evaluations one
    process wrote (``elapsed_s`` counts from the process's start); for a run with no such
    history yet, the median of the other runs' beside it (the other tasks' experts); None
    where none has one."""
    run_dir = Path(run_dir)
    own = _history_rate(run_dir)
    if own is not None:
        return own
    others = [
        rate
        for path in sorted(run_dir.parent.glob("*/history.json"))
        if path.parent != run_dir and (rate := _history_rate(path.parent)) is not None
    ]
    return float(np.median(others)) if others else None


@torch.no_grad()
def evaluate_policy(actor, task: str, episodes: int, seed: int) -> list[float]:
    """Undiscounted returns of the deterministic policy ``tanh(mean)``, one env, in sequence;
    episode i reset with ``seed + i``."""
    env = make_locomotion(task)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            action = actor.mode(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0]
            obs, reward, term, trunc, _ = env.step(action.numpy())
            total += float(reward)
            done = term or trunc
        returns.append(total)
    env.close()
    return returns


def replay_trajectory(
    task: str, actions: np.ndarray, seeds: np.ndarray, buffer: ReplayBuffer | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Step ``task`` through the logged ``actions``, resetting episode e with ``seeds[e]``;
    fills ``buffer`` (if given) and returns the rewards and the episode returns."""
    env = make_locomotion(task)
    rewards = np.zeros(len(actions), dtype=np.float64)
    returns, episode, total = [], 0, 0.0
    obs = env.reset(seed=int(seeds[0]))[0] if len(actions) else None
    for t, action in enumerate(actions):
        next_obs, reward, term, trunc, _ = env.step(action)
        rewards[t] = reward
        total += float(reward)
        if buffer is not None:
            buffer.add(
                obs,
                torch.from_numpy(action),
                float(reward),
                float(term),
                float(trunc and not term),
                next_obs,
            )
        obs = next_obs
        if term or trunc:
            returns.append(total)
            episode, total = episode + 1, 0.0
            if t + 1 < len(actions):
                obs = env.reset(seed=int(seeds[episode]))[0]
    env.close()
    return rewards, np.asarray(returns)


@dataclass
class SavedRun:
    """What a run directory's committed checkpoint holds (:func:`read_checkpoint`)."""

    step: int
    actions: np.ndarray  # float32 [step, act_dim]
    seeds: list[int]  # the reset seed of every episode started so far
    reward_sum: float  # the rewards' sum in step order: the replay's exactness check
    algo: dict
    sample_gen: torch.Tensor
    explore_gen: torch.Tensor
    history: list[dict]
    episode_returns: list[float]


def _json_list(ck: dict, key: str, where: Path) -> list:
    try:
        value = json.loads(ck[key])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise PeblError(f"{where}: field {key!r} missing or not JSON") from None
    if not isinstance(value, list):
        raise PeblError(f"{where}: field {key!r} is not a list")
    return value


def _compared(config_json: object) -> object:
    """The part of a stored configuration a resume must match: all but ``checkpoint_every``
    (how often a run saves itself changes none of its numbers)."""
    try:
        config = json.loads(config_json) if isinstance(config_json, str) else None
    except json.JSONDecodeError:
        return None
    if not isinstance(config, dict):
        return None
    return {k: v for k, v in config.items() if k != "checkpoint_every"}


def read_state(run_dir: Path, config_json: str, total_steps: int) -> dict:
    """Read and check ``state.pt`` of a run with configuration ``config_json`` (the log not
    read); anything missing, of the wrong type or inconsistent is a one-line error."""
    state_path = run_dir / "state.pt"
    ck = load_torch(state_path)
    if not isinstance(ck, dict) or ck.get("kind") != KIND:
        raise PeblError(f"{state_path}: not an online SAC checkpoint of pebl")
    if _compared(ck.get("config_json")) != _compared(config_json):
        raise PeblError(f"{run_dir}: holds a run with another configuration; use another --run-dir")
    step = ck.get("step")
    if not isinstance(step, int) or isinstance(step, bool) or not 0 <= step <= total_steps:
        raise PeblError(f"{state_path}: step {step!r} is not an integer in [0, {total_steps}]")
    for key in ("sample_gen", "explore_gen"):
        if not isinstance(ck.get(key), torch.Tensor) or ck[key].dtype != torch.uint8:
            raise PeblError(f"{state_path}: field {key!r} missing or not a random-stream state")
    if not isinstance(ck.get("algo"), dict):
        raise PeblError(f"{state_path}: field 'algo' missing or not the networks' state")
    history = _json_list(ck, "history_json", state_path)
    episode_returns = _json_list(ck, "episode_returns_json", state_path)
    if not all(isinstance(h, dict) and isinstance(h.get("step"), int) for h in history):
        raise PeblError(f"{state_path}: 'history_json' holds entries without a step")
    if not all(isinstance(r, int | float) and not isinstance(r, bool) for r in episode_returns):
        raise PeblError(f"{state_path}: 'episode_returns_json' holds non-numbers")
    return {**ck, "history": history, "episode_returns": episode_returns}


def read_checkpoint(run_dir: Path, config_json: str, total_steps: int, act_dim: int) -> SavedRun:
    """Read and check ``state.pt`` + ``trajectory.npz`` of a run with configuration
    ``config_json``; anything missing, of the wrong type or inconsistent is a one-line error."""
    ck = read_state(run_dir, config_json, total_steps)
    step, log_path = ck["step"], run_dir / "trajectory.npz"
    if not log_path.is_file():
        raise PeblError(
            f"{log_path}: missing (the action log the checkpoint resumes from; without it the "
            "run cannot resume exactly: --end-at-checkpoint ends it where it is)"
        )
    actions, arrays = read_action_log(log_path)
    seeds = arrays["seeds"]
    if "reward_sum" not in arrays:
        raise PeblError(f"{log_path}: no array 'reward_sum' in the action log")
    reward_sum = arrays["reward_sum"]
    if len(actions) > step and "episodes_started" in ck:
        # the log is written first: a kill before the checkpoint's own write leaves a log
        # that runs ahead of it, whose head up to the checkpoint's step is the checkpoint's
        started, kept_sum, state_path = (
            ck["episodes_started"],
            ck.get("reward_sum"),
            run_dir / "state.pt",
        )
        if not isinstance(started, int) or not 0 <= started <= len(seeds):
            raise PeblError(f"{state_path}: 'episodes_started' {started!r} does not fit its log")
        if not isinstance(kept_sum, float):
            raise PeblError(f"{state_path}: 'reward_sum' missing or not a number")
        actions, seeds, reward_sum = actions[:step], seeds[:started], np.asarray(kept_sum)
    if actions.dtype != np.float32 or actions.shape != (step, act_dim):
        raise PeblError(
            f"{log_path}: actions {actions.dtype} {list(actions.shape)} for a checkpoint at "
            f"step {step}; expected float32 [{step}, {act_dim}]"
        )
    if not np.isfinite(actions).all() or np.abs(actions).max(initial=0.0) > 1.0:
        raise PeblError(f"{log_path}: actions outside [-1, 1] or not finite")
    if seeds.dtype != np.int64 or seeds.ndim != 1 or (step and len(seeds) == 0):
        raise PeblError(f"{log_path}: seeds must be a 1-D int64 array (one per episode)")
    if reward_sum.shape != () or not np.isfinite(reward_sum):
        raise PeblError(f"{log_path}: reward_sum must be one finite number")
    return SavedRun(
        step,
        actions,
        seeds.tolist(),
        float(reward_sum),
        ck["algo"],
        ck["sample_gen"],
        ck["explore_gen"],
        ck["history"],
        ck["episode_returns"],
    )


class RerunDiverged(Exception):
    """A rerun (``train_online_sac(expect_returns=...)``) scored episode ``index`` ``got``
    where the run it repeats logged ``logged``."""

    def __init__(self, index: int, got: float, logged: float) -> None:
        super().__init__(f"scores episode {index} {got!r}, the run logged {logged!r}")
        self.index, self.got, self.logged = index, got, logged


def train_online_sac(
    cfg: OnlineSACConfig,
    run_dir: str | Path,
    progress: bool = True,
    speed: SpeedOptions | None = None,
    *,
    choose_expert: bool = True,
    expect_returns: Sequence[float] | None = None,
) -> Path:
    """Train (or resume) online SAC; returns the path of the chosen expert (``expert.pt``), or
    with ``choose_expert=False`` that of the final checkpoint (``state.pt``: a run's prefix
    rerun by :func:`recover_action_prefix`). ``expect_returns``: the episode returns another
    run logged, which this one must repeat; the first episode that scores otherwise stops it
    with :class:`RerunDiverged` (a rerun on another machine fails in minutes, not hours)."""
    from pebl.envs.scores import reference_returns

    cfg.validate()
    run_dir = Path(run_dir)
    state_path, log_path = run_dir / "state.pt", run_dir / "trajectory.npz"
    config_json = cfg.to_json()
    env = make_locomotion(cfg.task)
    obs_dim, act_dim = locomotion_dims(env)
    references = reference_returns(f"mujoco:{cfg.task}")
    if references is None:  # every locomotion task has D4RL's references
        raise PeblError(f"{cfg.task}: no reference returns to place the snapshot window")
    expert_reference = references[1]
    window = [f * expert_reference for f in cfg.snapshot_window]

    torch.manual_seed(cfg.seed)
    algo = SAC((obs_dim,), act_dim, cfg.sac_config())
    if speed is not None:
        algo.set_speed(speed)
    buffer = ReplayBuffer(cfg.total_steps, obs_dim, act_dim)
    actions = np.zeros((cfg.total_steps, act_dim), dtype=np.float32)
    seeds: list[int] = []
    sample_gen = torch.Generator().manual_seed(cfg.seed + 1)
    explore_gen = torch.Generator().manual_seed(cfg.seed + 2)
    step = 0
    history: list[dict] = []
    episode_returns: list[float] = []

    if state_path.exists() and (run_dir / "expert.pt").exists():
        read_state(run_dir, config_json, cfg.total_steps)  # the same run, or an error
        return run_dir / "expert.pt"  # finished, or ended at its checkpoint
    if state_path.exists():
        saved = read_checkpoint(run_dir, config_json, cfg.total_steps, act_dim)
        step, seeds = saved.step, saved.seeds
        actions[:step] = saved.actions
        logged_reward_sum = saved.reward_sum
        try:
            rewards, _ = replay_trajectory(cfg.task, actions[:step], np.asarray(seeds), buffer)
        except IndexError:  # more episodes in the action log than reset seeds
            raise PeblError(f"{log_path}: fewer episode seeds than the logged episodes") from None
        replayed = float(np.cumsum(rewards)[-1]) if step else 0.0  # in step order, as logged
        if replayed != logged_reward_sum:
            raise PeblError(
                f"{run_dir}: replaying the logged actions gives other rewards "
                f"({replayed:.6f} vs {logged_reward_sum:.6f}): another "
                "MuJoCo build or machine; the run cannot resume exactly here"
            )
        try:
            algo.load_state_dict(saved.algo)
            sample_gen.set_state(saved.sample_gen)
            explore_gen.set_state(saved.explore_gen)
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            raise PeblError(
                f"{state_path}: networks or random streams do not fit ({first})"
            ) from None
        history, episode_returns = saved.history, saved.episode_returns
        if step == cfg.total_steps and (run_dir / "expert.pt").exists():
            return run_dir / "expert.pt"  # finished
    else:
        run_dir.mkdir(parents=True, exist_ok=True)

    def checkpoint() -> None:
        save_action_log(
            log_path,
            actions[:step],
            seeds=np.asarray(seeds, dtype=np.int64),
            reward_sum=np.asarray(reward_sum, dtype=np.float64),
        )
        save_torch(
            state_path,
            {
                "kind": KIND,
                "config_json": config_json,
                "algo": algo.state_dict(),
                "sample_gen": sample_gen.get_state(),
                "explore_gen": explore_gen.get_state(),
                "step": step,
                "history_json": json.dumps(history),
                "episode_returns_json": json.dumps(episode_returns),
                # what the log held at this step: a run killed after the log's write and
                # before this one's resumes from a log that runs ahead, cut back to these
                "reward_sum": float(reward_sum),
                "episodes_started": len(seeds),
            },
        )

    # metrics.csv and tb/, both cut back to the checkpoint (a resumed run redoes the rest,
    # identically)
    log = TrainingLog(run_dir, step, tensorboard=step < cfg.total_steps)

    def reset():
        seeds.append(int(torch.randint(2**31 - 1, (1,), generator=explore_gen)))
        return env.reset(seed=seeds[-1])[0]

    # the sum of the rewards in step order (float64): the replay's exactness check
    reward_sum = logged_reward_sum if step else 0.0
    # (a run resumed at its last step, to choose its expert, starts no episode)
    obs, ep_return, ended = (reset() if step < cfg.total_steps else None), 0.0, False
    next_checkpoint = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    t0 = time.time()
    bar = tqdm(
        total=cfg.total_steps,
        initial=step,
        disable=not progress,
        desc=f"sac {cfg.task}",
        mininterval=2.0,
    )
    while step < cfg.total_steps:
        if step < cfg.random_steps:
            action = torch.rand(act_dim, generator=explore_gen) * 2 - 1
        else:
            with torch.no_grad():
                mean, log_std = algo.actor(torch.as_tensor(obs, dtype=torch.float32)[None])
                noise = torch.randn(act_dim, generator=explore_gen)
                action = torch.tanh(mean[0] + log_std[0].exp() * noise)
        actions[step] = action.numpy()
        next_obs, reward, term, trunc, _ = env.step(actions[step])
        ended = term or trunc
        buffer.add(obs, action, float(reward), float(term), float(trunc and not term), next_obs)
        reward_sum += float(reward)
        obs, ep_return, step = next_obs, ep_return + float(reward), step + 1

        if step > cfg.random_steps:
            metrics = algo.update(buffer.sample(cfg.batch_size, sample_gen))
            if step % cfg.log_every == 0:
                log.train(step, {k: float(v) for k, v in metrics.items()})
        if step % cfg.eval_every == 0 or step == cfg.total_steps:
            returns = evaluate_policy(
                algo.actor, cfg.task, cfg.eval_episodes, seed=1_000_000 + step
            )
            recent = episode_returns[-10:]
            history.append(
                {
                    "step": step,
                    "eval_return_mean": float(np.mean(returns)),
                    "eval_return_std": float(np.std(returns)),
                    "train_return_last10": float(np.mean(recent)) if recent else None,
                    "episodes": len(episode_returns),
                    "compiled": speed is not None and speed.compile,
                    "elapsed_s": round(time.time() - t0, 1),
                }
            )
            late = step >= CANDIDATES_FROM * cfg.total_steps
            if late or window[0] <= history[-1]["eval_return_mean"] <= window[1]:
                save_policy(
                    run_dir / "snapshots" / f"step{step:07d}.pt",
                    algo.actor.state_dict(),
                    cfg,
                    {"step": step, "eval": history[-1]},
                )
            log.returns(step, history[-1]["eval_return_mean"])
            bar.write(json.dumps(history[-1]))
            write_json(run_dir / "history.json", history)
        if term or trunc:
            episode_returns.append(ep_return)
            i = len(episode_returns) - 1
            logged = None if expect_returns is None else expect_returns[i : i + 1]
            if logged and ep_return != logged[0]:  # a rerun that does not repeat its run
                bar.close()
                log.close()
                raise RerunDiverged(i, ep_return, float(logged[0]))
            if step >= next_checkpoint:  # before the reset: a resumed run draws its seed anew
                checkpoint()
                next_checkpoint = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            obs, ep_return = reset(), 0.0
        bar.update(1)
    bar.close()
    log.close()
    if ended:
        seeds.pop()  # the reset after the last step started no logged episode
    checkpoint()
    save_policy(
        run_dir / "final.pt",
        algo.actor.state_dict(),
        cfg,
        {"step": step, "eval": history[-1] if history else None},
    )
    write_json(run_dir / "history.json", history)
    if not choose_expert:
        return state_path
    return select_expert(run_dir, cfg, progress=progress, speed=speed)


def _task_dims(task: str) -> tuple[int, int]:
    """Observation and action dimensions of a locomotion task (its environment closed)."""
    env = make_locomotion(task)
    try:
        return locomotion_dims(env)
    finally:
        env.close()


def end_at_checkpoint(
    cfg: OnlineSACConfig,
    run_dir: str | Path,
    progress: bool = True,
    speed: SpeedOptions | None = None,
) -> Path:
    """End a run at its checkpoint (``state.pt``, step S) instead of at ``cfg.total_steps``:
    ``final.pt`` is the checkpoint's actor, the expert is chosen from the candidates saved
    from ``CANDIDATES_FROM`` of the planned run up to S, the medium as always. For a run whose
    action log (``trajectory.npz``) is lost, e.g. with the machine, and which therefore cannot
    resume exactly; medium-replay's log prefix is then regenerated by rerunning the run's start
    (:func:`recover_action_prefix`). ``expert.json`` records where the run ended."""
    cfg.validate()
    run_dir = Path(run_dir)
    if (run_dir / "expert.pt").exists():
        return run_dir / "expert.pt"  # ended (or finished) before
    config_json = cfg.to_json()
    ck = read_state(run_dir, config_json, cfg.total_steps)
    obs_dim, act_dim = _task_dims(cfg.task)
    algo = SAC((obs_dim,), act_dim, cfg.sac_config())
    try:
        algo.load_state_dict(ck["algo"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        why = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        raise PeblError(f"{run_dir / 'state.pt'}: networks do not fit ({why})") from None
    step, history = ck["step"], ck["history"]
    first = int(CANDIDATES_FROM * cfg.total_steps)
    if step < first:
        raise PeblError(
            f"{run_dir}: its checkpoint (step {step}) is before the expert's candidates "
            f"(from step {first} of {cfg.total_steps}); it cannot end there"
        )
    TrainingLog(run_dir, step, tensorboard=False).close()  # metrics.csv cut back to the end
    save_policy(
        run_dir / "final.pt",
        algo.actor.state_dict(),
        cfg,
        {"step": step, "eval": history[-1] if history else None},
    )
    write_json(run_dir / "history.json", history)  # the curve up to the checkpoint
    return select_expert(run_dir, cfg, progress=progress, last_step=step, speed=speed)


def select_expert(
    run_dir: Path,
    cfg: OnlineSACConfig,
    progress: bool = True,
    *,
    last_step: int | None = None,
    speed: SpeedOptions | None = None,
) -> Path:
    """Evaluate every expert candidate (the snapshots from ``CANDIDATES_FROM`` of the run on,
    the final actor's included) over ``SELECT_EPISODES`` fresh episodes, write the best
    to ``expert.pt`` (last: it marks the run finished), ``expert.json``, and ``medium.pt``.
    ``last_step``: where the run ended (default ``cfg.total_steps``; see
    :func:`end_at_checkpoint`); ``speed``: the run's, for a rerun of its start."""
    import shutil

    first = CANDIDATES_FROM * cfg.total_steps
    last = cfg.total_steps if last_step is None else last_step
    candidates = {
        int(p.stem[4:]): p
        for p in sorted((run_dir / "snapshots").glob("step*.pt"))
        if p.stem[4:].isdigit() and first <= int(p.stem[4:]) <= last
    }
    if last not in candidates and (run_dir / "final.pt").is_file():
        candidates[last] = run_dir / "final.pt"  # a run begun by older code
    if not candidates:
        raise PeblError(f"{run_dir}: no actor from step {int(first)} on to choose the expert from")
    try:
        history = json.loads((run_dir / "history.json").read_text())
        evaluated = {int(h["step"]) for h in history if first <= int(h["step"]) <= last}
    except (OSError, KeyError, TypeError, ValueError):
        evaluated = set()
    rows = []
    for step, path in tqdm(
        sorted(candidates.items()), desc="choosing the expert", disable=not progress
    ):
        actor, _ = load_actor(path)
        returns = evaluate_policy(actor, cfg.task, SELECT_EPISODES, seed=SELECT_SEED)
        rows.append(
            {
                "file": path.relative_to(run_dir).as_posix(),
                "step": step,
                "return_mean": float(np.mean(returns)),
                "return_std": float(np.std(returns)),
            }
        )
    best = max(rows, key=lambda r: (r["return_mean"], r["step"]))
    # evaluations of the candidate range without a saved actor (made by code that kept none)
    missing = sorted(evaluated - set(candidates))
    ended = (
        ""
        if last == cfg.total_steps
        else f"the run ended at its checkpoint at step {last} of {cfg.total_steps}; "
    )
    write_json(
        run_dir / "expert.json",
        {
            "protocol": (
                f"{ended}every actor evaluated from step {int(first)} on (the final one "
                f"included), evaluated over {SELECT_EPISODES} episodes (reset seeds "
                f"{SELECT_SEED} + i); the highest mean return is the expert"
            ),
            "ended_at_step": last,
            "planned_steps": cfg.total_steps,
            "chosen": best,
            "candidates": rows,
            "evaluated_without_a_saved_actor": missing,
        },
    )
    medium = select_medium(run_dir, expert_return=best["return_mean"], before_step=int(first))
    if medium is not None:
        write_medium_replay_log(run_dir, recover=cfg, speed=speed, progress=progress)
    with atomic_path(run_dir / "expert.pt") as tmp:
        shutil.copyfile(run_dir / best["file"], tmp)
    return run_dir / "expert.pt"


def select_medium(
    run_dir: str | Path,
    *,
    expert_return: float | None = None,
    fraction: float = 1 / 3,
    before_step: int | None = None,
) -> Path | None:
    """Copy the snapshot whose evaluated return is closest to ``fraction`` of
    ``expert_return`` (default: the learning curve's last evaluation) to ``medium.pt``, among
    the snapshots before ``before_step`` (the expert's candidates are not medium policies);
    None if no snapshot was kept."""
    import shutil

    run_dir = Path(run_dir)
    try:
        history = json.loads((run_dir / "history.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PeblError(f"{run_dir / 'history.json'}: not readable ({exc})") from None
    if not isinstance(history, list) or not history:
        raise PeblError(f"{run_dir}: no evaluations in the learning curve")
    try:
        if expert_return is None:
            expert_return = float(history[-1]["eval_return_mean"])
        target = fraction * expert_return
        by_step = {int(h["step"]): float(h["eval_return_mean"]) for h in history}
    except (KeyError, TypeError, ValueError):
        raise PeblError(
            f"{run_dir}: learning-curve entries without step/eval_return_mean"
        ) from None
    snapshots = [
        p
        for p in sorted((run_dir / "snapshots").glob("step*.pt"))
        if p.stem[4:].isdigit()
        and int(p.stem[4:]) in by_step
        and (before_step is None or int(p.stem[4:]) < before_step)
    ]
    if not snapshots:
        return None
    best = min(snapshots, key=lambda p: abs(by_step[int(p.stem[4:])] - target))
    with atomic_path(run_dir / "medium.pt") as tmp:
        shutil.copyfile(best, tmp)
    write_json(
        run_dir / "medium.json",
        {
            "snapshot": best.name,
            "step": int(best.stem[4:]),
            "eval_return_mean": by_step[int(best.stem[4:])],
            "expert_return": expert_return,
            "target_fraction": fraction,
            "target_return": target,
        },
    )
    return run_dir / "medium.pt"


def write_medium_replay_log(
    run_dir: str | Path,
    *,
    recover: OnlineSACConfig | None = None,
    speed: SpeedOptions | None = None,
    progress: bool = True,
) -> Path:
    """``medium_replay.npz``: the action log's prefix up to the medium snapshot's step, every
    episode's reset seed and the run's logged episode returns: what regenerating medium-replay
    needs, committed with the run, in parts where it is long (:func:`save_action_log`), for
    runs whose whole log, ``trajectory.npz``, is not kept. The
    returns let the replay check itself: its complete episodes must score what training did.
    Without ``trajectory.npz`` the prefix is regenerated by rerunning the run's start with its
    configuration ``recover`` (:func:`recover_action_prefix`), or refused if none is given."""
    run_dir = Path(run_dir)
    try:
        medium_step = int(json.loads((run_dir / "medium.json").read_text())["step"])
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise PeblError(f"{run_dir / 'medium.json'}: no medium snapshot step ({exc})") from None
    state = load_torch(run_dir / "state.pt")
    returns = _json_list(state, "episode_returns_json", run_dir / "state.pt")
    out = run_dir / "medium_replay.npz"
    if (run_dir / "trajectory.npz").is_file():
        actions, arrays = read_action_log(run_dir / "trajectory.npz")
        seeds = arrays["seeds"]
    elif out.is_file() and _logged_steps(out) == medium_step:
        return out  # regenerated before (a run killed after writing it)
    elif recover is not None:
        actions, seeds = recover_action_prefix(
            run_dir, recover, medium_step, returns, speed=speed, progress=progress
        )
    else:
        raise PeblError(f"{run_dir / 'trajectory.npz'}: missing (the run's action log)")
    if len(actions) < medium_step:
        raise PeblError(f"{run_dir}: the action log ends before the medium step {medium_step}")
    save_action_log(
        out,
        actions[:medium_step],
        seeds=seeds,
        episode_returns=np.asarray(returns, dtype=np.float64),
    )
    if not (run_dir / "trajectory.npz").is_file():
        import shutil

        shutil.rmtree(run_dir / "recovery", ignore_errors=True)  # its log is now saved
    return out


def rebuild_medium_replay_log(run_dir: str | Path, progress: bool = True) -> Path:
    """``medium_replay.npz`` for a finished run whose action log is not here (a clean
    checkout of a run whose log was not committed), regenerated from code and seed by rerunning
    the run's start with the configuration its ``state.pt`` records and the speed options its
    ``history.json`` records up to the medium step (:func:`recover_action_prefix`, which
    refuses a rerun that does not repeat the run: another machine or build)."""
    run_dir = Path(run_dir)
    state = load_torch(run_dir / "state.pt")
    try:
        fields = json.loads(str(state["config_json"]))
        fields["hidden"] = tuple(fields["hidden"])
        fields["snapshot_window"] = tuple(fields["snapshot_window"])
        cfg = OnlineSACConfig(**fields)
        medium_step = int(json.loads((run_dir / "medium.json").read_text())["step"])
        history = json.loads((run_dir / "history.json").read_text())
        compiled = {bool(h["compiled"]) for h in history if int(h["step"]) <= medium_step}
    except (KeyError, TypeError, ValueError, OSError) as exc:
        raise PeblError(f"{run_dir}: cannot read the run's configuration ({exc})") from None
    cfg.validate()
    if len(compiled) != 1:
        raise PeblError(
            f"{run_dir}: its first {medium_step} steps ran under more than one speed option; "
            "a rerun cannot repeat them"
        )
    speed = SpeedOptions(compile=compiled.pop())
    return write_medium_replay_log(run_dir, recover=cfg, speed=speed, progress=progress)


def _log_parts(path: Path, count: int) -> list[Path]:
    """The part files of the action log ``path``: ``<stem>.part00.npz``, ``.part01`` ..."""
    return [path.with_name(f"{path.stem}.part{i:02d}.npz") for i in range(count)]


def save_action_log(
    path: Path, actions: np.ndarray, part_bytes: int | None = None, **arrays: np.ndarray
) -> list[Path]:
    """Write an action log: ``actions`` and the other ``arrays`` (the episodes' reset
    ``seeds``; ``reward_sum`` for a run's whole log, ``episode_returns`` for the medium-replay
    prefix) to ``path``. Where the actions take more than ``part_bytes`` (default
    :data:`LOG_PART_BYTES`) they go to part files beside it (:func:`_log_parts`) of a fixed
    number of rows, and ``path`` records how many. A log only grows, so a full part already
    holding its rows is left as it is (as git has it); the others are written first and
    ``path`` last, each atomically, so a log is complete once ``path`` is. Returns the files."""
    limit = LOG_PART_BYTES if part_bytes is None else part_bytes
    rows = max(1, limit // max(1, actions[:1].nbytes))
    count = 0 if len(actions) <= rows else -(-len(actions) // rows)
    parts = _log_parts(path, count)
    for i, part in enumerate(parts):
        chunk = actions[i * rows : (i + 1) * rows]
        if len(chunk) == rows and _holds(part, chunk):
            continue
        with atomic_path(part) as tmp, tmp.open("wb") as f:
            np.savez_compressed(f, actions=chunk)
    header = {
        **arrays,
        "action_parts": np.asarray(count, dtype=np.int64),
        "action_steps": np.asarray(len(actions), dtype=np.int64),
    }
    if count == 0:
        header["actions"] = actions
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        np.savez_compressed(f, allow_pickle=False, **header)
    for stale in set(path.parent.glob(f"{path.stem}.part*.npz")) - set(parts):
        stale.unlink()  # a part of an earlier, longer write
    return [*parts, path]


def _holds(part: Path, chunk: np.ndarray) -> bool:
    """Whether the part file ``part`` holds exactly the actions ``chunk``."""
    try:
        with np.load(part, allow_pickle=False) as log:
            return bool(np.array_equal(log["actions"], chunk))
    except (KeyError, OSError, ValueError, EOFError):
        return False


def read_action_log(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The actions and the other arrays (``seeds`` always) of an action log written by
    :func:`save_action_log`, or by older code as one file; a missing array, part or damaged
    file is a one-line error."""
    try:
        with np.load(path, allow_pickle=False) as log:
            arrays = {k: log[k] for k in log.files}
    except (OSError, ValueError, EOFError) as exc:
        raise PeblError(f"{path}: not an action log ({str(exc)[:120]})") from None
    if "seeds" not in arrays:  # every log has the episodes' reset seeds
        raise PeblError(f"{path}: no array 'seeds' in the action log")
    if "actions" in arrays:
        return arrays.pop("actions"), arrays
    try:
        count, steps = int(arrays.pop("action_parts")), int(arrays.pop("action_steps"))
    except (KeyError, TypeError, ValueError) as exc:
        raise PeblError(f"{path}: no actions and no parts in the action log ({exc})") from None
    chunks = []
    for i, part in enumerate(_log_parts(path, count)):
        try:
            with np.load(part, allow_pickle=False) as log:
                chunks.append(log["actions"])
        except (KeyError, OSError, ValueError, EOFError) as exc:
            raise PeblError(
                f"{part}: part {i + 1} of {count} of the action log {path.name} is missing or "
                f"damaged ({str(exc)[:80]})"
            ) from None
    actions = np.concatenate(chunks) if chunks else np.zeros((0, 0), np.float32)
    if len(actions) != steps:
        raise PeblError(f"{path}: its {count} parts hold {len(actions)} actions, not {steps}")
    return actions, arrays


def _logged_steps(path: Path) -> int | None:
    """The number of actions in an action log, or None where it is not readable."""
    try:
        return len(read_action_log(path)[0])
    except PeblError:
        return None


def recover_action_prefix(
    run_dir: Path,
    cfg: OnlineSACConfig,
    until: int,
    logged_returns: list,
    *,
    speed: SpeedOptions | None = None,
    progress: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """The first ``until`` actions and the episodes' reset seeds of the run in ``run_dir``,
    regenerated by rerunning it from step 0 with its configuration ``cfg`` (and ``speed``,
    the run's) to step ``until`` in ``run_dir/recovery`` (resumable). Training is
    deterministic on one machine and software stack, and nothing before step ``until``
    depends on the planned length, so the rerun takes the same actions; that is checked, not
    assumed: every episode it completes must score exactly the return the run logged, checked as
    each episode ends (a rerun that does not repeat the run stops at its first differing
    episode, minutes in, not at ``until``), or the recovery is refused (another machine,
    build or setting), and so is a rerun whose actor at
    ``until`` differs from ``medium.pt`` (the snapshot of that step); a refused rerun's folder
    is removed."""
    from dataclasses import replace

    prefix = replace(cfg, total_steps=until)
    scratch = run_dir / "recovery"
    problem = None
    try:
        train_online_sac(
            prefix,
            scratch,
            progress=progress,
            speed=speed,
            choose_expert=False,
            expect_returns=[float(r) for r in logged_returns],
        )
    except RerunDiverged as diverged:  # checked episode by episode: stops at the first
        problem = str(diverged)
    if problem is None:
        _, act_dim = _task_dims(cfg.task)
        rerun = read_checkpoint(scratch, prefix.to_json(), until, act_dim)
        if len(rerun.episode_returns) > len(logged_returns):
            problem = "completes more episodes than the run logged"
    medium = run_dir / "medium.pt"
    if problem is None and medium.is_file():  # the rerun's last actor is the snapshot's
        mine, _ = load_actor(scratch / "final.pt")
        theirs, _ = load_actor(medium)
        same = all(
            torch.equal(a, b)
            for a, b in zip(mine.state_dict().values(), theirs.state_dict().values(), strict=True)
        )
        if not same:
            problem = f"ends at step {until} with another actor than medium.pt"
    if problem is not None:
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)  # so that a retry starts afresh
        raise PeblError(
            f"{run_dir}: rerunning its first {until} steps here {problem}: another machine, "
            "build or setting (--compile as the run had?); the action log cannot be "
            "recovered here"
        )
    return rerun.actions, np.asarray(rerun.seeds, dtype=np.int64)
