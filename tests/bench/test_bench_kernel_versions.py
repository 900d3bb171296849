"""bench/kernel_versions.py refuses what it cannot run with one line and a non-zero exit,
before compiling anything. (A real comparison compiles two kernels, minutes on a small
machine; it is run by hand, see the bench's docstring.)"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = ["-m", "bench.kernel_versions"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("args, message", [
    (["--rounds", "0"], "--runs, --episodes and --rounds must be at least 1"),
    (["--baseline", "no-such-revision-18"], "no kernel at 'no-such-revision-18'"),
])
def test_the_kernel_versions_bench_refuses_what_it_cannot_run(args, message):
    done = subprocess.run([sys.executable, *BENCH, *args], cwd=REPO, capture_output=True,
                          text=True, timeout=100)
    assert done.returncode != 0
    assert message in done.stderr
    assert not done.stdout
