"""Regenerate the measured tables in the docs from the committed result files.

Every benchmark run with ``--json docs/results/bench/NAME.json`` records its command, code
version, machine and headline figures (``garbi_hil.provenance.result_record``). This script
puts them into the docs between markers, so a table never holds a number that is not in a
result file:

* ``docs/performance.md``, between ``<!-- generated: bench -->`` and ``<!-- end -->``:
  one row per figure of every ``docs/results/bench/*.json``;
* ``docs/walkthrough.md``, between ``<!-- generated: transfer -->`` and ``<!-- end -->``:
  the transfer table of ``docs/results/transfer/transfer.json`` (``garbi-transfer --out``).

    .venv/bin/python -m bench.tables          # rewrite the docs
    .venv/bin/python -m bench.tables --check  # exit 1 if the docs differ from the files
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from garbi_hil.transfer import report

ROOT = Path(__file__).resolve().parent.parent

RESULTS = ROOT / "docs" / "results"
END = "<!-- end -->"


def bench_table(folder: Path) -> str:
    rows = ["| figure | measured | target | machine (load) | code | command |",
            "|---|---|---|---|---|---|"]
    for path in sorted(folder.glob("*.json")):
        record = json.loads(path.read_text())
        m = record.get("machine", {})
        load = m.get("load_average_1_5_15") or ["?"]
        where = f"{m.get('cpu', '?')}, {m.get('cpus', '?')} CPUs ({load[0]}), " \
                f"{record.get('measured_utc', '?')}"
        for fig in record.get("figures", []):
            rows.append(f"| {fig['figure']} | **{fig['value']}** | {fig.get('target', '')} | "
                        f"{where} | `{record.get('code_version', '?')}` | "
                        f"`{record.get('command', '?')}` |")
    return "\n".join(rows)


def transfer_table(path: Path) -> str:
    result = json.loads(path.read_text())
    return (f"{report.markdown_table(result)}\n\n"
            f"From `{path.relative_to(ROOT)}` (code `{result.get('code_version', '?')}`).")


def replace_between(text: str, name: str, body: str) -> str:
    start = f"<!-- generated: {name} -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        raise SystemExit(f"tables.py: no '{start}' ... '{END}' block to fill")
    return pattern.sub(lambda _m: f"{start}\n{body}\n{END}", text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="change nothing; exit 1 if a doc is not what the files give")
    args = ap.parse_args(argv)
    jobs = [(ROOT / "docs" / "performance.md", "bench", lambda: bench_table(RESULTS / "bench"))]
    transfer = RESULTS / "transfer" / "transfer.json"
    if transfer.is_file():
        jobs.append((ROOT / "docs" / "walkthrough.md", "transfer",
                     lambda: transfer_table(transfer)))
    stale = []
    for doc, name, make in jobs:
        old = doc.read_text()
        new = replace_between(old, name, make())
        if new != old:
            stale.append(doc.name)
            if not args.check:
                doc.write_text(new)
    if args.check and stale:
        print(f"tables.py: out of date: {', '.join(stale)} (run python -m bench.tables)")
        return 1
    print(f"tables.py: {'up to date' if not stale else 'rewrote ' + ', '.join(stale)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
