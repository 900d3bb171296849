"""foxglove.CompressedVideo in CDR (garbi_hil.contract.compressed_video) against an
independent CDR implementation (rosbags), and the H.264 decoder's drop-and-recover rules
(garbi_hil.agent.h264.H264Stream) on a real libx264 stream."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from firmware_emulator.renderer import Renderer
from firmware_emulator.video import H264Encoder, nal_units, parameter_sets, sdp_text
from garbi_hil.agent.h264 import (
    FrameNumbers,
    H264Stream,
    annexb_nal_types,
    nal_payloads,
    sps_frame_num_bits,
)
from garbi_hil.contract import compressed_video as cv
from garbi_hil.contract.errors import ContractError
from garbi_hil.core.params import CameraParams, TaskParams
from garbi_hil.core.vehicle import VehicleState

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
TYPESTORE.register(get_types_from_msg(cv.ROS2_MSG, cv.ROS2_TYPE))
Msg = TYPESTORE.types[cv.ROS2_TYPE]
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]


def sample(data: bytes = b"\x00\x00\x00\x01\x67abc", frame_id: str = "camera",
           stamp_ns: int = 1_766_400_000_123_456_789) -> cv.CompressedVideo:
    return cv.CompressedVideo(stamp_ns, frame_id, data, "h264")


# ------------------------------------------------------------------ CDR, both directions
@pytest.mark.parametrize("frame_id", ["", "c", "camera", "cam_0123"])
@pytest.mark.parametrize("size", [0, 1, 3, 4, 5, 4097])
def test_rosbags_reads_our_cdr_and_we_read_its(frame_id, size):
    data = bytes(range(256)) * (size // 256) + bytes(range(size % 256))
    ours = sample(data, frame_id).to_cdr()
    theirs = TYPESTORE.deserialize_cdr(ours, cv.ROS2_TYPE)
    assert theirs.frame_id == frame_id and theirs.format == "h264"
    assert bytes(theirs.data) == data
    assert (theirs.timestamp.sec, theirs.timestamp.nanosec) == (1_766_400_000, 123_456_789)
    msg = Msg(timestamp=Time(sec=5, nanosec=7), frame_id=frame_id,
              data=np.frombuffer(data, np.uint8), format="h264")
    for little in (True, False):  # BlueOS writes little endian; big endian is legal CDR
        raw = TYPESTORE.serialize_cdr(msg, cv.ROS2_TYPE, little_endian=little)
        back = cv.parse(raw)
        assert back == cv.CompressedVideo(5_000_000_007, frame_id, data, "h264")
    assert TYPESTORE.serialize_cdr(msg, cv.ROS2_TYPE) == cv.CompressedVideo(
        5_000_000_007, frame_id, data, "h264").to_cdr()


def test_malformed_samples_are_refused_with_the_contract_error():
    good = sample().to_cdr()
    bad = {
        "empty": b"",
        "parameter-list CDR": b"\x00\x03" + good[2:],
        "XML, not CDR": b"<?xml version='1.0'?>",
        "nanosec 1e9": good[:8] + struct.pack("<I", 1_000_000_000) + good[12:],
        "frame_id without NUL": good[:12] + struct.pack("<I", 1) + b"c" + good[17:],
        "frame_id of 1 GB": good[:12] + struct.pack("<I", 10**9) + good[16:],
        "data longer than the sample": good[:24] + struct.pack("<I", 10**6) + good[28:],
        "trailing garbage": good + b"\x01\x02\x03\x04\x05",
        "not bytes": "text",
    }
    for what, raw in bad.items():
        with pytest.raises(ContractError) as err:
            cv.parse(raw)
        assert err.value.what == cv.WHAT, what
    for cut in range(len(good)):  # every truncation
        with pytest.raises(ContractError):
            cv.parse(good[:cut])


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_parse_or_raise_the_contract_error(raw):
    for candidate in (raw, cv.CDR_LE + raw, sample().to_cdr()[:12] + raw):
        try:
            cv.parse(candidate)
        except ContractError:
            pass


def test_stream_key():
    assert cv.stream_key("garbi") == "video/garbi/stream"
    for name in ("", "a/b", "*", "x?"):
        with pytest.raises(ContractError):
            cv.stream_key(name)


# ------------------------------------------------------------------ a real H.264 stream
CAMERA = CameraParams()


def rendered(n: int, width: int = 320, height: int = 240) -> list[np.ndarray]:
    cam = CameraParams(image_width_px=width, image_height_px=height)
    renderer = Renderer(cam, TaskParams(), seed=3)
    return [renderer.render(VehicleState(heading_rad=0.02 * i), (3.0, 0.2)) for i in range(n)]


def encode(images, keyint: int = 12) -> list[tuple[bytes, bool]]:
    h, w = images[0].shape[:2]
    enc = H264Encoder(w, h, 12.5, keyint)
    out = []
    for image in images:
        packets = enc.encode(image)
        assert len(packets) == 1  # zero latency: each frame's unit comes out at once
        out.append((bytes(packets[0]), bool(packets[0].is_keyframe)))
    return out


def test_encoder_units_are_annexb_with_parameter_sets_on_every_key_frame():
    units = encode(rendered(30))
    keys = [i for i, (_, key) in enumerate(units) if key]
    assert keys == [0, 12, 24]
    for data, key in units:
        types = annexb_nal_types(data)
        assert types is not None
        assert (7 in types and 8 in types and 5 in types) == key
        assert 5 not in types or key
    sps, pps = parameter_sets(320, 240, 12.5, 12)
    first = nal_units(units[0][0])
    assert sps in first and pps in first
    assert "sprop-parameter-sets=" in sdp_text("127.0.0.1", 5600, sps, pps, 12.5)


def test_clean_stream_decodes_every_frame_at_once():
    images = rendered(25)
    stream = H264Stream()
    out = [stream.feed(data) for data, _ in encode(images)]
    assert all(img is not None and img.shape == (240, 320, 3) for img in out)
    # lossy, but the picture is the picture: the red sphere's pixels stay red
    assert np.abs(out[10].astype(int) - images[10].astype(int)).mean() < 6
    c = stream.counts
    assert (c.decoded, c.dropped, c.before_key, c.refused) == (25, 0, 0, 0)


def test_joining_mid_stream_waits_for_the_key_frame():
    units = encode(rendered(30))
    stream = H264Stream()
    out = [stream.feed(data) for i, (data, _) in enumerate(units) if i >= 5]
    assert all(img is None for img in out[:7])          # units 5..11: no key frame yet
    assert all(img is not None for img in out[7:])      # from the key frame at 12 on
    assert stream.counts.before_key == 7 and stream.counts.dropped == 0


def test_a_lost_unit_drops_frames_until_the_next_key_frame():
    units = encode(rendered(40))
    stream = H264Stream()
    out = {}
    for i, (data, _) in enumerate(units):
        if i == 15:
            continue  # lost in transport: frame_num in the next slice header jumps
        out[i] = stream.feed(data)
    assert all(out[i] is not None for i in range(15))
    assert all(out[i] is None for i in range(16, 24))   # waiting for the key frame at 24
    assert all(out[i] is not None for i in range(24, 40))
    c = stream.counts
    assert (c.lost, c.waiting, c.resyncs) == (1, 8, 1)
    assert c.dropped == 9


def test_a_damaged_unit_is_dropped_and_the_stream_recovers_at_the_key_frame():
    units = encode(rendered(30))
    stream = H264Stream()
    out = {}
    for i, (data, _) in enumerate(units):
        if i == 13:
            data = data[:len(data) // 3]  # most of the slice gone
        if i == 14:
            data = data[:6] + bytes(len(data) - 6)  # the slice zeroed
        out[i] = stream.feed(data)
    assert out[12] is not None
    assert all(out[i] is None for i in range(14, 24))
    assert all(out[i] is not None for i in range(24, 30))
    assert stream.counts.damaged + stream.counts.waiting >= 10
    assert stream.counts.resyncs == 1


def test_frame_numbers_tell_lost_reference_frames_and_idr_restarts():
    units = encode(rendered(30))
    numbers = FrameNumbers()
    seen = [numbers.missing(nal_payloads(data)) for i, (data, _) in enumerate(units)
            if i not in (5, 6, 20)]
    # 7 follows 4 (two missing); 20 lost, but 21..23 follow it and 24 is an IDR
    assert seen[:6] == [0, 0, 0, 0, 0, 2] and sum(seen) == 3
    assert sps_frame_num_bits(nal_units(units[0][0])[0]) >= 4


def test_not_h264_is_refused_and_does_not_disturb_the_stream():
    units = encode(rendered(20))
    stream = H264Stream()
    jpeg = b"\xff\xd8\xff\xe0" + bytes(100)
    for i, (data, _) in enumerate(units):
        assert stream.feed(data) is not None
        if i == 5:
            for junk in (jpeg, b"", b"\x00\x00\x01\xff\x00", b"hello world"):
                with pytest.raises(ContractError) as err:
                    stream.feed(junk)
                assert err.value.what == "video frame"
    assert stream.counts.refused == 4 and stream.counts.decoded == 20


def test_a_resolution_change_mid_dive_is_refused_and_counted():
    big = encode(rendered(12))
    small = encode(rendered(24, 160, 120))
    stream = H264Stream()
    for data, _ in big:
        assert stream.feed(data) is not None
    refused = 0
    for data, _ in small:
        try:
            assert stream.feed(data) is None
        except ContractError as exc:
            assert "frame size changed to 160x120 from 320x240" in exc.why
            refused += 1
    assert refused == 24 and stream.counts.refused == 24
    assert stream.counts.size == (320, 240)


@settings(max_examples=60, deadline=None)
@given(st.binary(min_size=1, max_size=400))
def test_garbage_after_a_start_code_never_raises_anything_else(tail):
    stream = H264Stream()
    units = encode(rendered(2))
    stream.feed(units[0][0])
    for prefix in (b"\x00\x00\x00\x01", b"\x00\x00\x01"):
        try:
            stream.feed(prefix + tail)
        except ContractError:
            pass
