"""FQE against the simulator on maze2d: what `pebl ope` estimates vs the discounted return.

The continuous counterpart of ``python -m pebl.experiments.ope_validation`` (MinAtar). One
data set, a maze2d file made with D4RL's recipe (``pebl make-data --env maze2d:umaze --seed
0``). Its "episodes" for FQE are the stretches between target switches (the data is one
continuing trajectory whose ``timeouts`` mark the switches; FQE bootstraps across them, so the
value it estimates is the infinite-horizon one). Deterministic targets:

* the trained pebl policies given with ``--policy NAME=FILE`` (e.g. PEBL SAC, SAC, BC);
* ``planner``: the data's own controller made memoryless and noise-free: a PD step
  ``clip(10 (w - position) - velocity, -1, 1)`` towards ``w``, the next cell on the greedy
  Q-iteration path from the current cell to the evaluation goal (the goal itself in its cell);
* ``stay``: the zero action.

Truth: for ``--starts`` initial states drawn uniformly from the data's (its rows after a switch,
each with its exact ``infos/qpos`` and ``infos/qvel``), the simulator is set to that state and
the policy rolled out for ``--horizon`` steps without a time limit; the value is the mean over
starts of ``sum_t gamma^t r_t`` with the data's reward convention (the sparse goal reward of the
position *before* each step, as the data's rewards are relabelled). FQE's estimate is the mean
of ``Q(s0, pi(s0))`` over all the data's initial states, so both sides average over the same
distribution. The horizon cut loses at most ``gamma^H / (1 - gamma)`` (0.0043 at H = 1000).

    OMP_NUM_THREADS=1 python benchmarks/validate_ope_maze2d.py \
        --dataset data/maze2d/maze2d-umaze-v1_seed0_n1000000.hdf5 \
        --policy "PEBL SAC=runs/ope-maze2d/pebl_sac/policy.pt" ... --out-dir results/ope/maze2d
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from pebl.collect.maze2d import D_GAIN, P_GAIN, greedy_next_cells
from pebl.data import load_hdf5
from pebl.envs.maze2d import GOAL_RADIUS, Maze2DEnv, goal_cell, goal_xy, maze_walls
from pebl.errors import PeblError, run_script
from pebl.experiments.ope_validation import plot_validation
from pebl.io import write_json
from pebl.ope import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_STEPS,
    FQEConfig,
    TargetPolicy,
    derived_seed,
    estimate_value,
    initial_state_rows,
    load_target,
    provenance,
)
from pebl.uncertainty.metrics import spearman


def planner_target(maze: str) -> TargetPolicy:
    """The memoryless, noise-free waypoint controller towards the evaluation goal."""
    walls = maze_walls(maze)
    table = torch.as_tensor(greedy_next_cells(walls, goal_cell(maze)), dtype=torch.float32)
    goal = torch.as_tensor(goal_xy(maze), dtype=torch.float32)
    rows, cols = walls.shape

    def act(obs: torch.Tensor) -> torch.Tensor:
        pos, vel = obs[:, :2], obs[:, 2:4]
        # D4RL's gridify: round half to even, as torch.round does
        cell = torch.round(pos).long()
        i = cell[:, 0].clamp(0, rows - 1)
        j = cell[:, 1].clamp(0, cols - 1)
        waypoint = table[i, j]
        at_goal = (cell == torch.as_tensor(goal_cell(maze))).all(1, keepdim=True)
        waypoint = torch.where(at_goal, goal.expand_as(waypoint), waypoint)
        return (P_GAIN * (waypoint - pos) + D_GAIN * vel).clamp(-1.0, 1.0)

    return TargetPolicy(act, (4,), 2, False, name="planner")


def stay_target() -> TargetPolicy:
    return TargetPolicy(lambda obs: torch.zeros(len(obs), 2), (4,), 2, False, name="stay")


def true_values(
    target: TargetPolicy,
    maze: str,
    qpos: np.ndarray,
    qvel: np.ndarray,
    gamma: float,
    horizon: int,
) -> np.ndarray:
    """Discounted return from each start (data reward convention: goal reward of the position
    before each step), all starts stepped together."""
    envs = [Maze2DEnv(maze, max_episode_steps=0) for _ in range(len(qpos))]
    obs = np.stack(
        [
            e.reset(options={"qpos": p, "qvel": v})[0]
            for e, p, v in zip(envs, qpos, qvel, strict=True)
        ]
    )
    goal = goal_xy(maze)
    returns = np.zeros(len(envs))
    for t in range(horizon):
        near = np.hypot(obs[:, 0] - goal[0], obs[:, 1] - goal[1]) <= GOAL_RADIUS
        returns += gamma**t * near
        actions = target.actions(torch.as_tensor(obs)).numpy()
        obs = np.stack([e.step(a)[0] for e, a in zip(envs, actions, strict=True)])
    return returns


def parse_policy(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name.strip() or not path.strip():
        raise argparse.ArgumentTypeError(f"--policy: expected NAME=FILE, got {text!r}")
    return name.strip(), path.strip()


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="a pebl maze2d HDF5 file")
    p.add_argument(
        "--policy",
        type=parse_policy,
        action="append",
        default=[],
        help="NAME=FILE of a trained continuous pebl policy (repeatable)",
    )
    p.add_argument(
        "--starts",
        type=int,
        default=1000,
        help="initial states rolled out for the truth (default: %(default)s)",
    )
    p.add_argument("--horizon", type=int, default=1000, help="rollout steps (default: %(default)s)")
    p.add_argument(
        "--steps", type=int, default=DEFAULT_STEPS, help="FQE steps per fit (default: %(default)s)"
    )
    p.add_argument(
        "--bootstrap",
        type=int,
        default=DEFAULT_BOOTSTRAP,
        help="episode-bootstrap fits (default: %(default)s)",
    )
    p.add_argument("--gamma", type=float, default=0.99, help="discount (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="default: %(default)s")
    p.add_argument("--out-dir", default="results/ope/maze2d", help="default: %(default)s")
    args = p.parse_args(argv)
    if args.starts < 2 or args.horizon < 1 or args.steps < 1:
        p.error("--starts must be >= 2, --horizon and --steps >= 1")
    t0 = time.perf_counter()
    data = load_hdf5(args.dataset)
    env_id = str(data.attrs.get("env", ""))
    if not env_id.startswith("maze2d:") or "qpos" not in data.infos:
        raise PeblError(f"{args.dataset}: not a pebl maze2d data set (env {env_id!r})")
    maze = env_id.split(":", 1)[1].split("-")[0]
    if "dense" in env_id:
        raise PeblError("the truth uses the sparse reward; give a sparse maze2d data set")

    starts = initial_state_rows(data).numpy()
    rng = np.random.default_rng(derived_seed(args.seed, 300))
    picked = rng.choice(starts, size=min(args.starts, len(starts)), replace=False)
    qpos = data.infos["qpos"][picked].double().numpy()
    qvel = data.infos["qvel"][picked].double().numpy()

    targets = [(name, load_target(path)) for name, path in args.policy]
    targets += [
        ("planner (data's controller, no noise)", planner_target(maze)),
        ("stay (zero action)", stay_target()),
    ]
    rows: list[dict[str, Any]] = []
    for k, (name, target) in enumerate(tqdm(targets, desc="policies", file=sys.stderr)):
        if target.discrete:
            raise PeblError(f"{name}: a discrete policy cannot act on maze2d")
        t_roll = time.perf_counter()
        g0 = true_values(target, maze, qpos, qvel, args.gamma, args.horizon)
        roll_s = time.perf_counter() - t_roll
        res = estimate_value(
            target, data, args.gamma, args.steps, derived_seed(args.seed, k), args.bootstrap
        )
        truth = float(g0.mean())
        rows.append(
            {
                "name": name,
                "policy": target.describe(),
                "estimate": res.estimate,
                "ci95": [res.ci_low, res.ci_high],
                "bootstrap_estimates": res.bootstrap_estimates,
                "true_value": truth,
                "true_value_se": float(g0.std(ddof=1) / math.sqrt(len(g0))),
                "error": res.estimate - truth,
                "ci_covers_truth": bool(res.ci_low <= truth <= res.ci_high),
                "fqe_seconds": round(res.seconds, 1),
                "rollout_seconds": round(roll_s, 1),
            }
        )
        tqdm.write(
            f"{name}: estimate {res.estimate:.3f} [{res.ci_low:.3f}, {res.ci_high:.3f}]"
            f", truth {truth:.3f} ± {rows[-1]['true_value_se']:.3f}",
            file=sys.stderr,
        )
    est = [r["estimate"] for r in rows]
    truth = [r["true_value"] for r in rows]
    summary = {
        "spearman": spearman(est, truth),
        "mean_absolute_error": float(np.mean(np.abs(np.subtract(est, truth)))),
        "ci_coverage": f"{sum(r['ci_covers_truth'] for r in rows)}/{len(rows)}",
        "policies": len(rows),
    }
    report = {
        "what": "FQE estimates of J(pi) at a maze2d data set's initial states vs the "
        "simulator's discounted return from the same states",
        "summary": summary,
        "policies": rows,
        "scale": {
            "data": {
                "file": args.dataset,
                "env": env_id,
                "transitions": len(data),
                "initial_states": int(len(starts)),
                "attrs_seed": data.attrs.get("seed"),
            },
            "fqe": {
                **FQEConfig(gamma=args.gamma, steps=args.steps).__dict__,
                "bootstrap": args.bootstrap,
                "seed": args.seed,
            },
            "truth": {
                "starts": len(picked),
                "horizon": args.horizon,
                "gamma": args.gamma,
                "truncation_bound": args.gamma**args.horizon / (1 - args.gamma),
                "reward": "sparse goal reward of the position before each step",
            },
        },
        "seconds": round(time.perf_counter() - t0, 1),
        "torch_threads": torch.get_num_threads(),
        **provenance(),
        "command": shlex.join(["python", "benchmarks/validate_ope_maze2d.py", *argv]),
    }
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "validation.json", report)
    plot_validation(
        rows,
        out / "estimate_vs_truth.png",
        f"FQE vs truth: {env_id}, {len(data)} transitions\n"
        f"Spearman {summary['spearman']:.2f}, MAE "
        f"{summary['mean_absolute_error']:.2f}, gamma {args.gamma:g}",
    )
    print(f"wrote {out / 'validation.json'}: {summary}")
    return 0


if __name__ == "__main__":
    run_script(main)
