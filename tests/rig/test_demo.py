"""make demo (``python -m garbi_hil.rig.demo``): exits 0 within a minute, prints the dive
summary, names its plots, and leaves no emulator or agent process behind, also when it is
interrupted or killed."""

from __future__ import annotations

import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from proc_scan import leftovers, marked_env, marked_processes

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(90)
def test_demo_exits_0_with_summary_and_plots(tmp_path):
    out = tmp_path / "demo"
    env, token = marked_env()
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "garbi_hil.rig.demo", "--out", str(out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=80)
    wall = time.monotonic() - started
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert not leftovers(token, grace_s=0.0)
    assert wall < 60, f"make demo took {wall:.1f} s"
    text = done.stdout
    assert "20/20 done" in text                       # the agent's progress lines
    assert "garbi-log summary" in text and "episodes" in text and "frames received" in text
    assert (out / "dive.mcap").stat().st_size > 100_000
    pngs = sorted((out / "plots").glob("*.png"))
    assert pngs
    for png in pngs:
        assert str(png) in text                       # every plot is named
        assert png.read_bytes()[:4] == b"\x89PNG"


def _start_long_demo(tmp_path: Path):
    env, token = marked_env()
    proc = subprocess.Popen([sys.executable, "-m", "garbi_hil.rig.demo", "--episodes", "100000",
                             "--out", str(tmp_path / "demo")], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 40
    seen = ""
    while time.monotonic() < end and "logging to" not in seen:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            line = proc.stdout.readline()
            if not line:
                break
            seen += line
    assert "logging to" in seen, seen
    children = [p for p in marked_processes(token) if p[0] != proc.pid]
    assert any("firmware_emulator" in c for _, c in children)
    assert any("garbi_hil.agent" in c for _, c in children)
    return proc, token


@pytest.mark.timeout(90)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_demo_interrupted_leaves_no_process(tmp_path, sig):
    proc, token = _start_long_demo(tmp_path)
    proc.send_signal(sig)  # to the demo only, not its process group: the worst case
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert not leftovers(token, grace_s=0.0)


@pytest.mark.timeout(90)
def test_demo_killed_leaves_no_process(tmp_path):
    proc, token = _start_long_demo(tmp_path)
    proc.kill()  # SIGKILL: no clean-up code runs; PR_SET_PDEATHSIG stops the children
    proc.communicate(timeout=10)
    assert not leftovers(token, grace_s=15.0)
