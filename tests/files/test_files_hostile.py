"""garbi-log on hostile MCAP files: malformed Schema and Channel records, a foreign log whose
records hold the wrong JSON types, zstd and lz4 bombs, a FIFO given as the log. Every
subcommand gives a result, or one line on stderr and exit code 2; never a traceback."""

from __future__ import annotations

import os
import struct
import time
import tracemalloc

import mcap_files as mf
import pytest

from garbi_hil.contract import log_topics as topics
from garbi_hil.review import cli
from garbi_hil.review.reader import read_log
from garbi_hil.review.summary import summarize


def commands(log, tmp_path):
    out = tmp_path / "out"
    return {"summary": ["summary", str(log)],
            "summary --json": ["summary", str(log), "--json"],
            "plot": ["plot", str(log), "--out", str(out / "plots")],
            "export": ["export", str(log), "--out", str(out / "csv")],
            "export tlog": ["export", str(log), "--out", str(out / "tlog"), "--format", "tlog"],
            "export parquet": ["export", str(log), "--out", str(out / "pq"), "--format",
                               "parquet"],
            "extract-policy": ["extract-policy", str(log), "--out", str(out / "p.npz")],
            "extract best": ["extract-policy", str(log), "--out", str(out / "b.npz"),
                             "--which", "best"],
            "recover": ["recover", str(log), "--out", str(out / "fixed.mcap")]}


def run_all(log, tmp_path, capsys, skip=()):
    """Every subcommand on ``log``: exit 0 or 2, and on 2 exactly one line on stderr."""
    codes = {}
    for name, argv in commands(log, tmp_path).items():
        if name in skip:
            continue
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code in (0, 2), (name, code, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) <= 1, (name, err)
        if code == 2:
            assert err.startswith("garbi-log: error: "), (name, err)
        codes[name] = code
    return codes


def two_topic_log(path, compression="none"):
    messages = []
    for i in range(6):
        messages.append((topics.EPISODE, {"event": "start", "episode": i, "step": 10 * i},
                         mf.T0 + 2 * i))
        messages.append((topics.REWARD, {"step": i, "event": "step"}, mf.T0 + 2 * i + 1))
    return mf.write_json_log(path, messages, compression=compression)


def damage_string_length(data: bytearray, text: bytes, occurrence: int = 0) -> int:
    """Make the u32 length in front of the ``occurrence``-th ``text`` field huge."""
    needle = mf.string(text)
    at = -1
    for _ in range(occurrence + 1):
        at = data.index(needle, at + 1)
    struct.pack_into("<I", data, at, 0xFFFF_FFF0)
    return at


@pytest.mark.timeout(60)
def test_a_malformed_schema_record_is_skipped(tmp_path, capsys):
    path = two_topic_log(tmp_path / "ok.mcap")
    data = bytearray(path.read_bytes())
    damage_string_length(data, b"agent.reward")  # the schema's name, inside the chunk
    bad = tmp_path / "schema.mcap"
    bad.write_bytes(data)
    log = read_log(bad)
    assert log.report.bad_records == 1 and "Schema" in log.report.first_damage
    assert log.complete  # the rest of the file is whole
    # JSON needs no schema: both topics still decode, the reward one without a schema name
    assert len(log.data(topics.EPISODE)) == len(log.data(topics.REWARD)) == 6
    assert {m.schema_name for m in log.on(topics.REWARD)} == {""}
    codes = run_all(bad, tmp_path, capsys)
    assert codes["summary"] == 0 and codes["recover"] == 0


@pytest.mark.timeout(60)
def test_a_malformed_channel_record_orphans_its_messages(tmp_path, capsys):
    path = two_topic_log(tmp_path / "ok.mcap")
    data = bytearray(path.read_bytes())
    damage_string_length(data, b"/agent/reward")  # the channel's topic, inside the chunk
    bad = tmp_path / "channel.mcap"
    bad.write_bytes(data)
    log = read_log(bad)
    assert log.report.bad_records == 1 and "Channel" in log.report.first_damage
    assert len(log.data(topics.EPISODE)) == 6 and log.data(topics.REWARD) == []
    assert log.report.orphan_messages == 6 and log.undecodable == 6
    codes = run_all(bad, tmp_path, capsys)
    assert codes["summary"] == 0
    capsys.readouterr()
    assert cli.main(["summary", str(bad), "--json"]) == 0
    assert '"bad_records": 1' in capsys.readouterr().out
    assert cli.main(["summary", str(bad)]) == 0
    assert "finished (index and footer present); 1 damaged records skipped" in \
        capsys.readouterr().out


