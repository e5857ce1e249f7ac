"""The ``pebl`` command. Thin: it parses arguments and calls the library.

Every failure caused by user input prints one line ``pebl: error: ...`` and exits with code 2.
An interrupt (SIGINT, or SIGTERM during training) prints one line ``pebl: interrupted ...``
and exits with ``128 + signal`` (130, 143).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from pebl.arguments import DefaultsHelpFormatter
from pebl.errors import PeblError, one_line


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump), exit code 2, and every option's default
    in ``--help`` (:class:`pebl.arguments.DefaultsHelpFormatter`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise PeblError(f"{self.prog}: {message}")


Command = Callable[[argparse.Namespace], int | None]


def _lazy(module: str, func: str) -> Command:
    """Import a command's module only when it runs, so ``pebl --help`` stays fast."""

    def run(args: argparse.Namespace) -> int | None:
        import importlib

        return getattr(importlib.import_module(module), func)(args)

    return run


def _add(
    sub: argparse._SubParsersAction[_Parser],
    name: str,
    help_: str,
    target: str,
    selected: bool,
) -> argparse.ArgumentParser:
    """``target`` is ``module`` (functions add_arguments and main) or ``module:prefix``
    (functions <prefix>_arguments and <prefix>_main). Only the selected command's module is
    imported, so ``pebl --help`` and each command start fast."""
    import importlib

    module, _, prefix = target.partition(":")
    add_name, run_name = (
        (f"{prefix}_arguments", f"{prefix}_main") if prefix else ("add_arguments", "main")
    )
    parser = sub.add_parser(name, help=help_, description=help_)
    if selected:
        getattr(importlib.import_module(module), add_name)(parser)
        parser.set_defaults(_run=_lazy(module, run_name))
    return parser


# (command, help, where its add-arguments and main functions live)
COMMANDS: list[tuple[str, str, str]] = [
    ("demo", "the main job: a small Breakout data set, PEBL vs DDQN, in minutes", "pebl.demo"),
    (
        "make-data",
        "generate a data set (MinAtar epsilon-greedy, maze2d, MuJoCo locomotion)",
        "pebl.commands:make_data",
    ),
    ("inspect", "validate a data set file and print its summary", "pebl.commands:inspect"),
    ("train", "train an algorithm offline on a data set (resumes if rerun)", "pebl.commands:train"),
    ("evaluate", "evaluate a trained policy", "pebl.commands:evaluate"),
    (
        "ensemble-stats",
        "a trained ensemble's spread on a data set: data vs policy (vs other) actions",
        "pebl.commands:ensemble_stats",
    ),
    (
        "predict",
        "a trained policy's actions, values, uncertainty and OOD flags for an .npy "
        "batch of observations (no environment)",
        "pebl.predict:predict",
    ),
    (
        "report",
        "an uncertainty report of a policy on a data set (HTML + JSON): sigma at data "
        "vs policy actions, OOD share, FQE value (no environment)",
        "pebl.report",
    ),
    (
        "ope",
        "off-policy evaluation by fitted-Q evaluation: a policy's value at a data set's "
        "initial states, with a bootstrap confidence interval (no environment)",
        "pebl.ope",
    ),
    (
        "export",
        "export a trained policy as TorchScript or ONNX (outputs: action, mean, std, "
        "lower bound, OOD flag)",
        "pebl.export:export",
    ),
    (
        "train-expert",
        "online DQN expert (MinAtar) or online SAC run (locomotion data), resumable",
        "pebl.commands:train_expert",
    ),
    (
        "experiment",
        "run a thesis experiment grid and aggregate it (pebl experiment --help lists them)",
        "pebl.experiments.runner:experiment",
    ),
    (
        "queue",
        "work through a queue file of long runs (several workers; resumes from results)",
        "pebl.experiments.queue",
    ),
    (
        "plot",
        "aggregate an experiment's result files into tables and figures",
        "pebl.experiments.runner:plot",
    ),
    (
        "uncertainty-map",
        "thesis Figure 7.5: PEBL SAC's penalty and penalised value over a maze",
        "pebl.experiments.maze2d:uncertainty_map",
    ),
    (
        "uncertainty-study",
        "two-cluster comparison of epistemic-uncertainty estimators (thesis §4.2)",
        "pebl.experiments.two_cluster",
    ),
    (
        "tabular-study",
        "tabular comparison of offline-RL families (thesis Figure 3.1)",
        "pebl.experiments.tabular_study",
    ),
]


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The ``pebl`` parser; only the command named in ``argv`` gets its options (and imports
    its module), every other command is listed by name and help."""
    parser = _Parser(prog="pebl", description="Uncertainty-aware offline deep RL (PEBL).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    selected = next((a for a in argv if not a.startswith("-")), None)
    for name, help_, module in COMMANDS:
        _add(sub, name, help_, module, selected == name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        args = build_parser(argv).parse_args(argv)
        run: Command = args._run
        return int(run(args) or 0)
    except PeblError as exc:
        # one_line: a message quoting a library's (torch, h5py) may span lines; the CLI's never
        print(f"pebl: error: {one_line(exc, 2000)}", file=sys.stderr)
        return exc.exit_code
    except MemoryError:
        # What the size checks before allocating (pebl.validate) did not foresee.
        print("pebl: error: out of memory; use smaller settings or data", file=sys.stderr)
        return PeblError.exit_code
    except KeyboardInterrupt as exc:  # SIGINT, and SIGTERM during training (Interrupted)
        print(f"pebl: {exc}" if str(exc) else "pebl: interrupted", file=sys.stderr)
        return int(getattr(exc, "exit_code", 130))
    except BrokenPipeError:
        # The reader of stdout left (``pebl ... | head``): stop quietly, as a shell tool does;
        # stdout goes to /dev/null so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE


if __name__ == "__main__":
    sys.exit(main())
