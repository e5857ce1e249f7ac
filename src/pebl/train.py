"""The one offline training loop, for every algorithm.

Step budget, periodic evaluation, CSV + TensorBoard logs (``pebl.trainlog``), a tqdm bar,
periodic atomic checkpoints, resume by rerunning the same command (``pebl.rundir``: the run's
identity, its checkpoint, its result), and a guard that stops on NaN/inf.

Resuming is exact: a checkpoint holds the algorithm (networks, optimizers, counters), the
sampler's generator and the global torch RNG, so a run killed at any point and rerun with the
same command ends with the same numbers as an uninterrupted run (on the same machine, CPU).
Evaluation uses its own seeds and never touches the training random streams.

Without an environment (``env_id`` None or ``"none"``: a data set from a system there is no
simulator of) the loop is the same, but returns cannot be measured: a seeded sample of the
data (``holdout_fraction``) is held out of training, and offline metrics on it stand in for
evaluation (``pebl.offline``), in ``learning_curve`` and ``offline_metrics``; ``return_mean``
is null and ``evaluation_skipped`` says why. Observation shape and action set then come from
the data set (discrete: its largest action + 1, or ``attrs["n_actions"]``).

Every run ends with ``policy.pt`` (``pebl.policy``): the inference state only, and the
ensemble's out-of-distribution threshold, calibrated on the training data.

Every input is checked before anything is written (``pebl.validate``: settings, data against
the environment and its evaluation seeds, memory). A run directory has one writer at a time
(``pebl.io.run_lock``, held for the whole run; it also clears leftovers of interrupted atomic
writes). SIGTERM stops training as SIGINT does: an :class:`pebl.errors.Interrupted` that
names the checkpoint a rerun resumes from.

Every run sets glibc's allocator to keep freed memory (``pebl.speed.keep_freed_memory``: no
number changes; ``PEBL_KEEP_FREED_MEMORY=0`` leaves glibc's defaults). A compiled run
(``compile``) first clears every compiled function of the process (``torch.compiler.reset``).
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from pebl import algos, offline
from pebl.config import to_dict
from pebl.data import Sampler, Transitions, bootstrap_masks
from pebl.envs import env_spaces, make_env
from pebl.envs.scores import normalized_score
from pebl.errors import Interrupted, PeblError
from pebl.evaluate import evaluate
from pebl.memory import check_fits
from pebl.policy import (
    inference_module,
    policy_description,
    read_algorithm,
    sigma_calibration,
    write_policy_file,
)
from pebl.provenance import command_line, machine_info, package_versions
from pebl.rundir import CHECKPOINT_FORMAT as CHECKPOINT_FORMAT  # where tests and tools look
from pebl.rundir import (
    Progress,
    RunDir,
    RunIdentity,
    fingerprint,
    identity_differences,
    run_identity_config,
    same_identity,
)
from pebl.speed import SpeedOptions, keep_freed_memory
from pebl.trainlog import TrainingLog
from pebl.validate import (
    check_config,
    check_data_env,
    check_no_env_data,
    check_train_config,
    training_bytes,
)

#: the ``env_id`` (and ``pebl train --env``) of a run without a simulator
NO_ENV = "none"
NO_ENV_REASON = (
    "no environment (the data set names none, or --env none): returns cannot be "
    "measured; offline metrics on held-out data stand in (offline_metrics)"
)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 75_000
    log_every: int = 500
    checkpoint_every: int = 1_000  # not in a run's identity: any schedule resumes exactly
    eval_every: int = 0  # 0: evaluate only the final policy
    eval_episodes_during: int = 10
    eval_episodes: int = 250  # final evaluation (thesis §7.1: 250 for MinAtar)
    eval_num_envs: int = 16
    eval_step_cap: int | None = None  # None: the env family's limit (MinAtar 10 000, maze2d D4RL's)
    seed: int = 0
    device: str = "cpu"
    tensorboard: bool = True
    progress: bool = True
    # Speed options (pebl.speed; they change rounding, so they are off by default):
    compile: bool = False  # torch.compile the update's forward maths
    precision: str = "float32"  # "bf16": bfloat16 autocast, targets and losses in float32
    # Runs without an environment only: the fraction of transitions held out of training for
    # the offline metrics (at least 1, at most pebl.offline.HOLDOUT_CAP; 0: none held out).
    holdout_fraction: float = 0.05


def _eval_seed(seed: int, step: int) -> int:
    # Disjoint from data-collection seeds (< 2**31 draws are reset seeds there, but these are
    # fixed, documented offsets so every algorithm is evaluated on the same episodes).
    return 1_000_000 * (seed + 1) + step


def data_spaces(data: Transitions) -> tuple[tuple[int, ...], int]:
    """Observation shape and action size of a data set, for a run without an environment
    (``pebl.validate.check_no_env_data``): discrete, ``attrs["n_actions"]`` when given or the
    largest action + 1; continuous, the action dimension (actions in [-1, 1])."""
    return check_no_env_data(data)


def train(
    algo_name: str,
    algo_config: Any,
    data: Transitions,
    env_id: str | None,
    run_dir: str | Path,
    cfg: TrainConfig,
    dataset_info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train ``algo_name`` offline on ``data``; evaluate on ``env_id``; return the result dict.

    ``env_id`` None (or ``"none"``): no evaluation; offline metrics on held-out data instead
    (module docstring). Every input is checked first (one PeblError line, nothing written);
    then ``run_dir`` is locked for the whole run (a second writer is refused). Rerunning with
    the same arguments resumes from ``run_dir/checkpoint.pt``; a finished run returns its
    stored ``result.json``. SIGINT and SIGTERM raise :class:`pebl.errors.Interrupted`.
    """
    if env_id in (None, "", NO_ENV):
        env_id = None
    obs_shape, n_actions = _check_inputs(algo_name, algo_config, data, env_id, cfg)
    speed = SpeedOptions(cfg.compile, cfg.precision)
    keep_freed_memory()
    if speed.compile:
        torch.compiler.reset()  # earlier runs' compiled code (an experiment runs many in turn)
    # Built before the run directory is touched, so that an algorithm's own checks of its
    # settings leave nothing behind; seeded first, so the initial weights are the seed's.
    torch.manual_seed(cfg.seed)
    algo = algos.build(algo_name, obs_shape, n_actions, algo_config, device=cfg.device)
    algo.set_speed(speed)
    run = RunDir(run_dir)
    with run.locked(), _sigterm_as_interrupt():
        try:
            return _train(
                algo_name,
                algo_config,
                algo,
                data,
                env_id,
                run,
                cfg,
                dataset_info,
                obs_shape,
                n_actions,
            )
        except KeyboardInterrupt as exc:
            raise _interrupted(exc, run) from None


