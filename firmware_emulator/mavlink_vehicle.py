"""GARBI as a MAVLink 2 vehicle: endpoints, robust parsing, signing, and the messages.

Each ``--mavlink`` URL is one :class:`Link` built by ``pymavlink.mavutil`` (udpin:,
udpout:, udp:, udpbcast:, tcpin:, tcp:). The emulator reads the raw bytes itself and
feeds them to a MAVLink 2 parser of the ``ardupilotmega`` dialect with robust parsing, one
UDP datagram at a time, so a malformed or truncated datagram is counted and dropped without
touching the next one, and nothing a peer sends can raise out of the parser.

Signing (``--signing-key FILE``): the file holds the 32-byte secret key, or else a
passphrase whose SHA-256 is the key (as MAVProxy's ``signing setup``). Then every outgoing
message is signed with a timestamp taken from the wall clock (units of 10 us since
2015-01-01), and every incoming message must carry a valid signature with a timestamp newer
than the last one of its (link id, system, component) stream; a stream's first message may
be at most 60 s old. Unsigned, wrongly signed and replayed messages are dropped and
counted. pymavlink's own check records a stream's timestamp before it verifies the
signature, which would let a forged packet lock out the real sender, so the check here
verifies the signature first.

Error counters (SYS_STATUS): ``errors_comm`` = everything rejected; ``errors_count1`` =
malformed/truncated/unknown datagrams; ``errors_count2`` = unsigned; ``errors_count3`` =
bad signature or replay; ``errors_count4`` = well-formed messages with invalid content
(e.g. an INT16_MAX "invalid" MANUAL_CONTROL axis, a NaN command parameter).
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import math
import os
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ["MAVLINK20"] = "1"  # before pymavlink: see FIELD-NOTES.md

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

SIGNING_EPOCH_S = 1420070400
"""MAVLink signing timestamps count 10 us units from 2015-01-01T00:00:00Z."""

SUPPORTED_SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcpin:", "tcp:")

INT16_MAX = 32767

# telemetry streams (sim-time scheduled) and their default intervals [us]
DEFAULT_INTERVALS_US = {
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000,
    mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
}
HEARTBEAT_INTERVAL_S = 1.0


class LinkError(Exception):
    """A --mavlink endpoint could not be opened (bad URL, port in use, ...)."""


def signing_timestamp_now() -> int:
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


def load_signing_key(path: str) -> bytes:
    """32 raw bytes, or sha256(passphrase) for any other content (whitespace stripped)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read signing key {path}: {exc.strerror}") from exc
    if len(data) == 32:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError as exc:
        raise ValueError(f"signing key {path} is neither 32 raw bytes nor a text "
                         "passphrase") from exc
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


@dataclass
class LinkCounters:
    messages: int = 0
    malformed: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    invalid: int = 0

    @property
    def rejected(self) -> int:
        return (self.malformed + self.unsigned + self.bad_signature + self.replayed
                + self.invalid)


def _check_udp_port_free(address: str) -> None:
    host, _, port = address.rpartition(":")
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, int(port)))
    except OSError as exc:
        raise LinkError(f"cannot bind UDP {host}:{port}: {exc.strerror}") from exc
    finally:
        probe.close()


