"""garbi-log plot and export on a real dive log."""

from __future__ import annotations

import csv

import matplotlib.image
import pytest
import review_harness

from garbi_hil.contract import log_topics as topics
from garbi_hil.review import cli
from garbi_hil.review.export import csv_name
from garbi_hil.review.plots import pick, trajectories
from garbi_hil.review.reader import read_dive_log, read_log


@pytest.mark.timeout(120)
def test_plot_writes_readable_pngs(learn, tmp_path, capsys):
    out = tmp_path / "plots"
    assert cli.main(["plot", str(learn.log), "--out", str(out)]) == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if line]
    names = {p.rsplit("/", 1)[-1] for p in printed}
    assert {"trajectories_01.png", "trajectories_overview.png", "returns.png",
            "latency.png"} <= names
    for path in printed:
        image = matplotlib.image.imread(path)
        assert image.shape[0] > 300 and image.shape[1] > 500, path
        assert image.std() > 0.05, f"{path} looks blank"


@pytest.mark.timeout(120)
def test_trajectories_follow_the_ground_truth(learn):
    log = read_log(learn.log, [topics.EPISODE, topics.SIM_STATE, topics.SIM_RESET,
                               topics.VEHICLE_POSE])
    eps = trajectories(log)
    assert len(eps) == review_harness.LEARN_EPISODES
    resets = log.data(topics.SIM_RESET)
    for ep, reset in zip(eps, resets, strict=True):
        # each path starts where the reset put the robot and heads for that reset's target
        assert ep["target"] == (reset["target"]["x_m"], reset["target"]["y_m"])
        assert ep["xy"][0] == pytest.approx((reset["robot"]["x_m"], reset["robot"]["y_m"]))
        assert abs(len(ep["xy"]) - ep["steps"]) <= 2  # one state per step
        start = ep["xy"][0]
        end = ep["xy"][-1]
        target = ep["target"]
        assert (sum((end - target) ** 2) < sum((start - target) ** 2)), "did not get closer"
    assert pick(5, 64) == [0, 1, 2, 3, 4]
    assert pick(1000, 10) == [0, 111, 222, 333, 444, 555, 666, 777, 888, 999]
    assert pick(7, 3) == [0, 3, 6] and pick(7, 1) == [6]


@pytest.mark.timeout(120)
def test_export_one_csv_per_topic(learn, tmp_path, capsys):
    out = tmp_path / "csv"
    assert cli.main(["export", str(learn.log), "--out", str(out)]) == 0
    capsys.readouterr()
    full = read_dive_log(learn.log)
    files = {p.name for p in out.iterdir()}
    assert files == {csv_name(t) for t in full.topics}
    for topic in full.topics:
        with open(out / csv_name(topic), newline="") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == len(full.data(topic)), topic
        assert [int(r["log_time_ns"]) for r in rows] == [m.log_time_ns for m in full.on(topic)]
    with open(out / "camera.image.csv", newline="") as f:
        images = list(csv.DictReader(f))
    assert "data" not in images[0] and int(images[0]["data_bytes"]) > 1000
    assert images[0]["format"] == "jpeg" and int(images[0]["timestamp_ns"]) > 0
    with open(out / "sim.state.csv", newline="") as f:
        state = next(csv.DictReader(f))
    assert "robot.x_m" in state and "target.y_m" in state
    with open(out / "agent.weights.csv", newline="") as f:
        weights = next(csv.DictReader(f))
    assert float(weights["theta.30"]) == full.data(topics.WEIGHTS)[0]["theta"][30]
    with open(out / "vehicle.pose.csv", newline="") as f:
        pose = next(csv.DictReader(f))
    assert "pose.position.x" in pose and "pose.orientation.w" in pose

    only = tmp_path / "only"
    assert cli.main(["export", str(learn.log), "--out", str(only),
                     "--topics", "/agent/*", topics.SIM_STATE]) == 0
    assert {p.name for p in only.iterdir()} == {
        csv_name(t) for t in full.topics if t.startswith("/agent/") or t == topics.SIM_STATE}


