"""The camera as H.264, as a BlueOS vehicle sends it: on Zenoh and as RTP on UDP.

Each rendered frame (the same BGR image whose JPEG goes on ``camera/image``; the JPEG
contract stays, and lockstep keeps using it) is encoded once with libx264 (FFmpeg inside
PyAV's wheels), tuned for a control loop: ``tune=zerolatency``, ``preset=ultrafast``, no
B-frames, an IDR key frame every ``keyint`` frames (12 at 12.5 Hz: under a second) and
SPS/PPS repeated on every key frame, so a receiver that joins late or loses packets decodes
again from the next key frame. Each access unit (Annex B, one frame) then goes to:

* Zenoh, key ``video/<name>/stream``: one ``foxglove.CompressedVideo`` in CDR
  (``garbi_hil.contract.compressed_video``), encoding ``application/cdr;foxglove.
  CompressedVideo``, priority RealTime, as BlueOS's mavlink-camera-manager publishes it.
  Congestion control BLOCK: a lost delta frame spoils every frame up to the next key frame.
  The timestamp is the frame's capture wall time (the JPEG attachment's ``wall_time_ns``).
* RTP/H.264 (RFC 6184, payload type 96, 90 kHz clock) to a UDP address, by FFmpeg's RTP
  muxer: QGroundControl's default video source for ArduSub is UDP 5600. The SDP that
  describes it (written with ``--video-sdp`` and printed on start) opens in FFmpeg, VLC and
  GStreamer; it carries the SPS/PPS (``sprop-parameter-sets``) from a probe encode.
* RTSP (``--rtsp``), as mavlink-camera-manager also serves it: ``firmware_emulator.rtsp``,
  RTP over TCP (interleaved) or UDP, to every client that asks.

Failures to send are counted (``video_errors``) and never stop the vehicle.
"""

from __future__ import annotations

import base64
import ipaddress
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import zenoh

from firmware_emulator import rtsp as rtsp_server
from firmware_emulator import rtsp_messages
from garbi_hil.contract import compressed_video as cv
from garbi_hil.contract.messages import FrameAttachment
from garbi_hil.core.params import CameraParams

RTP_CLOCK_HZ = 90_000
PAYLOAD_TYPE = 96
DEFAULT_RTP_URL = "udp://127.0.0.1:5600"
KEYINT = 12
"""Frames between key frames: 0.96 s at 12.5 Hz."""
FRAME_ID = "camera"


def x264_options(keyint: int) -> dict[str, str]:
    return {"tune": "zerolatency", "preset": "ultrafast",
            "x264-params": f"keyint={keyint}:min-keyint={keyint}:scenecut=0:bframes=0:"
                           "repeat-headers=1"}


@dataclass(frozen=True)
class VideoConfig:
    zenoh_name: str | None = None
    """Publish on Zenoh key ``video/<zenoh_name>/stream`` (None: not on Zenoh)."""
    rtp_url: str | None = None
    """Send RTP/H.264 to ``udp://HOST:PORT`` (None: no RTP)."""
    sdp_path: str | None = None
    """Write the RTP stream's SDP here (needs ``rtp_url``); ``-``: print it on start."""
    keyint: int = KEYINT
    rtsp: str | None = None
    """Serve the camera over RTSP: ``PORT`` or ``rtsp://HOST:PORT/NAME``
    (``firmware_emulator.rtsp``; None: no RTSP server)."""

    def __post_init__(self) -> None:
        if self.zenoh_name is not None:
            cv.stream_key(self.zenoh_name)  # ContractError (a ValueError) on a bad name
        if self.rtp_url is not None:
            parse_udp_url(self.rtp_url)
        if self.rtsp is not None:
            rtsp_messages.parse_rtsp_option(self.rtsp)
        if self.sdp_path is not None and self.rtp_url is None:
            raise ValueError("--video-sdp needs --video-rtp")
        if not 1 <= self.keyint <= 250:
            raise ValueError("the key frame interval must lie in [1, 250] frames")

    @property
    def enabled(self) -> bool:
        return self.zenoh_name is not None or self.rtp_url is not None \
            or self.rtsp is not None

    def with_zenoh(self, name: str) -> VideoConfig:
        """The same, also publishing on ``video/<name>/stream`` (``--blueos`` uses this)."""
        return replace(self, zenoh_name=name)