@dataclass
class Link:
    """One MAVLink endpoint with its own parser, sequence numbers, signing state and
    message rates."""

    url: str
    link_id: int
    sysid: int
    compid: int
    key: bytes | None = None
    intervals_us: dict[int, int] = field(default_factory=lambda: dict(DEFAULT_INTERVALS_US))
    next_due_us: dict[int, int] = field(default_factory=dict)
    counters: LinkCounters = field(default_factory=LinkCounters)

    def __post_init__(self) -> None:
        if not self.url.startswith(SUPPORTED_SCHEMES):
            raise LinkError(f"unsupported MAVLink URL {self.url!r}; use one of "
                            f"{', '.join(s + 'HOST:PORT' for s in SUPPORTED_SCHEMES)}")
        address = self.url.split(":", 1)[1]
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise LinkError(f"bad MAVLink URL {self.url!r}: expected HOST:PORT")
        self.stream = self.url.startswith(("tcp:", "tcpin:"))
        if self.url.startswith(("udpin:", "udp:")):
            _check_udp_port_free(address)
        try:
            self.conn = mavutil.mavlink_connection(self.url, source_system=self.sysid,
                                                   source_component=self.compid,
                                                   retries=1)
        except (OSError, ValueError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            raise LinkError(f"cannot open MAVLink {self.url}: {reason}") from exc
        # our own MAVLink 2 parser/packer, whatever pymavlink's global dialect state is
        self.mav = mavlink2.MAVLink(self.conn, srcSystem=self.sysid, srcComponent=self.compid)
        self.mav.robust_parsing = True
        self.conn.mav = self.mav
        if self.key is not None:
            self.mav.signing.secret_key = self.key
            self.mav.signing.link_id = self.link_id & 0xFF
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
            self.mav.check_signature = self._check_signature  # instance override
        self.closed = False

    # --------------------------------------------------------------- transport
    def fileno(self) -> int | None:
        return None if self.closed else self.conn.fd

    @property
    def bound_address(self) -> tuple[str, int] | None:
        sock = getattr(self.conn, "listen", None) or getattr(self.conn, "port", None)
        try:
            return sock.getsockname() if sock is not None else None
        except OSError:
            return None

    def read(self) -> list:
        """Read what is waiting and return the valid messages; count everything bad."""
        if self.closed:
            return []
        conn = self.conn
        try:
            if self.url.startswith("tcp:"):
                data = conn.port.recv(4096)  # not conn.recv: it prints and retries on EOF
                if not data:
                    self._peer_gone()
                    return []
                good, bad = self._parse(data)
                self.counters.malformed += bad
                return good
            if self.stream:
                had_peer = getattr(conn, "port", None) is not None
                data = conn.recv(4096)
                if not data and had_peer:
                    self._drop_tcp_client()
                    return []
                if not data:
                    return []
                good, bad = self._parse(data)
                self.counters.malformed += bad
                return good
            out = []
            for _ in range(64):  # drain a burst of datagrams
                data = conn.recv()
                if not data:
                    break
                # a datagram is parsed on its own: a truncated packet cannot eat the next
                self._reset_parser()
                good, bad = self._parse(data)
                if bad or self.mav.buf_len() > 0:
                    self.counters.malformed += 1  # one count per bad datagram
                self._reset_parser()
                out.extend(good)
            return out
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                return []
            if self.url.startswith("tcpin:"):
                self._drop_tcp_client()
            elif self.url.startswith("tcp:"):
                self._peer_gone()
            return []  # a UDP error (e.g. ICMP): nothing to read now

    def _peer_gone(self) -> None:
        sys.stderr.write(f"garbi-emulator: MAVLink {self.url}: connection closed by the peer; "
                         "link dropped\n")
        self.close()

    def _drop_tcp_client(self) -> None:
        conn = self.conn
        try:
            conn.port.close()
        except OSError:
            pass
        conn.port = None
        conn.fd = conn.listen.fileno()
        self._reset_parser()

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def _parse(self, data: bytes) -> tuple[list, int]:
        """(valid messages, number of malformed or unknown packets) in ``data``.
        Signature failures are counted here or in :meth:`_check_signature`."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a peer's bytes must never stop the vehicle
            self._reset_parser()
            return [], 1
        good, bad = [], 0
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                if getattr(m, "reason", "") == "Invalid signature":
                    raw = bytes(m.data)
                    signed = len(raw) > 2 and raw[0] == 0xFD and raw[2] & 0x01
                    if not signed:  # signed failures were counted by _check_signature
                        self.counters.unsigned += 1
                else:
                    bad += 1
            elif kind.startswith("UNKNOWN"):
                bad += 1
            else:
                self.counters.messages += 1
                good.append(m)
        return good, bad

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        signing = self.mav.signing
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self.counters.bad_signature += 1
            return False
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        timestamp = tlow | (thigh << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            self.counters.replayed += 1
            return False
        if last is None and timestamp + 6_000_000 < max(signing.timestamp,
                                                        signing_timestamp_now()):
            self.counters.replayed += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    def send(self, msg) -> None:
        if self.closed:
            return
        if self.key is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp,
                                             signing_timestamp_now())
        try:
            self.mav.send(msg)
        except OSError:
            pass

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.conn.close()
            except OSError:
                pass


class MavlinkVehicle:
    """The vehicle's MAVLink side: decodes requests into calls on the emulator and encodes
    its state into telemetry. ``emu`` is a :class:`firmware_emulator.emulator.Emulator`."""

    def __init__(self, emu, urls: list[str], sysid: int, compid: int, gcs_sysid: int,
                 key: bytes | None):
        self.emu = emu
        self.sysid, self.compid, self.gcs_sysid = sysid, compid, gcs_sysid
        self.links: list[Link] = []
        try:
            for i, url in enumerate(urls):
                self.links.append(Link(url, i, sysid, compid, key))
        except LinkError:
            self.close()
            raise
        self.mav = self.links[0].mav if self.links else mavlink2.MAVLink(None, sysid, compid)
        self.boot_mono_ns = time.monotonic_ns()

    # ------------------------------------------------------------------ input
    def handle_readable(self, link: Link, now_s: float) -> None:
        for msg in link.read():
            try:
                self._dispatch(link, msg, now_s)
            except Exception:  # noqa: BLE001 - one bad message must not stop the vehicle
                link.counters.invalid += 1

    def _dispatch(self, link: Link, msg, now_s: float) -> None:
        src = msg.get_srcSystem()
        if src == self.sysid and msg.get_srcComponent() == self.compid:
            return  # our own echo
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if src == self.gcs_sysid:
                self.emu.gcs_heartbeat(now_s)
        elif kind == "MANUAL_CONTROL":
            if msg.target != self.sysid or src != self.gcs_sysid:
                return
            if INT16_MAX in (msg.x, msg.r):
                link.counters.invalid += 1
                return
            surge = max(-1000, min(1000, msg.x)) / 1000.0
            yaw = max(-1000, min(1000, msg.r)) / 1000.0
            self.emu.manual_control(surge, yaw, now_s)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, self.sysid) or msg.target_component not in (
                    0, self.compid):
                return
            if kind == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                          msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                          float(msg.y), msg.z)
            self._command(link, msg, msg.command, params, now_s)
        elif kind == "PARAM_REQUEST_LIST":
            if msg.target_system in (0, self.sysid):
                for i in range(len(self.emu.params)):
                    link.send(self._param_value(i))
        elif kind == "PARAM_REQUEST_READ":
            if msg.target_system not in (0, self.sysid):
                return
            index = msg.param_index
            if index < 0:
                index = self.emu.params.index_of(msg.param_id)
            if index is not None and 0 <= index < len(self.emu.params):
                link.send(self._param_value(index))
        elif kind == "PARAM_SET":
            if msg.target_system != self.sysid:
                return
            index, error = self.emu.set_param(msg.param_id, msg.param_value)
            if error:
                self.statustext(4, error)
                if index is None:
                    link.counters.invalid += 1
            if index is not None:
                reply = self._param_value(index)
                for each in self.links:  # a change is announced on every link
                    each.send(reply)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                link.send(self.mav.timesync_encode(time.monotonic_ns() - self.boot_mono_ns,
                                                   msg.ts1))

    def _command(self, link: Link, msg, command: int, params, now_s: float) -> None:
        m = mavlink2
        p1, p2 = params[0], params[1]
        result = m.MAV_RESULT_ACCEPTED
        follow_up = None
        notes: list[str] = []  # STATUSTEXT sent after the ACK
        if command == m.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p1) or p1 not in (0.0, 1.0):
                result = m.MAV_RESULT_DENIED
                link.counters.invalid += 1
                notes.append("Arm: param1 must be 1 (arm) or 0 (disarm)")
            elif p1 == 1.0:
                ok, reason = self.emu.arm(now_s)
                if not ok:
                    result = m.MAV_RESULT_DENIED
                    notes.append(reason)
            else:
                self.emu.disarm("Disarmed by command")
        elif command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p1) if math.isfinite(p1) else -1
            if msg_id not in DEFAULT_INTERVALS_US or not math.isfinite(p2):
                result = m.MAV_RESULT_UNSUPPORTED if math.isfinite(p2) else m.MAV_RESULT_DENIED
            elif p2 == 0:
                link.intervals_us[msg_id] = DEFAULT_INTERVALS_US[msg_id]
            elif p2 < 0:
                link.intervals_us[msg_id] = -1
            else:
                link.intervals_us[msg_id] = int(p2)
            link.next_due_us.pop(msg_id, None)
        elif command == m.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p1) if math.isfinite(p1) else -1
            if msg_id in DEFAULT_INTERVALS_US:
                follow_up = self.mav.message_interval_encode(msg_id, link.intervals_us[msg_id])
            elif msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
                follow_up = self.mav.message_interval_encode(
                    msg_id, int(HEARTBEAT_INTERVAL_S * 1e6))
            else:
                follow_up = self.mav.message_interval_encode(max(0, min(msg_id, 65535)), 0)
        elif command in (m.MAV_CMD_REQUEST_MESSAGE, m.MAV_CMD_REQUEST_CAMERA_INFORMATION,
                         m.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION,
                         m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if command == m.MAV_CMD_REQUEST_MESSAGE:
                msg_id = int(p1) if math.isfinite(p1) else -1
            else:
                msg_id = {m.MAV_CMD_REQUEST_CAMERA_INFORMATION:
                          m.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                          m.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION:
                          m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
                          m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                          m.MAVLINK_MSG_ID_AUTOPILOT_VERSION}[command]
            follow_up = self.message_by_id(msg_id)
            if follow_up is None:
                result = m.MAV_RESULT_UNSUPPORTED
        else:
            result = m.MAV_RESULT_UNSUPPORTED
        link.send(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent()))
        if follow_up is not None:
            link.send(follow_up)
        for text in notes:
            self.statustext(4, text)

    # ----------------------------------------------------------------- output
    def broadcast(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.broadcast(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def send_heartbeat(self) -> None:
        self.broadcast(self.heartbeat())

    def heartbeat(self):
        m = mavlink2
        arming = self.emu.arming
        base_mode = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if arming.armed:
            base_mode |= m.MAV_MODE_FLAG_SAFETY_ARMED
        status = {"standby": m.MAV_STATE_STANDBY, "active": m.MAV_STATE_ACTIVE,
                  "critical": m.MAV_STATE_CRITICAL}[arming.status]
        custom_mode = 19  # ArduSub MANUAL
        return self.mav.heartbeat_encode(m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         base_mode, custom_mode, status, 3)

    def _param_value(self, index: int):
        table = self.emu.params
        d = table.defs[index]
        return self.mav.param_value_encode(d.name.encode("ascii"), table.value(index),
                                           d.param_type, len(table), index)

    def telemetry(self, time_us: int) -> None:
        """Send the streams due at simulated time ``time_us`` on every link."""
        cache: dict[int, object] = {}
        for link in self.links:
            for msg_id, interval in link.intervals_us.items():
                if interval <= 0:
                    continue
                due = link.next_due_us.get(msg_id)
                if due is not None and time_us < due:
                    continue
                nxt = (due if due is not None else time_us) + interval
                link.next_due_us[msg_id] = nxt if nxt > time_us else time_us + interval
                if msg_id not in cache:
                    cache[msg_id] = self.message_by_id(msg_id)
                link.send(cache[msg_id])

    def reset_schedules(self) -> None:
        for link in self.links:
            link.next_due_us.clear()

    def message_by_id(self, msg_id: int):
        m, emu = mavlink2, self.emu
        sim = emu.sim
        boot_ms = sim.time_us // 1000
        v = sim.vehicle
        if msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id == m.MAVLINK_MSG_ID_ATTITUDE:
            return self.mav.attitude_encode(boot_ms, 0.0, 0.0, v.heading_rad, 0.0, 0.0,
                                            v.yaw_rate_rps)
        if msg_id == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return self.mav.local_position_ned_encode(
                boot_ms, v.x_m, v.y_m, 0.0, v.surge_mps * math.cos(v.heading_rad),
                v.surge_mps * math.sin(v.heading_rad), 0.0)
        if msg_id == m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            port, stbd = sim.thruster_fractions()
            pwm = [int(round(1500 + 400 * f)) for f in (port, stbd)]
            return self.mav.servo_output_raw_encode(sim.time_us & 0xFFFFFFFF, 0, pwm[0], pwm[1],
                                                    1500, 1500, 1500, 0, 0, 0)
        if msg_id == m.MAVLINK_MSG_ID_SYS_STATUS:
            c = [link.counters for link in self.links]
            total = sum(x.rejected for x in c)
            sensors = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                       | m.MAV_SYS_STATUS_SENSOR_RC_RECEIVER)
            return self.mav.sys_status_encode(
                sensors, sensors, sensors, 0, 16000, -1, -1, 0,
                min(total, 65535),
                min(sum(x.malformed for x in c), 65535),
                min(sum(x.unsigned for x in c), 65535),
                min(sum(x.bad_signature + x.replayed for x in c), 65535),
                min(sum(x.invalid for x in c), 65535))
        if msg_id == m.MAVLINK_MSG_ID_SYSTEM_TIME:
            return self.mav.system_time_encode(time.time_ns() // 1000, boot_ms & 0xFFFFFFFF)
        if msg_id == m.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            return self._camera_information()
        if msg_id == m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION:
            return self._video_stream_information()
        if msg_id == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.mav.autopilot_version_encode(
                m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, 0, 0, 0, 0, [0] * 8, [0] * 8,
                [0] * 8, 0, 0, 0)
        if msg_id == m.MAVLINK_MSG_ID_TIMESYNC:
            return None
        return None

    # camera: a nominal 1/4" sensor, 3.6 mm wide, gives the focal length in mm
    SENSOR_WIDTH_MM = 3.6

    def _camera_information(self):
        cam = self.emu.sim.nominal.camera
        pitch_mm = self.SENSOR_WIDTH_MM / cam.image_width_px
        return self.mav.camera_information_encode(
            self.emu.sim.time_us // 1000, list(b"GARBI-HIL".ljust(32, b"\0")),
            list(b"emulated forward camera".ljust(32, b"\0")), 0,
            cam.focal_length_px * pitch_mm, self.SENSOR_WIDTH_MM,
            cam.image_height_px * pitch_mm, cam.image_width_px, cam.image_height_px, 0,
            mavlink2.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM, 0,
            f"zenoh:{self.emu.zenoh_prefix}camera/info".encode()[:140])

    def _video_stream_information(self):
        cam = self.emu.sim.nominal.camera
        key = f"{self.emu.zenoh_prefix}camera/image"
        return self.mav.video_stream_information_encode(
            1, 1, mavlink2.VIDEO_STREAM_TYPE_TCP_MPEG, mavlink2.VIDEO_STREAM_STATUS_FLAGS_RUNNING,
            cam.frame_rate_hz, cam.image_width_px, cam.image_height_px, 0, 0,
            int(round(cam.horizontal_fov_deg)), key.encode()[:32],
            f"zenoh:{key}".encode()[:160], mavlink2.VIDEO_STREAM_ENCODING_UNKNOWN)

    def close(self) -> None:
        for link in self.links:
            link.close()
