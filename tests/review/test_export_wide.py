"""garbi-log export of a hostile log with a new JSON key in every record (issue 16, C7): the
tables stop at MAX_COLUMNS columns, the fields beyond go into one JSON column (nothing is
lost, a warning says how many), and the cost grows linearly with the number of columns."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import mcap_files as mf
import pyarrow.parquet as pq
import pytest

from garbi_hil.review import cli, columns
from garbi_hil.review.columns import EXTRA, LEADING, MAX_COLUMNS
from garbi_hil.review.export import export_tables


def wide_log(path: Path, records: int, keys_per_record: int) -> Path:
    """``records`` JSON records on one topic, each with ``keys_per_record`` keys that no
    other record has."""
    return mf.write_json_log(path, [
        ("/hostile", {f"k{r}_{j}": r * keys_per_record + j for j in range(keys_per_record)},
         mf.T0 + r) for r in range(records)])


def every_field(columns: list[str], rows: list[dict]) -> dict[tuple[int, str], object]:
    """(row, field) -> value over the named columns and the EXTRA JSON objects."""
    out = {}
    for i, row in enumerate(rows):
        for name in columns:
            if name == EXTRA:
                if row[name] not in (None, ""):
                    for key, value in json.loads(row[name]).items():
                        out[(i, key)] = value
            elif not name.startswith("k") or row[name] in (None, ""):
                continue
            else:
                out[(i, name)] = row[name]
    return out


@pytest.mark.timeout(120)
def test_a_log_with_thousands_of_keys_is_capped_and_nothing_is_lost(tmp_path, capsys):
    """50 records of 400 new keys each: 20,000 fields. Today's export makes 20,004 columns
    and runs for many minutes (quadratic); capped, it is one table of MAX_COLUMNS columns
    whose last column holds every field beyond, as JSON."""
    log = wide_log(tmp_path / "wide.mcap", 50, 400)
    expected = {(r, f"k{r}_{j}"): r * 400 + j for r in range(50) for j in range(400)}
    for fmt in ("parquet", "csv"):
        out = tmp_path / fmt
        assert cli.main(["export", str(log), "--out", str(out), "--format", fmt]) == 0
        captured = capsys.readouterr()
        assert f"50 rows, {MAX_COLUMNS} columns" in captured.out
        warning = captured.err.strip().splitlines()
        assert len(warning) == 1 and "warning: /hostile" in warning[0], captured.err
        beyond = 50 * 400 - (MAX_COLUMNS - len(LEADING) - 1)
        assert f"{beyond:,} values in " in warning[0] and EXTRA in warning[0]
        if fmt == "parquet":
            table = pq.read_table(out / "hostile.parquet")
            columns, rows = table.column_names, table.to_pylist()
        else:
            with open(out / "hostile.csv", newline="") as f:
                reader = csv.DictReader(f)
                columns, rows = list(reader.fieldnames), list(reader)
            expected = {k: str(v) for k, v in expected.items()}
        assert len(columns) == MAX_COLUMNS and columns[:len(LEADING)] == list(LEADING)
        assert columns[-1] == EXTRA
        got = every_field(columns, rows)
        if fmt == "csv":  # the JSON column keeps numbers as numbers; a CSV cell is text
            got = {k: str(v) for k, v in got.items()}
        assert got == expected


def test_a_field_named_like_the_extra_column_is_kept(tmp_path, capsys):
    """The reserved name: a foreign record's own ``extra_fields`` key goes into the JSON
    object, so the column always means one thing."""
    log = mf.write_json_log(tmp_path / "d.mcap", [("/t", {"a": 1, EXTRA: "mine"}, mf.T0)])
    assert cli.main(["export", str(log), "--out", str(tmp_path / "pq"), "--format",
                     "parquet"]) == 0
    assert capsys.readouterr().err == ""  # not the cap: no warning
    table = pq.read_table(tmp_path / "pq" / "t.parquet")
    assert table.column_names == [*LEADING, "a", EXTRA]
    assert json.loads(table.column(EXTRA)[0].as_py()) == {EXTRA: "mine"}


def export_cpu_seconds(log: Path, out: Path) -> float:
    """Process CPU time of one Parquet export (best of two: CPU time, not wall time, so a
    busy machine slows both sizes alike)."""
    best = float("inf")
    for attempt in range(2):
        start = time.process_time()
        export_tables([(log, None, None)], out / str(attempt), None, "parquet")
        best = min(best, time.process_time() - start)
    return best


@pytest.mark.timeout(300)
def test_export_cost_is_linear_in_the_columns(tmp_path, monkeypatch):
    """Without the cap, 8 times the columns costs about 8 times the CPU, not 64 times (the
    quadratic step was a search by name for every column of every batch). The bound, 24,
    leaves three times the linear ratio for noise; today's code gives about 50."""
    monkeypatch.setattr(columns, "MAX_COLUMNS", 10**9)
    small = wide_log(tmp_path / "small.mcap", 50, 20)  # 1,000 columns
    large = wide_log(tmp_path / "large.mcap", 50, 160)  # 8,000 columns
    export_tables([(small, None, None)], tmp_path / "warm", None, "parquet")  # imports
    ratio = export_cpu_seconds(large, tmp_path / "l") / export_cpu_seconds(small, tmp_path / "s")
    assert pq.read_schema(tmp_path / "l" / "0" / "hostile.parquet").names[-1] == "k49_159"
    assert ratio < 24, ratio
