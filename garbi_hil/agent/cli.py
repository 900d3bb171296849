"""``garbi-agent``: the command line over ``garbi_hil.agent.runner.Agent``.

Exit codes: 0 done (episodes or duration reached, or stopped by SIGINT/SIGTERM);
2 bad arguments, a bad policy file or checkpoint; 3 the link never came up (or the vehicle is
not a submarine); 4 writing the dive log failed (the vehicle was left neutral and disarmed).
Every failure is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from pathlib import Path
from typing import Any

from garbi_hil.agent.config import AgentConfig
from garbi_hil.cli_common import (
    EXIT_LOG_WRITE,
    EXIT_NO_LINK,
    EXIT_OK,
    OneLineParser,
    exit_code,
)
from garbi_hil.errors import GarbiError

PROG = "garbi-agent"
FAILURE_WORDS = {EXIT_NO_LINK: "link never came up", EXIT_LOG_WRITE: "dive log write failed"}
"""How the one-line message starts, by exit code (else "error")."""

EPILOG = ("Exit codes: 0 done (or stopped by SIGINT/SIGTERM), 2 bad arguments, policy file or "
          "checkpoint, 3 link never came up (or the vehicle is not a submarine), 4 writing the "
          "dive log failed (vehicle left neutral and disarmed).")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Onboard agent for GARBI: camera frames over Zenoh -> OpenCV features -> "
                    "policy -> MANUAL_CONTROL over MAVLink 2, with optional online OLPOMDP "
                    "learning and an MCAP log of every dive.",
        epilog=EPILOG,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_config_arguments(parser, AgentConfig)
    return parser


_SCALARS = (str, int, float, Path)
"""Field types a flag can take as they are; ``X | None`` and ``list[X]`` of them too."""


def _without_none(hint: Any) -> tuple[Any, bool]:
    """``X | None`` (or ``Optional[X]``) as (X, True); anything else as (hint, False)."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = tuple(a for a in args if a is not type(None))
        if len(rest) == 1:
            return rest[0], True
    return hint, False


def add_config_arguments(parser: argparse.ArgumentParser, config: type) -> None:
    """One flag per field of the dataclass ``config``, from the field's resolved type (not
    its annotation's text, so ``Path | None`` and ``Optional[Path]`` work alike): a bool is
    a switch (``bool | None``: tri-state, unset means "as the policy was trained"), a
    ``list[X]`` a repeatable flag, and str, int, float or Path a flag taking one value. The
    field's metadata holds its help and any extra argparse keywords."""
    hints = typing.get_type_hints(config)
    for f in dataclasses.fields(config):
        meta = dict(f.metadata)
        help_text = meta.pop("help")
        flags = meta.pop("flags", ("--" + f.name.replace("_", "-"),))
        kind, optional = _without_none(hints[f.name])
        if kind is bool:
            if optional or f.default:
                parser.add_argument(flags[0], dest=f.name, action=argparse.BooleanOptionalAction,
                                    default=None if optional else True, help=help_text)
            else:
                parser.add_argument(flags[0], dest=f.name, action="store_true", help=help_text)
            continue
        if typing.get_origin(kind) is list and len(typing.get_args(kind)) == 1:
            meta["action"] = "append"
            (kind,) = typing.get_args(kind)
        if kind not in _SCALARS:
            raise TypeError(f"{config.__name__}.{f.name}: no command-line form for "
                            f"{hints[f.name]!r}")
        parser.add_argument(*flags, dest=f.name, type=kind, default=f.default,
                            help=help_text, **meta)


def parse_config(argv: list[str] | None = None) -> AgentConfig:
    return AgentConfig(**vars(build_parser().parse_args(argv)))


def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    # Imported after parsing so that --help and argument errors stay instant.
    from garbi_hil.agent import runner

    def fail(code: int, message: str) -> int:
        print(f"{PROG}: {message}", file=sys.stderr, flush=True)
        return code

    try:
        agent = runner.Agent(config)
        return agent.run()
    except GarbiError as exc:  # a bad policy, key or endpoint; no link; no dive log
        code = exit_code(exc)
        return fail(code, f"{FAILURE_WORDS.get(code, 'error')}: {exc}")
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
