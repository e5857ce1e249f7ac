"""Fitted-Q evaluation against the simulator on MinAtar (results/ope/README.md).

``python -m pebl.experiments.ope_validation`` (:func:`validate`) checks :mod:`pebl.ope` at its
defaults: on one fixed data set (50 000 epsilon-greedy steps, epsilon 0.5, of the committed
Breakout expert, seed 2024) it compares FQE's estimate and interval for the expert acted
epsilon-greedily at epsilon 0, 0.2, 0.5 and 1, and for a BC policy trained 300 updates on the
data, with each policy's mean discounted return over 1000 simulator episodes from the same
reset distribution; it reports the Spearman rank correlation over the policies, the mean
absolute error and the interval coverage, and writes ``results/ope/validation.json`` and
``estimate_vs_truth.png`` (about 15 minutes on one thread).
``benchmarks/validate_ope_maze2d.py`` is its continuous counterpart.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pebl.arguments import bootstrap_count, positive_int
from pebl.data import Transitions
from pebl.errors import run_script
from pebl.ope import (
    DEFAULT_BOOTSTRAP,
    DEFAULT_STEPS,
    FQEConfig,
    TargetPolicy,
    as_target,
    derived_seed,
    estimate_value,
    expert_target,
    initial_state_rows,
    provenance,
    rollout_returns,
)
from pebl.uncertainty.metrics import spearman

EXPERTS = Path(__file__).resolve().parents[1] / "assets" / "experts"

#: the validation's defaults: behaviour epsilon of the data set, the evaluated epsilons, seeds
VALIDATION: dict[str, Any] = {
    "game": "breakout",
    "behaviour_epsilon": 0.5,
    "data_steps": 50_000,
    "data_seed": 2024,
    "epsilons": (0.0, 0.2, 0.5, 1.0),
    "bc_steps": 300,
    "episodes": 1000,
    "rollout_seed": 777_000,
    "horizon": 1000,
}


def train_bc_target(data: Transitions, steps: int, seed: int) -> Any:
    """A discrete BC policy (pebl.algos.bc) after ``steps`` updates: a target of a different
    kind from the expert's epsilon-greedy family, acted through pebl's Policy."""
    from pebl.algos.bc import BC, BCConfig
    from pebl.data import Sampler
    from pebl.policy import Policy, inference_module, policy_description

    n_actions = int(data.actions.max()) + 1
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        algo = BC(data.obs_shape, n_actions, BCConfig())
    sampler = Sampler(data, algo.config.batch_size, seed)
    for _ in range(steps):
        algo.update(sampler.sample())
    algo.train_mode(False)
    desc = policy_description("bc", data.obs_shape, n_actions, True, "bool", False, None)
    return Policy(inference_module(algo), desc)


def plot_validation(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """Estimate (with its 95 % interval) against the simulator's discounted return."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pebl.io import atomic_path

    truth = np.array([r["true_value"] for r in rows])
    est = np.array([r["estimate"] for r in rows])
    low = est - np.array([r["ci95"][0] for r in rows])
    high = np.array([r["ci95"][1] for r in rows]) - est
    t_err = 1.96 * np.array([r["true_value_se"] for r in rows])
    fig, ax = plt.subplots(figsize=(5.2, 5.0))
    ax.errorbar(
        truth,
        est,
        yerr=[low, high],
        xerr=t_err,
        fmt="o",
        capsize=3,
        label="FQE estimate, 95 % bootstrap CI",
    )
    for r, x, y in zip(rows, truth, est, strict=True):
        ax.annotate(r["name"], (x, y), textcoords="offset points", xytext=(5, -10), fontsize=8)
    top = float(max(np.max(truth + t_err), np.max(est + high))) * 1.08
    bottom = min(0.0, float(min(np.min(truth - t_err), np.min(est - low))) * 1.08)
    ax.plot([bottom, top], [bottom, top], "k--", lw=1, label="y = x")
    ax.set_xlim(bottom, top)
    ax.set_ylim(bottom, top)
    ax.set_xlabel("true value: mean discounted return of rollouts (±1.96 SE)")
    ax.set_ylabel("FQE estimate at the data's initial states")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp, tmp.open("wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)


def validate(
    out_dir: str | Path = "results/ope",
    steps: int = DEFAULT_STEPS,
    bootstrap: int = DEFAULT_BOOTSTRAP,
    seed: int = 0,
    gamma: float = 0.99,
    settings: dict[str, Any] | None = None,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """FQE against the simulator (module docstring, results/ope/README.md).

    One data set: ``data_steps`` epsilon-greedy steps (``behaviour_epsilon``) of the committed
    MinAtar expert (pebl.collect.epsilon_greedy, seed ``data_seed``). Targets: the expert
    epsilon-greedy at each of ``epsilons``, and a BC policy trained ``bc_steps`` updates on the
    data. For each: FQE's estimate and interval (:func:`estimate_value`) and the true value,
    the mean discounted return of ``episodes`` rollouts (:func:`rollout_returns`) with its
    standard error. Writes ``validation.json`` and ``estimate_vs_truth.png`` in ``out_dir``;
    ``command`` is recorded as the command that made them (default: this process's)."""
    from pebl.collect.dqn_expert import load_expert
    from pebl.collect.epsilon_greedy import generate_epsilon_greedy
    from pebl.envs.minatar import DEFAULT_EVAL_STEP_CAP, make_minatar
    from pebl.io import write_json

    s = {**VALIDATION, **(settings or {})}
    out = Path(out_dir)
    t0 = time.perf_counter()

    def say(line: str) -> None:
        if progress:
            print(f"[{time.perf_counter() - t0:7.1f} s] {line}", file=sys.stderr, flush=True)

    expert_path = EXPERTS / f"{s['game']}.pt"
    net, meta = load_expert(expert_path)
    with torch.random.fork_rng(devices=[]):  # the expert acts deterministically; be sure
        data = generate_epsilon_greedy(
            net, s["game"], s["behaviour_epsilon"], s["data_steps"], seed=s["data_seed"]
        )
    say(f"data set: {len(data)} transitions, {data.attrs['completed_episodes']} episodes")

    targets: list[tuple[str, TargetPolicy]] = [
        (
            f"expert eps={e:g}",
            expert_target(net, net.obs_shape, net.n_actions, e, f"expert eps={e:g}"),
        )
        for e in s["epsilons"]
    ]
    if s["bc_steps"]:
        bc = train_bc_target(data, int(s["bc_steps"]), derived_seed(seed, 900))
        targets.append(
            (f"bc {s['bc_steps']} steps", as_target(bc, name=f"bc {s['bc_steps']} steps"))
        )

    def env() -> Any:
        return make_minatar(
            s["game"], float(data.attrs["sticky_action_prob"]), DEFAULT_EVAL_STEP_CAP
        )

    rows: list[dict[str, Any]] = []
    for i, (name, target) in enumerate(targets):
        t_roll = time.perf_counter()
        g0 = rollout_returns(
            target, env, int(s["episodes"]), int(s["rollout_seed"]), gamma, int(s["horizon"])
        )
        roll_s = time.perf_counter() - t_roll

        def fit_progress(line: str, n: str = name) -> None:
            say(f"{n}: {line}")

        res = estimate_value(
            target,
            data,
            gamma,
            steps,
            derived_seed(seed, i),
            bootstrap,
            progress=fit_progress,
        )
        row = {
            "name": name,
            "policy": target.describe(),
            "estimate": res.estimate,
            "ci95": [res.ci_low, res.ci_high],
            "bootstrap_estimates": res.bootstrap_estimates,
            "fits": res.fits,
            "true_value": float(g0.mean()),
            "true_value_se": float(g0.std(ddof=1) / math.sqrt(len(g0))),
            "error": res.estimate - float(g0.mean()),
            "ci_covers_truth": bool(res.ci_low <= g0.mean() <= res.ci_high),
            "fqe_seconds": round(res.seconds, 1),
            "rollout_seconds": round(roll_s, 1),
            "trace_full_data_fit": [list(t) for t in res.traces[0]],
        }
        rows.append(row)
        say(
            f"{name}: estimate {row['estimate']:.3f} [{res.ci_low:.3f}, {res.ci_high:.3f}], "
            f"truth {row['true_value']:.3f} ± {row['true_value_se']:.3f}"
        )
    est = [r["estimate"] for r in rows]
    truth = [r["true_value"] for r in rows]
    summary = {
        "spearman": spearman(est, truth),
        "mean_absolute_error": float(np.mean(np.abs(np.subtract(est, truth)))),
        "mean_relative_error": float(np.mean(np.abs(np.subtract(est, truth)) / np.abs(truth))),
        "ci_coverage": f"{sum(r['ci_covers_truth'] for r in rows)}/{len(rows)}",
        "policies": len(rows),
    }
    report = {
        "what": "FQE estimates of J(pi) at the data's initial states vs the simulator's "
        "discounted return, on one fixed epsilon-greedy MinAtar data set",
        "summary": summary,
        "policies": rows,
        "scale": {
            "data": {
                "game": s["game"],
                "behaviour_epsilon": s["behaviour_epsilon"],
                "transitions": len(data),
                "episodes": int(len(initial_state_rows(data))),
                "seed": s["data_seed"],
                "expert": str(expert_path.name),
                "sticky_action_prob": data.attrs["sticky_action_prob"],
            },
            "fqe": {
                **asdict(FQEConfig(gamma=gamma, steps=steps)),
                "bootstrap": bootstrap,
                "fits_per_policy": 1 + bootstrap,
                "seed": seed,
            },
            "truth": {
                "episodes": s["episodes"],
                "rollout_seed": s["rollout_seed"],
                "horizon": s["horizon"],
                "gamma": gamma,
                "truncation_bound": gamma ** s["horizon"] / (1 - gamma),
                "note": "episode i reset with seed rollout_seed + i (same initial-state "
                "distribution as the data's resets); cut after `horizon` steps, "
                "which loses at most truncation_bound * max reward",
            },
        },
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.items()},
        "seconds": round(time.perf_counter() - t0, 1),
        "torch_threads": torch.get_num_threads(),
        **provenance(),
    }
    if command:
        report["command"] = command
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "validation.json", report)
    plot_validation(
        rows,
        out / "estimate_vs_truth.png",
        f"FQE vs truth: MinAtar {s['game']}, data eps={s['behaviour_epsilon']:g}, "
        f"{len(data)} transitions\nSpearman {summary['spearman']:.2f}, "
        f"MAE {summary['mean_absolute_error']:.2f}, gamma {gamma:g}",
    )
    say(f"wrote {out / 'validation.json'}: {json.dumps(summary)}")
    return report


