"""garbi-log export --format parquet: the CSV export's tables, typed; and a folder of dives
in one table per topic with dive and vehicle columns."""

from __future__ import annotations

import csv
import math
import shutil
import subprocess
import sys
from pathlib import Path

import mcap_files as mf
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from garbi_hil.review import cli, parquet
from garbi_hil.review.export import table_name
from garbi_hil.review.reader import read_dive_log

ROOT = Path(__file__).resolve().parents[2]


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def same_cell(text: str, value) -> bool:
    """A CSV cell and the Parquet value of the same field."""
    if value is None:
        return text == ""
    if isinstance(value, bool):
        return text == str(value)
    if isinstance(value, int):
        return int(text) == value
    if isinstance(value, float):
        return float(text) == value  # repr round-trips a double exactly
    return text == value


def assert_same_tables(csv_dir: Path, parquet_dir: Path) -> int:
    """Every CSV has its Parquet twin with the same columns and the same rows; returns the
    number of cells compared."""
    names = sorted(p.name[:-4] for p in csv_dir.glob("*.csv"))
    assert names == sorted(p.name[:-8] for p in parquet_dir.glob("*.parquet"))
    cells = 0
    for name in names:
        header, rows = read_csv(csv_dir / f"{name}.csv")
        table = pq.read_table(parquet_dir / f"{name}.parquet")
        assert table.column_names == header, name
        assert table.num_rows == len(rows), name
        columns = [table.column(c).to_pylist() for c in header]
        for i, row in enumerate(rows):
            for j, text in enumerate(row):
                assert same_cell(text, columns[j][i]), (name, i, header[j], text,
                                                        columns[j][i])
                cells += 1
    return cells


