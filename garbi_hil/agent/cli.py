"""``garbi-agent``: the command line over ``garbi_hil.agent.runner.Agent``.

Exit codes: 0 done (episodes or duration reached, or stopped by SIGINT/SIGTERM);
2 bad arguments or a bad policy file; 3 the link never came up. Every failure is one line
on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from garbi_hil.agent.config import AgentConfig
from garbi_hil.cli_common import OneLineParser

EXIT_OK, EXIT_USAGE, EXIT_LINK = 0, 2, 3
PROG = "garbi-agent"

_TYPES = {"str": str, "int": int, "float": float, "str | None": str, "int | None": int,
          "float | None": float}


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Onboard agent for GARBI: camera frames over Zenoh -> OpenCV features -> "
                    "policy -> MANUAL_CONTROL over MAVLink 2, with optional online OLPOMDP "
                    "learning and an MCAP log of every dive.",
        epilog="Exit codes: 0 done, 2 bad arguments or policy file, 3 link never came up.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    for f in dataclasses.fields(AgentConfig):
        flag = "--" + f.name.replace("_", "-")
        meta = dict(f.metadata)
        help_text = meta.pop("help")
        if f.type == "bool | None":  # tri-state: unset means "as the policy was trained"
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                                default=None, help=help_text)
            continue
        if f.type == "bool":
            if f.default:
                parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction,
                                    default=True, help=help_text)
            else:
                parser.add_argument(flag, dest=f.name, action="store_true", help=help_text)
            continue
        parser.add_argument(flag, dest=f.name, type=_TYPES[f.type], default=f.default,
                            help=help_text, **meta)
    return parser


def parse_config(argv: list[str] | None = None) -> AgentConfig:
    return AgentConfig(**vars(build_parser().parse_args(argv)))


def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    # Imported after parsing so that --help and argument errors stay instant.
    from garbi_hil.agent import runner
    from garbi_hil.agent.link import LinkError
    from garbi_hil.policy_file import PolicyFileError

    def fail(code: int, message: str) -> int:
        print(f"{PROG}: {message}", file=sys.stderr, flush=True)
        return code

    try:
        agent = runner.Agent(config)
    except (PolicyFileError, runner.StartupError) as exc:
        return fail(EXIT_USAGE, f"error: {exc}")
    try:
        return agent.run()
    except (runner.StartupError, LinkError) as exc:
        return fail(EXIT_USAGE, f"error: {exc}")
    except runner.LinkDown as exc:
        return fail(EXIT_LINK, f"link never came up: {exc}")
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
