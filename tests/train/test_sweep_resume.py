"""garbi-sweep resuming from hostile or corrupt state in OUT (issue 16, C8).

A cell file whose content is unusable (a field missing or of the wrong type, JSON nested
100,000 deep, a link to a 3 GB sparse file) is trained again with one warning line; a cell
path or output that is not a regular file (a directory, a FIFO, OUT/cells a file, sweep.json
a directory) stops the sweep at once with one line and exit code 2, and is left as it was.
Every run is a real ``garbi-sweep`` subprocess with a time limit."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from garbi_hil.io.atomic import UnreadableFile, read_regular_file

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--variant", "entropy", "--runs", "1", "--episodes", "20", "--bin-size", "10",
        "--jobs", "1", "--quiet"]
RUN = ("import resource, sys\n"
       "from garbi_hil.train.sweep import main\n"
       "code = main(sys.argv[1:])\n"
       "print('peak-rss-kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,"
       " file=sys.stderr)\n"
       "sys.exit(code)\n")


def sweep(out: Path, timeout: float = 240, extra=()) -> tuple[int, str, str, int]:
    """(exit code, stdout, stderr without the peak line, peak RSS in kB) of one sweep."""
    proc = subprocess.run([sys.executable, "-c", RUN, *ARGS, *extra, "--out", str(out)],
                          cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    lines = proc.stderr.splitlines()
    peak = [int(x.split()[1]) for x in lines if x.startswith("peak-rss-kb ")]
    err = "\n".join(x for x in lines if not x.startswith("peak-rss-kb "))
    return proc.returncode, proc.stdout, err, peak[0] if peak else 0


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished one-cell sweep (the first run may compile the kernels)."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    code, stdout, err, _ = sweep(out, timeout=600)
    assert code == 0, err
    assert "1 cells (0 reused)" in stdout
    return out


def copy_of(finished: Path, tmp_path: Path) -> tuple[Path, Path, dict]:
    out = tmp_path / "out"
    shutil.copytree(finished, out, symlinks=True)
    (cell,) = (out / "cells").glob("*.json")
    return out, cell, json.loads(cell.read_text())


def nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def assert_trained_again(out: Path, cell: Path, good: dict, expected: str) -> None:
    code, stdout, err, _ = sweep(out)
    assert code == 0, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    warnings = [x for x in lines if "warning:" in x]
    assert len(warnings) == 1 and expected in warnings[0] and str(cell) in warnings[0], err
    assert "1 cells (0 reused, 1 unusable and trained again)" in stdout
    again = json.loads(cell.read_text())  # a regular file again, the same numbers
    assert not cell.is_symlink()
    for name in ("key", "cell", "summary", "curve", "final_per_run"):
        assert again[name] == good[name], name
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["cells_recomputed"] == 1 and meta["cells_reused"] == 0


@pytest.mark.timeout(900)
@pytest.mark.parametrize("case, expected", [
    ("no summary", "no summary object"),
    ("summary a string", "no summary object"),
    ("final_mean_return a string", "summary.final_mean_return is not a finite number"),
    ("curve of strings", "curve is not a list"),
    ("nested 100,000 deep", "JSON nested too deep"),
    ("truncated", "not JSON"),
])
def test_an_unusable_cell_is_trained_again(finished, tmp_path, case, expected):
    out, cell, good = copy_of(finished, tmp_path)
    bad = dict(good)
    if case == "no summary":
        del bad["summary"]
    elif case == "summary a string":
        bad["summary"] = "fine"
    elif case == "final_mean_return a string":
        bad["summary"] = dict(good["summary"], final_mean_return="-40")
    elif case == "curve of strings":
        bad["curve"] = [str(v) for v in good["curve"]]
    if case == "nested 100,000 deep":
        cell.write_text(json.dumps(good)[:-1] + ', "extra": ' + nested(100_000) + "}")
    elif case == "truncated":
        cell.write_text(json.dumps(good)[:50])
    else:
        cell.write_text(json.dumps(bad))
    assert_trained_again(out, cell, good, expected)


@pytest.mark.timeout(900)
def test_a_cell_linked_to_a_huge_sparse_file_is_not_read(finished, tmp_path):
    """The link is replaced by the new cell; the 3 GB file is neither read nor touched."""
    out, cell, good = copy_of(finished, tmp_path)
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as f:
        f.truncate(3 << 30)  # sparse: no disk used
    cell.unlink()
    cell.symlink_to(huge)
    code, _, err, peak_kb = sweep(out)
    assert code == 0, err
    # reading the 3 GB file would take more than 3 GB; the sweep's own peak, numba compiling
    # from an empty cache included, is about 1 GB (1.10 GB seen in a fresh CI clone)
    assert peak_kb < 2_000_000, peak_kb
    assert huge.stat().st_size == 3 << 30 and huge.stat().st_blocks == 0
    assert "3,221,225,472 bytes, over the limit" in err
    assert json.loads(cell.read_text())["summary"] == good["summary"]
    assert not cell.is_symlink()


def assert_refused(out: Path, expected: str, timeout: float = 120, extra=()) -> str:
    code, stdout, err, _ = sweep(out, timeout=timeout, extra=extra)
    assert code == 2, (code, err)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert expected in err, err
    assert stdout == ""
    return err


@pytest.mark.timeout(300)
def test_a_cell_that_is_not_a_file_stops_the_sweep_and_is_kept(finished, tmp_path):
    """A directory and a FIFO where the cell file goes: exit 2 at once (the FIFO is never
    opened for a blocking read), and both are still there afterwards."""
    out, cell, _ = copy_of(finished, tmp_path)
    cell.unlink()
    cell.mkdir()
    (cell / "notes.txt").write_text("mine")
    assert_refused(out, "is a directory, not a regular file")
    assert (cell / "notes.txt").read_text() == "mine"
    cell.joinpath("notes.txt").unlink()
    cell.rmdir()
    os.mkfifo(cell)
    assert_refused(out, "is a FIFO, not a regular file", timeout=60)
    assert cell.is_fifo()


@pytest.mark.timeout(300)
def test_out_cells_a_file_or_sweep_json_a_directory_is_one_line(finished, tmp_path):
    out, _, _ = copy_of(finished, tmp_path)
    shutil.rmtree(out / "cells")
    (out / "cells").write_text("not a folder")
    assert_refused(out, "cells exists and is not a directory")
    assert (out / "cells").read_text() == "not a folder"
    out, _, _ = copy_of(finished, tmp_path / "b")
    (out / "sweep.json").unlink()
    (out / "sweep.json").mkdir()
    assert_refused(out, "sweep.json exists and is a directory")
    assert (out / "sweep.json").is_dir()
    assert len(list((out / "cells").glob("*.json"))) == 1  # nothing trained, nothing lost


@pytest.mark.timeout(300)
def test_a_corrupt_optuna_study_is_one_line(tmp_path):
    """``--optuna`` resumes from OUT/optuna.db: bytes that are not SQLite are refused with
    one line (it is kept), not a SQLAlchemy traceback."""
    pytest.importorskip("optuna")
    out = tmp_path / "out"
    out.mkdir()
    junk = bytes(range(256)) * 20
    (out / "optuna.db").write_bytes(junk)
    assert_refused(out, "optuna.db: not a study this sweep can resume", extra=["--optuna", "1"])
    assert (out / "optuna.db").read_bytes() == junk


def test_the_bounded_reader_reads_only_small_regular_files(tmp_path):
    """``atomic.read_regular_file``, which reads the cells: each refusal says why, and
    none of them blocks or reads more than the limit."""
    small = tmp_path / "small"
    small.write_bytes(b"x" * 10)
    assert read_regular_file(small, 10) == b"x" * 10
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with tempfile.TemporaryDirectory(dir="/tmp") as short:  # a socket path is short
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(os.path.join(short, "s"))
        cases = [(small, 9, "too large"), (tmp_path / "none", 10, "missing"),
                 (fifo, 10, "not regular"), (tmp_path, 10, "not regular"),
                 (Path("/dev/zero"), 10, "not regular"),
                 (Path(short) / "s", 10, "not regular")]
        try:
            for path, limit, why in cases:
                with pytest.raises(UnreadableFile) as refused:
                    read_regular_file(path, limit)
                assert refused.value.why == why, (path, refused.value)
                assert str(path) in str(refused.value)
        finally:
            sock.close()