def _check_inputs(
    algo_name: str, algo_config: Any, data: Transitions, env_id: str | None, cfg: TrainConfig
) -> tuple[tuple[int, ...], int]:
    """Every input checked (one PeblError line; nothing is written yet): the run's
    observation shape and action count."""
    check_train_config(cfg)
    check_config(algo_config, algo_name)
    algos.check_kind(algo_name, data)
    if env_id is None:
        obs_shape, n_actions = check_no_env_data(data)
    else:
        obs_shape, n_actions = check_data_env(data, env_id, _eval_seed_range(cfg))
    check_fits(
        training_bytes(algo_config, obs_shape, n_actions, len(data), data.is_discrete),
        f"training {algo_name} with these settings",
        cfg.device,
    )
    return obs_shape, n_actions


def _eval_seed_range(cfg: TrainConfig) -> tuple[int, int]:
    """The lowest and highest reset seed a run's evaluations use (:func:`_eval_seed`)."""
    high = _eval_seed(cfg.seed, 0) + cfg.eval_episodes - 1
    if cfg.eval_every:
        high = max(high, _eval_seed(cfg.seed, cfg.steps) + cfg.eval_episodes_during - 1)
    return _eval_seed(cfg.seed, 0), high


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM raises :class:`Interrupted` as SIGINT raises
    KeyboardInterrupt, so both stop a run the same way. Only in the main thread: Python runs
    signal handlers there, and no other thread may set one."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise Interrupted(f"interrupted by {signal.Signals(signum).name}", signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _interrupted(exc: KeyboardInterrupt, run: RunDir) -> Interrupted:
    """The :class:`Interrupted` a stopped run raises: by which signal, and what a rerun does."""
    signum = getattr(exc, "signum", signal.SIGINT)
    if run.saved_step is not None:
        then = (
            f"rerun the same command to resume from step {run.saved_step} ({run.checkpoint_path})"
        )
    elif run.result_path.exists():  # stopped re-evaluating a finished run
        then = "the finished run's result is kept"
    else:
        then = "no checkpoint yet: rerun the same command to start again"
    return Interrupted(f"interrupted by {signal.Signals(signum).name}; {then}", signum)


