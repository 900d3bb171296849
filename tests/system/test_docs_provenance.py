"""The docs hold only measured numbers from committed result files, and cite only files in
the repository."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_generated_tables_match_the_result_files():
    done = subprocess.run([sys.executable, "-m", "bench.tables", "--check"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_every_bench_result_file_records_what_made_it():
    files = sorted((REPO / "docs" / "results" / "bench").glob("*.json"))
    assert files
    for path in files:
        record = json.loads(path.read_text())
        for key in ("command", "argv", "code_version", "environment", "machine",
                    "measured_utc", "figures", "results"):
            assert key in record, (path.name, key)
        assert record["figures"], path.name


def test_docs_cite_nothing_outside_the_repository():
    outside = ("TASK.md", "FIELD-NOTES", "../shared", "shared/docs", "shared/seed")
    for path in [REPO / "README.md", *REPO.glob("docs/**/*.md"), *REPO.glob("policies/*.md")]:
        text = path.read_text()
        for name in outside:
            assert name not in text, (path.relative_to(REPO), name)


def test_a_result_file_is_written_whole_or_not_at_all(tmp_path):
    from garbi_hil.io.provenance import write_result

    path = tmp_path / "new" / "folder" / "bench.json"
    record = write_result(path, "zenoh_hop", ["--rounds", "3"], {"x": 1},
                          [{"figure": "f", "value": "1", "target": ""}])
    assert json.loads(path.read_text()) == record
    assert record["command"] == "python -m bench.zenoh_hop --rounds 3"
    before = path.read_bytes()
    try:  # a result that cannot be written (here: not JSON) leaves the old file as it was
        write_result(path, "zenoh_hop", [], {"x": object()}, [])
    except TypeError:
        pass
    else:
        raise AssertionError("an unwritable result was accepted")
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == ["bench.json"]  # no temporary left
