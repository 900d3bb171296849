"""garbi-log export --format tlog: the logged MAVLink messages of a real dive, rebuilt as a
telemetry log that pymavlink and mavlogdump.py read back as they were logged."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported

import mcap_files as mf  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from garbi_hil.contract import log_topics as topics
from garbi_hil.review import cli  # noqa: E402
from garbi_hil.review.reader import read_dive_log  # noqa: E402

MAVLOGDUMP = Path(sys.executable).with_name("mavlogdump.py")


def read_tlog(path):
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    out = []
    while (msg := conn.recv_match()) is not None:
        out.append(msg)
    conn.close()
    return out


def same(a, b) -> bool:
    """A logged JSON value and a decoded field: NaN was logged as null."""
    if b is None and isinstance(a, float):
        return math.isnan(a)
    if isinstance(a, float) and isinstance(b, int | float):
        return a == pytest.approx(b, rel=1e-6, abs=1e-30) or (math.isnan(a) and math.isnan(b))
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.timeout(120)
def test_a_dive_exported_as_tlog_reads_back_message_by_message(learn, tmp_path, capsys):
    out = tmp_path / "tlog"
    assert cli.main(["export", str(learn.log), "--out", str(out), "--format", "tlog"]) == 0
    line = capsys.readouterr().out.strip()
    path = out / f"{learn.log.stem}.tlog"
    assert line.startswith(f"{path}  ") and "MAVLink messages" in line
    logged = [m for m in read_dive_log(learn.log).messages
              if m.topic.startswith(("/mavlink/in/", "/mavlink/out/"))]
    assert len(logged) > 1000
    expected = Counter(m.topic.rsplit("/", 1)[1] for m in logged)
    assert {"HEARTBEAT", "MANUAL_CONTROL", "ATTITUDE", "COMMAND_LONG", "COMMAND_ACK",
            "STATUSTEXT"} <= set(expected)
    assert f"{len(logged)} MAVLink messages" in line

    got = read_tlog(path)
    assert Counter(m.get_type() for m in got) == expected  # no BAD_DATA either
    for m, msg in zip(logged, got, strict=True):
        header = m.data["_header"]
        assert msg.get_type() == m.topic.rsplit("/", 1)[1] == m.data["mavpackettype"]
        assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()) == (
            header["srcSystem"], header["srcComponent"], header["seq"])
        assert msg.get_msgId() == header["msgId"]
        assert round(msg._timestamp * 1e6) == m.log_time_ns // 1000
        fields = msg.to_dict()
        for name in msg.get_fieldnames():
            assert same(fields[name], m.data[name]), (msg.get_type(), name, fields[name],
                                                      m.data[name])
    # the vehicle's MANUAL_CONTROL commands are the agent's, in order
    sent = [msg.x for msg in got if msg.get_type() == "MANUAL_CONTROL"]
    assert sent == [m.data["x"] for m in logged if m.topic == topics.mavlink_out("MANUAL_CONTROL")]

    if MAVLOGDUMP.exists():  # the command-line tool as a user runs it
        done = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", str(path)],
                              capture_output=True, text=True, timeout=120,
                              env={**os.environ, "MAVLINK20": "1"})
        assert done.returncode == 0, done.stderr
        dumped = [json.loads(x) for x in done.stdout.splitlines() if x.startswith("{")]
        assert Counter(d["meta"]["type"] for d in dumped) == expected
        assert [d["meta"]["timestamp"] for d in dumped] == pytest.approx(
            [m.log_time_ns / 1e9 for m in logged], abs=2e-6)


@pytest.mark.timeout(60)
def test_tlog_records_that_are_not_messages_are_skipped_and_counted(tmp_path, capsys):
    def hb(**header):
        return {"type": 12, "autopilot": 3, "base_mode": 0, "custom_mode": 0,
                "system_status": 3, "mavlink_version": 3,
                "_header": {"srcSystem": 1, "srcComponent": 1, "seq": 7, "msgId": 0,
                            "signed": False, **header}}

    attitude = {"time_boot_ms": 5, "roll": None, "pitch": 0.5, "yaw": 1.0, "rollspeed": 0.0,
                "pitchspeed": 0.0, "yawspeed": 0.0,
                "_header": {"srcSystem": 1, "srcComponent": 1, "seq": 8, "msgId": 30,
                            "signed": True}}
    t = mf.T0
    path = mf.write_json_log(tmp_path / "m.mcap", [
        (topics.mavlink_in("HEARTBEAT"), hb(), t),
        (topics.mavlink_in("ATTITUDE"), attitude, t + 1000),  # roll logged as null (NaN)
        (topics.mavlink_in("HEARTBEAT"), hb(seq=256), t + 2000),  # out of range
        (topics.mavlink_in("HEARTBEAT"), hb(msgId=64999), t + 3000),  # not in the dialect
        (topics.mavlink_in("HEARTBEAT"), {**hb(), "type": "submarine"}, t + 4000),
        (topics.mavlink_in("HEARTBEAT"), [1, 2, 3], t + 5000),
        (topics.mavlink_out("MANUAL_CONTROL"), {"target": 1, "x": 500, "y": 0, "z": 500, "r": -300,
                                         "buttons": 0, "_header": {
                                             "srcSystem": 255, "srcComponent": 190, "seq": 1,
                                             "msgId": 69}}, t + 6000),  # no extensions
        (topics.REWARD, {"x": 1}, t + 7000),
    ])
    assert cli.main(["export", str(path), "--out", str(tmp_path / "o"), "--format",
                     "tlog"]) == 0
    line = capsys.readouterr().out
    assert "3 MAVLink messages" in line and "4 records skipped" in line
    assert "1 were signed on the link and are written unsigned" in line
    got = read_tlog(tmp_path / "o" / "m.tlog")
    assert [m.get_type() for m in got] == ["HEARTBEAT", "ATTITUDE", "MANUAL_CONTROL"]
    assert math.isnan(got[1].roll) and got[1].pitch == 0.5 and got[1].get_seq() == 8
    assert (got[2].x, got[2].r, got[2].get_srcSystem()) == (500, -300, 255)
    # --topics selects among the MAVLink topics
    assert cli.main(["export", str(path), "--out", str(tmp_path / "out"), "--format", "tlog",
                     "--topics", "/mavlink/out/*"]) == 0
    capsys.readouterr()
    assert [m.get_type() for m in read_tlog(tmp_path / "out" / "m.tlog")] == [
        "MANUAL_CONTROL"]
    # nothing to export: exit 2, one line, no empty file left
    assert cli.main(["export", str(path), "--out", str(tmp_path / "none"), "--format", "tlog",
                     "--topics", "/agent/*"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no MAVLink messages" in err
    assert list((tmp_path / "none").iterdir()) == []
