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

from garbi_hil.agent.config import AgentConfig
from garbi_hil.cli_common import OneLineParser

EXIT_OK, EXIT_USAGE, EXIT_LINK, EXIT_LOG = 0, 2, 3, 4
PROG = "garbi-agent"

_TYPES = {"str": str, "int": int, "float": float, "str | None": str, "int | None": int,
          "float | None": float, "list[str] | None": str}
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
    for f in dataclasses.fields(AgentConfig):
        meta = dict(f.metadata)
        help_text = meta.pop("help")
        flags = meta.pop("flags", ("--" + f.name.replace("_", "-"),))
        flag = flags[0]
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
        if f.type.startswith("list["):
            meta["action"] = "append"
        parser.add_argument(*flags, dest=f.name, type=_TYPES[f.type], default=f.default,
                            help=help_text, **meta)
    return parser


def parse_config(argv: list[str] | None = None) -> AgentConfig:
    return AgentConfig(**vars(build_parser().parse_args(argv)))


def main(argv: list[str] | None = None) -> int:
    config = parse_config(argv)
    # Imported after parsing so that --help and argument errors stay instant.
    from garbi_hil.agent import runner
    from garbi_hil.agent.errors import LinkDown, LinkError, LogWriteFailed, StartupError
    from garbi_hil.io.policy_file import PolicyFileError

    def fail(code: int, message: str) -> int:
        print(f"{PROG}: {message}", file=sys.stderr, flush=True)
        return code

    try:
        agent = runner.Agent(config)
    except (PolicyFileError, StartupError) as exc:
        return fail(EXIT_USAGE, f"error: {exc}")
    try:
        return agent.run()
    except (StartupError, LinkError) as exc:
        return fail(EXIT_USAGE, f"error: {exc}")
    except LinkDown as exc:
        return fail(EXIT_LINK, f"link never came up: {exc}")
    except LogWriteFailed as exc:
        return fail(EXIT_LOG, f"dive log write failed: {exc}")
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
