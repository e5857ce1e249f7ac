"""``pebl experiment NAME`` and ``pebl plot NAME``: the grids of the thesis experiments.

Each experiment module named in ``EXPERIMENTS`` provides ``GRID``, a
:class:`pebl.experiments.grid.Grid` (its profiles: ``thesis`` = the thesis protocol, ``small`` =
what this project's 2-core machines run, ``tiny`` = smoke tests; its options, runs and
aggregation).

Before any run starts, ``pebl experiment`` prints the grid's size and an estimate of its time
(from the wall times of the result files already under ``results/<name>/``, this CPU model's
where an algorithm has some; an algorithm with none is named with the rate assumed for it: a
variant's measured class, its own runs in another experiment, or a fixed guess).
``--dry-run`` prints that and each run's state, and runs nothing. Without
``--profile`` it prints that plan for the thesis protocol and stops: a days-long grid is never
started by default.
"""

from __future__ import annotations

import argparse
import importlib
import json
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from pebl.arguments import speed_arguments
from pebl.errors import PeblError
from pebl.experiments.backends import add_backend_arguments, check_backend_arguments
from pebl.experiments.grid import Grid, PlannedRun, check_grid_arguments

EXPERIMENTS = {
    "minatar": "pebl.experiments.minatar",
    "maze2d": "pebl.experiments.maze2d",
    "locomotion": "pebl.experiments.locomotion",
}


def grid(name: str) -> Grid[Any, Any]:
    """The grid of experiment ``name`` (its module's ``GRID``)."""
    found: Grid[Any, Any] = importlib.import_module(EXPERIMENTS[name]).GRID
    return found


def results_dir(name: str, profile: str, given: str | None) -> Path:
    """Where an experiment's result files and aggregates live: one directory per profile, so
    runs at different scales never mix (``reuse_result`` refuses a mismatch as well)."""
    return Path(given) if given else Path("results") / name / profile


#: what each profile name means (an experiment has thesis, small, tiny and maybe its own)
PROFILES_MEAN = {
    "thesis": "the thesis protocol",
    "thesis-steps": "(MinAtar) its 75k steps on 5 epsilons and 2 seeds",
    "small": "a reduced grid a 2-core machine runs in about a day",
    "tiny": "smoke test",
}


def profile_help(names: Iterable[str]) -> str:
    """``thesis = the thesis protocol; small = ...`` for the profiles ``names``."""
    return "; ".join(f"{n} = {PROFILES_MEAN[n]}" if n in PROFILES_MEAN else n for n in names)


PROFILE_HELP = profile_help(PROFILES_MEAN)

#: seconds per gradient step when no result file of an algorithm exists yet (a PEBL update on
#: this project's 2-core CPU, one thread: the slowest of the learners)
FALLBACK_SECONDS_PER_STEP = 0.06


def experiment_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="name", metavar="NAME", parser_class=type(p))
    sub.required = True
    for name, module_name in EXPERIMENTS.items():
        module = importlib.import_module(module_name)
        q = sub.add_parser(
            name,
            help=(module.__doc__ or "").strip().splitlines()[0],
            description=(module.__doc__ or "").strip(),
        )
        q.add_argument(
            "--profile",
            choices=list(module.GRID.profiles),
            default=None,
            help=profile_help(module.GRID.profiles) + " (required: without it the thesis "
            "protocol's plan is printed and nothing runs)",
        )
        module.GRID.add_arguments(q)
        add_backend_arguments(q)
        q.add_argument("--device", default="cpu", help="torch device of every run")
        speed_arguments(q)
        q.add_argument("--no-progress", action="store_true", help="no progress bars")
        q.add_argument(
            "--dry-run",
            action="store_true",
            help="print the plan and each run's state (done, to re-evaluate, started at step "
            "S, to run), and run nothing",
        )


class _RunTime(NamedTuple):
    algo: str
    steps: int
    per_step: float  # wall seconds per gradient step
    cpu: str | None  # CPU model
    precision: str  # float32 or bf16