def _train(
    algo_name: str,
    algo_config: Any,
    algo: Any,
    data: Transitions,
    env_id: str | None,
    run: RunDir,
    cfg: TrainConfig,
    dataset_info: dict[str, Any] | None,
    obs_shape: tuple[int, ...],
    n_actions: int,
) -> dict[str, Any]:
    """:func:`train` after its checks, with ``algo`` built (initial weights) and ``run``
    locked: the finished result, or training from the start or the checkpoint, the final
    measurement, ``policy.pt`` and ``result.json``."""
    identity = _identity(algo_name, algo_config, data, env_id, cfg)
    stored = run.finished_result(identity)
    if stored is not None:
        if env_id is not None and stored.get("episodes") != cfg.eval_episodes:
            stored = _reevaluate(stored, run.policy_path, cfg, env_id)
            run.write_result(stored)
        return stored

    gamma = float(getattr(algo_config, "gamma", 0.99))
    measure: _Returns | _Offline
    if env_id is None:
        train_data, held = _hold_out(data, cfg)
        measure = _Offline(algo, held, gamma)
    else:
        train_data = data.to(cfg.device)
        measure = _Returns(algo, env_id, cfg, gamma)
    sampler = _sampler(algo, train_data, algo_config.batch_size, cfg)
    progress = run.resume(identity, algo, sampler, cfg.steps)
    algo.attach_data(sampler.data)
    log = TrainingLog(run.path, progress.step, cfg.tensorboard)
    obs_dtype = str(train_data.observations.dtype).removeprefix("torch.")

    def describe(ensemble: bool, calibration: dict[str, Any] | None) -> dict[str, Any]:
        return policy_description(
            algo_name,
            obs_shape,
            n_actions,
            train_data.is_discrete,
            obs_dtype,
            ensemble,
            calibration,
        )

    # A checkpoint states its spaces too, so pebl.load_policy reads one even without an env.
    spaces_json = json.dumps(describe(False, None))
    progress.started = time.time()
    _train_steps(
        algo,
        sampler,
        cfg,
        progress,
        log,
        measure,
        lambda: run.save_checkpoint(identity, progress, algo, sampler, spaces_json),
        run.checkpoint_path,
        algo_name,
    )

    module = inference_module(algo)  # shares the algorithm's networks
    calibration = sigma_calibration(module, train_data.observations, train_data.actions, cfg.seed)
    summary = measure.final(module, calibration)
    history = [*progress.history, {"step": progress.step, **summary, "final": True}]
    measure.log(log, progress.step, summary)
    log.close()
    write_policy_file(
        run.policy_path, algo, algo_name, identity.fields, describe(module.ensemble, calibration)
    )
    wall = progress.wall_time()
    result = {
        "algo": algo_name,
        "env": env_id,
        "dataset": _dataset_info(dataset_info, len(data), train_data.attrs),
        "seed": cfg.seed,
        "gradient_steps": progress.step,
        **measure.result_fields(summary),
        "learning_curve": history,
        "command": command_line(),
        "config": to_dict(algo_config),
        "train_config": to_dict(cfg),
        "versions": package_versions(),
        "machine": machine_info(cfg.device),
        "wall_time_s": wall,
        "identity": identity.fields,
    }
    run.finish(result)
    return result


def _identity(
    algo_name: str, algo_config: Any, data: Transitions, env_id: str | None, cfg: TrainConfig
) -> RunIdentity:
    """The run's identity (``pebl.rundir``); its fingerprint is of the whole data set."""
    return RunIdentity(
        {
            "algo": algo_name,
            "config": to_dict(algo_config),
            "train_config": run_identity_config(cfg),
            "dataset_fingerprint": fingerprint(data),
            "env": env_id,
        },
        to_dict(type(algo_config)()),
    )