@pytest.mark.timeout(120)
def test_parquet_holds_the_csv_tables_typed(learn, tmp_path, capsys):
    assert cli.main(["export", str(learn.log), "--out", str(tmp_path / "csv")]) == 0
    assert cli.main(["export", str(learn.log), "--out", str(tmp_path / "pq"), "--format",
                     "parquet"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert any(line.endswith(".parquet  12 rows, 14 columns") and "agent.episode" in line
               for line in printed)
    assert assert_same_tables(tmp_path / "csv", tmp_path / "pq") > 10_000
    full = read_dive_log(learn.log)
    assert {p.name for p in (tmp_path / "pq").iterdir()} == {
        table_name(t, ".parquet") for t in full.topics}
    schema = pq.read_schema(tmp_path / "pq" / "agent.episode.parquet")
    assert schema.field("log_time_ns").type == pa.int64()
    assert schema.field("t_s").type == pa.float64()
    assert schema.field("success").type == pa.bool_()
    assert schema.field("return").type == pa.float64()
    assert schema.field("reason").type == pa.string()
    state = pq.read_table(tmp_path / "pq" / "sim.state.parquet")
    assert state.schema.field("robot.x_m").type == pa.float64()
    assert state.column("step").to_pylist() == [s["step"] for s in full.data("/sim/state")]
    image = pq.read_schema(tmp_path / "pq" / "camera.image.parquet")
    assert image.field("data_bytes").type == pa.int64() and "data" not in image.names
    assert "dive" not in schema.names  # one log: exactly the CSV's columns


@pytest.mark.timeout(120)
def test_a_folder_of_dives_is_one_table_per_topic(learn, tmp_path, capsys):
    season = tmp_path / "season"
    for day in ("2025-06-01", "2025-06-02"):
        (season / day).mkdir(parents=True)
        shutil.copy(learn.log, season / day / "dive-1.mcap")
    (season / "2025-06-02" / "broken.mcap").write_bytes(b"not a dive log")
    topics = ["/agent/*", "/sim/state"]
    for fmt in ("csv", "parquet"):
        assert cli.main(["export", str(season), "--out", str(tmp_path / fmt), "--format", fmt,
                         "--topics", *topics]) == 0
        captured = capsys.readouterr()
        assert captured.out.startswith(f"2 of 3 dive logs under {season}:")
        assert "skipped" in captured.err and "broken.mcap" in captured.err
    assert assert_same_tables(tmp_path / "csv", tmp_path / "parquet") > 1000
    one = pq.read_table(tmp_path / "parquet" / "agent.episode.parquet")
    assert one.column_names[4:6] == ["dive", "vehicle"]
    dives = one.column("dive").to_pylist()
    assert sorted(set(dives)) == ["2025-06-01/dive-1", "2025-06-02/dive-1"]
    assert set(one.column("vehicle").to_pylist()) == {"garbi"}
    single = read_dive_log(learn.log).data("/agent/episode")
    assert one.num_rows == 2 * len(single)
    # each dive's own clock: t_s starts again at the second dive
    t_s = one.column("t_s").to_pylist()
    assert t_s[len(single)] < t_s[len(single) - 1]
    # a season's question in one call: successes per dive
    per_dive = one.filter(pa.compute.equal(one.column("event"), "end")).group_by(
        "dive").aggregate([("success", "sum")]).to_pylist()
    ended = sum(1 for e in single if e["event"] == "end" and e["success"])
    assert sorted(r["success_sum"] for r in per_dive) == [ended, ended]


def test_types_merge_across_spilled_batches(tmp_path, monkeypatch):
    """A field that is an integer at first and a number later, a column that appears late,
    text among numbers, NaN (null), a uint64: each column gets one type for the file."""
    monkeypatch.setattr(parquet, "SPILL_ROWS", 3)
    monkeypatch.setattr(parquet, "ROW_GROUP_ROWS", 5)
    rows = []
    for i in range(10):
        rec = {"n": i if i < 5 else i + 0.5, "flag": i % 2 == 0, "mixed": 1 if i < 7 else "x",
               "big": 2**64 - 1 - i, "nan": math.nan if i % 2 else 1.5}
        if i >= 8:
            rec["late"] = i
        rows.append(("/t/x", rec, mf.T0 + i))
    log = mf.write_json_log(tmp_path / "d.mcap", rows)
    for fmt in ("csv", "parquet"):
        assert cli.main(["export", str(log), "--out", str(tmp_path / fmt), "--format",
                         fmt]) == 0
    assert_same_tables(tmp_path / "csv", tmp_path / "parquet")
    table = pq.read_table(tmp_path / "parquet" / "t.x.parquet")
    types = {f.name: f.type for f in table.schema}
    assert types["n"] == pa.float64() and types["flag"] == pa.bool_()
    assert types["mixed"] == pa.string() and types["big"] == pa.uint64()
    assert types["late"] == pa.int64() and types["nan"] == pa.float64()
    assert table.column("nan").to_pylist()[:2] == [1.5, None]
    assert table.column("n").to_pylist()[:2] == [0.0, 1.0]
    assert table.column("mixed").to_pylist()[0] == "1"
    assert table.column("late").to_pylist() == [None] * 8 + [8, 9]
    assert table.column("big").to_pylist()[0] == 2**64 - 1
    meta = pq.ParquetFile(tmp_path / "parquet" / "t.x.parquet").metadata
    assert meta.num_row_groups == 2  # batches of 3 rows joined: 6, then 4
    assert len(meta.row_group(0).to_dict()["columns"]) == len(types)
    assert parquet.merge_types(pa.null(), pa.bool_()) == pa.bool_()
    assert parquet.merge_types(pa.int64(), pa.uint64()) == pa.float64()
    assert parquet.column_type([None, math.inf]) == pa.float64()


def test_text_parquet_cannot_hold_is_escaped_as_in_the_csv(tmp_path):
    """A foreign log's JSON escapes can make lone surrogates, which UTF-8 cannot encode."""
    log = mf.write_json_log(tmp_path / "d.mcap", [
        ("/t/x", b'{"k\\ud800": "v\\udc00", "n": 1}', mf.T0),
        ("/t/x", b'{"k\\ud800": "fine", "n": 2}', mf.T0 + 1)])
    for fmt in ("csv", "parquet"):
        assert cli.main(["export", str(log), "--out", str(tmp_path / fmt), "--format",
                         fmt]) == 0
    assert_same_tables(tmp_path / "csv", tmp_path / "parquet")
    table = pq.read_table(tmp_path / "parquet" / "t.x.parquet")
    assert table.column("k\\ud800").to_pylist() == ["v\\udc00", "fine"]


def test_folder_export_errors_are_one_line(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "dives").mkdir()
    log = mf.write_json_log(tmp_path / "dives" / "a.mcap", [("/t/x", {"a": 1}, mf.T0)])
    cases = [(["export", str(empty), "--out", str(tmp_path / "o")], "no .mcap dive logs"),
             (["export", str(log.parent), "--out", str(tmp_path / "o"), "--format", "tlog"],
              "one log, not a folder"),
             (["export", str(log.parent), "--out", str(tmp_path / "o"), "--topics", "/none"],
              "no messages"),
             (["export", str(log), "--out", str(log), "--format", "parquet"], "--out")]
    for argv, expected in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and expected in err, (argv, err)
    with pytest.raises(SystemExit) as bad:
        cli.main(["export", str(log), "--out", str(tmp_path / "o"), "--format", "xlsx"])
    assert bad.value.code == 2
    assert "invalid choice: 'xlsx'" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_a_full_disk_is_one_line_and_leaves_no_file(tmp_path):
    """The export hits a file-size limit (as a disk filling up): exit 1, one line, and no
    Parquet file or temporary left behind."""
    rows = [("/t/x", {"i": i, "text": f"row {i} " * 20}, mf.T0 + i) for i in range(3000)]
    log = mf.write_json_log(tmp_path / "d.mcap", rows)
    out = tmp_path / "out"
    script = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
              "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
              "from garbi_hil.review.cli import main; sys.exit(main(sys.argv[1:]))")
    done = subprocess.run([sys.executable, "-c", script, "export", str(log), "--out", str(out),
                           "--format", "parquet"], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert done.returncode == 1, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
    assert "File too large" in done.stderr, done.stderr
    assert list(out.iterdir()) == []