def _per_step_times(paths: Iterable[Path], identified: bool = False) -> Iterator[_RunTime]:
    """The wall time per step of each run result among ``paths``, with what it depends on
    (files that are no run result are skipped; ``identified``: also those without a pebl
    run's ``identity``, such as another library's)."""
    for path in paths:
        try:
            r = json.loads(path.read_text())
            algo, steps = r["algo"], int(r["gradient_steps"])
            per_step = float(r["wall_time_s"]) / steps
            run_cpu = (r.get("machine") or {}).get("cpu")
            precision = (r.get("train_config") or {}).get("precision") or "float32"
        except (ValueError, KeyError, TypeError, ZeroDivisionError, AttributeError, OSError):
            continue
        if isinstance(algo, str) and not (identified and "identity" not in r):
            yield _RunTime(algo, steps, per_step, run_cpu, str(precision))


def _run_rates(
    paths: Iterable[Path], cpu: str | None, identified: bool = False
) -> dict[str, tuple[float, bool]]:
    """Median wall time per gradient step of each algorithm over the result files ``paths``
    (:func:`_per_step_times`), and whether it is of CPU model ``cpu``'s runs: with ``cpu``, an
    algorithm's runs on that CPU alone where it has any (machines differ by ~2x)."""
    return _median_rates(_per_step_times(paths, identified), cpu)


def _median_rates(runs: Iterable[_RunTime], cpu: str | None) -> dict[str, tuple[float, bool]]:
    """:func:`_run_rates` over runs already read."""
    import statistics

    here: dict[str, list[float]] = {}
    anywhere: dict[str, list[float]] = {}
    for run in runs:
        anywhere.setdefault(run.algo, []).append(run.per_step)
        if cpu is not None and run.cpu == cpu:
            here.setdefault(run.algo, []).append(run.per_step)
    return {
        algo: (statistics.median(here.get(algo) or t), algo in here) for algo, t in anywhere.items()
    }


def _grid_runs(name: str) -> list[_RunTime]:
    """The run results committed under ``results/<name>/<profile>/runs/``."""
    return list(_per_step_times(Path("results", name).glob("*/runs/*.json")))


def seconds_per_step_at_length(
    name: str, cpu: str | None, runs: Sequence[_RunTime] | None = None
) -> dict[tuple[str, int, str], float]:
    """Median wall time per gradient step of each (algorithm, gradient steps, precision) over
    CPU model ``cpu``'s result files under ``results/<name>/``: a run of the planned length
    shares its profile's per-step costs (evaluations, data set, the profile's settings such as
    the MinAtar 75k profiles' ``cache_target``), which a run of another length does not, and
    bf16 runs PEBL's updates ~2.4x faster than float32 where it is native. ``runs``: those
    files already read (:func:`_grid_runs`)."""
    import statistics

    times: dict[tuple[str, int, str], list[float]] = {}
    for run in _grid_runs(name) if runs is None else runs:
        if cpu is not None and run.cpu == cpu:
            times.setdefault((run.algo, run.steps, run.precision), []).append(run.per_step)
    return {key: statistics.median(t) for key, t in times.items()}


def seconds_per_step(
    name: str, cpu: str | None = None, runs: Sequence[_RunTime] | None = None
) -> dict[str, float]:
    """Median wall time per gradient step of each algorithm over the result files committed
    under ``results/<name>/`` (every profile: the estimate of a new grid's time). With ``cpu``,
    an algorithm's runs on that CPU model alone where it has any (machines differ by ~2x).
    ``runs``: those files already read (:func:`_grid_runs`)."""
    rates = _median_rates(_grid_runs(name) if runs is None else runs, cpu)
    return {algo: rate for algo, (rate, _) in rates.items()}