@dataclass(frozen=True)
class _HeldOut:
    """What a run without an environment measures its policy on (on the run's device): the
    held-out transitions (``held_out`` False: none are held out, and a fixed sample of the
    training data stands in) and the data set's episode-start observations."""

    data: Transitions
    initial_obs: Tensor
    held_out: bool


def _hold_out(data: Transitions, cfg: TrainConfig) -> tuple[Transitions, _HeldOut]:
    """A run without an environment: its training transitions and what it is measured on,
    both on ``cfg.device`` (a seeded split, ``cfg.holdout_fraction`` of the rows held out)."""
    train_rows, held_rows = offline.holdout_split(len(data), cfg.holdout_fraction, cfg.seed)
    starts = offline.thin(offline.episode_starts(data), offline.INITIAL_STATES_CAP)
    initial_obs = data.observations[starts]
    if not len(held_rows):
        # The TD error is then measured on a fixed sample of the training data, and
        # result.json says so (td_held_out: false).
        train_data = data.to(cfg.device)
        rows = offline.thin(torch.arange(len(train_data)), offline.HOLDOUT_CAP)
        sample = train_data.subset(rows).to(cfg.device)
        return train_data, _HeldOut(sample, initial_obs.to(cfg.device), held_out=False)
    held, train_data = data.subset(held_rows), data.subset(train_rows).to(cfg.device)
    return train_data, _HeldOut(held.to(cfg.device), initial_obs.to(cfg.device), held_out=True)


def _sampler(algo: Any, data: Transitions, batch_size: int, cfg: TrainConfig) -> Sampler:
    """The seeded batch sampler of a run, with the bootstrap masks of an ensemble that has
    them (``algo.mask_heads``)."""
    masks = None
    if algo.mask_heads:
        masks = bootstrap_masks(len(data), algo.mask_heads, algo.mask_prob, cfg.seed)
        masks = masks.to(cfg.device)
    return Sampler(data, batch_size, seed=cfg.seed, masks=masks, device=cfg.device)


def _make_eval_env(env_id: str, cfg: TrainConfig) -> Any:
    return make_env(env_id, max_episode_steps=cfg.eval_step_cap)


class _Returns:
    """How a run with an environment measures its policy: returns over episodes on the run's
    fixed evaluation seeds (``cfg.eval_episodes_during`` during training, ``eval_episodes``
    at the end)."""

    def __init__(self, algo: Any, env_id: str, cfg: TrainConfig, gamma: float) -> None:
        self.algo, self.env_id, self.cfg, self.gamma = algo, env_id, cfg, gamma

    def during(self, step: int) -> dict[str, Any]:
        cfg = self.cfg
        return evaluate(
            self.algo,
            lambda: _make_eval_env(self.env_id, cfg),
            cfg.eval_episodes_during,
            _eval_seed(cfg.seed, step),
            cfg.eval_num_envs,
            gamma=self.gamma,
        ).summary()

    def final(self, module: Any, calibration: dict[str, Any] | None) -> dict[str, Any]:
        return _final_evaluation(self.algo, self.env_id, self.cfg.seed, self.cfg)

    def log(self, log: TrainingLog, step: int, summary: dict[str, Any]) -> None:
        log.returns(step, summary["return_mean"])

    def result_fields(self, summary: dict[str, Any]) -> dict[str, Any]:
        cap = _make_eval_env(self.env_id, self.cfg).max_episode_steps
        return {**_final_fields(self.env_id, summary), "eval_step_cap": cap}


class _Offline:
    """How a run without an environment measures its policy: offline metrics on held-out
    data (``pebl.offline``); at the end also the share of held-out states the policy flags
    out of distribution."""

    def __init__(self, algo: Any, held: _HeldOut, gamma: float) -> None:
        self.algo, self.held, self.gamma = algo, held, gamma

    def during(self, step: int) -> dict[str, Any]:
        return self._metrics()

    def final(self, module: Any, calibration: dict[str, Any] | None) -> dict[str, Any]:
        summary = self._metrics()
        if calibration is not None:
            module.sigma_threshold.fill_(calibration["sigma_threshold"])
            summary["ood_fraction"] = _ood_fraction(module, self.held.data)
            summary["sigma_threshold"] = calibration["sigma_threshold"]
        return summary

    def log(self, log: TrainingLog, step: int, summary: dict[str, Any]) -> None:
        log.offline(step, summary)

    def _metrics(self) -> dict[str, Any]:
        held = self.held
        return offline.offline_metrics(
            self.algo, held.data, held.initial_obs, self.gamma, held.held_out
        )

    def result_fields(self, summary: dict[str, Any]) -> dict[str, Any]:
        return {**_offline_fields(summary), "eval_step_cap": None}


