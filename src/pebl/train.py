"""The one offline training loop, for every algorithm.

Step budget, periodic evaluation, CSV + TensorBoard logs, a tqdm bar, periodic atomic
checkpoints, resume by rerunning the same command, and a guard that stops on NaN/inf.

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
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from pebl import algos, offline
from pebl.config import to_dict
from pebl.data import Sampler, Transitions, bootstrap_masks
from pebl.envs import env_spaces, make_env
from pebl.envs.scores import normalized_score
from pebl.errors import PeblError
from pebl.evaluate import evaluate
from pebl.io import atomic_path, load_torch, save_torch, write_json
from pebl.policy import (
    inference_module,
    policy_description,
    read_algorithm,
    sigma_calibration,
    write_policy_file,
)
from pebl.provenance import command_line, machine_info, package_versions
from pebl.speed import SpeedOptions, keep_freed_memory

CHECKPOINT_FORMAT = "pebl-checkpoint-v1"
#: the ``env_id`` (and ``pebl train --env``) of a run without a simulator
NO_ENV = "none"
NO_ENV_REASON = ("no environment (the data set names none, or --env none): returns cannot be "
                 "measured; offline metrics on held-out data stand in (offline_metrics)")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 75_000
    log_every: int = 500
    checkpoint_every: int = 5_000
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


# Settings that do not change the numbers, or (speed options) that are named in a run's
# identity only when set, so runs made before the options existed still resume and match.
# The final evaluation's episode count is one of them: a finished run asked for more episodes
# re-evaluates its saved final policy (``_reevaluate``) instead of training again.
_NOT_IN_IDENTITY = ("progress", "eval_episodes")
_IN_IDENTITY_WHEN_SET = {k: getattr(TrainConfig(), k)
                         for k in ("compile", "precision", "holdout_fraction")}


def run_identity_config(cfg: TrainConfig) -> dict[str, Any]:
    return {
        k: v for k, v in to_dict(cfg).items()
        if k not in _NOT_IN_IDENTITY
        and not (k in _IN_IDENTITY_WHEN_SET and v == _IN_IDENTITY_WHEN_SET[k])
    }


def same_identity(
    stored: dict | None, current: dict, config_defaults: dict[str, Any] | None = None
) -> bool:
    """Whether a stored run identity is this run's; settings later moved out of the identity
    (``_NOT_IN_IDENTITY``) are ignored in identities written before the move, and algorithm
    config fields added since (absent from the stored config) count as their defaults
    (``config_defaults``: the config class's defaults, ``to_dict``-ed)."""
    if not isinstance(stored, dict) or not isinstance(stored.get("train_config"), dict):
        return False
    tc = {k: v for k, v in stored["train_config"].items() if k not in _NOT_IN_IDENTITY}
    stored = {**stored, "train_config": tc}
    if config_defaults and isinstance(stored.get("config"), dict):
        added = {k: v for k, v in config_defaults.items() if k not in stored["config"]}
        stored["config"] = {**added, **stored["config"]}
    return stored == current


def fingerprint(data: Transitions) -> str:
    """A cheap content hash of a data set (size, shapes and a strided sample of its arrays)."""
    h = hashlib.sha256()
    n = len(data)
    idx = torch.linspace(0, n - 1, steps=min(n, 4096)).long()
    arrays = (data.observations, data.actions, data.rewards, data.terminals,
              data.next_observations)
    for t in arrays:
        h.update(str(tuple(t.shape)).encode())
        h.update(t[idx].contiguous().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def _eval_seed(seed: int, step: int) -> int:
    # Disjoint from data-collection seeds (< 2**31 draws are reset seeds there, but these are
    # fixed, documented offsets so every algorithm is evaluated on the same episodes).
    return 1_000_000 * (seed + 1) + step


def _check_compatible(algo_name: str, data: Transitions, env_id: str,
                      obs_shape: tuple[int, ...], n_actions: int) -> None:
    """One-line errors for an algorithm, data set and environment that do not fit together."""
    if tuple(data.obs_shape) != tuple(obs_shape):
        raise PeblError(f"data set observations have shape {tuple(data.obs_shape)}, env "
                        f"{env_id} has {tuple(obs_shape)}")
    _check_kind(algo_name, data)
    if data.is_discrete:
        low, high = int(data.actions.min()), int(data.actions.max())
        if low < 0 or high >= n_actions:
            raise PeblError(f"data set actions span {low}..{high}; env {env_id} has "
                            f"{n_actions} actions")
    elif data.actions.shape[1] != n_actions:
        raise PeblError(f"data set actions have dimension {data.actions.shape[1]}; env "
                        f"{env_id} has {n_actions}")


def _check_kind(algo_name: str, data: Transitions) -> None:
    _, _, kind = algos.lookup(algo_name)
    if (kind == "discrete") != data.is_discrete:
        have = "discrete" if data.is_discrete else "continuous"
        raise PeblError(f"{algo_name} is for {kind} actions but the data set's are {have}")


def data_spaces(data: Transitions) -> tuple[tuple[int, ...], int]:
    """Observation shape and action size of a data set, for a run without an environment:
    discrete, ``attrs["n_actions"]`` when given (it must cover the data) or the largest
    action + 1; continuous, the action dimension (actions in [-1, 1])."""
    if not data.is_discrete:
        return tuple(data.obs_shape), int(data.actions.shape[1])
    needed = int(data.actions.max()) + 1 if len(data) else 1
    stated = data.attrs.get("n_actions")
    if stated is None:
        return tuple(data.obs_shape), needed
    if not isinstance(stated, int) or stated < needed:
        raise PeblError(f"data set metadata n_actions={stated!r} does not cover its actions "
                        f"(0..{needed - 1})")
    return tuple(data.obs_shape), stated


def _finite(metrics: dict[str, float]) -> str | None:
    for key, value in metrics.items():
        if not math.isfinite(value):
            return key
    return None


class _CsvLog:
    """Append-only CSV whose rows after a given step are dropped on resume."""

    def __init__(self, path: Path, resume_step: int) -> None:
        self.path = path
        self.fields: list[str] | None = None
        if path.exists():
            with path.open() as f:
                rows = list(csv.DictReader(f))
            # A row cut short by a kill has missing fields: drop it with the rows after resume.
            kept = [r for r in rows if None not in r.values() and r["step"]
                    and int(r["step"]) <= resume_step]
            self.fields = list(rows[0].keys()) if rows else None
            with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
                if self.fields:
                    w = csv.DictWriter(f, fieldnames=self.fields)
                    w.writeheader()
                    w.writerows(kept)

    def write(self, row: dict[str, Any]) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row.keys())
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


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
    (module docstring). Rerunning with the same arguments resumes from
    ``run_dir/checkpoint.pt``; a finished run returns its stored ``result.json``.
    """
    if env_id in (None, "", NO_ENV):
        env_id = None
    if not 0.0 <= cfg.holdout_fraction < 1.0:
        raise PeblError(f"holdout_fraction must be in [0, 1), got {cfg.holdout_fraction}")
    if cfg.checkpoint_every % cfg.log_every:
        raise PeblError("checkpoint_every must be a multiple of log_every")
    if cfg.eval_every and cfg.eval_every % cfg.log_every:
        raise PeblError("eval_every must be a multiple of log_every")
    run_dir = Path(run_dir)
    result_path = run_dir / "result.json"
    ckpt_path = run_dir / "checkpoint.pt"
    config_defaults = to_dict(type(algo_config)())
    identity = {
        "algo": algo_name,
        "config": to_dict(algo_config),
        "train_config": run_identity_config(cfg),
        "dataset_fingerprint": fingerprint(data),
        "env": env_id,
    }
    if result_path.exists():
        stored = json.loads(result_path.read_text())
        if same_identity(stored.get("identity"), identity, config_defaults):
            if env_id is not None and stored.get("episodes") != cfg.eval_episodes:
                stored = _reevaluate(stored, run_dir / "policy.pt", cfg)
                write_json(result_path, stored)
            return stored
        raise PeblError(f"{run_dir} holds a finished run with other settings; use a new --run-dir")

    held, initial_obs, held_out, full_size = None, None, False, len(data)
    if env_id is None:
        _check_kind(algo_name, data)
        obs_shape, n_actions = data_spaces(data)
        train_rows, held_rows = offline.holdout_split(len(data), cfg.holdout_fraction, cfg.seed)
        starts = offline.thin(offline.episode_starts(data), offline.INITIAL_STATES_CAP)
        initial_obs = data.observations[starts]
        if len(held_rows):
            held, data = data.subset(held_rows), data.subset(train_rows)
    else:
        obs_shape, n_actions = env_spaces(env_id)
        _check_compatible(algo_name, data, env_id, obs_shape, n_actions)
    device = cfg.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PeblError("device cuda requested but CUDA is not available")
    speed = SpeedOptions(cfg.compile, cfg.precision)
    keep_freed_memory()
    if speed.compile:
        torch.compiler.reset()  # earlier runs' compiled code (an experiment runs many in turn)
    torch.manual_seed(cfg.seed)
    algo = algos.build(algo_name, obs_shape, n_actions, algo_config, device=device)
    algo.set_speed(speed)
    data = data.to(device)
    if env_id is None:
        # No rows held out (holdout_fraction 0): the TD error is measured on a fixed sample of
        # the training data instead, and result.json says so (td_held_out: false).
        held_out = held is not None
        if held is None:
            held = data.subset(offline.thin(torch.arange(len(data)), offline.HOLDOUT_CAP))
        held, initial_obs = held.to(device), initial_obs.to(device)
    masks = None
    if algo.mask_heads:
        masks = bootstrap_masks(len(data), algo.mask_heads, algo.mask_prob, cfg.seed).to(device)
    sampler = Sampler(data, algo_config.batch_size, seed=cfg.seed, masks=masks, device=device)

    step, history, wall_before = 0, [], 0.0
    if ckpt_path.exists():
        ck = load_torch(ckpt_path)
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise PeblError(f"checkpoint {ckpt_path}: not a pebl training checkpoint")
        if not same_identity(json.loads(ck["identity_json"]), identity, config_defaults):
            raise PeblError(f"{run_dir} holds a run with other settings; use a new --run-dir")
        try:
            algo.load_state_dict(ck["algorithm"])
            sampler.load_state_dict(ck["sampler"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise PeblError(
                f"checkpoint {ckpt_path}: does not match the algorithm ({exc})"
            ) from None
        torch.set_rng_state(ck["torch_rng"])
        step = int(ck["step"])
        history = json.loads(ck["history_json"])
        wall_before = float(ck["wall_time_s"])
    algo.attach_data(sampler.data)

    run_dir.mkdir(parents=True, exist_ok=True)
    csv_log = _CsvLog(run_dir / "metrics.csv", step)
    writer = None
    if cfg.tensorboard:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"), purge_step=step + 1 if step else None)

    def make_eval_env():
        return make_env(env_id, max_episode_steps=cfg.eval_step_cap)

    gamma = float(getattr(algo_config, "gamma", 0.99))

    def offline_eval() -> dict[str, Any]:
        return offline.offline_metrics(algo, held, initial_obs, gamma, held_out)

    # A checkpoint states its spaces too, so pebl.load_policy reads one even without an env.
    spaces_json = json.dumps(policy_description(
        algo_name, obs_shape, n_actions, data.is_discrete,
        str(data.observations.dtype).removeprefix("torch."), False, None))

    def checkpoint() -> None:
        save_torch(ckpt_path, {
            "format": CHECKPOINT_FORMAT,
            "identity_json": json.dumps(identity),
            "policy_json": spaces_json,
            "step": step,
            "algorithm": algo.state_dict(),
            "sampler": sampler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "history_json": json.dumps(history),
            "wall_time_s": wall_before + (time.time() - t0),
        })

    t0 = time.time()
    sums: dict[str, torch.Tensor] = {}
    window = 0
    bar = tqdm(total=cfg.steps, initial=step, disable=not cfg.progress, desc=algo_name,
               dynamic_ncols=True)
    while step < cfg.steps:
        metrics = algo.update(sampler.sample())
        for key, value in metrics.items():
            sums[key] = sums[key] + value if key in sums else value.detach().clone()
        window += 1
        step += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            row = {key: float(value) / window for key, value in sums.items()}
            sums, window = {}, 0
            bad = _finite(row)
            if bad is not None:
                bar.close()
                kept = "the last good checkpoint is kept" if ckpt_path.exists() else "no checkpoint"
                raise PeblError(
                    f"training diverged: {bad} is {row[bad]} at step {step}; {kept}"
                    f" ({ckpt_path})"
                )
            csv_log.write({"step": step, **row})
            if writer is not None:
                for key, value in row.items():
                    writer.add_scalar(f"train/{key}", value, step)
            bar.set_postfix({k: f"{v:.3g}" for k, v in list(row.items())[:3]})
        if cfg.eval_every and step % cfg.eval_every == 0 and step < cfg.steps:
            if env_id is None:
                ev = offline_eval()
                history.append({"step": step, **ev})
                if writer is not None:
                    _log_offline(writer, ev, step)
            else:
                ev = evaluate(algo, make_eval_env, cfg.eval_episodes_during,
                              _eval_seed(cfg.seed, step), cfg.eval_num_envs, gamma=gamma).summary()
                history.append({"step": step, **ev})
                if writer is not None:
                    writer.add_scalar("eval/return_mean", ev["return_mean"], step)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            checkpoint()  # the last one too: a kill during the final evaluation loses no steps
    bar.close()

    module = inference_module(algo)  # shares the algorithm's networks
    calibration = sigma_calibration(module, data.observations, data.actions, cfg.seed)
    if env_id is None:
        summary = offline_eval()
        if calibration is not None:
            module.sigma_threshold.fill_(calibration["sigma_threshold"])
            summary["ood_fraction"] = _ood_fraction(module, held)
            summary["sigma_threshold"] = calibration["sigma_threshold"]
        history = [*history, {"step": step, **summary, "final": True}]
        if writer is not None:
            _log_offline(writer, summary, step)
            writer.close()
    else:
        summary = _final_evaluation(algo, env_id, cfg.seed, cfg)
        history = [*history, {"step": step, **summary, "final": True}]
        if writer is not None:
            writer.add_scalar("eval/return_mean", summary["return_mean"], step)
            writer.close()
    obs_dtype = str(data.observations.dtype).removeprefix("torch.")
    write_policy_file(run_dir / "policy.pt", algo, algo_name, identity, policy_description(
        algo_name, obs_shape, n_actions, data.is_discrete, obs_dtype, module.ensemble,
        calibration))
    wall = wall_before + (time.time() - t0)
    info = dict(dataset_info or {})
    info.setdefault("size", full_size)
    for key in ("name", "epsilon", "seed", "env"):
        if key in data.attrs:
            info.setdefault(key, data.attrs[key])
    result = {
        "algo": algo_name,
        "env": env_id,
        "dataset": info,
        "seed": cfg.seed,
        "gradient_steps": step,
        **(_final_fields(env_id, summary) if env_id is not None else _offline_fields(summary)),
        "eval_step_cap": make_eval_env().max_episode_steps if env_id is not None else None,
        "learning_curve": history,
        "command": command_line(),
        "config": to_dict(algo_config),
        "train_config": to_dict(cfg),
        "versions": package_versions(),
        "machine": machine_info(device),
        "wall_time_s": wall,
        "identity": identity,
    }
    write_json(result_path, result)
    if ckpt_path.exists():
        ckpt_path.unlink()  # the run is complete; policy.pt and result.json remain
    return result


def _log_offline(writer: Any, metrics: dict[str, Any], step: int) -> None:
    for key, value in metrics.items():
        if isinstance(value, float):
            writer.add_scalar(f"offline/{key}", value, step)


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
    return evaluate(algo, lambda: make_env(env_id, max_episode_steps=cfg.eval_step_cap),
                    cfg.eval_episodes, _eval_seed(seed, 0), cfg.eval_num_envs,
                    gamma=float(getattr(algo.config, "gamma", 0.99))).summary()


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


def _reevaluate(stored: dict, policy_path: Path, cfg: TrainConfig) -> dict:
    """A finished run's final evaluation over ``cfg.eval_episodes`` episodes instead of the
    stored count: the saved final policy, on the same evaluation seeds; training is untouched."""
    if not policy_path.is_file():
        raise PeblError(f"{policy_path}: missing, so the finished run cannot be re-evaluated "
                        f"over {cfg.eval_episodes} episodes")
    algo, _ = load_policy(policy_path, cfg.device)
    t0 = time.time()
    summary = _final_evaluation(algo, stored["env"], stored["seed"], cfg)
    curve = [c for c in stored.get("learning_curve", []) if not c.get("final")]
    return {
        **stored,
        **_final_fields(stored["env"], summary),
        "learning_curve": [*curve, {"step": stored["gradient_steps"], **summary, "final": True}],
        "train_config": {**stored.get("train_config", {}), "eval_episodes": cfg.eval_episodes},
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
    algo, identity, _ = read_algorithm(path, device)
    if need_env and not identity.get("env"):
        raise PeblError(f"policy {path}: trained without an environment, so there is none to "
                        "run it in; pebl predict (or pebl.load_policy) gives its actions, "
                        "values and uncertainty")
    return algo, identity


__all__ = ["TrainConfig", "train", "load_policy", "fingerprint"]
