"""garbi-log on bad input: one line on stderr, a non-zero exit, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from garbi_hil.review import cli

ROOT = Path(__file__).resolve().parents[2]



def one_line(text: str) -> bool:
    return len(text.strip().splitlines()) == 1 and "Traceback" not in text


@pytest.mark.timeout(60)
def test_bad_logs_exit_2_with_one_line(tmp_path, capsys):
    not_mcap = tmp_path / "policy.npz"
    not_mcap.write_bytes(b"PK\x03\x04 not an mcap file at all")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cases = {"no such file": tmp_path / "missing.mcap", "not an MCAP": not_mcap,
             "empty file": empty, "is a directory": tmp_path}
    for expected, log in cases.items():
        # summary and export take a folder: see below
        one = [["summary", str(log)], ["export", str(log), "--out", str(tmp_path / "e")]]
        for command in (*(one if log != tmp_path else []),
                        ["plot", str(log), "--out", str(tmp_path / "p")],
                        ["extract-policy", str(log), "--out", str(tmp_path / "x.npz")],
                        ["recover", str(log), "--out", str(tmp_path / "r.mcap")]):
            assert cli.main(command) == 2, (expected, command)
            err = capsys.readouterr().err
            assert one_line(err) and expected in err, (command, err)
            assert err.startswith("garbi-log: error: ")
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "r.mcap").exists()
    # summary takes a folder (a season, a fleet): the unreadable logs are rows, not a stop
    assert cli.main(["summary", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "empty.mcap" in out and "unreadable" in out and "0/1 logs" in out
    # export too, but with nothing readable there is nothing to export
    assert cli.main(["export", str(tmp_path), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert one_line(err) and "none of the 1 .mcap files" in err and "empty.mcap" in err


@pytest.mark.timeout(120)
def test_unwritable_out_exits_2_with_one_line(learn, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    for command in (["plot", str(learn.log), "--out", str(blocker / "plots")],
                    ["export", str(learn.log), "--out", str(blocker)],
                    ["extract-policy", str(learn.log), "--out", str(blocker / "p.npz")],
                    ["extract-policy", str(learn.log), "--out", str(tmp_path)],
                    ["recover", str(learn.log), "--out", str(blocker / "r.mcap")]):
        assert cli.main(command) == 2, command
        err = capsys.readouterr().err
        assert one_line(err) and "--out" in err, (command, err)


@pytest.mark.timeout(60)
def test_usage_errors_and_help_from_the_tools_wrapper(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, str(ROOT / "tools" / "garbi_log.py"), *args],
                              capture_output=True, text=True, timeout=30, cwd=tmp_path)

    done = run("--help")
    assert done.returncode == 0
    for name in ("summary", "plot", "export", "extract-policy", "recover", "Exit codes"):
        assert name in done.stdout
    assert run("recover", "--help").returncode == 0
    for args in ([], ["summary"], ["plot", "x.mcap"], ["frobnicate", "x.mcap"],
                 ["extract-policy", "x.mcap", "--out", "p.npz", "--which", "median"],
                 ["plot", "x.mcap", "--out", "d", "--trajectories", "0"]):
        done = run(*args)
        assert done.returncode == 2, (args, done.stderr)
        assert one_line(done.stderr), (args, done.stderr)
    done = run("summary", "missing.mcap")
    assert done.returncode == 2 and one_line(done.stderr) and "missing.mcap" in done.stderr