class _MetricWindow:
    """Running sums of the updates' metrics since the last log row (tensors, so no step waits
    for a device-to-host copy)."""

    def __init__(self) -> None:
        self.sums: dict[str, Tensor] = {}
        self.count = 0

    def add(self, metrics: dict[str, Tensor]) -> None:
        for key, value in metrics.items():
            self.sums[key] = self.sums[key] + value if key in self.sums else value.detach().clone()
        self.count += 1

    def means(self) -> dict[str, float]:
        """The window's means; the next window starts empty."""
        row = {key: float(value) / self.count for key, value in self.sums.items()}
        self.sums, self.count = {}, 0
        return row


def _train_steps(
    algo: Any,
    sampler: Sampler,
    cfg: TrainConfig,
    progress: Progress,
    log: TrainingLog,
    measure: _Returns | _Offline,
    save_checkpoint: Callable[[], None],
    checkpoint_path: Path,
    desc: str,
) -> None:
    """The updates from ``progress.step`` to ``cfg.steps``. Every ``log_every`` steps (and at
    the last) the window's mean metrics are logged, and a non-finite one stops the run; every
    ``eval_every`` steps before the last the policy is measured into ``progress.history``;
    every ``checkpoint_every`` steps and at the last a checkpoint is saved (so a kill during
    the final measurement loses no steps)."""
    window = _MetricWindow()
    bar = tqdm(
        total=cfg.steps,
        initial=progress.step,
        disable=not cfg.progress,
        desc=desc,
        dynamic_ncols=True,
    )
    while progress.step < cfg.steps:
        window.add(algo.update(sampler.sample()))
        progress.step += 1
        step = progress.step
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            row = window.means()
            bad = _finite(row)
            if bad is not None:
                bar.close()
                raise _diverged(bad, row[bad], step, checkpoint_path)
            log.train(step, row)
            bar.set_postfix({k: f"{v:.3g}" for k, v in list(row.items())[:3]})
        if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
            ev = measure.during(step)
            progress.history.append({"step": step, **ev})
            measure.log(log, step, ev)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            save_checkpoint()
    bar.close()


def _diverged(key: str, value: float, step: int, checkpoint_path: Path) -> PeblError:
    kept = "the last good checkpoint is kept" if checkpoint_path.exists() else "no checkpoint"
    return PeblError(
        f"training diverged: {key} is {value} at step {step}; {kept} ({checkpoint_path})"
    )


def _finite(metrics: dict[str, float]) -> str | None:
    """The first metric that is NaN or infinite (None: all finite)."""
    for key, value in metrics.items():
        if not math.isfinite(value):
            return key
    return None


def _dataset_info(given: dict[str, Any] | None, size: int, attrs: dict[str, Any]) -> dict[str, Any]:
    """The result's ``dataset``: what the caller says of it, its size, and its name, epsilon,
    seed and env from its metadata where the caller does not say."""
    info = dict(given or {})
    info.setdefault("size", size)
    for key in ("name", "epsilon", "seed", "env"):
        if key in attrs:
            info.setdefault(key, attrs[key])
    return info


@torch.no_grad()
def _ood_fraction(module: Any, held: Transitions) -> float:
    """Fraction of the held-out states that the policy flags (at its own chosen action)."""
    flags = [module(obs.to(torch.float32))[4] for obs in held.observations.split(4096)]
    return float(torch.cat(flags).float().mean()) if flags else float("nan")


def _offline_fields(metrics: dict[str, Any]) -> dict[str, Any]:
    """The result fields of a run without an environment: no episodes, no returns; why; and
    the offline metrics that stand in (``pebl.offline``)."""
    return {
        "episodes": None,
        "return_mean": None,
        "return_std": None,
        "normalized_score": None,
        "overestimation": None,
        "episode_length_mean": None,
        "truncated_episodes": None,
        "evaluation_skipped": NO_ENV_REASON,
        "offline_metrics": {k: v for k, v in metrics.items() if k != "final"},
    }