def rates_elsewhere(name: str, cpu: str | None = None) -> dict[str, tuple[float, str]]:
    """Per algorithm, its median wall time per step over the pebl run results under the
    *other* experiments' folders (``results/maze2d/``, with ``results/maze2d/cql_lagrange/``,
    ...), with where they came from (this CPU's first): the stand-in for an algorithm
    experiment ``name`` has not run (pebl's experiments' networks are of one size; the
    data's dimensions differ)."""
    found: dict[str, tuple[float, str]] = {}
    for other in sorted(EXPERIMENTS):
        folder = Path("results", other)
        if other == name or not folder.is_dir():
            continue
        files = (p for p in folder.rglob("*.json") if "metrics" not in p.parts)
        for algo, (rate, same_cpu) in _run_rates(files, cpu, identified=True).items():
            elsewhere = cpu is not None and not same_cpu
            where = f"its runs in results/{other}/" + (" on another CPU" if elsewhere else "")
            if algo not in found or (not elsewhere and found[algo][1].endswith("another CPU")):
                found[algo] = (rate, where)
    return found


def stand_in(algo: str, measured: Iterable[str]) -> str | None:
    """A measured algorithm of the same class as ``algo`` (a named variant such as
    ``pebl_sac_bc`` of ``pebl_sac``: the same update, another setting), whose rate stands in
    for it; None where none has run. A base class's rate is not used: PEBL SAC extends SAC
    and its float32 update is ~13x SAC's (maze2d, `results/speed/bench_updates_2026-12-13_1716`:
    10.1 against 135.5 updates/s)."""
    from pebl.algos import REGISTRY

    if algo not in REGISTRY:
        return None
    cls, measured = REGISTRY[algo][0], set(measured)
    return next((o for o in REGISTRY if o in measured and REGISTRY[o][0] is cls), None)


@dataclass(frozen=True)
class PlanEstimate:
    """What a grid's runs need: the runs to train (``left``), the steps their checkpoints
    already hold (``started``), how many are only re-evaluated (``again``), the estimated hours
    of the rest and the rates assumed for algorithms not measured here (``assumed``)."""

    left: list[PlannedRun]
    started: dict[PlannedRun, int]
    again: int
    hours: float
    assumed: list[str]
    #: each run's :meth:`PlannedRun.finished` (True, False: re-evaluate, None: to train)
    state: dict[PlannedRun, bool | None]


def estimate(name: str, runs: Sequence[PlannedRun]) -> PlanEstimate:
    """The estimate :func:`describe_plan` prints (its docstring says how it is made)."""
    from pebl.provenance import cpu_model

    cpu, done = cpu_model(), _grid_runs(name)  # the grid's result files, read once
    rates = seconds_per_step(name, cpu, done)
    state = {run: run.finished() for run in runs}
    left = [run for run in runs if state[run] is None]
    again = sum(state[run] is False for run in runs)  # re-evaluated only: minutes, not counted
    started = {run: step for run in left if (step := run.started_step()) > 0}
    assumed, guessed = [], {}
    unrated = sorted({run.algo for run in left if run.algo not in rates})
    elsewhere = rates_elsewhere(name, cpu) if unrated else {}
    for algo in unrated:
        other = stand_in(algo, rates)
        if other is not None:
            guessed[algo] = rates[other]
            assumed.append(f"{algo} not run yet: {other}'s rate assumed")
        elif algo in elsewhere:
            guessed[algo], where = elsewhere[algo]
            assumed.append(f"{algo} not run here yet: the rate of {where}")
        else:
            guessed[algo] = FALLBACK_SECONDS_PER_STEP
            assumed.append(f"{algo} not run yet: {FALLBACK_SECONDS_PER_STEP} s a step assumed")
    rate = {**rates, **guessed}
    at_length = seconds_per_step_at_length(name, cpu, done)

    def say(note: str) -> None:
        if note not in assumed:
            assumed.append(note)

    def per_step(run: PlannedRun) -> float:
        """This CPU's runs of the same algorithm and length in the run's precision, else of a
        same-class algorithm (a named variant, the same update) there; then the same in any
        precision (the slower one where both ran, named in ``assumed``); else the algorithm's
        rate."""
        precision = run.precision or "float32"
        for same_precision in (True, False):
            there = {
                (a, p): t
                for (a, steps, p), t in at_length.items()
                if steps == run.steps and (p == precision or not same_precision)
            }
            algos = {a for a, _ in there}
            other = run.algo if run.algo in algos else stand_in(run.algo, algos)
            if other is None:
                continue
            if other != run.algo:
                say(f"{run.algo} not run at {run.steps} steps here: {other}'s rate assumed")
            used, t = max(((p, t) for (a, p), t in there.items() if a == other), key=lambda x: x[1])
            if used != precision:
                say(f"{other} not run in {precision} at {run.steps} steps here: its {used} rate")
            return t
        return rate[run.algo]

    hours = sum(per_step(run) * (run.steps - started.get(run, 0)) for run in left) / 3600
    return PlanEstimate(left, started, again, hours, assumed, state)