@pytest.mark.timeout(120)
def test_plot_data_of_a_long_dive_is_reduced_as_it_is_read(tmp_path):
    """The per-step topics of a long learning dive (ground truth, latency) are reduced to
    the numbers the plots draw while they are read, never held decoded; the trajectories
    built from them still follow each episode's own states."""
    import tracemalloc

    from garbi_hil.agent.dive_log import DiveLogWriter
    from garbi_hil.review.plots import PlotData

    episodes, steps = 400, 20
    path = tmp_path / "long.mcap"
    log = DiveLogWriter(path)
    t = 1_000_000_000_000
    for ep in range(episodes):
        start = t + ep * steps * 1_000_000
        log.write_json(topics.EPISODE, {"event": "start", "episode": ep, "step": ep * steps,
                                        "reset": True}, start)
        log.write_json(topics.SIM_RESET, {"reset_count": ep + 1,
                                          "robot": {"x_m": 0.0, "y_m": float(ep)},
                                          "target": {"x_m": 5.0, "y_m": float(ep)}}, start)
        for i in range(steps):
            now = start + i * 1_000_000
            log.write_json(topics.SIM_STATE, {
                "reset_count": ep + 1, "sim_time_s": i * 0.1, "episode_step": i,
                "robot": {"x_m": 0.25 * i, "y_m": float(ep), "heading_rad": 0.0,
                          "surge_mps": 0.3, "yaw_rate_rps": 0.0},
                "target": {"x_m": 5.0, "y_m": float(ep)},
                "thrusters": {"port_n": 1.5, "stbd_n": 1.5}, "armed": True}, now)
            log.write_json(topics.LATENCY, {
                "seq": i, "capture_to_command_ms": 2.0 + i % 5,
                "arrival_to_command_ms": 1.0 + i % 5, "marker_to_command_ms": 0.4,
                "lockstep": True, "sent_ns": now}, now)
        log.write_json(topics.EPISODE, {"event": "end", "episode": ep, "return": -20.0,
                                        "success": True, "steps": steps, "reason": "success"},
                       start + steps * 1_000_000)
    log.finish()

    tracemalloc.start()
    try:
        data = PlotData.read(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(data.states) == episodes * steps
    assert len(data.latency["arrival_to_command_ms"]) == episodes * steps
    assert max(data.latency["capture_to_command_ms"]) == 6.0
    # 16,000 step records held decoded take about 25 MB (read_log); reduced, 3 to 4
    assert peak < 8e6, f"reading peaked at {peak / 1e6:.1f} MB for {2 * episodes * steps} records"
    eps = trajectories(data)
    assert len(eps) == episodes
    for ep, e in enumerate(eps[:: episodes // 8]):
        ep *= episodes // 8
        assert e["target"] == (5.0, float(ep))
        assert e["xy"].shape == (steps, 2)
        assert e["xy"][-1] == pytest.approx((0.25 * (steps - 1), float(ep)))


@pytest.mark.timeout(60)
def test_plot_takes_a_foreign_reset_count_as_missing(tmp_path, capsys):
    """A ground-truth record whose reset_count is not an integer (another tool's file, a
    damaged one) used to stop `plot` with an internal error; it counts as missing."""
    from garbi_hil.agent.dive_log import DiveLogWriter

    path = tmp_path / "foreign.mcap"
    log = DiveLogWriter(path)
    t = 1_000_000_000_000
    log.write_json(topics.EPISODE, {"event": "start", "episode": 0, "step": 0, "reset": True}, t)
    log.write_json(topics.SIM_RESET, {"reset_count": 1}, t)
    for i, count in enumerate(([1], {"n": 1}, "1", 1)):
        log.write_json(topics.SIM_STATE, {"reset_count": count,
                                          "robot": {"x_m": float(i), "y_m": 0.0}}, t + i + 1)
    log.write_json(topics.EPISODE, {"event": "end", "episode": 0, "return": -4.0,
                                    "success": False, "steps": 4}, t + 9)
    log.finish()
    assert cli.main(["plot", str(path), "--out", str(tmp_path / "out")]) == 0
    eps = trajectories(read_log(path, [topics.EPISODE, topics.SIM_STATE, topics.SIM_RESET]))
    assert eps[0]["xy"].tolist() == [[3.0, 0.0]]  # the one state of reset 1