def _final_evaluation(algo: Any, env_id: str, seed: int, cfg: TrainConfig) -> dict[str, Any]:
    """The final policy's evaluation summary over ``cfg.eval_episodes`` episodes, on the run's
    fixed evaluation seeds (the same episodes for every algorithm of a seed)."""
    return evaluate(
        algo,
        lambda: make_env(env_id, max_episode_steps=cfg.eval_step_cap),
        cfg.eval_episodes,
        _eval_seed(seed, 0),
        cfg.eval_num_envs,
        gamma=float(getattr(algo.config, "gamma", 0.99)),
    ).summary()


def _final_fields(env_id: str, summary: dict) -> dict[str, Any]:
    return {
        "episodes": summary["episodes"],
        "return_mean": summary["return_mean"],
        "return_std": summary["return_std"],
        "normalized_score": normalized_score(env_id, summary["return_mean"]),
        "overestimation": summary["overestimation"],
        "episode_length_mean": summary["length_mean"],
        "truncated_episodes": summary["truncated_episodes"],
    }


def _reevaluate(stored: dict, policy_path: Path, cfg: TrainConfig, env_id: str) -> dict:
    """A finished run's final evaluation over ``cfg.eval_episodes`` episodes instead of the
    stored count: the saved final policy, on the same evaluation seeds; training is untouched.
    (``stored``'s identity is this run's, so its env and seed are ``env_id`` and ``cfg``'s.)"""
    if not policy_path.is_file():
        raise PeblError(
            f"{policy_path}: missing, so the finished run cannot be re-evaluated "
            f"over {cfg.eval_episodes} episodes"
        )
    algo, _ = load_policy(policy_path, cfg.device)
    t0 = time.time()
    summary = _final_evaluation(algo, env_id, cfg.seed, cfg)
    curve = [
        c for c in stored.get("learning_curve") or [] if isinstance(c, dict) and not c.get("final")
    ]
    step = stored.get("gradient_steps", cfg.steps)
    return {
        **stored,
        **_final_fields(env_id, summary),
        "learning_curve": [*curve, {"step": step, **summary, "final": True}],
        "train_config": {**(stored.get("train_config") or {}), "eval_episodes": cfg.eval_episodes},
        "final_evaluation": {
            "episodes": cfg.eval_episodes,
            "replaces_episodes": stored.get("episodes"),
            "what": "the saved final policy (policy.pt) re-evaluated; training unchanged",
            "command": command_line(),
            "wall_time_s": time.time() - t0,
        },
    }


def load_policy(path: str | Path, device: str = "cpu", need_env: bool = True):
    """Rebuild a trained algorithm from ``policy.pt`` (either format) or a training
    checkpoint, with its inference state loaded (``pebl.policy``: targets and optimizers keep
    their initial values, so the result acts and values but is not for training more).
    Returns ``(algo, identity)``. For deployment, ``pebl.load_policy`` gives a
    :class:`pebl.policy.Policy` instead.

    ``need_env``: the caller uses ``identity["env"]`` (evaluate, ensemble-stats,
    uncertainty-map), so a policy trained without an environment is refused in one line."""
    algo, identity, description = read_algorithm(path, device)
    if need_env:
        env = identity.get("env")
        if not env:
            raise PeblError(
                f"policy {path}: trained without an environment, so there is none "
                "to run it in; pebl predict (or pebl.load_policy) gives its "
                "actions, values and uncertainty"
            )
        if not isinstance(env, str):
            raise PeblError(f"policy {path}: its environment {env!r} is not an id")
        obs_shape, n_actions = env_spaces(env)
        action = description["action"]
        size = action.get("n", action.get("dim"))
        if tuple(description["obs_shape"]) != obs_shape or size != n_actions:
            raise PeblError(
                f"policy {path}: observations {description['obs_shape']} and "
                f"{size} actions do not fit env {env} ({list(obs_shape)}, "
                f"{n_actions})"
            )
    return algo, identity


__all__ = [
    "TrainConfig",
    "train",
    "load_policy",
    "fingerprint",
    "same_identity",
    "identity_differences",
]