def main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="python -m pebl.experiments.ope_validation",
        description="FQE against the simulator on MinAtar (writes validation.json and "
        "estimate_vs_truth.png)",
    )
    p.add_argument("--out-dir", default="results/ope")
    p.add_argument("--steps", type=positive_int, default=DEFAULT_STEPS)
    p.add_argument("--bootstrap", type=bootstrap_count, default=DEFAULT_BOOTSTRAP)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=VALIDATION["episodes"],
        help="rollouts per policy for the true value",
    )
    p.add_argument("--data-steps", type=positive_int, default=VALIDATION["data_steps"])
    p.add_argument(
        "--epsilons",
        default=",".join(f"{e:g}" for e in VALIDATION["epsilons"]),
        help="comma-separated epsilons of the expert targets",
    )
    p.add_argument(
        "--bc-steps",
        type=int,
        default=VALIDATION["bc_steps"],
        help="updates of the BC target (0: leave it out)",
    )
    args = p.parse_args(list(argv))
    try:
        epsilons = tuple(float(e) for e in args.epsilons.split(",") if e.strip())
    except ValueError:
        p.error(f"--epsilons: not a list of numbers: {args.epsilons!r}")
    validate(
        args.out_dir,
        args.steps,
        args.bootstrap,
        args.seed,
        settings={
            "episodes": args.episodes,
            "data_steps": args.data_steps,
            "epsilons": epsilons,
            "bc_steps": args.bc_steps,
        },
        command=shlex.join(["python", "-m", "pebl.experiments.ope_validation", *argv]),
    )
    return 0


if __name__ == "__main__":
    run_script(main)
