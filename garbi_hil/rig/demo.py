"""make demo: the whole story on embedded defaults, in well under a minute.

Starts the vehicle emulator in lockstep and garbi-agent with the shipped policy on free
127.0.0.1 ports, dives 20 episodes, writes the MCAP dive log, then prints the ``garbi-log
summary`` of that log and names the plots ``garbi-log plot`` wrote. Everything goes to
out/demo/. Both processes are stopped whatever happens (Ctrl-C and errors included).

    python -m garbi_hil.rig.demo [--episodes 20] [--out out/demo]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from garbi_hil.cli_common import EXIT_FAILURE, EXIT_NO_LINK, OneLineParser, positive_int
from garbi_hil.io.policy_file import shipped_policy_path
from garbi_hil.rig.loopback import Children, LoopbackLink, terminate_on_sigterm, wait_for_exit

PROG = "garbi-demo"
SEED = 1
DIVE_TIMEOUT_S = 45.0
"""The dive itself takes a few seconds in lockstep; this bounds a stuck one."""


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=positive_int, default=20,
                   help="episodes to dive [%(default)s]")
    p.add_argument("--out", type=Path, default=Path("out/demo"),
                   help="dive log, process logs and plots go here [%(default)s]")
    return p


def dive(out: Path, episodes: int) -> tuple[int, Path]:
    """Emulator + agent until the agent is done. Returns (agent exit code, log path)."""
    log = out / "dive.mcap"
    log.unlink(missing_ok=True)
    link = LoopbackLink()
    policy = shipped_policy_path()

    def relay(line: str) -> None:
        print(f"  {line}", flush=True)

    with Children() as children:
        emulator = children.emulator(link, "--lockstep", "--seed", str(SEED),
                                     log=out / "emulator.log", on_line=relay)
        agent = children.agent(link, "--clock", "lockstep", "--policy", str(policy),
                               "--episodes", str(episodes), "--seed", str(SEED),
                               "--log", str(log), "--progress", log=out / "agent.log",
                               on_line=relay)
        code = wait_for_exit(agent, time.monotonic() + DIVE_TIMEOUT_S, also=[emulator])
        if code is None:
            why = ("the emulator exited: " + emulator.tail(3) if emulator.poll() is not None
                   else f"the dive took longer than {DIVE_TIMEOUT_S:g} s")
            print(f"{PROG}: {why}; stopping", file=sys.stderr, flush=True)
            code = agent.stop()
            code = code or EXIT_FAILURE
    return code, log


def review(log: Path, plots: Path) -> int:
    """``garbi-log summary`` and ``garbi-log plot`` on the dive log."""
    try:
        from garbi_hil.review.cli import main as garbi_log
    except ImportError as exc:
        print(f"{PROG}: garbi-log is not available ({exc}); the log is {log}", file=sys.stderr)
        return EXIT_FAILURE
    print(f"== garbi-log summary {log}", flush=True)
    code = garbi_log(["summary", str(log)])
    if code:
        return code
    print(f"== garbi-log plot {log} --out {plots}  (the plots it wrote:)", flush=True)
    for stale in plots.glob("*.png"):  # only this dive's plots in the folder
        stale.unlink()
    return garbi_log(["plot", str(log), "--out", str(plots)])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    undo = terminate_on_sigterm()
    started = time.monotonic()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        print(f"== {PROG}: emulator (lockstep) + garbi-agent with {shipped_policy_path().name}"
              f", {args.episodes} episodes, on 127.0.0.1; output in {args.out}/", flush=True)
        code, log = dive(args.out, args.episodes)
        if code != 0:
            what = "the link never came up" if code == EXIT_NO_LINK else f"exit code {code}"
            print(f"{PROG}: the dive failed ({what}); see {args.out}/agent.log and "
                  f"{args.out}/emulator.log", file=sys.stderr)
            return code
        code = review(log, args.out / "plots")
        if code:
            return code
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; emulator and agent stopped", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    finally:
        undo()
    print(f"== {PROG}: done in {time.monotonic() - started:.1f} s; dive log {log} "
          "(open it in Foxglove: docs/walkthrough.md)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