def describe_plan(name: str, runs: Sequence[PlannedRun], plan: PlanEstimate | None = None) -> str:
    """One line: how many runs, how many are done, and the estimated time of the rest (from
    this CPU's runs of the same algorithm, length and precision where there are some, else of
    a same-class algorithm there (:func:`stand_in`, named with it), else this CPU's
    runs of the algorithm at any length; an algorithm this experiment never ran takes
    the rate of a measured one of its class (:func:`stand_in`), else its own rate in another
    experiment (:func:`rates_elsewhere`), else a fixed guess, and is named with it).
    A started run counts only the steps after its checkpoint's; a finished one with fewer
    final-evaluation episodes than asked, whose policy is at hand, is only re-evaluated
    (:func:`pebl.experiments.grid.reuse_result`) and counts no training time. A result file
    the grid would refuse (another scale, not readable) is refused here, before any work.
    ``plan``: :func:`estimate`'s of these runs, when already made."""
    plan = estimate(name, runs) if plan is None else plan
    resumed = ""
    if plan.started:
        share = sum(plan.started.values()) / sum(run.steps for run in plan.started)
        whose = "its" if len(plan.started) == 1 else "their"
        resumed = f" ({len(plan.started)} started, {share:.0%} of {whose} steps done)"
    guess = f"; {'; '.join(plan.assumed)}" if plan.assumed else ""
    evaluate = f", {plan.again} to re-evaluate over more episodes" if plan.again else ""
    return (
        f"{len(runs)} runs, {len(runs) - len(plan.left) - plan.again} done{evaluate}, "
        f"{len(plan.left)} to run{resumed}: about "
        f"{plan.hours:.1f} hours one after another on this machine (estimate from the wall "
        f"times in results/{name}/{guess})"
    )


def command_progress(command: str) -> tuple[int, int, float | None] | None:
    """(steps trained, steps in all, estimated hours left or None) of the unfinished runs a
    ``pebl experiment``, ``pebl train`` or ``pebl train-expert`` command line would train, from
    their checkpoints (``pebl queue --status``; hours for grids by :func:`estimate`, for the
    SAC collector from its own or its sibling runs' logged wall times, else None); None for
    another command or one that does not parse."""
    import shlex

    from pebl.cli import build_parser
    from pebl.rundir import checkpoint_step

    try:
        words = shlex.split(command)
        argv = words[1:] if words and Path(words[0]).name == "pebl" else []
        if not argv or argv[0] not in ("experiment", "train", "train-expert"):
            return None
        args = build_parser(argv).parse_args(argv)
        if args.command == "train":
            return min(checkpoint_step(args.run_dir), args.steps), args.steps, None
        if args.command == "train-expert":  # the SAC collector's state.pt, the DQN expert's
            name = "state.pt" if args.env else "checkpoint.pt"
            done = min(checkpoint_step(args.run_dir, name), args.steps)
            rate = None
            if args.env:  # the SAC collector logs its wall time; the DQN expert does not
                from pebl.collect.sac_online import seconds_per_step as collector_rate

                rate = collector_rate(args.run_dir)
            hours = None if rate is None else (args.steps - done) * rate / 3600
            return done, args.steps, hours
        chosen = grid(args.name)
        if args.profile is None:
            return None
        args.results = str(results_dir(args.name, args.profile, args.results))
        plan = estimate(args.name, chosen.planned(args, chosen.profiles[args.profile]))
    except (SystemExit, Exception):  # advisory only: a line that does not parse shows nothing
        return None
    return sum(plan.started.values()), sum(r.steps for r in plan.left), plan.hours


