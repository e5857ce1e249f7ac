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
from pebl.errors import PeblError

EXPERIMENTS = {"minatar": "pebl.experiments.minatar", "maze2d": "pebl.experiments.maze2d"}


def results_dir(name: str, profile: str, given: str | None) -> Path:
    """Where an experiment's result files and aggregates live: one directory per profile, so
    runs at different scales never mix (``reuse_result`` refuses a mismatch as well)."""
    return Path(given) if given else Path("results") / name / profile


PROFILE_HELP = ("full = the thesis protocol (default); medium (MinAtar) / small = what this "
                "2-core machine runs; tiny = smoke test")


def experiment_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="name", metavar="NAME", parser_class=type(p))
    sub.required = True
    for name, module_name in EXPERIMENTS.items():
        module = importlib.import_module(module_name)
        q = sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0],
                           description=(module.__doc__ or "").strip())
        q.add_argument("--profile", choices=list(module.PROFILES), default="full",
                       help=PROFILE_HELP)
        module.add_grid_arguments(q)
        q.add_argument("--device", default="cpu")
        speed_arguments(q)
        q.add_argument("--no-progress", action="store_true")


def experiment_main(args: argparse.Namespace) -> int:
    module = importlib.import_module(EXPERIMENTS[args.name])
    args.results = str(results_dir(args.name, args.profile, args.results))
    module.run_grid(args, module.PROFILES[args.profile])
    print(json.dumps(module.aggregate(Path(args.results))))
    return 0


def plot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=list(EXPERIMENTS))
    p.add_argument("--profile", default="full", help="whose results: " + PROFILE_HELP)
    p.add_argument("--results", default=None, help="default: results/<name>/<profile>")


def plot_main(args: argparse.Namespace) -> int:
    module = importlib.import_module(EXPERIMENTS[args.name])
    if args.results is None and args.profile not in module.PROFILES:
        raise PeblError(f"unknown profile {args.profile!r}; choose from "
                        f"{', '.join(module.PROFILES)}")
    print(json.dumps(module.aggregate(results_dir(args.name, args.profile, args.results))))
    return 0
