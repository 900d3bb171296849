"""bench/cold_floor.py, briefly: it times the floor's work hot and after each kind of
pause, writes a result file with its configuration, and refuses bad arguments. Whether
cold work is slower is the bench's finding on a machine (docs/performance.md), not a
property this test can hold any machine to."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = ["-m", "bench.cold_floor"]


@pytest.mark.timeout(120)
def test_the_cold_floor_bench_times_each_way_and_records_it(tmp_path):
    out = tmp_path / "cold.json"
    done = subprocess.run([sys.executable, *BENCH, "--frames", "8", "--rounds", "1",
                           "--pause-ms", "1", "--json", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=100)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.strip().splitlines()
    assert [line.split("  ")[0].strip() for line in lines] == \
        ["hot", "after a sleep", "after a spin"]
    record = json.loads(out.read_text())
    assert record["bench"] == "cold_floor" and record["results"]["pause_ms"] == 1.0
    ways = record["results"]["ways"]
    for way in ("hot", "after a sleep", "after a spin"):
        stages = [ways[way][k] for k in ("render", "encode", "decode", "detect")]
        assert all(s > 0 for s in stages)
        assert ways[way]["total"] == pytest.approx(sum(stages))
    assert all(ways[w]["mavlink_parse"] > 0 for w in ways)
    assert len(record["figures"]) == 4


def test_the_cold_floor_bench_refuses_bad_arguments():
    done = subprocess.run([sys.executable, *BENCH, "--rounds", "0"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--rounds" in done.stderr