def plan_rows(runs: Sequence[PlannedRun], plan: PlanEstimate | None = None) -> list[str]:
    """One line a run, in running order: its name (the result file's), algorithm, steps and
    state: done, to re-evaluate (more episodes, its policy at hand), started (the step of its
    checkpoint) or to run (``pebl experiment --dry-run``). ``plan``: :func:`estimate`'s of
    these runs, whose states it reuses (else each is read afresh)."""
    rows = []
    for run in runs:
        done = run.finished() if plan is None else plan.state[run]
        if done is None:
            step = run.started_step() if plan is None else plan.started.get(run, 0)
            state = f"started: step {step} of {run.steps}" if step else "to run"
        else:
            state = "done" if done else "to re-evaluate over more episodes"
        rows.append(f"  {run.result.stem}  [{run.algo}, {run.steps} steps]  {state}")
    return rows


def experiment_main(args: argparse.Namespace) -> int:
    chosen = grid(args.name)
    check_grid_arguments(args)
    check_backend_arguments(args)
    if args.profile is None:
        args.profile = "thesis"
        args.results = str(results_dir(args.name, args.profile, args.results))
        planned = chosen.planned(args, chosen.profiles["thesis"])
        plan = estimate(args.name, planned)
        print(f"the thesis protocol: {describe_plan(args.name, planned, plan)}")
        if args.dry_run:
            print("\n".join(plan_rows(planned, plan)))
            return 0
        raise PeblError(
            f"no --profile given: choose one of {', '.join(chosen.profiles)} "
            "(--profile thesis runs the plan above)"
        )
    args.results = str(results_dir(args.name, args.profile, args.results))
    prof = chosen.profiles[args.profile]
    planned = chosen.planned(args, prof)
    plan = estimate(args.name, planned)
    print(
        f"pebl experiment {args.name} --profile {args.profile}: "
        f"{describe_plan(args.name, planned, plan)}",
        flush=True,
    )
    if args.dry_run:
        print("\n".join(plan_rows(planned, plan)))
        return 0
    failed = chosen.run(args, prof)
    if any(Path(args.results, "runs").glob("*.json")):
        print(json.dumps(chosen.aggregate(Path(args.results))))
    return 1 if failed else 0


def plot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=list(EXPERIMENTS))
    p.add_argument("--profile", default="thesis", help="whose results: " + PROFILE_HELP)
    p.add_argument("--results", default=None, help="default: results/<name>/<profile>")
    p.add_argument(
        "--against",
        default=None,
        help="minatar: a grid's results directory; the tagged candidate runs in --results are "
        "judged against its improved PEBL and baselines on the development cells "
        "(selection.md, src/pebl/experiments/minatar_selection.py)",
    )


def plot_main(args: argparse.Namespace) -> int:
    chosen = grid(args.name)
    if args.results is None and args.profile not in chosen.profiles:
        raise PeblError(
            f"unknown profile {args.profile!r}; choose from {', '.join(chosen.profiles)}"
        )
    results = results_dir(args.name, args.profile, args.results)
    against = None if args.against is None else Path(args.against)
    if against is not None:
        if type(chosen).select is Grid.select:
            raise PeblError(f"--against: pebl plot {args.name} has no selection rule")
        if not any((against / "runs").glob("*.json")):
            raise PeblError(f"--against: no result files under {against / 'runs'}")
    # the selection first: a candidate set it refuses leaves no tables rewritten
    selection = None if against is None else chosen.select(results, against)
    summary = chosen.aggregate(results)
    if selection is not None:
        summary["selection"] = selection
    print(json.dumps(summary))
    return 0
