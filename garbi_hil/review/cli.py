"""``garbi-log``: review a dive log (MCAP) after the dive.

    garbi-log summary LOG [--json]
    garbi-log plot LOG --out DIR [--trajectories N]
    garbi-log export LOG|DIR --out DIR [--format csv|parquet|tlog] [--topics TOPIC ...]
    garbi-log extract-policy LOG --out POLICY.npz [--which last|best] [--window N]
    garbi-log recover LOG --out FIXED.mcap

Every subcommand reads finished logs and logs cut short by a crash (it says so), and any
file at all: damaged chunks and records are skipped and counted. Exit codes: 0 done; 2 bad
arguments, a log that cannot be read (missing, not a regular file, not MCAP), nothing to
extract or export, or an --out that cannot be written (or that is a FIFO, a device node or
a socket: never replaced); 1 any other failure. A failure is one line on stderr, never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from garbi_hil.cli_common import (
    EXIT_FAILURE,
    EXIT_OK,
    CommandError,
    OneLineParser,
    exit_code,
    fail,
    positive_int,
)
from garbi_hil.errors import GarbiError
from garbi_hil.io.atomic import UnsafeSaveTarget, save_target

PROG = "garbi-log"


def _writable_dir(path: Path) -> Path:
    """Create ``path`` if needed and check that files can be written in it."""
    if path.exists() and not path.is_dir():
        raise CommandError(f"--out {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise CommandError(f"cannot write to --out {path}: {exc.strerror or exc}") from exc
    return path


def _writable_file(path: Path) -> Path:
    if path.is_dir():
        raise CommandError(f"--out {path} is a directory; give a file name")
    try:
        save_target(path)
    except UnsafeSaveTarget as exc:
        raise CommandError(f"--out {exc.strerror or exc}") from exc
    _writable_dir(path.parent if str(path.parent) else Path("."))
    return path


def _print(text: str, file=None) -> None:
    """print, but text the terminal cannot encode (e.g. from a foreign log) is escaped."""
    file = file or sys.stdout
    try:
        print(text, file=file)
    except UnicodeEncodeError:
        encoding = getattr(file, "encoding", None) or "utf-8"
        print(text.encode(encoding, "backslashreplace").decode(encoding, "replace"), file=file)


def _note_truncated(log) -> None:
    report = log.report
    if not log.complete:
        _print(f"{PROG}: note: {log.path} is {report.state()}; using the readable part",
               sys.stderr)
    elif report.bad_chunks or report.bad_records:
        _print(f"{PROG}: note: {log.path} is {report.state()} ({report.first_damage})",
               sys.stderr)


def cmd_summary(args: argparse.Namespace) -> int:
    from garbi_hil.review.summary import (
        format_folder,
        format_summary,
        summarize,
        summarize_folder,
    )

    if args.log.is_dir():  # many dives (a season, a fleet): one table
        result = summarize_folder(args.log)
        if not result["totals"]["logs"]:
            raise CommandError(f"no .mcap dive logs under {args.log}")
        _print(json.dumps(result, indent=2) if args.json else format_folder(result))
        return EXIT_OK
    result = summarize(args.log)
    if args.json:
        _print(json.dumps(result, indent=2))
    else:
        _print(format_summary(result))
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    out = _writable_dir(args.out)
    from garbi_hil.review import plots

    data = plots.PlotData.read(args.log)
    written = plots.write_plots(args.log, out, args.trajectories, data)
    _note_truncated(data.log)  # notes only on success: a failure is one line
    for path in written:
        _print(str(path))
    return EXIT_OK


def cmd_export(args: argparse.Namespace) -> int:
    from garbi_hil.review.reader import ReviewLog

    if args.log.is_dir():
        return _export_folder(args)
    out = _writable_dir(args.out)
    log = ReviewLog(path=args.log)
    if args.format == "tlog":
        from garbi_hil.review.tlog import export_tlog

        r = export_tlog(args.log, out, args.topics, log=log)
        _note_truncated(log)
        types = ", ".join(f"{n} {name}" for name, n in r.types.most_common())
        notes = "".join(x for x in (
            f"; {r.skipped} records skipped (not MAVLink messages)" if r.skipped else "",
            f"; {r.signed} were signed on the link and are written unsigned"
            if r.signed else ""))
        _print(f"{r.path}  {r.written} MAVLink messages ({types}){notes}")
        return EXIT_OK
    from garbi_hil.review.export import export_tables

    written = export_tables([(args.log, None, log)], out, args.topics, args.format,
                            on_capped=_note_capped)
    if not written:
        raise CommandError(f"{args.log}: no messages" + (
            f" on the topics {' '.join(args.topics)}" if args.topics else ""))
    _note_truncated(log)
    for path, rows, columns in written:
        _print(f"{path}  {rows} rows, {columns} columns")
    return EXIT_OK


def _note_capped(topic: str, path: Path, values: int, rows: int) -> None:
    from garbi_hil.review.columns import EXTRA, MAX_COLUMNS

    _print(f"{PROG}: warning: {topic} has more fields than the {MAX_COLUMNS:,}-column cap: "
           f"{values:,} values in {rows:,} rows are in the {EXTRA} column of {path} "
           "(as JSON)", sys.stderr)


def _export_folder(args: argparse.Namespace) -> int:
    """Every dive log below the folder into one table per topic, with ``dive`` and
    ``vehicle`` columns; a log that cannot be read is named on stderr and skipped."""
    from garbi_hil.review.export import export_tables, find_logs
    from garbi_hil.review.reader import ReviewLog

    if args.format == "tlog":
        raise CommandError("--format tlog exports one log, not a folder")
    found = find_logs(args.log)
    if not found:
        raise CommandError(f"no .mcap dive logs under {args.log}")
    out = _writable_dir(args.out)  # inside the folder is fine: only .mcap files are read
    dives = [(path, name, ReviewLog(path=path)) for path, name in found]
    skipped: dict[Path, str] = {}

    def unreadable(path: Path, exc: Exception, partly: bool) -> None:
        skipped[path] = " ".join(str(exc).splitlines()) + (
            "; the messages read before it are exported" if partly else "")

    written = export_tables(dives, out, args.topics, args.format, on_unreadable=unreadable,
                            on_capped=_note_capped)
    if skipped and len(skipped) == len(found):
        raise CommandError(f"none of the {len(found)} .mcap files under {args.log} can be "
                           f"read ({next(iter(skipped.values()))})")
    if not written:
        raise CommandError(f"{args.log}: no messages in {len(found)} logs" + (
            f" on the topics {' '.join(args.topics)}" if args.topics else ""))
    for path, _name, log in dives:
        if path not in skipped:
            _note_truncated(log)
    for why in skipped.values():
        _print(f"{PROG}: note: skipped {why}", sys.stderr)
    _print(f"{len(found) - len(skipped)} of {len(found)} dive logs under {args.log}:")
    for path, rows, columns in written:
        _print(f"{path}  {rows} rows, {columns} columns")
    return EXIT_OK


def cmd_extract(args: argparse.Namespace) -> int:
    out = _writable_file(args.out)
    from garbi_hil.review.extract import TOPICS, extract_policy
    from garbi_hil.review.reader import read_log

    log = read_log(args.log, TOPICS)
    r = extract_policy(args.log, out, args.which, args.window, log=log)
    _note_truncated(log)
    score = (f", mean return {r['score_mean_return_next_episodes']:.1f} over the next "
             f"{r['score_episodes']} episodes" if r["score_mean_return_next_episodes"]
             is not None else ", no finished episode after it")
    _print(f"wrote {r['out']}: {r['which']} weight snapshot ({r['index'] + 1} of {r['of']}), "
           f"step {r['step']}, episode {r['episode']}, at {r['time_utc']} "
           f"({r['dive_time_s']:.1f} s into the log){score}")
    return EXIT_OK


def cmd_recover(args: argparse.Namespace) -> int:
    out = _writable_file(args.out)
    from garbi_hil.review.recover import describe, recover_log

    _print(describe(recover_log(args.log, out)))
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Post-dive review of a garbi-agent MCAP dive log: summary table, plots, "
                    "CSV export, policy extraction and crash recovery. Works on finished logs "
                    "and on logs cut short by a crash.",
        epilog="Exit codes: 0 done; 2 bad arguments, unreadable or non-MCAP log, nothing to "
               "extract, or unwritable --out; 1 any other failure.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=OneLineParser)

    def command(name: str, help_text: str, handler,
                folders: bool = False) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text,
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.add_argument("log", type=Path, metavar="LOG|DIR" if folders else "LOG",
                       help="the dive log (.mcap)" + (
                           ", or a folder: every .mcap below it" if folders else ""))
        p.set_defaults(handler=handler)
        return p

    p = command("summary", "One table for the dive: duration, episodes, successes, mean "
                "return, time with the target lost; frames received and dropped, command "
                "latency p50/p99, failsafes and reconnects. Given a folder, one row per dive "
                "log below it (a season, a fleet) and the totals.", cmd_summary, folders=True)
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead")

    p = command("plot", "PNGs: trajectory per episode (robot path and target), return per "
                "episode (the learning curve), latency histogram. Prints the paths written.",
                cmd_plot)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--trajectories", type=positive_int, default=64, metavar="N",
                   help="draw at most N episodes (spread evenly over the dive, 16 a page)")

    p = command("export", "One CSV per topic: JSON and protobuf fields flattened into "
                "columns; image bytes left out (their size and metadata kept). With "
                "--format parquet: the same tables, typed. Given a folder: every .mcap "
                "below it in the same one table per topic, with 'dive' and 'vehicle' "
                "columns. With --format tlog: the MAVLink messages sent and received, "
                "rebuilt as a telemetry log (LOGNAME.tlog) for mavlogdump, MAVProxy or "
                "MAVExplorer.", cmd_export, folders=True)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--format", choices=("csv", "parquet", "tlog"), default="csv",
                   help="csv: one file per topic; parquet: the same, typed (for pandas, "
                        "DuckDB, Polars); tlog: the MAVLink messages "
                        "(/mavlink/in/*, /mavlink/out/*) as one .tlog")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", default=None,
                   help="only these topics (names or shell patterns such as '/agent/*'); "
                        "tlog: among the MAVLink topics")

    p = command("extract-policy", "Write a weight snapshot of a learn-mode log as a policy "
                ".npz that garbi-agent --policy loads. 'last': the newest snapshot; 'best': "
                "the one with the highest mean return over the next --window finished "
                "episodes.", cmd_extract)
    p.add_argument("--out", type=Path, required=True, metavar="POLICY.npz",
                   help="policy file to write")
    p.add_argument("--which", choices=("last", "best"), default="last",
                   help="which snapshot")
    p.add_argument("--window", type=positive_int, default=10, metavar="N",
                   help="'best': episodes after a snapshot that score it")

    p = command("recover", "Rewrite a log cut short by a crash into a valid, indexed MCAP "
                "file, and say how much was saved.", cmd_recover)
    p.add_argument("--out", type=Path, required=True, metavar="FIXED.mcap",
                   help="file to write (never the log itself)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except UnsafeSaveTarget as exc:  # a FIFO or device node where a file would go
        return _fail(f"{exc.strerror or exc}", exit_code(exc))
    except GarbiError as exc:  # CommandError, or LogError: a log that cannot be read at all
        return _fail(str(exc), exit_code(exc))
    except BrokenPipeError:  # `garbi-log summary x.mcap | head`: not an error
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keeps the exit flush quiet
        return EXIT_OK
    except OSError as exc:  # e.g. the disk filled up while writing
        where = f"{exc.filename}: " if exc.filename else ""
        return _fail(f"{where}{exc.strerror or exc}", EXIT_FAILURE)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug: still one line, with where it happened
        return _fail(f"internal error: {_where(exc)}{type(exc).__name__}: {exc}",
                     EXIT_FAILURE)


def _fail(message: str, code: int) -> int:
    """One line on stderr, whatever the message holds."""
    return fail(PROG, " ".join(message.splitlines()) or "failed", code)


def _where(exc: BaseException) -> str:
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    if tb is None:
        return ""
    return f"{Path(tb.tb_frame.f_code.co_filename).name}:{tb.tb_lineno}: "


if __name__ == "__main__":
    sys.exit(main())