@pytest.mark.timeout(60)
def test_damage_inside_a_record_is_reported_not_hidden(tmp_path, capsys):
    """The reader used to memory-map the file; an exception while a view into the map was
    alive turned into 'BufferError: cannot close exported pointers exist', hiding the real
    error. Damage in a top-level record (outside any chunk) must be counted and named."""
    path = mf.write_json_log(tmp_path / "ok.mcap", [("/a", {"i": 1}, mf.T0)],
                             metadata={"garbi-agent": {"config": {"learn": False}}})
    data = bytearray(path.read_bytes())
    damage_string_length(data, b"garbi-agent")  # the Metadata record's name
    bad = tmp_path / "metadata.mcap"
    bad.write_bytes(data)
    log = read_log(bad)
    assert log.report.bad_records == 1 and "Metadata" in log.report.first_damage
    assert log.metadata == {} and log.data("/a") == [{"i": 1}]
    run_all(bad, tmp_path, capsys)


def foreign_messages():
    t = mf.T0
    episode = [[1, 2], 5, "start", {"event": "start"}, {"event": "end", "return": "-3"},
               {"event": "start", "episode": 1, "step": 0},
               {"event": "end", "episode": 1, "return": -12.5, "success": True, "steps": 12,
                "step": 12},
               b'{"event": "end", "return": 1e400}', {"event": ["start"]}]
    out = [(topics.EPISODE, e, t + i) for i, e in enumerate(episode)]
    out += [(topics.REWARD, r, t + 20 + i) for i, r in enumerate(
        [[1], {"event": "lost"}, "x", None, {"event": 3}])]
    out += [(topics.LATENCY, x, t + 30 + i) for i, x in enumerate(
        [{"arrival_to_command_ms": "5"}, {"arrival_to_command_ms": 2.0}, [3],
         {"arrival_to_command_ms": 10 ** 400}, {"arrival_to_command_ms": True}])]
    out += [(topics.DETECTION, d, t + 40 + i) for i, d in enumerate(
        [{"seq": "1"}, {"seq": 1.5}, {"seq": 2}, [], {"seq": 5}])]
    out += [(topics.mavlink_in("HEARTBEAT"), {"system_status": "5", "_header": [1]}, t + 50),
            (topics.mavlink_in("HEARTBEAT"), {"system_status": 5,
                                               "_header": {"srcSystem": 1}}, t + 51),
            (topics.mavlink_in("STATUSTEXT"), {"severity": "2", "text": 5}, t + 52),
            (topics.mavlink_in("STATUSTEXT"), {"severity": 2, "text": "Failsafe", "_header": "x"},
             t + 53),
            (topics.LINK, "reconnected", t + 54),
            (topics.LINK, {"event": "reconnected"}, t + 55),
            (topics.SIM_STATE, [1, 2], t + 2),
            (topics.SIM_STATE, {"robot": [1], "target": {"x_m": "1"}}, t + 3),
            (topics.SIM_STATE, {"robot": {"x_m": 1.0, "y_m": 2.0}, "target": {"x_m": 3.0,
                                                                          "y_m": 4.0}}, t + 6),
            (topics.SIM_STATE, {"robot": {"x_m": 1e300, "y_m": 2.0}}, t + 6),
            (topics.SIM_RESET, [0], t + 5),
            (topics.VEHICLE_POSE, {"pose": 1}, t + 6),
            (topics.WEIGHTS, {"theta": ["1"] * 31}, t + 7),
            (topics.WEIGHTS, {"theta": [0.1] * 31, "step": "x"}, t + 8),
            (topics.WEIGHTS, {"theta": [[1]] * 31}, t + 9),
            (topics.WEIGHTS, {"theta": [10 ** 400] * 31}, t + 10),
            (topics.mavlink_out("MANUAL_CONTROL"), {"x": "1", "_header": {"msgId": 69}}, t + 11),
            (topics.mavlink_out("MANUAL_CONTROL"), [69], t + 12)]
    return out


