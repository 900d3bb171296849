"""Dives on the H.264 camera, read back as the official mcap reader sees them, with the
logged video decoded by PyAV."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from garbi_hil.contract import log_topics as topics

NEAR = '[{"target": {"x_m": 1.6, "y_m": 0.1}}, {"target": {"x_m": 1.7, "y_m": -0.1}}]'


FOUR = ('[{"target": {"x_m": 1.6, "y_m": 0.1}}, {"target": {"x_m": 1.7, "y_m": -0.1}}, '
        '{"target": {"x_m": 2.0, "y_m": 0.2}}, {"target": {"x_m": 2.2, "y_m": -0.2}}]')
"""Targets close enough that an episode ends in success within a couple of seconds."""


def read_back(path: Path) -> dict:
    """Topics, the CompressedVideo messages, latency records and the summary, as the
    official mcap reader sees them."""
    out = {"video": [], "latency": [], "link": [], "commands": [], "schemas": {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, decoded in reader.iter_decoded_messages(
                topics=[topics.CAMERA_VIDEO]):
            out["schemas"][channel.topic] = schema.name
            out["video"].append(decoded)
        f.seek(0)
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(
                topics=[topics.LATENCY, topics.LINK, topics.COMMAND]):
            record = json.loads(message.data)
            key = {topics.LATENCY: "latency", topics.LINK: "link",
                   topics.COMMAND: "commands"}[channel.topic]
            out[key].append(record)
        f.seek(0)
        summary = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    out["summary"] = {k: _json_or_text(v) for k, v in summary[topics.SUMMARY_METADATA].items()}
    return out


def _json_or_text(value: str):
    """Metadata values that are not strings are stored as JSON (dive_log.add_metadata)."""
    try:
        return json.loads(value)
    except ValueError:
        return value


def decode_logged(units) -> tuple[int, int]:
    """(frames PyAV decodes from the logged units from the first key frame on, units)."""
    decoder = av.CodecContext.create("h264", "r")
    started = False
    decoded = n = 0
    for msg in units:
        assert msg.format == "h264" and msg.frame_id == "camera"
        started = started or b"\x00\x00\x01\x65" in msg.data or b"\x00\x00\x01e" in msg.data
        if not started:
            continue
        n += 1
        try:
            decoded += len(decoder.decode(av.Packet(msg.data)))
        except av.error.InvalidDataError:
            pass
    return decoded, n


def check_dive(done, log: Path, episodes: int) -> dict:
    assert done.returncode == 0, done.stderr + done.stdout
    back = read_back(log)
    s = back["summary"]
    assert s["episodes"] == episodes and s["steps"] > 0
    assert back["schemas"][topics.CAMERA_VIDEO] == "foxglove.CompressedVideo"
    decoded, units = decode_logged(back["video"])
    assert units > 10 and decoded >= 0.9 * units, (decoded, units)
    ages = [r["capture_to_command_ms"] for r in back["latency"]]
    assert len(ages) == s["steps"] and all(np.isfinite(a) and a > 0 for a in ages)
    assert s["camera"]["decoded"] > 10 and s["camera"]["size"] == [320, 240]
    return back


