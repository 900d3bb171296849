"""garbi-transfer: the sim-to-real transfer test as a CI gate, on real processes.

The end-to-end runs use small target sets to bound time (a full default run, 200 targets
and four presets, took 75 s during development). Only 127.0.0.1 and free ports are used,
and every run is checked for emulator or agent processes left behind.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from proc_scan import leftovers, marked_env

from garbi_hil.core import policy as mlp
from garbi_hil.core.params import GarbiParams
from garbi_hil.io.policy_file import Policy, load_policy, save_policy, shipped_policy_path
from garbi_hil.transfer import stats, targets
from garbi_hil.transfer.fast import run_fast
from garbi_hil.transfer.stats import EpisodeResult

REPO = Path(__file__).resolve().parents[2]


def transfer(*args: str, timeout: float = 120.0) -> tuple[subprocess.CompletedProcess, float,
                                                          list]:
    env, token = marked_env()
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "garbi_hil.transfer.cli", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)
    return done, time.monotonic() - started, leftovers(token, grace_s=0.0)


def bad_policy(path: Path) -> Path:
    """Deliberately bad: docs/task.md's hand-written rule with the surge reversed (backward while
    far, forward when close), so it drives away from the target. It reaches 7 % of 200
    seeded targets in the fast simulator, mostly those that start inside the goal window."""
    k, g = 20.0, 10.0
    w1, b1 = np.zeros((3, 4)), np.zeros(3)
    w1[0, 0], b1[0] = k, -0.3 * k       # h0 > 0: far
    w1[1, 1] = k                         # h1 > 0: target to starboard
    w2 = np.zeros((4, 3))
    w2[:, 0] = [-g, -g, g, g]            # far -> backward (the rule goes forward)
    w2[:, 1] = [g, -g, g, -g]            # turn toward the target, as the rule does
    shape = mlp.PolicyShape()
    theta = mlp.pack({"w1": w1, "b1": b1, "w2": w2, "b2": np.zeros(4)}, shape)
    return save_policy(path, Policy(theta=theta, shape=shape),
                       extra={"origin": "deliberately bad policy (tests)"})


# ------------------------------------------------------------------ end to end
@pytest.mark.timeout(150)
def test_shipped_policy_passes_the_gate(tmp_path):
    out = tmp_path / "transfer"
    done, wall, left = transfer(str(shipped_policy_path()), "--targets", "20", "--seed", "3",
                                "--out", str(out))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert not left, f"processes left behind: {left}"
    assert "gate passed" in done.stdout
    assert "[hil]" in done.stdout or "(b) HIL: complete" in done.stdout  # progress lines
    result = json.loads((out / "transfer.json").read_text())
    names = [s["name"] for s in result["settings"]]
    assert names == ["sim", "hil", "heavy", "weak-thrusters", "camera-noise", "latency-100ms"]
    # Lockstep dives and the fast simulator are deterministic for a seed: these are the
    # outcomes of seed 3 (successes, mean return, mean steps, agreement with the emulator's
    # ground truth), measured twice, bit for bit the same. The disagreements end at the edge
    # of the goal window, judged on a frame up to one camera period old (older with the
    # 100 ms latency).
    expected = {"sim": (20, -25.1, 17.55, None), "hil": (20, -23.25, 15.7, 0.95),
                "heavy": (20, -27.45, 18.95, 0.95), "weak-thrusters": (20, -26.65, 18.15, 0.95),
                "camera-noise": (20, -23.0, 15.45, 0.95),
                "latency-100ms": (20, -33.6, 23.2, 0.9)}
    for s in result["settings"]:
        assert s["status"] == "complete", s
        st = s["summary"]
        assert st["episodes"] == 20
        got = (st["successes"], st["mean_return"], st["mean_steps"], st.get("truth_agreement"))
        assert got == pytest.approx(expected[s["name"]]), s["name"]
        if s["name"] != "sim":
            gap = s["gap"]
            assert gap["paired_targets"] == 20
            assert gap["mean_return_gap"] == pytest.approx(
                expected[s["name"]][1] - expected["sim"][1])
            assert s["episodes_run"] == 28  # 20 seeded + 8 Fig. 9 targets
    assert result["gate"]["passed"] and result["gate"]["targets_judged"] == 20
    hil = result["settings"][1]["summary"]
    assert hil["success_rate"] >= 0.9 * result["settings"][0]["summary"]["success_rate"]
    with open(out / "transfer.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["setting"] for r in rows] == names
    assert float(rows[1]["mean_return"]) == pytest.approx(-23.25)
    with open(out / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) == 6 * 28
    assert "| (b) HIL |" in (out / "transfer.md").read_text()
    for name in ("hil", "heavy", "weak-thrusters", "camera-noise", "latency-100ms"):
        png = out / f"fig9_sim_vs_{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / f"hil-{name}" / "dive.mcap").is_file()
    assert wall < 140


@pytest.mark.timeout(90)
def test_bad_policy_fails_the_gate_within_the_time_limit(tmp_path):
    bad = bad_policy(tmp_path / "bad.npz")
    out = tmp_path / "bad"
    done, wall, left = transfer(str(bad), "--targets", "5", "--presets", "--no-fig9",
                                "--time-limit", "25", "--out", str(out))
    assert done.returncode == 1, done.stdout[-3000:] + done.stderr[-2000:]
    assert not left, f"processes left behind: {left}"
    assert "gate FAILED" in done.stdout
    result = json.loads((out / "transfer.json").read_text())
    assert [s["name"] for s in result["settings"]] == ["sim", "hil"]
    assert result["settings"][0]["summary"]["success_rate"] <= 0.2
    assert not result["gate"]["passed"]
    assert result["settings"][1]["status"] in ("complete", "time limit")
    assert wall < 25 + 20  # the time limit bounds the HIL run, plus start-up and reading


@pytest.mark.timeout(30)
def test_usage_errors_exit_2(tmp_path):
    for args in (["--presets", "no-such-preset"], ["--targets", "0"],
                 [str(tmp_path / "missing.npz")], ["--min-success", "2"]):
        done = subprocess.run([sys.executable, "-m", "garbi_hil.transfer.cli", *args,
                               "--out", str(tmp_path / "o")], cwd=REPO, capture_output=True,
                              text=True, timeout=25)
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


# ------------------------------------------------------------------ the agent's --resets
@pytest.mark.timeout(30)
def test_agent_resets_option_is_checked_before_connecting(tmp_path):
    cases = {"missing.json": None, "not-json.json": "[{", "empty.json": "[]",
             "not-objects.json": "[1, 2]"}
    for name, text in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        done = subprocess.run([sys.executable, "-m", "garbi_hil.agent.cli", "--resets",
                               str(path), "--log", str(tmp_path / "x.mcap")], cwd=REPO,
                              capture_output=True, text=True, timeout=25)
        assert done.returncode == 2, (name, done.stderr)
        assert "--resets" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    plan = tmp_path / "plan.json"
    plan.write_text('[{"seed": 3}]')
    done = subprocess.run([sys.executable, "-m", "garbi_hil.agent.cli", "--resets", str(plan),
                           "--no-reset"], cwd=REPO, capture_output=True, text=True, timeout=25)
    assert done.returncode == 2 and "--no-reset" in done.stderr


# ------------------------------------------------------------------ library pieces
@pytest.mark.timeout(60)
def test_seeded_targets_are_where_the_emulator_puts_its_seeded_resets():
    from _emulator_harness import EmulatorProcess, zenoh_get_json

    params = GarbiParams()
    plan = targets.seeded_targets(30, 7, params)
    half_fov = math.degrees(params.camera.half_hfov_rad)
    for t in plan:
        assert abs(t.bearing_deg) <= half_fov + 1e-9
        assert (params.task.reset_distance_min_m - 1e-9 <= t.distance_m
                <= params.task.reset_distance_max_m + 1e-9)
    emulator = EmulatorProcess("--lockstep")
    try:
        with _zenoh(emulator.zenoh_endpoint) as session:
            for t in plan[:4]:
                ok, state = zenoh_get_json(session, "garbi/garbi/sim/reset", {"seed": 7 + t.index})
                assert ok, state
                assert (state["target"]["x_m"], state["target"]["y_m"]) == pytest.approx(
                    t.xy, abs=1e-9)
    finally:
        emulator.stop()
    fig9 = targets.plan(3, 1, params)
    assert [t.kind for t in fig9] == ["fig9"] * 8 + ["seeded"] * 3
    assert [t.index for t in fig9] == list(range(11))


def _zenoh(endpoint: str):
    from _emulator_harness import zenoh_session

    return zenoh_session(endpoint)


def test_fast_setting_is_reproducible_and_good_for_the_shipped_policy():
    policy = load_policy(shipped_policy_path())
    params = GarbiParams().replace(actions=policy.actions)
    plan = targets.seeded_targets(40, 5, params)
    a = run_fast(policy, plan, 5)
    b = run_fast(policy, plan, 5)
    assert [(e.ret, e.steps, e.success) for e in a] == [(e.ret, e.steps, e.success) for e in b]
    assert stats.summarise(a)["success_rate"] >= 0.95


def _episodes(flags: list[bool], ret: float = -20.0) -> list[EpisodeResult]:
    return [EpisodeResult(i, ret if ok else -500.0, 20 if ok else 500, ok)
            for i, ok in enumerate(flags)]


def test_paired_interval_and_gate():
    # every target succeeds in both: a zero gap, but an interval of honest width
    lo, hi = stats.paired_proportion_interval(20, 0, 0, 0)
    assert lo < 0.0 < hi and hi == pytest.approx(-lo) and 0.1 < hi < 0.2
    lo, hi = stats.paired_proportion_interval(180, 2, 10, 8)
    assert lo < (2 - 10) / 200 < hi < 0.0
    sim = _episodes([True] * 20)
    hil = _episodes([True] * 17 + [False] * 3)
    gap = stats.paired_gap(hil, sim)
    assert gap["success_rate_gap"] == pytest.approx(-0.15)
    assert gap["hil_success_rate"] == pytest.approx(0.85)
    assert not stats.gate(gap, 0.9, 0.5, 20, 20)["passed"]    # 85 % < 90 % of 100 %
    assert stats.gate(gap, 0.8, 0.5, 20, 20)["passed"]
    assert not stats.gate(gap, 0.8, 0.9, 20, 20)["passed"]    # below the absolute floor
    # both settings fail every target: perfect "transfer", still no pass
    none = _episodes([False] * 10)
    assert not stats.gate(stats.paired_gap(none, none), 0.9, 0.5, 10, 10)["passed"]
    # nothing ran over the link
    assert not stats.gate(stats.paired_gap([], sim), 0.9, 0.5, 20, 20)["passed"]
    # a cut-short run: 5 of 20 targets judged does not pass unless 5 are enough
    gap = stats.paired_gap(_episodes([True] * 5), sim)
    assert gap["paired_targets"] == 5
    verdict = stats.gate(gap, 0.9, 0.5, 20, 20)
    assert not verdict["passed"] and "only 5 of 20 targets" in verdict["reasons"][0]
    assert stats.gate(gap, 0.9, 0.5, 20, 5)["passed"]
    summary = stats.summarise(hil)
    assert summary["mean_steps_to_success"] == 20 and summary["successes"] == 17