@pytest.mark.timeout(60)
def test_a_foreign_log_with_the_wrong_json_types(tmp_path, capsys):
    """Lists, numbers, strings and dicts missing keys where records should be: the summary
    counts what is usable and ignores the rest."""
    meta = {"garbi-agent": {"config": [1, 2], "params": "x", "learner": 5,
                            "policy_metadata": {"network": {"n_hidden": True}}}}
    path = mf.write_json_log(tmp_path / "foreign.mcap", foreign_messages(), metadata=meta)
    s = summarize(path)
    d, k = s["dive"], s["link"]
    assert d["episodes"] == 3 and d["successes"] == 1 and d["mean_return"] == -12.5
    assert d["episodes_unfinished"] == 0 and d["control_period_s"] == 0.1
    assert d["steps"] == 2 and d["target_lost_steps"] == 1
    assert k["latency_ms"] == {"n": 1, "p50": 2.0, "p99": 2.0, "max": 2.0}
    assert k["frames_received"] == 4 and k["frames_dropped"] == 2  # seq 2 -> 5
    assert k["failsafes"] == 1 and k["failsafe_texts"] == ["Failsafe"]
    assert k["heartbeat_critical_entries"] == 1 and k["reconnects"] == 1
    codes = run_all(path, tmp_path, capsys)
    assert codes["summary"] == codes["plot"] == codes["export"] == codes["recover"] == 0
    assert codes["export parquet"] == 0
    assert codes["extract-policy"] == 2  # the policy metadata is unusable
    assert codes["export tlog"] == 2  # no record makes a MAVLink message
    # without the broken policy metadata the one whole snapshot is extracted
    meta["garbi-agent"].pop("policy_metadata")
    path = mf.write_json_log(tmp_path / "foreign2.mcap", foreign_messages(), metadata=meta)
    assert cli.main(["extract-policy", str(path), "--out", str(tmp_path / "p.npz")]) == 0
    assert "step -1" in capsys.readouterr().out


def bomb(path, blocks, declared, cut=False):
    frame = mf.zstd_rle(blocks)
    data = mf.MAGIC + mf.header() + mf.chunk(frame, compression=b"zstd", declared=declared)
    data = data[:-10] if cut else data + mf.closing()
    path.write_bytes(data)
    return path


@pytest.mark.timeout(30)
@pytest.mark.parametrize("case", ["declared huge", "declared small", "declared zero",
                                  "cut, declared huge", "cut, declared zero"])
def test_a_zstd_bomb_costs_nothing(tmp_path, capsys, case):
    """12 kB that decompress to 393 MB. The declared size is checked before anything is
    decompressed, and decompression is streamed with a cap: at most min(declared, limit)."""
    declared = {"declared huge": 3000 * 131072, "declared small": 1000,
                "declared zero": 0}[case.split(", ")[-1]]
    path = bomb(tmp_path / "bomb.mcap", 3000, declared, cut=case.startswith("cut"))
    assert path.stat().st_size < 13_000
    tracemalloc.start()
    t = time.perf_counter()
    try:
        log = read_log(path)
        took = time.perf_counter() - t
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert took < 5.0 and peak < 96 << 20, (took, peak)  # the limit is 64 MiB
    assert log.messages == []
    rep = log.report
    if case.startswith("cut"):
        assert not rep.complete
    else:
        assert rep.complete and rep.bad_chunks == 1
        assert ("limit" in rep.first_damage if declared != 1000
                else "declared 1,000" in rep.first_damage), rep.first_damage
    t = time.perf_counter()
    run_all(path, tmp_path, capsys, skip={"plot"})
    assert time.perf_counter() - t < 10.0


@pytest.mark.timeout(60)
def test_lz4_chunks_over_the_limit_are_counted(tmp_path):
    import lz4.frame

    rows = [("/big", {"i": i, "pad": "y" * 1000}, mf.T0 + i) for i in range(1500)]
    path = mf.write_json_log(tmp_path / "lz4.mcap", rows, compression="lz4",
                             chunk_size=4 << 20)
    assert len(read_log(path).data("/big")) == 1500  # within the default limit
    small = read_log(path, max_chunk_bytes=1 << 20)  # declared 1.5 MB > 1 MB
    assert small.data("/big") == [] and small.report.bad_chunks == 1
    assert "limit" in small.report.first_damage and small.complete
    # the actual size is capped too: an lz4 chunk that does not declare its size
    frame = lz4.frame.compress(b"\0" * (3 << 20))
    raw = tmp_path / "lz4bomb.mcap"
    raw.write_bytes(mf.MAGIC + mf.header()
                    + mf.chunk(frame, compression=b"lz4", declared=0) + mf.closing())
    log = read_log(raw, max_chunk_bytes=1 << 20)
    assert log.report.bad_chunks == 1 and "limit" in log.report.first_damage


