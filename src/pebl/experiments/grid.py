"""The one grid runner of the experiments (:class:`Grid`) and the plumbing it shares.

An experiment grid is seeds x cells x algorithms: a *cell* is the family's own unit (a MinAtar
(game, epsilon), a maze, a locomotion (task, kind)) with its own data set, and every algorithm
of the grid trains once on it per seed. :meth:`Grid.specs` is the one loop that turns a grid's
command line and profile into :class:`pebl.experiments.backends.RunSpec` lists, in running
order (seed, then cell, then algorithm); :meth:`Grid.run` executes them on the chosen backend,
skipping runs finished at the grid's scale. An experiment module subclasses :class:`Grid` with
only what is its own: its name, algorithms and profiles, its axis options and cells
(:meth:`Grid.add_axes`, :meth:`Grid.cells`), each cell's data set and how it is built
(:meth:`Grid.dataset`), run names and directories (:meth:`Grid.run_name`,
:meth:`Grid.run_dirs`), evaluation environment and extra result fields (:meth:`Grid.env`,
:meth:`Grid.extra`), and its aggregation (:meth:`Grid.aggregate`), and exposes an instance as
``GRID``. Every run's files are then laid out alike::

    <runs-dir>/<profile>/<run_dirs(cell)...>/seed<seed>/<label>/     run directory
    <results>/runs/<run_name(cell, label, seed)>.json                  result file
    <results>/metrics/<run_name(cell, label, seed)>.csv                its training metrics

where ``label`` is the algorithm, or ``<algo>-<tag>`` for an ablation (``--tag``, with
``--set`` overrides; grids with ``ablations = True``).

A grid over an environment pebl already has (``pebl.envs``, with a data-set recipe) touches
three files:

1. ``src/pebl/experiments/<family>.py``: its :class:`Grid` subclass (as ``GRID``), profiles
   and aggregation;
2. ``src/pebl/experiments/runner.py``: its entry in ``EXPERIMENTS`` (``pebl experiment`` and
   ``pebl plot`` find it there);
3. ``tests/test_experiment_<family>.py``: its grid end to end at a ``tiny`` profile.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, NamedTuple, Protocol, TypeVar

from pebl.errors import PeblError
from pebl.speed import resolve_precision

if TYPE_CHECKING:
    from pebl.experiments.backends import RunSpec
    from pebl.train import TrainConfig


def schedule(every: int, log_every: int, steps: int) -> int:
    """``every`` capped at ``steps`` and rounded down to a multiple of ``log_every``."""
    return max(log_every, min(every, steps) // log_every * log_every)


def reuse_result(path: Path, steps: int, episodes: int, run_dir: Path | None = None) -> bool:
    """True if ``path`` holds a finished run at this scale that the grid keeps as it is: one
    evaluated over ``episodes`` final-evaluation episodes or more (a count is never lowered:
    the first episodes of a longer evaluation are the shorter one's), or over fewer when its
    saved policy is not at hand (``run_dir`` given and no ``run_dir/policy.pt``: a run made on
    another machine, its result file committed alone, which only training again could
    evaluate further). False: not finished, or finished over fewer episodes with its policy
    at hand or ``run_dir`` unknown (training returns it re-evaluated, see ``pebl.train``). A
    run at another step count is an error (it would silently mix into the aggregate), and so
    is a file that is not a result."""
    from pebl.io import read_json

    if not path.exists():
        return False
    stored = read_json(path, "result file")
    if not isinstance(stored, dict):
        raise PeblError(f"result file {path}: a JSON {type(stored).__name__}, not a pebl result")
    if stored.get("gradient_steps") != steps:
        raise PeblError(
            f"{path} holds a run at another scale ({stored.get('gradient_steps')} steps, "
            f"{stored.get('episodes')} episodes; profile {stored.get('profile')}); use another "
            "--results directory"
        )
    done = stored.get("episodes")
    if isinstance(done, int) and done >= episodes:
        return True
    return run_dir is not None and not (run_dir / "policy.pt").is_file()


def run_precision(requested: str, resolved: str, run_dir: Path, device: str) -> str:
    """One run's precision under ``--precision requested`` (``resolved`` for this device by
    :func:`pebl.speed.resolve_precision`). With ``auto``, a run already started keeps the
    precision its checkpoint records (part of its identity: another would refuse to resume
    it) where this device runs that at speed: float32 anywhere, bf16 where it is native. A
    bf16 run here without native bf16 is refused in one line, not resumed ~30x slower and not
    restarted (its steps would be lost unasked). Other requests are taken as they are."""
    from pebl.rundir import started_precision
    from pebl.speed import native_bf16

    started = started_precision(run_dir) if requested == "auto" else None
    if started is None or started == resolved:
        return resolved
    if started == "float32" or native_bf16(device):
        return started
    raise PeblError(
        f"{run_dir}: started in {started} under --precision auto, which this device does not "
        f"compute natively (~30x slower): rerun with --precision {started} to finish it here, "
        f"or move the directory away to train it again in {resolved}"
    )


def speed_label(result: dict[str, Any]) -> str:
    """How a run's updates were computed: ``float32`` (the reference), ``compile``, ``bf16``..."""
    tc = result.get("train_config") or {}
    parts = (["compile"] if tc.get("compile") else []) + (
        ["bf16"] if tc.get("precision", "float32") != "float32" else []
    )
    return "+".join(parts) or "float32"


