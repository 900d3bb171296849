"""bench/bare_loop.py, briefly: the bare lockstep loop really moves frames between two
processes over UDP and Zenoh on 127.0.0.1, decodes them, and ends (its children die
with it: ``garbi_hil.rig.loopback.Children``). Its
speed is the bench's business (docs/performance.md), not this test's."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("transport", ["zenoh", "udp"])
def test_the_bare_loop_runs_its_steps_over_the_real_transports(transport):
    done = subprocess.run([sys.executable, "-m", "bench.bare_loop",
                           "--steps", "30", "--transport", transport], cwd=REPO,
                          capture_output=True, text=True, timeout=100)
    assert done.returncode == 0, done.stdout + done.stderr
    line = done.stdout.strip().splitlines()[-1]
    found = re.match(rf"bare loop \({transport}\): ([0-9.]+) steps/s", line)
    assert found, line
    assert float(found.group(1)) > 0
    # the floor's work was done in both roles, every step (render + encode, decode + detect)
    assert "render + encode" in line and "decode + detect" in line
