"""The emulator's RTSP server (``--rtsp``) against FFmpeg's RTSP client (through PyAV), over
TCP (interleaved) and UDP at once, and against hostile clients: garbage, huge headers, slow
requests, silence, a client that never reads, too many connections, requests out of place.
Real sockets on 127.0.0.1; the hostile clients must never cost the good client its frames
nor hold the emulator's loop."""

from __future__ import annotations

import socket
import threading
import time

import av
import pytest
from _emulator_harness import InProcessEmulator, free_port, gcs_heartbeat, mav_client, pump
from pymavlink import mavutil

from firmware_emulator.rtsp import RtspLimits
from firmware_emulator.rtsp_messages import (
    DEFAULT_NAME,
    choose_transport,
    parse_rtsp_option,
    rtp_payloads,
)
from firmware_emulator.video import VideoConfig

m = mavutil.mavlink


class RtspReader(threading.Thread):
    """FFmpeg's RTSP client reading and decoding until told to stop."""

    def __init__(self, url: str, transport: str):
        super().__init__(daemon=True)
        self.url, self.transport = url, transport
        self.frames: list[tuple[int, int, bool]] = []
        self.error: str | None = None
        self.opened = threading.Event()
        self.stop = threading.Event()

    def run(self) -> None:
        try:
            container = av.open(self.url, options={"rtsp_transport": self.transport},
                                timeout=(15.0, 3.0))
        except av.error.FFmpegError as exc:
            self.error = str(exc)
            return
        self.opened.set()
        try:
            for packet in container.demux(container.streams.video[0]):
                for frame in packet.decode():
                    self.frames.append((frame.width, frame.height, frame.key_frame))
                if self.stop.is_set():
                    break
        except av.error.FFmpegError as exc:
            self.error = str(exc)
        finally:
            container.close()


def rtsp_emulator(port: int, name: str = "cam") -> InProcessEmulator:
    return InProcessEmulator(video=VideoConfig(rtsp=f"rtsp://127.0.0.1:{port}/{name}"))


