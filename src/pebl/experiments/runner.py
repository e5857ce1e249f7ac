"""``pebl experiment NAME`` and ``pebl plot NAME``: the grids of the thesis experiments.

Each experiment module provides ``PROFILES`` (``full`` = the thesis protocol, ``small`` = what
this project's 2-core machines run, ``tiny`` = smoke tests), ``add_grid_arguments(parser)``,
``run_grid(args, profile)`` and ``aggregate(results_dir)``.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from pebl.commands import speed_arguments

EXPERIMENTS = {"minatar": "pebl.experiments.minatar", "maze2d": "pebl.experiments.maze2d"}
DEFAULT_RESULTS = {"minatar": "results/minatar", "maze2d": "results/maze2d"}


def experiment_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="name", metavar="NAME", parser_class=type(p))
    sub.required = True
    for name, module_name in EXPERIMENTS.items():
        module = importlib.import_module(module_name)
        q = sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0],
                           description=(module.__doc__ or "").strip())
        q.add_argument("--profile", choices=list(module.PROFILES), default="full",
                       help="full = the thesis protocol (default); small = this machine's; "
                            "tiny = smoke test")
        module.add_grid_arguments(q)
        q.add_argument("--device", default="cpu")
        speed_arguments(q)
        q.add_argument("--no-progress", action="store_true")


def experiment_main(args: argparse.Namespace) -> int:
    module = importlib.import_module(EXPERIMENTS[args.name])
    module.run_grid(args, module.PROFILES[args.profile])
    print(json.dumps(module.aggregate(Path(args.results))))
    return 0


def plot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=list(EXPERIMENTS))
    p.add_argument("--results", default=None, help="default: results/<name>")


def plot_main(args: argparse.Namespace) -> int:
    module = importlib.import_module(EXPERIMENTS[args.name])
    print(json.dumps(module.aggregate(Path(args.results or DEFAULT_RESULTS[args.name]))))
    return 0
