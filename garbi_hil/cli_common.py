"""What every garbi-* command shares: argparse that fails in one line, number arguments,
the exit codes, and the one place where library errors become exit codes (``exit_code``).
Saving and reading files is ``garbi_hil.io.atomic``."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from garbi_hil.agent.errors import LinkDown, LogWriteFailed
from garbi_hil.errors import GarbiError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_NO_LINK, EXIT_LOG_WRITE = 0, 1, 2, 3, 4
"""Every command's exit codes; 4 is garbi-agent's "the dive log could not be written"."""


class CommandError(GarbiError):
    """An expected failure: printed as one line, exits with ``code``."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def exit_code(exc: GarbiError) -> int:
    """The exit code of a library error that reached a command: the one place errors become
    exit codes. A CommandError carries its own; a link that never came up is 3, a dive log
    that could not be written 4; any other (a log, policy, contract, key or endpoint the
    command was given and refused) is bad input, exit code 2."""
    if isinstance(exc, CommandError):
        return exc.code
    if isinstance(exc, LinkDown):
        return EXIT_NO_LINK
    if isinstance(exc, LogWriteFailed):
        return EXIT_LOG_WRITE
    return EXIT_USAGE


def fail(prog: str, message: str, code: int) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def _number(text: str, convert, accept, requirement: str):
    try:
        value = convert(text)
    except ValueError:
        kind = "an integer" if convert is int else "a number"
        raise argparse.ArgumentTypeError(f"not {kind}: {text!r}") from None
    if not accept(value):
        raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
    return value


def positive_int(text: str) -> int:
    return _number(text, int, lambda v: v >= 1, "a positive integer")


def positive_float(text: str) -> float:
    return _number(text, float, lambda v: math.isfinite(v) and v > 0.0, "a positive number")


def non_negative_float(text: str) -> float:
    return _number(text, float, lambda v: math.isfinite(v) and v >= 0.0,
                   "a non-negative number")


def unit_interval(text: str) -> float:
    return _number(text, float, lambda v: 0.0 <= v < 1.0, "in [0, 1)")


def prepare_out(out: Path) -> None:
    """Create ``--out`` and prove it is writable before any long work starts."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CommandError(f"cannot write to --out {out}: {exc.strerror or exc}") from exc