def run_until(emu: InProcessEmulator, done, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end and not done():
        emu.run(0.1)


def session_sent(server, transport: str) -> int:
    rows = [s for s in server.stats()["sessions_open"] if s["transport"] == transport]
    assert len(rows) == 1, server.stats()
    return rows[0]["frames_sent"]


def test_ffmpeg_plays_the_rtsp_stream_over_tcp_and_udp_at_once():
    port = free_port()
    with rtsp_emulator(port) as emu:
        server = emu.emu.video.rtsp
        url = f"rtsp://127.0.0.1:{port}/cam"
        assert server.url == url
        readers = [RtspReader(url, "tcp"), RtspReader(url, "udp")]
        for r in readers:
            r.start()
        try:
            run_until(emu, lambda: all(r.opened.is_set() or not r.is_alive() for r in readers),
                      30.0)
            assert all(r.opened.is_set() for r in readers), [r.error for r in readers]
            emu.run(5.0)
            sent = {r.transport: session_sent(server, r.transport) for r in readers}
            # the frames sent so far reach the readers (the loop keeps going meanwhile)
            run_until(emu, lambda: all(len(r.frames) >= sent[r.transport] for r in readers),
                      10.0)
        finally:
            for r in readers:
                r.stop.set()
            emu.run(0.5)
            for r in readers:
                r.join(10.0)
        stats = server.stats()
    for r in readers:
        n = sent[r.transport]
        assert n >= 40, (r.transport, n)  # 12.5 Hz for 5 s, on a loaded machine
        assert len(r.frames) >= 0.95 * n, (r.transport, len(r.frames), n, r.error)
        assert all((w, h) == (320, 240) for w, h, _ in r.frames)
        assert r.frames[0][2], "a client starts at a key frame"
    assert stats["plays"] == 2 and stats["bad_requests"] == 0
    assert stats["frames_dropped_slow_client"] == 0


# ------------------------------------------------------------------ a raw client
class Raw:
    """A plain TCP client speaking RTSP by hand."""

    def __init__(self, port: int, rcvbuf: int | None = None):
        self.sock = socket.socket()
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(5.0)
        self.sock.connect(("127.0.0.1", port))
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def request(self, method: str, url: str, cseq: int, *headers: str) -> tuple[str, dict]:
        head = f"{method} {url} RTSP/1.0\r\nCSeq: {cseq}\r\n" + "".join(
            f"{h}\r\n" for h in headers) + "\r\n"
        self.send(head.encode())
        return self.response()

    def response(self, timeout: float = 5.0) -> tuple[str, dict]:
        """The next response's status line and headers (interleaved data skipped)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while self.buf[:1] == b"$" and len(self.buf) >= 4:
                n = int.from_bytes(self.buf[2:4], "big")
                if len(self.buf) < 4 + n:
                    break
                self.buf = self.buf[4 + n:]
            at = self.buf.find(b"\r\n\r\n")
            if self.buf[:1] != b"$" and at >= 0:
                lines = self.buf[:at].decode().split("\r\n")
                headers = dict(line.split(": ", 1) for line in lines[1:])
                length = int(headers.get("Content-Length", "0"))
                if len(self.buf) >= at + 4 + length:
                    self.buf = self.buf[at + 4 + length:]
                    return lines[0], headers
            chunk = self.sock.recv(65536)
            if not chunk:
                break
            self.buf += chunk
        raise AssertionError(f"no response (have {self.buf[:80]!r})")

    def closed_by_server(self, timeout: float) -> bool:
        """True once the server has closed the connection (what it sent first is read)."""
        self.sock.settimeout(timeout)
        try:
            while self.sock.recv(65536):
                pass
            return True
        except ConnectionResetError:
            return True
        except TimeoutError:
            return False

    def close(self) -> None:
        self.sock.close()


def test_hostile_clients_get_an_error_or_a_counted_drop_and_the_good_client_plays_on():
    port = free_port()
    with rtsp_emulator(port) as emu:
        server = emu.emu.video.rtsp
        server.limits = RtspLimits(max_clients=6, request_timeout_s=2.0, idle_timeout_s=3.0,
                                   stall_timeout_s=3.0, max_buffer_bytes=20_000)
        url = f"rtsp://127.0.0.1:{port}/cam"
        good = RtspReader(url, "tcp")
        good.start()
        run_until(emu, lambda: good.opened.is_set() or not good.is_alive(), 30.0)
        assert good.opened.is_set(), good.error
        seen: dict[str, object] = {}
        failures: list[BaseException] = []

        def attack() -> None:
            try:
                # garbage: a one-line error, then the connection closes
                c = Raw(port)
                c.send(b"\x16\x03\x01\x02\x00 not rtsp at all\r\n\r\n")
                seen["garbage"] = c.response()[0]
                seen["garbage_closed"] = c.closed_by_server(5.0)
                # a header that never ends
                c = Raw(port)
                c.send(b"OPTIONS * RTSP/1.0\r\nCSeq: 1\r\nX-Junk: " + b"a" * 20000)
                seen["huge"] = c.response()[0]
                seen["huge_closed"] = c.closed_by_server(5.0)
                # requests out of place on one connection
                c = Raw(port)
                seen["options"] = c.request("OPTIONS", url, 1)
                seen["not_found"] = c.request("DESCRIBE", "rtsp://127.0.0.1/nothing", 2)[0]
                seen["no_session"] = c.request("PLAY", url, 3, "Session: 1234")[0]
                seen["multicast"] = c.request("SETUP", f"{url}/trackID=0", 4,
                                              "Transport: RTP/AVP;multicast")[0]
                seen["record"] = c.request("RECORD", url, 5)[0]
                c.send(b"OPTIONS * RTSP/2.0\r\nCSeq: 6\r\n\r\n")
                seen["version"] = c.response()[0]
                c.close()
                # requests pipelined as fast as they go, their replies never read
                c = Raw(port, rcvbuf=4096)
                c.sock.settimeout(10.0)
                try:
                    for k in range(20000):
                        c.send(f"OPTIONS * RTSP/1.0\r\nCSeq: {k}\r\n\r\n".encode())
                    seen["flood_closed"] = False
                except OSError:  # reset by the server once its reply queue is full
                    seen["flood_closed"] = True
                c.close()
                # a request sent a byte at a time, never finished; and a silent connection
                slow, silent = Raw(port), Raw(port)
                slow.send(b"OPTIONS * RTSP/1.0\r\n")
                # a client that plays over TCP and never reads
                sink = Raw(port, rcvbuf=4096)
                sink.request("DESCRIBE", url, 1)
                _, h = sink.request("SETUP", f"{url}/trackID=0", 2,
                                    "Transport: RTP/AVP/TCP;unicast;interleaved=0-1")
                sink.request("PLAY", url, 3, f"Session: {h['Session'].split(';')[0]}")
                # fill the server up: the sixth connection is one too many
                extra = [Raw(port) for _ in range(2)]
                seen["busy"] = Raw(port).response()[0]
                seen["slow_closed"] = slow.closed_by_server(6.0)
                seen["silent_closed"] = silent.closed_by_server(6.0)
                # the sink reads nothing until the server has given up on it
                end = time.monotonic() + 30.0
                while server.counts["stalled"] < 2 and time.monotonic() < end:
                    time.sleep(0.1)
                seen["sink_closed"] = sink.closed_by_server(5.0)
                for c in extra:
                    c.close()
            except BaseException as exc:  # noqa: BLE001 - reported by the test
                failures.append(exc)

        attacker = threading.Thread(target=attack, daemon=True)
        first_sent = session_sent(server, "tcp")
        first_decoded = len(good.frames)
        attacker.start()
        run_until(emu, lambda: not attacker.is_alive(), 60.0)
        emu.run(1.0)
        sent = session_sent(server, "tcp") - first_sent
        run_until(emu, lambda: len(good.frames) - first_decoded >= sent, 10.0)
        good.stop.set()
        emu.run(0.5)
        good.join(10.0)
        stats = server.stats()
        lateness = emu.emu.stats()["tick_lateness_ms"]
    assert not failures, failures
    assert seen["garbage"] == "RTSP/1.0 400 Bad Request" and seen["garbage_closed"]
    assert seen["huge"] == "RTSP/1.0 400 Bad Request" and seen["huge_closed"]
    status, headers = seen["options"]
    assert status == "RTSP/1.0 200 OK" and "GET_PARAMETER" in headers["Public"]
    assert seen["not_found"] == "RTSP/1.0 404 Not Found"
    assert seen["no_session"] == "RTSP/1.0 454 Session Not Found"
    assert seen["multicast"] == "RTSP/1.0 461 Unsupported Transport"
    assert seen["record"] == "RTSP/1.0 501 Not Implemented"
    assert seen["version"] == "RTSP/1.0 505 RTSP Version Not Supported"
    assert seen["busy"] == "RTSP/1.0 503 Service Unavailable"
    assert seen["slow_closed"] and seen["silent_closed"] and seen["sink_closed"]
    assert seen["flood_closed"]
    assert stats["refused_busy"] >= 1 and stats["bad_requests"] >= 3
    assert stats["timeouts"] >= 2 and stats["stalled"] == 2, stats
    assert stats["frames_dropped_slow_client"] > 0
    # the good client lost nothing to them, and the loop was never held for seconds
    assert sent >= 60, sent
    assert len(good.frames) - first_decoded >= 0.95 * sent, (len(good.frames), sent)
    assert lateness["max"] < 2000.0, lateness


def test_the_camera_component_points_ground_stations_at_the_rtsp_server():
    port = free_port()
    with rtsp_emulator(port) as emu:
        gcs = mav_client(emu.mav_port)
        hb = pump(emu, gcs, "HEARTBEAT", 5.0, each=lambda: gcs_heartbeat(gcs))
        assert hb is not None
        gcs.mav.command_long_send(1, 100, m.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, 0,
                                  1, 0, 0, 0, 0, 0, 0)
        info = pump(emu, gcs, "VIDEO_STREAM_INFORMATION", 5.0)
        gcs.close()
    assert info is not None and info.get_srcComponent() == 100
    assert info.uri == f"rtsp://127.0.0.1:{port}/cam"
    assert info.type == m.VIDEO_STREAM_TYPE_RTSP
    assert info.encoding == m.VIDEO_STREAM_ENCODING_H264


def test_rtsp_option_and_transport_parsing():
    assert parse_rtsp_option("8554") == ("127.0.0.1", 8554, DEFAULT_NAME)
    assert parse_rtsp_option("rtsp://0.0.0.0:0/cam") == ("0.0.0.0", 0, "cam")
    for bad in ("rtsp://host/cam", "http://h:1/x", "rtsp://h:99999/x", "rtsp://h:1/a/b c"):
        with pytest.raises(ValueError):
            parse_rtsp_option(bad)
    assert choose_transport("RTP/AVP/TCP;unicast;interleaved=2-3") == ("tcp", (2, 3))
    assert choose_transport("RTP/AVP;multicast,RTP/AVP/UDP;unicast;client_port=5000-5001") \
        == ("udp", (5000, 5001))
    assert choose_transport("RTP/AVP;unicast") is None
    # a NAL unit over the payload limit goes as FU-A fragments that rebuild it
    nal = bytes([0x65]) + bytes(range(256)) * 20
    payloads = rtp_payloads([nal], limit=1000)
    assert len(payloads) > 1 and all(len(p) <= 1000 for p in payloads)
    assert payloads[0][1] & 0x80 and payloads[-1][1] & 0x40
    assert bytes([payloads[0][0] & 0xE0 | payloads[0][1] & 0x1F]) + b"".join(
        p[2:] for p in payloads) == nal


def test_a_bad_rtsp_option_or_a_taken_port_is_a_one_line_error(tmp_path):
    import subprocess
    import sys
    busy = socket.create_server(("127.0.0.1", 0))
    try:
        for arg, text in ((f"rtsp://127.0.0.1:{busy.getsockname()[1]}/cam",
                           "cannot serve RTSP on 127.0.0.1"),
                          ("rtsp://127.0.0.1/cam", "--rtsp takes PORT or")):
            done = subprocess.run(
                [sys.executable, "-m", "firmware_emulator", "--mavlink",
                 f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}", "--zenoh-listen",
                 f"tcp/127.0.0.1:{free_port()}", "--rtsp", arg],
                capture_output=True, text=True, timeout=60)
            lines = done.stderr.strip().splitlines()
            assert done.returncode == 2 and len(lines) == 1 and text in lines[0], done.stderr
    finally:
        busy.close()
