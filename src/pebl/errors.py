"""One error type for bad user input: the CLI prints its message on one line and exits with 2."""

from __future__ import annotations

import sys
from collections.abc import Callable


class PeblError(Exception):
    """A problem with user input (data set, config, checkpoint, CLI option), stated in one line."""

    exit_code = 2


class Interrupted(KeyboardInterrupt):
    """Training stopped by SIGINT or SIGTERM; the message says where it can resume from.

    A KeyboardInterrupt, so code that handles Ctrl-C handles SIGTERM the same way; the CLI exits
    with ``128 + signum`` (130 for SIGINT, 143 for SIGTERM), the shells' convention."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def one_line(text: object, limit: int = 300) -> str:
    """``text`` with its whitespace (newlines included) collapsed, cut to ``limit`` characters:
    library messages (torch's state-dict errors, h5py's) span lines; a PeblError must not."""
    return " ".join(str(text).split())[:limit]


def run_script(main: Callable[[list[str]], int]) -> None:
    """Exit with ``main(sys.argv[1:])``, or with a PeblError's one line ``pebl: error: ...`` and
    its exit code: the CLI's behaviour for a module or benchmark run as a script."""
    try:
        code = main(sys.argv[1:])
    except PeblError as exc:
        print(f"pebl: error: {one_line(exc)}", file=sys.stderr)
        code = exc.exit_code
    sys.exit(code)
