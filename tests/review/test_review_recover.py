"""garbi-log recover: logs cut mid-chunk (file bytes truncated at several points) and a
SIGKILLed agent's log become valid MCAP files that the indexed reader opens."""

from __future__ import annotations

import struct

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from garbi_hil.agent.dive_log import DiveLogWriter
from garbi_hil.contract import log_topics as topics
from garbi_hil.review import cli
from garbi_hil.review.reader import read_dive_log, read_log
from garbi_hil.review.recover import recover_log


def indexed(path):
    """Every message via the official reader's summary and index (seeking reader)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        messages = [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                    for _, c, m in reader.iter_messages(log_time_order=False)]
        assert summary.statistics.message_count == len(messages)
        assert bool(summary.chunk_indexes) == bool(messages)
        metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return messages, summary, metadata


def official_prefix(path):
    """The messages the mcap library's own StreamReader gets out of a file, front to back,
    before it fails (an independent reader to compare with)."""
    out, channels = [], {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, record_size_limit=1 << 30).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    out.append((channels[record.channel_id], record.log_time,
                                record.publish_time, record.sequence, bytes(record.data)))
        except Exception:  # noqa: BLE001 - it raises several types at a cut
            pass
    return out


def span_s(messages):
    times = [m[1] for m in messages]
    return (max(times) - min(times)) / 1e9 if times else 0.0


def chunk_spans(path):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


@pytest.mark.timeout(120)
def test_recover_cuts_at_several_points(learn, tmp_path):
    original, _, _ = indexed(learn.log)
    data = learn.log.read_bytes()
    spans = chunk_spans(learn.log)
    assert len(spans) >= 4
    first, mid, last = spans[0], spans[len(spans) // 2], spans[-1]
    cuts = {
        "inside the first chunk": first[0] + first[1] // 2,
        "mid-chunk, mid-file": mid[0] + mid[1] // 3,
        "at a chunk boundary": mid[0],
        "inside the last chunk": last[0] + last[1] - 100,
        "in the summary section": len(data) - 60,
    }
    for what, cut in cuts.items():
        src = tmp_path / f"cut{cut}.mcap"
        src.write_bytes(data[:cut])
        fixed = tmp_path / f"fixed{cut}.mcap"
        result = recover_log(src, fixed)
        got, _, metadata = indexed(fixed)
        assert got == original[:len(got)], f"{what}: not a clean prefix"
        assert result["messages"] == len(got)
        # everything the mcap library's own stream reader gets out of the cut file ...
        official = official_prefix(src)
        assert got[:len(official)] == official, what
        # ... and exactly what the one dive-log reader gets
        assert [(m.topic, m.log_time_ns, m.sequence) for m in read_dive_log(src).messages] \
            == [(m[0], m[1], m[3]) for m in got], what
        assert "garbi-agent" in metadata and "garbi-log-recover" in metadata
        assert metadata["garbi-log-recover"]["source_complete"] == "false"
        if what == "in the summary section":
            assert len(got) == len(original)  # the data section was whole
        else:
            assert len(got) < len(original), what
        assert result["seconds"] == pytest.approx(span_s(got), abs=1e-9), what
        assert read_log(fixed).complete


@pytest.mark.timeout(60)
def test_messages_of_a_cut_chunk_are_salvaged(tmp_path):
    """An uncompressed chunk cut in the middle still gives its whole messages."""
    path = tmp_path / "plain.mcap"
    log = DiveLogWriter(path, compression="none", chunk_size=1 << 20)
    for i in range(400):
        log.write_json("/tick", {"i": i, "pad": "x" * 100}, 1_000 + i)
    log.flush()  # one chunk of 400 messages
    log.finish()
    data = path.read_bytes()
    (start, length), = chunk_spans(path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:start + length // 2])
    assert official_prefix(cut) == []  # the mcap stream reader loses the whole chunk
    result = recover_log(cut, tmp_path / "fixed.mcap")
    got, _, _ = indexed(tmp_path / "fixed.mcap")
    # every message record wholly before the cut, counted here from the original bytes:
    # chunk record header (9), chunk header (8+8+8+4+4, no compression name), records
    # length (8), then records of opcode (1), length (8), body
    records_at = start + 9 + 32 + 8
    records_len = struct.unpack_from("<Q", data, records_at - 8)[0]
    p, whole = records_at, 0
    while p < records_at + records_len:
        op, n = struct.unpack_from("<BQ", data, p)
        p += 9 + n
        whole += op == 0x05 and p <= start + length // 2
    assert 150 < whole < 400
    assert result["messages"] == whole
    assert result["messages"] == result["salvaged_from_cut_chunk"] == len(got)
    assert [m[1] for m in got] == [1_000 + i for i in range(len(got))]
    # the one reader salvages the same messages
    assert [m.data["i"] for m in read_dive_log(cut).messages] == list(range(len(got)))


@pytest.mark.timeout(120)
def test_recover_a_sigkilled_agent(killed, tmp_path, capsys):
    with open(killed.log, "rb") as f:  # the official indexed reader refuses it
        with pytest.raises(Exception):  # noqa: B017 - mcap raises several types here
            make_reader(f).get_summary() or list(make_reader(f).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(killed.log), "--out", str(fixed)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("recovered") and "messages" in line and " s of dive" in line
    got, summary, metadata = indexed(fixed)
    before = read_dive_log(killed.log)
    assert [(m.topic, m.log_time_ns, m.sequence) for m in before.messages] \
        == [(m[0], m[1], m[3]) for m in got]
    official = official_prefix(killed.log)
    assert len(official) > 100 and got[:len(official)] == official
    assert "garbi-agent" in metadata
    present = {c.topic for c in summary.channels.values()}
    assert {topics.CAMERA_IMAGE, topics.WEIGHTS, topics.REWARD} <= present
    # the recovered file summarises like the original, without the truncation note
    assert cli.main(["summary", str(fixed)]) == 0
    assert "finished" in capsys.readouterr().out


@pytest.mark.timeout(60)
def test_recover_a_finished_log_is_a_copy(learn, tmp_path, capsys):
    fixed = tmp_path / "copy.mcap"
    assert cli.main(["recover", str(learn.log), "--out", str(fixed)]) == 0
    assert "already complete" in capsys.readouterr().out
    assert indexed(fixed)[0] == indexed(learn.log)[0]
    # never over the log itself
    assert cli.main(["recover", str(learn.log), "--out", str(learn.log)]) == 2
    assert "the log itself" in capsys.readouterr().err
