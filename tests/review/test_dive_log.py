"""The MCAP dive log: round trip, truncation recovery, and a real SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader

from garbi_hil.agent.dive_log import DiveLogWriter, LogWriteError
from garbi_hil.contract import log_topics as topics
from garbi_hil.review.reader import read_dive_log


def write_some(path, n=300):
    log = DiveLogWriter(path, chunk_size=64 * 1024)
    log.add_metadata(topics.AGENT_METADATA, {"config": {"a": 1}, "policy_sha256": "x"})
    for i in range(n):
        log.write_json(topics.REWARD, {"step": i, "reward": -1.0, "nan": float("nan")})
        img = CompressedImage(frame_id="camera", data=os.urandom(2000), format="jpeg")
        img.timestamp.FromNanoseconds(time.time_ns())
        log.write_proto(topics.CAMERA_IMAGE, img)
    return log


@pytest.mark.timeout(30)
def test_round_trip_with_official_reader(tmp_path):
    path = tmp_path / "d.mcap"
    write_some(path).finish()
    log = read_dive_log(path)
    assert log.complete and log.error is None and log.undecodable == 0
    assert log.topics == {topics.REWARD, topics.CAMERA_IMAGE}
    assert [m["step"] for m in log.data(topics.REWARD)] == list(range(300))
    assert log.data(topics.REWARD)[0]["nan"] is None
    assert log.channels[topics.CAMERA_IMAGE] == "foxglove.CompressedImage"
    assert log.meta_json(topics.AGENT_METADATA, "config") == {"a": 1}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == 600
    assert {c.message_encoding for c in summary.channels.values()} == {"json", "protobuf"}


@pytest.mark.timeout(30)
def test_truncated_file_reads_up_to_the_damage(tmp_path):
    path = tmp_path / "d.mcap"
    log = write_some(path)
    log.flush()
    flushed = read_dive_log(path)
    log.finish()
    data = path.read_bytes()
    for cut in (len(data) // 3, len(data) // 2 + 17, len(data) - 40):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        part = read_dive_log(p)
        assert not part.complete and part.error
        assert part.undecodable == 0
        steps = [m["step"] for m in part.data(topics.REWARD)]
        assert steps == list(range(len(steps)))  # a clean prefix
    assert len(flushed.messages) == 600 and not flushed.complete


FLUSH_INTERVAL_S = 0.25
MARGIN_S = 0.15
"""Beyond the flush interval: the writer's loop period (2 ms), one flush (well under 10 ms on
these files) and the scheduling of two processes on a loaded two-core machine."""
WRITER = textwrap.dedent(f"""
    import sys, time
    from garbi_hil.agent.dive_log import DiveLogWriter
    log = DiveLogWriter(sys.argv[1], flush_interval_s={FLUSH_INTERVAL_S})
    i = 0
    while True:
        log.write_json("/tick", {{"i": i, "wall_time_ns": time.time_ns()}})
        log.maybe_flush()
        if i == 0:
            print("ready", flush=True)
        i += 1
        time.sleep(0.002)
""")


@pytest.mark.timeout(30)
def test_sigkill_loses_at_most_the_last_flush_interval(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(2.0)
        killed_at = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log = read_dive_log(path)
    assert not log.complete
    ticks = log.data("/tick")
    assert ticks and [t["i"] for t in ticks] == list(range(len(ticks)))
    lost_s = (killed_at - ticks[-1]["wall_time_ns"]) / 1e9
    assert lost_s < FLUSH_INTERVAL_S + MARGIN_S, f"{lost_s:.3f} s lost"


@pytest.mark.timeout(30)
def test_bad_record_times_are_replaced_and_counted(tmp_path):
    """A time outside [0, 2^63) would make the mcap writer fail half-way through a record and
    corrupt the open chunk; the writer uses its own clock instead, and counts it."""
    path = tmp_path / "t.mcap"
    log = DiveLogWriter(path, time_ns=lambda: 123)
    log.write_json("/a", {"i": 0}, -1_000_000_000_000_000_000)
    log.write_json("/a", {"i": 1}, 5, -7)
    log.write_json("/a", {"i": 2}, 2**64, 2**63)
    log.write_json("/a", {"i": 3}, 1.5e9)  # not an integer
    log.write_json("/a", {"i": 4}, 10, 20)
    log.finish()
    assert log.bad_times == 5
    got = read_dive_log(path)
    assert got.complete and [m.data["i"] for m in got.on("/a")] == [0, 1, 2, 3, 4]
    assert [(m.log_time_ns, m.publish_time_ns) for m in got.on("/a")] == [
        (123, 123), (5, 123), (123, 123), (123, 123), (10, 20)]


@pytest.mark.timeout(30)
def test_a_failing_disk_raises_once_then_drops(tmp_path):
    log = DiveLogWriter("/dev/full")
    with pytest.raises(LogWriteError) as failure:
        log.add_metadata(topics.AGENT_METADATA, {"a": 1})
    assert "No space left" in str(failure.value)
    log.write_json("/a", {"i": 0})  # after the failure: dropped, counted, no exception
    log.flush()
    log.finish()
    assert log.dropped >= 2 and log.finished