@pytest.mark.timeout(60)
def test_hand_made_records_and_unknown_compression(tmp_path, capsys):
    """A file no writer makes: a message shorter than its header, an unknown opcode
    (skipped, as the MCAP spec says), a chunk with an unknown compression."""
    records = (mf.schema_record(1, b"s", b"jsonschema", b"{}")
               + mf.channel_record(1, 1, b"/a", b"json")
               + mf.message_record(1, mf.T0, b'{"i": 1}')
               + mf.record(0x05, b"\x01\x00")  # a message record of 2 bytes
               + mf.record(0x7F, b"private record")
               + mf.message_record(1, mf.T0 + 1, b'{"i": 2}')
               + mf.chunk(b"xx", compression=b"brotli")
               + mf.message_record(2, mf.T0 + 2, b"{}"))  # no such channel
    path = tmp_path / "hand.mcap"
    path.write_bytes(mf.MAGIC + mf.header() + records + mf.closing())
    log = read_log(path)
    assert log.data("/a") == [{"i": 1}, {"i": 2}]
    assert log.report.bad_records == 1 and log.report.bad_chunks == 1
    assert log.report.orphan_messages == 1 and log.complete
    assert "a message record of 2 bytes" in summarize(path)["log"]["error"]  # the first
    run_all(path, tmp_path, capsys)


@pytest.mark.timeout(20)
def test_a_fifo_or_device_as_the_log_is_refused_at_once(tmp_path, capsys):
    fifo = tmp_path / "log.mcap"
    os.mkfifo(fifo)
    for argv in commands(fifo, tmp_path).values():
        assert cli.main(argv) == 2, argv  # opening it would block until a writer comes
        err = capsys.readouterr().err
        assert "not a regular file" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["summary", "/dev/zero"]) == 2
    assert "not a regular file" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_recover_keeps_the_channels_of_a_chunk_that_fails_its_crc(tmp_path, capsys):
    """Bit rot inside the first chunk (where the schemas and channels are) that still
    decompresses: its messages are dropped, but the messages of the later chunks, on
    the channels it defined, are all kept."""
    rows = [("/tick", {"i": i, "pad": "z" * 200}, mf.T0 + i) for i in range(200)]
    path = mf.write_json_log(tmp_path / "ok.mcap", rows, compression="none", chunk_size=4096)
    data = bytearray(path.read_bytes())
    at = data.index(b'"i": 3,')  # a message of the first chunk
    data[at + 5] = ord("7")  # "i": 7 -- still JSON, but not what the CRC covers
    bad = tmp_path / "rot.mcap"
    bad.write_bytes(data)
    first_chunk = [m["i"] for m in read_log(bad).data("/tick")][:20]
    assert 7 in first_chunk[:5]  # the damage reads silently without the CRC check
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(bad), "--out", str(fixed)]) == 0
    assert "1 damaged chunks skipped" in capsys.readouterr().out
    got = [m["i"] for m in read_log(fixed).data("/tick")]
    per_chunk = 4096 // 240 + 1
    assert got[0] > 3 and got == list(range(got[0], 200)) and got[0] <= per_chunk


@pytest.mark.timeout(60)
def test_text_from_the_log_is_drawn_as_text(tmp_path, capsys):
    """A '$' in a file name or a logged string would start a mathtext formula, and a broken
    one made matplotlib raise while saving."""
    bad = "$\\frac{$"
    path = mf.write_json_log(tmp_path / "dive $1$.mcap", [
        (topics.EPISODE, {"event": "start", "episode": 0, "step": 0}, mf.T0),
        (topics.EPISODE, {"event": "end", "episode": 0, "return": -4.0, "success": False,
                            "steps": 4, "reason": bad}, mf.T0 + 1),
        (topics.SIM_STATE, {"robot": {"x_m": 0.0, "y_m": 0.0}, "target": {"x_m": 1.0,
                                                                       "y_m": 1.0}}, mf.T0),
        (topics.SIM_STATE, {"robot": {"x_m": 0.5, "y_m": 0.5}}, mf.T0 + 1)],
        metadata={"garbi-agent": {"config": {"learn": True}, "learner": {"alpha": bad}}})
    assert summarize(path)["dive"]["episodes"] == 1
    out = tmp_path / "plots"
    assert cli.main(["plot", str(path), "--out", str(out)]) == 0, capsys.readouterr().err
    assert {p.name for p in out.iterdir()} == {"trajectories_01.png", "returns.png",
                                               "latency.png", "trajectories_overview.png"}