def _list_of(kind: Callable[[str], Any], what: str) -> Callable[[str], tuple[Any, ...]]:
    def parse(text: str) -> tuple[Any, ...]:
        parts = [v.strip() for v in text.split(",")]
        try:
            if not all(parts):  # "" or "1,,2"
                raise ValueError(text)
            return tuple(kind(v) for v in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"not a comma-separated list of {what}: {text!r}"
            ) from None

    return parse


#: argparse ``type=`` parsers for comma-separated options (``--epsilons 0,0.2``, ``--seeds 0,1``)
float_list = _list_of(float, "numbers")
int_list = _list_of(int, "integers")
name_list = _list_of(str, "names")


def check_grid_arguments(args: argparse.Namespace) -> None:
    """Refuse overrides that parse but make no sense, before any plan or work: seeds outside
    [0, 2**32 - 1], epsilons outside [0, 1] (or not finite), steps or episodes below 1, an
    unknown device."""
    import math

    from pebl.validate import check_device, check_seed

    for seed in getattr(args, "seeds", None) or ():
        check_seed(seed, "--seeds")
    for eps in getattr(args, "epsilons", None) or ():
        if not (math.isfinite(eps) and 0.0 <= eps <= 1.0):
            raise PeblError(f"--epsilons {eps}: must be in [0, 1]")
    for name in ("steps", "episodes"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise PeblError(f"--{name} {value}: must be >= 1")
    check_device(getattr(args, "device", "cpu"))


def grid_train_config(
    args: argparse.Namespace,
    steps: int,
    episodes: int,
    checkpoint_every: int,
    eval_every: int = 0,
    eval_episodes_during: int = 10,
) -> TrainConfig:
    """The :class:`pebl.train.TrainConfig` every run of a grid shares (seed 0; each run sets
    its own): logs every 500 steps (or fewer), progress bars only for one run at a time."""
    from pebl.train import TrainConfig

    parallel = getattr(args, "backend", "local") != "local" or getattr(args, "jobs", 1) > 1
    log_every = min(500, eval_every or 500, steps)
    return TrainConfig(
        steps=steps,
        seed=0,
        eval_episodes=episodes,
        eval_every=schedule(eval_every, log_every, steps) if eval_every else 0,
        eval_episodes_during=eval_episodes_during,
        checkpoint_every=schedule(checkpoint_every, log_every, steps),
        log_every=log_every,
        device=args.device,
        progress=not (args.no_progress or parallel),
        compile=args.compile,
        precision=resolve_precision(args.precision, args.device),
    )


class PlannedRun(NamedTuple):
    """One run of a grid's plan: where its result goes, its algorithm and gradient steps, and
    its run directory (where a started run's checkpoint is; None: not known)."""

    result: Path
    algo: str
    steps: int
    run_dir: Path | None = None
    episodes: int | None = None  # final-evaluation episodes (None: any count is finished)
    precision: str | None = None  # float32 or bf16 (None: not known)

    def finished(self) -> bool | None:
        """True: finished, kept as it is (:func:`reuse_result`); False: finished over fewer
        episodes than asked, its policy at hand (re-evaluated, not trained); None: to train."""
        if not self.result.exists():
            return None
        if self.episodes is None:
            return True
        return reuse_result(self.result, self.steps, self.episodes, self.run_dir)

    def started_step(self) -> int:
        """The step its run directory's checkpoint holds, at most ``steps`` (0: none, or no
        run directory known): what a rerun would resume from."""
        from pebl.rundir import checkpoint_step

        return 0 if self.run_dir is None else min(checkpoint_step(self.run_dir), self.steps)


def planned_from(specs: list[RunSpec]) -> list[PlannedRun]:
    """The plan of each run spec, in running order."""
    return [
        PlannedRun(
            s.result,
            s.algo,
            s.train_config.steps,
            s.run_dir,
            s.train_config.eval_episodes,
            s.train_config.precision,
        )
        for s in specs
    ]


def execute_specs(specs: list[RunSpec], args: argparse.Namespace, episodes: int) -> int:
    """Run the specs on the chosen backend, skipping runs finished at this scale; returns the
    number of failed runs."""
    from pebl.experiments.backends import execute_grid

    return execute_grid(
        specs, args, lambda s: reuse_result(s.result, s.train_config.steps, episodes, s.run_dir)
    )


# --------------------------------------------------------------------------- the grid runner
class GridProfile(Protocol):
    """What the runner reads of an experiment's profile (each experiment's own frozen
    dataclass, which holds its cell axes and data-set sizes besides)."""

    @property
    def steps(self) -> int: ...
    @property
    def seeds(self) -> tuple[int, ...]: ...
    @property
    def episodes(self) -> int: ...
    @property
    def checkpoint_every(self) -> int: ...
    @property
    def eval_every(self) -> int: ...  # 0: final evaluation only
    @property
    def eval_episodes_during(self) -> int: ...
    @property
    def overrides(self) -> tuple[tuple[str, str], ...]: ...  # for algorithms with the field


CellT = TypeVar("CellT")
ProfileT = TypeVar("ProfileT", bound=GridProfile)


def run_label(result: dict) -> str:
    """The label a result is tabled under: ``algo``, or ``algo-tag`` for a tagged ablation."""
    return f"{result['algo']}-{result['tag']}" if result.get("tag") else result["algo"]


#: an ablation's ``--tag``: it becomes part of file names, table rows and figure labels
TAG_PATTERN = r"[A-Za-z0-9][A-Za-z0-9.=+]*"


class Grid(Generic[CellT, ProfileT]):
    """An experiment grid (module docstring). A subclass sets the class attributes and
    implements the methods that raise :class:`NotImplementedError` here."""

    #: ``pebl experiment NAME``; default ``data/NAME``, ``runs/NAME``, ``results/NAME/<profile>``
    name: ClassVar[str]
    #: the action kind of the algorithms a grid takes (``pebl.algos.REGISTRY``)
    algo_kind: ClassVar[str]
    #: the default ``--algos``
    algos: ClassVar[tuple[str, ...]]
    #: named in the error for an unknown ``--algos`` (empty: ``algos``)
    known_algos: ClassVar[tuple[str, ...]] = ()
    #: ``--set`` / ``--tag`` ablations (the aggregation must table runs by their label)
    ablations: ClassVar[bool] = False
    #: ``--profile`` choices: ``thesis``, ``small``, ``tiny`` and any of the experiment's own
    profiles: Mapping[str, ProfileT]

    # ---------------------------------------------------------------- what is the family's
    def add_axes(self, p: argparse.ArgumentParser) -> None:
        """The options of the grid's own axes and data sources (``--games``, ``--mazes``...)."""
        raise NotImplementedError

    def cells(self, args: argparse.Namespace, profile: ProfileT) -> list[CellT]:
        """The grid's cells in running order; an unknown axis value is a :class:`PeblError`."""
        raise NotImplementedError

    def dataset(
        self, args: argparse.Namespace, profile: ProfileT, cell: CellT, seed: int
    ) -> tuple[Path, Callable[[], object]]:
        """The data set file of ``cell``'s runs with ``seed`` and the call that builds it (run
        once, by the driver, when the file is missing; picklable: a ``functools.partial`` of
        a module-level function)."""
        raise NotImplementedError

    def run_name(self, cell: CellT, label: str, seed: int) -> str:
        """The stem of a run's result and metrics files."""
        raise NotImplementedError

    def run_dirs(self, cell: CellT) -> tuple[str, ...]:
        """The directories of ``cell``'s runs between ``<runs-dir>/<profile>/`` and
        ``seed<seed>/<label>/``."""
        raise NotImplementedError

    def env(self, cell: CellT) -> str | None:
        """The evaluation environment of ``cell``'s runs (None: the data set's)."""
        return None

    def extra(self, cell: CellT, run_dir: Path) -> dict[str, Any]:
        """Fields a run's result file gets besides ``profile`` (and an ablation's ``tag``)."""
        return {}

    def aggregate(self, results: Path) -> dict[str, Any]:
        """Tables and figures from ``results/runs/*.json``; returns a short summary."""
        raise NotImplementedError

    def select(self, results: Path, against: Path) -> dict[str, str] | None:
        """Judge the tagged candidate runs in ``results`` against the grid in ``against`` by
        the family's selection rule, writing its files; label -> verdict. None: the family
        has no selection rule (``pebl plot --against`` is refused for it)."""
        return None

    # ---------------------------------------------------------------- shared
    def add_arguments(self, p: argparse.ArgumentParser) -> None:
        """The grid's options: its axes, then those every grid has."""
        self.add_axes(p)
        p.add_argument("--algos", type=name_list, default=self.algos, help="comma-separated")
        p.add_argument(
            "--seeds", type=int_list, default=None, help="comma-separated (default: the profile's)"
        )
        p.add_argument(
            "--steps", type=int, default=None, help="gradient steps a run (default: the profile's)"
        )
        p.add_argument(
            "--episodes",
            type=int,
            default=None,
            help="final evaluation episodes a run (default: the profile's)",
        )
        p.add_argument(
            "--data-dir",
            default=f"data/{self.name}",
            help="where the data sets are built (each once, for every algorithm)",
        )
        p.add_argument(
            "--runs-dir",
            default=f"runs/{self.name}",
            help="run directories (checkpoints, logs), one per profile",
        )
        p.add_argument(
            "--results",
            default=None,
            help=f"result files and aggregates (default: results/{self.name}/<profile>)",
        )
        if self.ablations:
            p.add_argument(
                "--set",
                action="append",
                metavar="NAME=VALUE",
                help="override an algorithm setting for every run (repeatable; needs --tag)",
            )
            p.add_argument(
                "--tag",
                default=None,
                help="name of an ablation: its runs are <algo>-<tag> in file names, tables "
                "and figures, so they never mix with the default configuration's (default: "
                "none)",
            )

    def specs(self, args: argparse.Namespace, profile: ProfileT) -> list[RunSpec]:
        """The grid's runs, in running order: seeds, then cells, then algorithms. Every
        setting is checked before the first spec is made."""
        import dataclasses

        from pebl.algos import REGISTRY, lookup
        from pebl.config import with_overrides
        from pebl.experiments.backends import RunSpec
        from pebl.validate import check_config

        for algo in args.algos:
            if algo not in REGISTRY or REGISTRY[algo][2] != self.algo_kind:
                known = self.known_algos or self.algos
                raise PeblError(f"unknown algorithm {algo!r}; choose from {', '.join(known)}")
        cells = self.cells(args, profile)
        tag, overrides = self._ablation(args)
        cfg = grid_train_config(
            args,
            args.steps or profile.steps,
            args.episodes or profile.episodes,
            profile.checkpoint_every,
            profile.eval_every,
            profile.eval_episodes_during,
        )
        tagged = {"tag": tag, "overrides": overrides} if tag else {}
        results = Path(args.results)
        specs = []
        for seed in args.seeds or profile.seeds:
            for cell in cells:
                dataset, build = self.dataset(args, profile, cell, seed)
                for algo in args.algos:
                    label = f"{algo}-{tag}" if tag else algo
                    name = self.run_name(cell, label, seed)
                    run_dir = Path(
                        args.runs_dir, args.profile, *self.run_dirs(cell), f"seed{seed}", label
                    )
                    fields = {f.name for f in dataclasses.fields(lookup(algo)[1])}
                    specs.append(
                        RunSpec(
                            name=name,
                            algo=algo,
                            dataset=dataset,
                            build=build,
                            run_dir=run_dir,
                            result=results / "runs" / f"{name}.json",
                            train_config=replace(
                                cfg,
                                seed=seed,
                                precision=run_precision(
                                    args.precision, cfg.precision, run_dir, args.device
                                ),
                            ),
                            overrides={k: v for k, v in profile.overrides if k in fields}
                            | overrides,
                            env=self.env(cell),
                            extra={"profile": args.profile} | self.extra(cell, run_dir) | tagged,
                            metrics_dir=results,
                        )
                    )
        # every run's settings, checked before any plan or work (a grid resumes for days:
        # an override that one of its algorithms cannot take must not fail runs one by one)
        checked = set()
        for spec in specs:
            key = (spec.algo, tuple(sorted(spec.overrides.items())))
            if key not in checked:
                checked.add(key)
                check_config(with_overrides(lookup(spec.algo)[1](), spec.overrides), spec.algo)
        return specs

    def planned(self, args: argparse.Namespace, profile: ProfileT) -> list[PlannedRun]:
        """Every run of the grid, in running order."""
        return planned_from(self.specs(args, profile))

    def run(self, args: argparse.Namespace, profile: ProfileT) -> int:
        """Run the grid on the chosen backend (``pebl.experiments.backends``), skipping runs
        finished at its scale; returns the number of failed runs."""
        return execute_specs(self.specs(args, profile), args, args.episodes or profile.episodes)

    def _ablation(self, args: argparse.Namespace) -> tuple[str | None, dict[str, str]]:
        """The ``--tag`` and the ``--set`` overrides it names (none without ablations)."""
        import re

        from pebl.config import parse_assignments

        tag = getattr(args, "tag", None)
        overrides = parse_assignments(getattr(args, "set", None))
        if overrides and not tag:
            raise PeblError("--set changes the algorithm: name the ablation with --tag")
        if tag is not None and not re.fullmatch(TAG_PATTERN, tag):
            raise PeblError(f"--tag {tag!r}: use letters, digits and . = + only")
        return tag, overrides
