"""Set the public library's baselines beside pebl's own on the same data files.

    python benchmarks/public_baselines/compare.py [--out results/public_baselines/summary.md]

Reads ``results/public_baselines/*_d3rlpy_seed*.json`` (``evaluate_d3rlpy.py``) and, for each
data set and algorithm there, pebl's result files of the same algorithm on the same file and
step count: ``results/maze2d/small/runs/<maze>_<algo>_seed*.json``,
``results/locomotion/small/runs/<task>-<kind>_<algo>_seed*.json`` and, for CQL, the
Lagrangian-weight runs ``results/maze2d/cql_lagrange/*.json``. One row per (data set,
algorithm), and for the Lagrangian CQL one per threshold τ (``target_action_gap``): mean
normalised score over the seeds present (each seed's in brackets), the steps and episodes,
and pebl's over-estimation at s0 where it has one. A pebl run at another step count or on
another file is left out, and the row says which seeds it has.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# d3rlpy's algorithm -> pebl's counterparts (registry names; "cql-lagrange": pebl's CQL with
# --set lagrange=true)
PEBL_NAMES = {
    "bc": ("bc_gaussian",),
    "sac": ("sac",),
    "bcq": ("bcq_vae",),
    "cql": ("cql", "cql-lagrange"),
}


def load(pattern: str, root: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(root.glob(pattern))]


def dataset_key(result: dict) -> str:
    """The data file a result trained on (pebl's results store it under ``dataset.path``)."""
    data = result["dataset"]
    return str(data["path"] if isinstance(data, dict) else data)


def pebl_runs(root: Path, public: dict, name: str) -> list[dict]:
    """pebl's results of ``name`` on the public run's data file and step count."""
    env = public["env"]
    family, _, task = env.partition(":")
    if name == "cql-lagrange":
        candidates = load("maze2d/cql_lagrange/*.json", root)
    elif family == "maze2d":
        candidates = load(f"maze2d/small/runs/{task}_{name}_seed*.json", root)
    else:
        kind = Path(public["dataset"]).name.split("_seed")[0].removeprefix(f"{task}-")
        candidates = load(f"locomotion/small/runs/{task}-{kind}_{name}_seed*.json", root)
    return [
        r
        for r in candidates
        if dataset_key(r) == public["dataset"]
        and int(r["gradient_steps"]) == int(public["gradient_steps"])
    ]


def scores(runs: list[dict]) -> str:
    if not runs:
        return "—"
    runs = sorted(runs, key=lambda r: r["seed"])
    mean = sum(r["normalized_score"] for r in runs) / len(runs)
    each = ", ".join(f"{r['normalized_score']:.1f}" for r in runs)
    seeds = ",".join(str(r["seed"]) for r in runs)
    return f"{mean:.1f} ({each}; seeds {seeds})"


def table(root: Path) -> str:
    public = load("public_baselines/*_d3rlpy_seed*.json", root)
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in public:
        groups.setdefault((r["dataset"], r["algo"]), []).append(r)
    lines = [
        "Normalised final score, mean over seeds (each seed's in brackets); d3rlpy with its own "
        "defaults (each result file's `d3rlpy_settings`), pebl with its documented defaults "
        "(`docs/defaults.md`). Written by `benchmarks/public_baselines/compare.py`.",
        "",
        "| data set | algorithm | steps | episodes | d3rlpy | pebl | pebl's over-est. at s₀ |",
        "|---|---|---:|---:|---|---|---:|",
    ]
    for (dataset, algo), runs in sorted(groups.items()):
        first = runs[0]
        for name in PEBL_NAMES.get(algo, (algo,)):
            for setting, ours in settings(name, pebl_runs(root, first, name)):
                first_name = name == PEBL_NAMES.get(algo, (algo,))[0]
                label = algo if first_name else f"{algo} ({name}{setting})"
                over = [r["overestimation"]["mean"] for r in ours if r.get("overestimation")]
                over_text = f"{sum(over) / len(over):+.1f}" if over else "—"
                lines.append(
                    f"| {Path(dataset).name} | {label} | {first['gradient_steps']} | "
                    f"{first['episodes']} | {scores(runs)} | {scores(ours)} | {over_text} |"
                )
    return "\n".join(lines) + "\n"


def settings(name: str, runs: list[dict]) -> list[tuple[str, list[dict]]]:
    """pebl's runs of one counterpart, one group a setting that differs between them: the
    Lagrangian CQL's threshold τ (``target_action_gap``), so that runs of two thresholds are
    never averaged as seeds. One empty group where there are none."""
    if name != "cql-lagrange" or not runs:
        return [("", runs)]
    by_gap: dict[float, list[dict]] = {}
    for r in runs:
        by_gap.setdefault(float(r["config"]["target_action_gap"]), []).append(r)
    return [(f", τ = {gap:g}", group) for gap, group in sorted(by_gap.items())]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", default="results", help="the results root (default: results)")
    p.add_argument("--out", default="results/public_baselines/summary.md")
    args = p.parse_args()
    from pebl.io import atomic_path

    text = table(Path(args.results))
    with atomic_path(Path(args.out)) as tmp:
        tmp.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