def parse_udp_url(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` (an IPv4 address or a host name) -> (host, port)."""
    scheme, sep, rest = url.partition("://")
    host, colon, port_text = rest.rpartition(":")
    if scheme != "udp" or not sep or not colon or not host or "/" in rest:
        raise ValueError(f"video RTP address must be udp://HOST:PORT, got {url!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"bad port in video RTP address {url!r}") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"port out of range in video RTP address {url!r}")
    return host, port


def nal_units(access_unit: bytes) -> list[bytes]:
    """The NAL units of an Annex B access unit, without their start codes."""
    out, i, n = [], 0, len(access_unit)
    starts = []
    while True:
        j = access_unit.find(b"\x00\x00\x01", i)
        if j < 0:
            break
        starts.append(j + 3)
        i = j + 3
    for k, s in enumerate(starts):
        end = starts[k + 1] - 3 if k + 1 < len(starts) else n
        unit = access_unit[s:end]
        out.append(unit.rstrip(b"\x00") if k + 1 < len(starts) else unit)
    return [u for u in out if u]


def sdp_text(host: str, port: int, sps: bytes | None, pps: bytes | None,
             rate_hz: float, control: str | None = None) -> str:
    """The session description of the RTP stream (RFC 4566, RFC 6184); with ``control``
    (RTSP's DESCRIBE), the track's ``a=control`` URL, relative to the Content-Base."""
    try:
        family = "IP6" if ipaddress.ip_address(host).version == 6 else "IP4"
    except ValueError:
        family = "IP4"
    fmtp = "packetization-mode=1"
    if sps and pps and len(sps) >= 4:
        fmtp += (f";profile-level-id={sps[1:4].hex()};sprop-parameter-sets="
                 f"{base64.b64encode(sps).decode()},{base64.b64encode(pps).decode()}")
    return ("v=0\r\n"
            f"o=- 0 0 IN {family} {host}\r\n"
            "s=garbi-emulator camera\r\n"
            f"c=IN {family} {host}\r\n"
            "t=0 0\r\n"
            + ("a=control:*\r\n" if control else "")
            + f"m=video {port} RTP/AVP {PAYLOAD_TYPE}\r\n"
            f"a=rtpmap:{PAYLOAD_TYPE} H264/{RTP_CLOCK_HZ}\r\n"
            f"a=fmtp:{PAYLOAD_TYPE} {fmtp}\r\n"
            f"a=framerate:{rate_hz:g}\r\n"
            + (f"a=control:{control}\r\n" if control else ""))


def _configure(ctx, width: int, height: int, rate: Fraction, keyint: int) -> None:
    ctx.width, ctx.height, ctx.pix_fmt = width, height, "yuv420p"
    ctx.time_base = 1 / rate
    ctx.framerate = rate
    ctx.thread_count = 1  # one frame in flight: no frame-threading delay
    ctx.options = x264_options(keyint)


class H264Encoder:
    """libx264 through PyAV; ``encode`` returns each frame's access unit at once (zero
    latency: no look-ahead, no B-frames)."""

    def __init__(self, width: int, height: int, rate_hz: float, keyint: int = KEYINT,
                 ctx=None):
        self.rate = Fraction(rate_hz).limit_denominator(1000)
        if ctx is None:
            ctx = av.CodecContext.create("libx264", "w")
        _configure(ctx, width, height, self.rate, keyint)
        self.ctx = ctx
        self.index = 0

    def encode(self, bgr: np.ndarray) -> list:
        """The packets (PyAV ``Packet``) of one BGR frame."""
        frame = av.VideoFrame.from_ndarray(bgr, format="bgr24")
        frame.pts = self.index
        self.index += 1
        return list(self.ctx.encode(frame))


def parameter_sets(width: int, height: int, rate_hz: float, keyint: int) -> tuple[bytes, bytes]:
    """SPS and PPS of this encoder set-up, from a probe encode of one grey frame."""
    probe = H264Encoder(width, height, rate_hz, keyint)
    packets = probe.encode(np.full((height, width, 3), 128, np.uint8))
    sps = pps = b""
    for unit in nal_units(b"".join(bytes(p) for p in packets)):
        kind = unit[0] & 0x1F
        if kind == 7 and not sps:
            sps = unit
        elif kind == 8 and not pps:
            pps = unit
    return sps, pps


def write_atomically(path: str, text: str) -> None:
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent or ".", prefix=f".{target.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class VideoOutputs:
    """The encoder and its sinks. ``frame`` is called with every published camera frame."""

    def __init__(self, config: VideoConfig, camera: CameraParams, session, seed: int = 0):
        self.config = config
        w, h, rate = camera.image_width_px, camera.image_height_px, camera.frame_rate_hz
        self.width, self.height = w, h
        self.frames_encoded = 0
        self.bytes_encoded = 0
        self.key_frames = 0
        self.zenoh_sent = 0
        self.rtp_sent = 0
        self.errors = 0
        self.encode_ns = 0
        self.sdp: str | None = None
        self._told: set[str] = set()
        self.key = None
        self._publisher = None
        self._container = None
        self._stream = None
        self.rtsp = None
        """The RTSP server (``firmware_emulator.rtsp.RtspServer``), with ``config.rtsp``."""
        try:
            if config.rtsp is not None:
                host, port, name = rtsp_messages.parse_rtsp_option(config.rtsp)
                sps, pps = parameter_sets(w, h, rate, config.keyint)
                self.rtsp = rtsp_server.RtspServer(host, port, name, sdp_text(
                    "0.0.0.0", 0, sps, pps, rate, control=rtsp_messages.TRACK), seed=seed)
            if config.rtp_url is not None:
                host, port = parse_udp_url(config.rtp_url)
                sps, pps = parameter_sets(w, h, rate, config.keyint)
                self.sdp = sdp_text(host, port, sps, pps, rate)
                if config.sdp_path not in (None, "-"):
                    try:
                        write_atomically(config.sdp_path, self.sdp)
                    except OSError as exc:
                        raise ValueError(f"cannot write SDP {config.sdp_path}: "
                                         f"{exc.strerror}") from None
                try:
                    self._container = av.open(f"rtp://{host}:{port}", "w", format="rtp")
                except (av.error.FFmpegError, OSError) as exc:
                    raise ValueError(f"cannot open RTP output {config.rtp_url}: {exc}") \
                        from None
                self._stream = self._container.add_stream("libx264", rate=Fraction(rate))
                self.encoder = H264Encoder(w, h, rate, config.keyint,
                                           self._stream.codec_context)
            else:
                self.encoder = H264Encoder(w, h, rate, config.keyint)
            if config.zenoh_name is not None:
                self.key = cv.stream_key(config.zenoh_name)
                self._publisher = session.declare_publisher(
                    self.key, encoding=zenoh.Encoding(cv.ZENOH_ENCODING),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.REAL_TIME, express=True)
        except BaseException:
            self.close()
            raise

    def frame(self, bgr: np.ndarray, attachment: FrameAttachment) -> None:
        t0 = time.perf_counter_ns()
        try:
            packets = self.encoder.encode(bgr)
        except (av.error.FFmpegError, ValueError) as exc:
            self._error("encoding a video frame", exc)
            return
        self.encode_ns += time.perf_counter_ns() - t0
        for packet in packets:
            data = bytes(packet)
            self.frames_encoded += 1
            self.bytes_encoded += len(data)
            self.key_frames += int(packet.is_keyframe)
            if self._publisher is not None:
                sample = cv.CompressedVideo(attachment.wall_time_ns, FRAME_ID, data, cv.H264)
                try:
                    self._publisher.put(sample.to_cdr())
                    self.zenoh_sent += 1
                except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
                    self._error(f"publishing {self.key}", exc)
            if self.rtsp is not None and self.rtsp.playing:
                self.rtsp.send(nal_units(data), packet.is_keyframe, time.monotonic_ns())
            if self._container is not None:
                try:
                    self._container.mux(packet)
                    self.rtp_sent += 1
                except (av.error.FFmpegError, OSError) as exc:
                    self._error(f"sending RTP to {self.config.rtp_url}", exc)

    def _error(self, where: str, exc: BaseException) -> None:
        """A failure to encode or send: counted; told once per kind (one line)."""
        self.errors += 1
        if where not in self._told:
            self._told.add(where)
            sys.stderr.write(f"garbi-emulator: video: error while {where}: "
                             f"{type(exc).__name__}: {exc} (counted, not told again)\n")

    def describe(self) -> str:
        parts = []
        if self.key is not None:
            parts.append(f"H.264 on Zenoh {self.key}")
        if self.config.rtp_url is not None:
            path = self.config.sdp_path
            sdp = f" (SDP {'below' if path == '-' else path})" if path else ""
            parts.append(f"RTP/H.264 to {self.config.rtp_url}{sdp}")
        if self.rtsp is not None:
            parts.append(f"RTSP at {self.rtsp.url}")
        return " and ".join(parts)

    def stats(self) -> dict:
        n = self.frames_encoded
        return {"frames_encoded": n, "key_frames": self.key_frames,
                "bytes_encoded": self.bytes_encoded, "zenoh_sent": self.zenoh_sent,
                "rtp_sent": self.rtp_sent, "errors": self.errors,
                "encode_ms_mean": self.encode_ns / n / 1e6 if n else None,
                **({"rtsp": self.rtsp.stats()} if self.rtsp is not None else {})}

    def close(self) -> None:
        if self.rtsp is not None:
            self.rtsp.close()
            self.rtsp = None
        if self._publisher is not None:
            try:
                self._publisher.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
            self._publisher = None
        if self._container is not None:
            try:
                self._container.close()
            except (av.error.FFmpegError, OSError):
                pass
            self._container = None

