"""A short soak in `make test`: studies/reliability/soak.py for under a minute, with one
emulator restart and two freezes of the agent (one the dive must survive, one that trips the
GCS failsafe), under garbage datagrams, a PARAM_SET flood and hostile Zenoh frames. The
10-minute run and its figures are in docs/reliability.md (``GARBI_SOAK_S=600`` runs that
long here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DURATION_S = float(os.environ.get("GARBI_SOAK_S", "40"))


@pytest.mark.timeout(int(DURATION_S) + 120)
def test_a_short_soak_under_attack_holds(tmp_path):
    out = tmp_path / "soak.json"
    # Two freezes, then an emulator restart. The first (3.5 s) outlasts FS_PILOT_TIMEOUT
    # (3 s), so the pilot-input failsafe acts in it, and not FS_GCS_TIMEOUT (5 s) counted
    # from a heartbeat up to 1 s before it: the dive must survive it. The second (6.5 s)
    # outlasts FS_GCS_TIMEOUT: the GCS failsafe disarms the vehicle, and the agent
    # (--rearm-after-failsafe) must see a failsafe, not the pilot, and re-arm.
    done = subprocess.run(
        [sys.executable, "-m", "studies.reliability.soak", "--duration", str(DURATION_S),
         "--restart-every", str(max(15.0, 0.68 * DURATION_S)),
         "--freeze", "3.5", "--freeze-at", "0.25", "--long-freeze", "6.5",
         "--long-freeze-at", "0.45", "--keep", str(tmp_path / "work"), "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=DURATION_S + 110)
    record = json.loads(out.read_text())
    r = record["results"]
    assert done.returncode == 0 and r["crashes"] == [], r["crashes"]
    assert r["restarts"] >= 1 and r["freezes"] == 2
    assert r["dive_survived"], r["stop_reason"]
    # one disarm: the GCS failsafe's, after the long freeze, put right by the agent
    assert [(d["cause"], d["freeze"], d["rearmed"]) for d in r["disarms"]] == [
        ("failsafe", 1, True)], r["disarms"]
    assert "no GCS heartbeat" in r["disarms"][0]["why"]
    assert r["log_complete"]
    # a frozen agent: the vehicle's pilot-input failsafe (1 s) neutralises the thrusters at
    # its next control tick, so thrust lasts at most that plus one period (measured: 1.10 s;
    # the margin is the observer's own delivery delay on a loaded machine)
    assert r["longest_unattended_thrust_s"] <= r["unattended_thrust_limit_s"] + 0.1
    assert r["ground_truth_lost"] == 0
    events = r["link_events"]
    assert events.get("bad_input", 0) > 0          # the hostile frames were seen and refused
    assert events.get("reconnected", 0) >= 1       # and the restarted vehicle was found again
    assert sum(r["attack"].values()) > 1000


RESTARTS = int(os.environ.get("GARBI_SOAK_RESTARTS", "5"))


@pytest.mark.timeout(60 + 30 * RESTARTS)
def test_agent_memory_stays_flat_over_emulator_restarts(tmp_path):
    """bench/soak_restarts.py with the agent as shipped: each emulator restart used to leave
    two more /dev/shm mappings (its Zenoh shared-memory pool) in the agent for good, about
    20 MiB of RSS each (issue 16). The bound is generous: a loaded machine changes timing,
    not what stays mapped."""
    out = tmp_path / "restarts.json"
    done = subprocess.run(
        [sys.executable, "-m", "bench.soak_restarts", "--restarts",
         str(RESTARTS), "--settle", "3", "--shm", "default", "--keep", str(tmp_path / "work"),
         "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=30 + 30 * RESTARTS)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    (run,) = json.loads(out.read_text())["results"]["runs"]
    samples = run["samples"]
    assert len(samples) == RESTARTS + 1 and run["reconnects"] == RESTARTS
    assert run["shm_mappings_growth"] == 0, samples
    assert run["rss_growth_kib"] < (16 + 4 * RESTARTS) * 1024, samples  # it was 20 per restart
    # the log keeps to what the dive did: a bounded number of records per step
    assert run["log_complete"] and run["steps"] > 0
    assert run["records_per_step"] < 40, run["records_by_topic"]
