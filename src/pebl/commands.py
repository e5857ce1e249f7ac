"""The core ``pebl`` commands: each one's argument definitions and a thin handler that calls
the library (``pebl.collect.datasets``, ``pebl.runs``, ``pebl.evaluate``, ...) and prints."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from pebl.arguments import fraction, speed_arguments
from pebl.arguments import positive_int as _positive_int
from pebl.arguments import seed as _seed
from pebl.collect.datasets import BUILTIN
from pebl.errors import PeblError

# benchmarks/validate_speed.py imports run_training from here
from pebl.runs import run_training
from pebl.speed import resolve_precision

_unit_fraction = fraction(0.0, 1.0, False)


def check_output_path(path: str | Path) -> None:
    """Refuse, before any work, an output path that is a directory or whose parent is a file."""
    from pebl.validate import check_output_path as check

    check(path, "--out")


# --------------------------------------------------------------------------- make-data
def make_data_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--env",
        required=True,
        help="minatar:<game> (epsilon-greedy expert play), "
        "maze2d:<umaze|medium|large>[-dense] (the D4RL planner recipe) or "
        "mujoco:<halfcheetah|hopper|walker2d>-<random|medium|medium-replay|"
        "expert> (D4RL's locomotion recipe from pebl's SAC runs)",
    )
    p.add_argument("--epsilon", type=_unit_fraction, default=None, help="MinAtar: required")
    p.add_argument(
        "--steps",
        type=_positive_int,
        default=None,
        help="default: MinAtar 50 000; maze2d 1M / 2M / 4M (umaze / medium / large); locomotion 1M",
    )
    p.add_argument("--seed", type=_seed, default=0, help="the data seed")
    p.add_argument("--expert", default=BUILTIN, help="MinAtar expert file, or 'builtin'")
    p.add_argument(
        "--policy-dir",
        default=None,
        help="locomotion: the SAC run's directory with expert.pt, medium.pt and "
        "medium_replay.npz (default: results/locomotion/experts/<task>)",
    )
    p.add_argument("--out", required=True, help="output HDF5 file")
    p.add_argument(
        "--summary",
        default=None,
        metavar="FILE.json",
        help="also write a small JSON record of the data set (metadata, command, versions; "
        "locomotion: D4RL's -v2 average beside it) and rebuild summary.md beside it",
    )
    p.add_argument(
        "--no-compress",
        action="store_true",
        help="write without gzip (maze2d files are always compressed)",
    )


def make_data_main(args: argparse.Namespace) -> int:
    from pebl.collect.datasets import make_dataset

    check_output_path(args.out)
    if args.summary is not None:
        from pebl.validate import check_output_path as check

        if not str(args.summary).endswith(".json"):
            raise PeblError(f"--summary {args.summary}: must name a .json file")
        check(args.summary, "--summary")
    data = make_dataset(
        args.env,
        args.out,
        steps=args.steps,
        seed=args.seed,
        epsilon=args.epsilon,
        expert=args.expert,
        policy_dir=args.policy_dir,
        compress=not args.no_compress,
    )
    if args.summary is not None:
        from pebl.collect.datasets import write_dataset_summary

        write_dataset_summary(data, args.out, args.summary)
    print(json.dumps({"out": args.out, **data.attrs}, default=str))
    return 0


# --------------------------------------------------------------------------- inspect
def inspect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="pebl HDF5 file, d4rl:<file.hdf5> or minari:<dataset id>")


def inspect_main(args: argparse.Namespace) -> int:
    """Print the summary of a data set that passes the data checks of ``pebl train``: its
    validation on loading and, when it names an environment, the fit to that environment
    (``pebl.validate.check_data_env``), else what a run without one needs."""
    from pebl.data import describe, load_dataset, load_hdf5
    from pebl.validate import check_data_env, check_no_env_data

    if str(args.path).startswith(("d4rl:", "minari:")):
        data, loaded = load_dataset(args.path), None
    else:
        loaded = load_hdf5(args.path, with_masks=True)
        data = loaded[0]
    env = data.attrs.get("env")
    if env:
        check_data_env(data, env)
    else:
        check_no_env_data(data)
    if loaded is None:
        summary = {
            "size": len(data),
            "obs_shape": list(data.obs_shape),
            "obs_dtype": str(data.observations.dtype).removeprefix("torch."),
            "actions": "discrete" if data.is_discrete else list(data.actions.shape[1:]),
            "reward_mean": float(data.rewards.mean()),
            "terminals": int(data.terminals.sum()),
            "timeouts": int(data.timeouts.sum()),
            "infos": sorted(data.infos),
            "metadata": data.attrs,
        }
    else:
        summary = describe(args.path, loaded)
    print(json.dumps(summary, indent=2, default=str))
    return 0


# --------------------------------------------------------------------------- train
def train_arguments(p: argparse.ArgumentParser) -> None:
    from pebl.algos import REGISTRY

    p.add_argument("--algo", required=True, choices=list(REGISTRY))
    p.add_argument(
        "--dataset", required=True, help="pebl HDF5 file, d4rl:<file.hdf5> or minari:<dataset id>"
    )
    p.add_argument(
        "--env",
        default=None,
        help="evaluation env (default: the data set's); 'none': train without a "
        "simulator (no evaluation; offline metrics on held-out data instead)",
    )
    p.add_argument("--run-dir", required=True, help="checkpoints, logs and result.json go here")
    p.add_argument("--steps", type=_positive_int, default=75_000, help="gradient steps")
    p.add_argument(
        "--seed", type=_seed, default=0, help="the run's seed (networks, masks, sampler)"
    )
    p.add_argument(
        "--eval-episodes", type=_positive_int, default=250, help="final evaluation episodes"
    )
    p.add_argument("--eval-every", type=int, default=0, help="steps; 0 = final evaluation only")
    p.add_argument(
        "--checkpoint-every", type=_positive_int, default=1_000, help="steps between checkpoints"
    )
    p.add_argument(
        "--log-every", type=_positive_int, default=500, help="steps between metrics.csv rows"
    )
    p.add_argument(
        "--holdout-fraction",
        type=float,
        default=0.05,
        help="without an env: the fraction of transitions in [0, 1) held out of "
        "training for the offline metrics (at most 10 000; 0: none)",
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:N)")
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override an algorithm setting, e.g. --set heads=15 (repeatable)",
    )
    speed_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def print_result(result: dict) -> None:
    over = result.get("overestimation") or {}
    parts = [
        f"{result['algo']}: return {result['return_mean']:.2f} ± {result['return_std']:.2f}"
        f" over {result['episodes']} episodes"
    ]
    if over:
        parts.append(f"over-estimation (mean) {over['mean']:+.2f}")
        if over.get("lower_bound") is not None:
            parts.append(f"(lower bound) {over['lower_bound']:+.2f}")
    print(", ".join(parts))


def train_main(args: argparse.Namespace) -> int:
    from pebl.config import parse_assignments
    from pebl.train import TrainConfig

    cfg = TrainConfig(
        steps=args.steps,
        seed=args.seed,
        eval_episodes=args.eval_episodes,
        eval_every=args.eval_every,
        checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
        device=args.device,
        progress=not args.no_progress,
        compile=args.compile,
        precision=resolve_precision(args.precision, args.device),
        holdout_fraction=args.holdout_fraction,
    )
    result = run_training(
        args.algo, args.dataset, args.run_dir, cfg, parse_assignments(args.set), args.env
    )
    if result["return_mean"] is None:  # no environment: the offline metrics stand in
        m = result.get("offline_metrics") or {}
        parts = [f"{result['algo']}: no evaluation (no environment)"]
        for key in ("td_error_abs_mean", "sigma_data_actions", "initial_value_mean"):
            if m.get(key) is not None:
                parts.append(f"{key} {m[key]:.4g}")
        print(", ".join(parts))
    else:
        print_result(result)
    print(f"result: {Path(args.run_dir) / 'result.json'}")
    return 0


# --------------------------------------------------------------------------- evaluate
def evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("policy", help="policy.pt (or checkpoint.pt) from a training run")
    p.add_argument("--episodes", type=_positive_int, default=250, help="evaluation episodes")
    p.add_argument(
        "--seed", type=_seed, default=12345, help="the first episode's seed (one per episode)"
    )
    p.add_argument(
        "--step-cap",
        type=_positive_int,
        default=None,
        help="episode step limit (default: MinAtar 10 000, maze2d D4RL's)",
    )
    p.add_argument(
        "--num-envs", type=_positive_int, default=16, help="environments stepped together"
    )
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:N)")


def evaluate_main(args: argparse.Namespace) -> int:
    from pebl.envs import make_env
    from pebl.evaluate import evaluate
    from pebl.train import load_policy
    from pebl.validate import check_env_seeds

    algo, identity = load_policy(args.policy, args.device)
    check_env_seeds(identity["env"], args.seed, args.seed + args.episodes - 1)
    result = evaluate(
        algo,
        lambda: make_env(identity["env"], args.step_cap),
        args.episodes,
        args.seed,
        args.num_envs,
    )
    print(json.dumps({"algo": identity["algo"], "env": identity["env"], **result.summary()}))
    return 0


def ensemble_stats_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("policy", help="policy.pt (or checkpoint.pt) of an ensemble algorithm")
    p.add_argument(
        "--dataset", required=True, help="pebl HDF5 file, d4rl:<file.hdf5> or minari:<dataset id>"
    )
    p.add_argument(
        "--states",
        type=_positive_int,
        default=4096,
        help="transitions drawn (uniformly, seeded) from the data set",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of the transitions drawn")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:N)")
    p.add_argument(
        "--out",
        default=None,
        help="also write the numbers as a result file (JSON: with the command, policy file "
        "and its run's identity, versions, machine and wall time)",
    )


def ensemble_stats_main(args: argparse.Namespace) -> int:
    from pebl.algos import check_kind
    from pebl.data.loaders import load_dataset
    from pebl.diagnostics import ensemble_stats
    from pebl.envs import env_spaces
    from pebl.train import load_policy
    from pebl.validate import check_data_env

    if args.out is not None:
        check_output_path(args.out)
    start = time.monotonic()
    algo, identity = load_policy(args.policy, args.device)
    data = load_dataset(args.dataset)
    check_kind(identity["algo"], data)
    check_data_env(data, identity["env"])
    data = data.to(args.device)
    _, n_actions = env_spaces(identity["env"])
    stats = ensemble_stats(algo, data, n_actions, args.states, args.seed)
    record = {"algo": identity["algo"], "env": identity["env"], "dataset": str(args.dataset)}
    record.update(stats)
    print(json.dumps(record))
    if args.out is not None:
        from pebl.io import write_json
        from pebl.provenance import command_line, machine_info, package_versions

        write_json(
            args.out,
            record
            | {
                "policy": str(args.policy),
                # which run the policy file is (algorithm, config, data fingerprint, seed):
                # the file itself is run data, so this is what identifies it from results/
                "policy_identity": identity,
                "seed": args.seed,
                "command": command_line(),
                "versions": package_versions(),
                "machine": machine_info(args.device),
                "wall_time_s": time.monotonic() - start,
            },
        )
    return 0


# --------------------------------------------------------------------------- train-expert
def train_expert_arguments(p: argparse.ArgumentParser) -> None:
    from pebl.envs.minatar import GAMES

    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--game", choices=list(GAMES), help="MinAtar: an online DQN expert")
    target.add_argument(
        "--env",
        metavar="mujoco:TASK",
        help="mujoco:<halfcheetah|hopper|walker2d>: online SAC, the expert and "
        "medium snapshots of the locomotion data sets",
    )
    p.add_argument(
        "--steps", type=_positive_int, default=1_000_000, help="online environment steps"
    )
    p.add_argument("--seed", type=_seed, default=0, help="the run's seed")
    p.add_argument("--run-dir", required=True, help="checkpoints and the expert's files go here")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--compile",
        action="store_true",
        help="locomotion: torch.compile SAC's update maths (~1.16x here; float reassociation, "
        "so a run resumed with another setting continues with other rounding)",
    )
    p.add_argument(
        "--export-to",
        default=None,
        metavar="PATH",
        help="MinAtar: do not train: export the run's latest checkpoint to an expert "
        "file, with its greedy return measured over 100 episodes",
    )
    p.add_argument(
        "--end-at-checkpoint",
        action="store_true",
        help="locomotion: do not train on: end the run at its checkpoint and choose the expert "
        "and medium from what it saved so far (for a run whose action log trajectory.npz "
        "is lost and so cannot resume exactly; medium-replay's log is regenerated by "
        "rerunning the run's start, checked against its logged returns)",
    )


def train_expert_main(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    if Path(args.run_dir).exists() and not Path(args.run_dir).is_dir():
        raise PeblError(f"--run-dir {args.run_dir}: not a directory")
    if args.env is not None:
        from pebl.collect.sac_online import OnlineSACConfig, train_online_sac

        family, _, task = args.env.partition(":")
        if family != "mujoco":
            raise PeblError(
                f"--env {args.env!r}: train-expert --env takes mujoco:<task>; "
                "MinAtar experts take --game"
            )
        if args.export_to:
            raise PeblError(
                "--export-to is for MinAtar experts; a locomotion run writes its "
                "policy files itself (expert.pt, snapshots/)"
            )
        from pebl.collect.sac_online import end_at_checkpoint
        from pebl.speed import SpeedOptions, keep_freed_memory

        cfg = OnlineSACConfig(task=task, total_steps=args.steps, seed=args.seed)
        cfg.validate()
        if args.end_at_checkpoint and not (Path(args.run_dir) / "state.pt").is_file():
            raise PeblError(f"--end-at-checkpoint: {args.run_dir} holds no checkpoint (state.pt)")
        keep_freed_memory()
        run = end_at_checkpoint if args.end_at_checkpoint else train_online_sac
        path = run(
            cfg,
            args.run_dir,
            progress=not args.no_progress,
            speed=SpeedOptions(compile=args.compile),
        )
        print(f"expert: {path}")
        return 0

    from pebl.collect.dqn_expert import ExpertConfig, export_expert, train_expert

    if args.compile or args.end_at_checkpoint:
        flag = "--compile" if args.compile else "--end-at-checkpoint"
        raise PeblError(f"{flag} is for locomotion runs (--env); not for MinAtar experts")

    if args.export_to:
        from pebl.validate import check_output_path as check

        check(args.export_to, "--export-to")
        meta = export_expert(args.run_dir, args.game, args.export_to)
        print(json.dumps({k: v for k, v in meta.items() if k != "history"}))
        return 0
    path = train_expert(
        ExpertConfig(game=args.game, total_steps=args.steps, seed=args.seed),
        args.run_dir,
        progress=not args.no_progress,
    )
    print(f"expert: {path}")
    return 0
