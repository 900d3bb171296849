"""``garbi-log export`` of a hostile log: a new JSON key in every record (issue 16, C7).

Each log is ``--records`` JSON records on one topic, each with keys no other record has
(``--keys`` in all), written with the mcap library. Every export runs in a fresh
interpreter and is timed in-process (CPU and wall time of ``export_tables`` alone, imports
excluded). ``--baseline DIR`` runs the same exports with another checkout's code as well
(e.g. ``git worktree add /tmp/main main``), side by side in one run, and prints the ratio.

    nice -n 19 .venv/bin/python -m bench.export_wide --baseline /tmp/main [--keys 1000 2000 4000]
        [--uncapped] [--format csv]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.writer import CompressionType, Writer

ROOT = Path(__file__).resolve().parent.parent
T0 = 1_700_000_000_000_000_000
TIMED = """
import json, sys, time
from pathlib import Path
from garbi_hil.review import columns
from garbi_hil.review.export import export_tables
log, out, fmt = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
if sys.argv[4] == "uncapped":
    columns.MAX_COLUMNS = 10**9  # the cost of wide tables themselves (code that has a cap)
cpu, wall = time.process_time(), time.perf_counter()
written = export_tables([(log, None, None)], out, None, fmt)
cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "columns": written[0][2]}))
"""


def write_log(path: Path, records: int, keys: int) -> Path:
    per_record = keys // records
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="", library="bench/export_wide.py")
        schema = writer.register_schema("hostile", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel("/hostile", "json", schema)
        for r in range(records):
            record = {f"k{r}_{j}": r * per_record + j for j in range(per_record)}
            writer.add_message(channel, log_time=T0 + r, publish_time=T0 + r,
                               data=json.dumps(record).encode())
        writer.finish()
    return path


def timed_export(tree: Path, log: Path, out: Path, fmt: str, uncapped: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.run([sys.executable, "-c", TIMED, str(log), str(out), fmt,
                           "uncapped" if uncapped else "capped"], env=env,
                          capture_output=True, text=True, check=True, cwd=tree)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keys", type=int, nargs="+", default=[1000, 2000, 4000])
    ap.add_argument("--records", type=int, default=50)
    ap.add_argument("--format", choices=("parquet", "csv"), default="parquet")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a checkout of the code to compare with")
    ap.add_argument("--uncapped", action="store_true",
                    help="lift this code's column cap (MAX_COLUMNS): times wide tables")
    args = ap.parse_args()
    trees = [("this", ROOT)] + ([("baseline", args.baseline)] if args.baseline else [])
    print(f"export --format {args.format}, {args.records} records, one topic"
          f"{', no column cap' if args.uncapped else ''}; CPU s (wall s), columns written")
    with tempfile.TemporaryDirectory() as tmp:
        for keys in args.keys:
            log = write_log(Path(tmp) / f"wide-{keys}.mcap", args.records, keys)
            results = {name: timed_export(tree, log, Path(tmp) / f"{name}-{keys}",
                                          args.format, args.uncapped)
                       for name, tree in trees}
            cells = "  ".join(f"{name} {r['cpu_s']:7.2f} ({r['wall_s']:6.2f}) "
                              f"{r['columns']:>5}" for name, r in results.items())
            ratio = ""
            if "baseline" in results:
                times = results["baseline"]["cpu_s"] / results["this"]["cpu_s"]
                ratio = f"  baseline/this CPU {times:6.1f}x"
            print(f"{keys:>6} keys  {cells}{ratio}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
