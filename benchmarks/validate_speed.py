"""Numerical validation of the speed options (``pebl.speed``) against the float32 reference.

    python benchmarks/validate_speed.py agree [--json results/speed/agreement.json]
    python benchmarks/validate_speed.py train [--steps 3000] [--json results/speed/training.json]

``agree``: per-update agreement on fixed inputs. Each algorithm is built twice from the same
seed, each copy takes the same K = 5 updates on the same fixed batches, one with the float32
eager reference and one with the option; reported per option: the relative difference of the
gradients each update stepped on, ``||g_opt - g_ref|| / ||g_ref||`` over all parameters, and
of the loss values, at the first update and after K (where the weights have drifted apart by
then). (Parameter steps are no measure: Adam's first step is ~lr * sign(g), which flips on
gradient entries near zero.) Tolerances (the pass/fail line, first update): compile in float32
1e-4 of the gradient and of the losses (reassociation only); bf16 0.02 of the gradient and 0.05
of the losses (bfloat16 keeps 8 bits of mantissa, ~0.4 % per rounding).

``train``: a short training run per option (by default PEBL DDQN on the MinAtar Breakout
ε = 0.5 data set of seed 0, which ``pebl experiment minatar`` makes; ``--algo pebl_sac
--dataset data/maze2d/...`` for PEBL SAC, which also gets a run with ``cache_data_priors``)
beside float32 runs with seeds 0-2: final return and value statistics of each option against
the float32 seeds' spread.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_updates import SHAPES, make_batch  # noqa: E402

from pebl import algos  # noqa: E402
from pebl.provenance import command_line, machine_info, package_versions  # noqa: E402
from pebl.speed import SpeedOptions, last_gradients, relative_difference  # noqa: E402

OPTIONS = {
    "compile": (SpeedOptions(compile=True), 1e-4, 1e-4),
    "bf16": (SpeedOptions(precision="bf16"), 0.02, 0.05),
    "compile+bf16": (SpeedOptions(compile=True, precision="bf16"), 0.02, 0.05),
}
# (algorithm, shapes, heads; 0: a baseline without heads, at its own default sizes)
CASES = [
    ("pebl_ddqn", "breakout", 10),
    ("pebl_sac", "maze2d", 15),
    ("pebl_sac", "halfcheetah", 15),
    ("sac", "maze2d", 0),
    ("cql", "maze2d", 0),
    ("bcq_vae", "maze2d", 0),
    ("ddqn", "breakout", 0),
    ("cql_discrete", "breakout", 0),
    ("bcq", "breakout", 0),
    ("bc", "breakout", 0),
]


def agreement(name: str, shape: str, heads: int, option: SpeedOptions, updates: int = 5) -> dict:
    _, config_cls, _ = algos.lookup(name)
    torch.manual_seed(0)
    ref = algos.build(name, *SHAPES[shape], config_cls(heads=heads) if heads else config_cls())
    opt = copy.deepcopy(ref)
    opt.set_speed(option)
    batches = [make_batch(shape, heads, "cpu") for _ in range(updates)]
    out = {}
    for k, batch in enumerate(batches):
        m_ref, m_opt = ref.update(batch), opt.update(batch)
        if k == 0 or k == updates - 1:
            losses = [key for key in m_ref if key.endswith("loss")]
            loss_diff = max(
                abs(float(m_ref[key]) - float(m_opt[key])) / max(abs(float(m_ref[key])), 1e-8)
                for key in losses
            )
            tag = "first" if k == 0 else f"after_{updates}"
            out[f"grad_rel_diff_{tag}"] = relative_difference(
                last_gradients(opt), last_gradients(ref)
            )
            out[f"loss_rel_diff_{tag}"] = loss_diff
    return out


def run_agree(args: argparse.Namespace) -> dict:
    rows, ok = [], True
    only = args.only.split(",") if args.only else None
    for name, shape, heads in CASES:
        if only and name not in only:
            continue
        for label, (option, grad_tol, loss_tol) in OPTIONS.items():
            r = agreement(name, shape, heads, option)
            passed = r["grad_rel_diff_first"] <= grad_tol and r["loss_rel_diff_first"] <= loss_tol
            ok &= passed
            rows.append(
                {
                    "algo": name,
                    "shape": shape,
                    "option": label,
                    **r,
                    "grad_tolerance": grad_tol,
                    "loss_tolerance": loss_tol,
                    "passed": passed,
                }
            )
            print(
                f"{name:<10} {shape:<12} {label:<13} grad {r['grad_rel_diff_first']:.2e} "
                f"(after 5: {r['grad_rel_diff_after_5']:.2e})  loss "
                f"{r['loss_rel_diff_first']:.2e}  {'ok' if passed else 'FAIL'}"
            )
    return {"rows": rows, "passed": ok}


def run_train(args: argparse.Namespace) -> dict:
    from pebl.commands import run_training
    from pebl.train import TrainConfig

    dataset = Path(args.dataset)
    if not dataset.exists():
        raise SystemExit(
            f"{dataset} does not exist: run `pebl experiment minatar --profile "
            "small --games breakout --epsilons 0.5 --seeds 0 --algos bc` first"
        )
    runs = [("float32", SpeedOptions(), s, None) for s in (0, 1, 2)]
    runs += [(label, o, 0, None) for label, (o, _, _) in OPTIONS.items()]
    if args.algo == "pebl_sac":  # the same function: should equal float32 seed 0
        runs.append(("cached data priors", SpeedOptions(), 0, {"cache_data_priors": "true"}))
    rows = []
    for label, option, seed, overrides in runs:
        cfg = TrainConfig(
            steps=args.steps,
            seed=seed,
            eval_episodes=args.episodes,
            log_every=500,
            checkpoint_every=args.steps,
            progress=False,
            tensorboard=False,
            compile=option.compile,
            precision=option.precision,
        )
        run_dir = Path(args.runs_dir) / f"{label.replace(' ', '_')}_seed{seed}"
        result = run_training(args.algo, dataset, run_dir, cfg, overrides)
        with open(run_dir / "metrics.csv") as f:  # the last logged training metrics
            last = {k: float(v) for k, v in list(csv.DictReader(f))[-1].items() if v}
        row = {
            "option": label,
            "seed": seed,
            "return_mean": result["return_mean"],
            "normalized_score": result.get("normalized_score"),
            "overestimation_mean": (result.get("overestimation") or {}).get("mean"),
            "q_data_mean": last.get("q_data_mean"),
            "loss": last.get("loss", last.get("critic_loss")),
            "sigma_data": last.get("sigma_data"),
            "wall_s": result.get("wall_time_s"),
        }
        rows.append(row)
        print(json.dumps(row))
    ref = [r for r in rows if r["option"] == "float32"]
    verdict = {}
    for key in ("return_mean", "q_data_mean", "sigma_data", "overestimation_mean"):
        vals = [r[key] for r in ref if r[key] is not None]
        if not vals:
            continue
        lo, hi = min(vals), max(vals)
        pad = max(hi - lo, 1e-9) * 0.5
        for r in rows:
            if r["option"] != "float32" and r[key] is not None:
                verdict.setdefault(r["option"], {})[key] = {
                    "value": r[key],
                    "float32_range": [lo, hi],
                    "within_spread": lo - pad <= r[key] <= hi + pad,
                }
    return {
        "rows": rows,
        "verdict": verdict,
        "algo": args.algo,
        "steps": args.steps,
        "episodes": args.episodes,
        "dataset": str(dataset),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("part", choices=["agree", "train"])
    p.add_argument("--json", default=None)
    p.add_argument("--only", default=None, help="agree: comma-separated algorithm names")
    p.add_argument("--algo", default="pebl_ddqn", help="train: the algorithm")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--dataset", default="data/minatar/breakout_eps0.5_seed0_n50000.hdf5")
    p.add_argument("--runs-dir", default="runs/validate_speed")
    args = p.parse_args()
    t = time.time()
    out = run_agree(args) if args.part == "agree" else run_train(args)
    out |= {
        "command": command_line(),
        "machine": machine_info("cpu"),
        "versions": package_versions(),
        "wall_time_s": time.time() - t,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    if out.get("passed") is False:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
