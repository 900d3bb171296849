"""GARBI as a MAVLink 2 vehicle: messages in, decisions, replies out.

:class:`MavlinkVehicle` owns the links (:mod:`~firmware_emulator.transport`), the
vehicle-wide signing replay state (:mod:`garbi_hil.link.signing`) and the telemetry
(:mod:`~firmware_emulator.telemetry`), and turns each accepted message into a call on the
emulator. Every message ends with one outcome (handled, ignored, invalid; see
:class:`~firmware_emulator.transport.LinkCounters`); an exception while handling one is
the emulator's own bug: it is counted as ``internal`` and reported through
:mod:`~firmware_emulator.health`, never as the peer's bad input, and the vehicle goes on.

Who may do what (docs/interfaces.md, "Threat model"): anyone on the link may read
(parameters, messages, intervals, TIMESYNC, FTP, home) and disarm; only ``SYSID_MYGCS``
feeds the failsafes and drives (MANUAL_CONTROL, RC_CHANNELS_OVERRIDE), and only it may
change ``SYSID_MYGCS`` and ``SYSID_ENFORCE``; with ``SYSID_ENFORCE = 1`` every other change
(PARAM_SET, arming, modes, message intervals) is the GCS's alone too, as in ArduPilot.
"""

from __future__ import annotations

import itertools

from firmware_emulator import commands
from firmware_emulator.commands import HANDLED, IGNORED, INVALID
from firmware_emulator.host import VehicleHost
from firmware_emulator.instruments import InstrumentSettings
from firmware_emulator.parameters import FRAME_CUSTOM
from firmware_emulator.telemetry import CAMERA_COMPID, Telemetry
from firmware_emulator.transport import Link, LinkError
from garbi_hil.contract import mavlink as contract
from garbi_hil.link import pymavlink_adapter as adapter
from garbi_hil.link import signing

m = adapter.mavlink2

UINT16_MAX = 65535
FTP_ACK, FTP_NAK = 128, 129
FTP_TERMINATE, FTP_RESET, FTP_OPEN_RO = 1, 2, 4
FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10
STATUSTEXT_CHUNK, STATUSTEXT_MAX_CHUNKS = 50, 4
DUPLICATE_WINDOW_S = 1.0
"""A MANUAL_CONTROL with the same sender and sequence number as the last one, within this
long, is the same datagram delivered twice (a duplicating link), not a new command: at the
agent's rates 256 messages (a wrap of the 8-bit sequence) take far longer."""


def rc_fraction(pwm: int) -> float | None:
    """An RC override channel as a fraction of full command; None = leave as it is."""
    if pwm == UINT16_MAX:
        return None
    if pwm == 0:  # released back to the (absent) RC receiver: neutral
        return 0.0
    return contract.pwm_to_fraction(pwm)


class MavlinkVehicle:
    def __init__(self, emu: VehicleHost, urls: list[str], sysid: int, compid: int,
                 gcs_sysid: int, key: bytes | None, health, lockstep: bool = False,
                 video_uri: str = "udp://127.0.0.1:5600"):
        """``video_uri``: the RTP stream the camera component announces."""
        self.emu, self.health = emu, health
        self.sysid, self.compid, self.gcs_sysid = sysid, compid, gcs_sysid
        self.enforce_gcs = 0
        self.key = key
        self.guard = signing.ReplayGuard()
        self.links: list[Link] = []
        try:
            for i, url in enumerate(urls):
                verifier = signing.Verifier(key, self.guard) if key is not None else None
                self.links.append(Link(url, i, sysid, compid, verifier, health.log))
        except LinkError:
            self.close()
            raise
        self.frame_config = FRAME_CUSTOM
        self.telemetry = Telemetry(emu, self.links, sysid, compid, lockstep=lockstep,
                                   settings=InstrumentSettings(video_uri=video_uri))
        self.mav = self.telemetry.mav
        self.camera_packers = [self._camera_packer(link) for link in self.links]
        """Per link, the camera component's (compid 100) own packer: its own sequence
        numbers and signing stream."""
        self._told_not_gcs: set[int] = set()
        """Systems already told that their MANUAL_CONTROL is ignored."""
        self._text_ids = itertools.cycle(range(1, 256))
        self._last_control: tuple[int, int, int, float] | None = None
        """(system, component, sequence, time) of the last MANUAL_CONTROL acted on."""

    def add_link(self, make) -> Link:
        """One more link, opened once start-up has what it needs (MAVLink over Zenoh needs
        the session): ``make(link_id, verifier)``. It gets the vehicle's signing rules and
        replay state, and its own telemetry schedule, as the ``--mavlink`` links."""
        verifier = signing.Verifier(self.key, self.guard) if self.key is not None else None
        link = make(len(self.links), verifier)
        self.links.append(link)
        self.telemetry.streams.add_schedule()
        self.camera_packers.append(self._camera_packer(link))
        return link

    def _camera_packer(self, link: Link):
        mav = adapter.new_parser(link, self.sysid, CAMERA_COMPID)
        if link.verifier is not None:
            adapter.install_signing(mav, link.verifier, link.link_id)
        return mav

    def camera_send(self, link: Link, msg) -> None:
        """Send ``msg`` on ``link`` from the camera component."""
        if link.closed:
            return
        packer = self.camera_packers[link.link_id]
        adapter.before_send(packer, link.verifier)
        packer.send(msg)

    def _duplicate(self, msg, now_s: float) -> bool:
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq())
        last = self._last_control
        self._last_control = (*key, now_s)
        return last is not None and last[:3] == key and now_s - last[3] < DUPLICATE_WINDOW_S

    def may_command(self, src: int) -> bool:
        return not self.enforce_gcs or src == self.gcs_sysid

    # ------------------------------------------------------------------ input
    def handle_readable(self, link: Link, now_s: float) -> None:
        for msg in link.read(now_s):
            self.handle(link, msg, now_s)

    def handle(self, link: Link, msg, now_s: float) -> str:
        """Dispatch one accepted message and count its outcome."""
        c = link.counters
        try:
            outcome = self._dispatch(link, msg, now_s)
        except Exception as exc:  # noqa: BLE001 - our bug: count it, tell it, stay up
            c.internal += 1
            self.health.internal_error(f"handling {msg.get_type()}", exc)
            return "internal"
        if outcome == HANDLED:
            c.handled += 1
        elif outcome == INVALID:
            c.invalid += 1
        else:
            c.ignored += 1
        return outcome

    def _dispatch(self, link: Link, msg, now_s: float) -> str:
        src = msg.get_srcSystem()
        if src == self.sysid and msg.get_srcComponent() == self.compid:
            return IGNORED  # our own echo
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if src != self.gcs_sysid:
                return IGNORED
            self.emu.gcs_heartbeat(now_s)
        elif kind == "MANUAL_CONTROL":
            if msg.target != self.sysid:
                return IGNORED
            if src != self.gcs_sysid:
                self._tell_not_gcs(src)
                return IGNORED
            if contract.AXIS_INVALID in (msg.x, msg.r):
                return INVALID
            if self._duplicate(msg, now_s):
                return IGNORED  # in lockstep it would advance physics a second time
            self.emu.manual_control(contract.field_to_axis(msg.x),
                                    contract.field_to_axis(msg.r), now_s)
        elif kind == "RC_CHANNELS_OVERRIDE":
            if not self._for_us(msg) or src != self.gcs_sysid:
                return IGNORED
            # ArduSub's default RC map: forward (surge) on channel 5, yaw on channel 4
            self.emu.pilot_override(rc_fraction(msg.chan5_raw), rc_fraction(msg.chan4_raw),
                                    now_s)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            camera = (msg.target_system in (0, self.sysid)
                      and msg.target_component == CAMERA_COMPID)
            if not camera and not self._for_us(msg):
                return IGNORED
            if kind == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                          msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x),
                          float(msg.y), msg.z)
            if camera:
                return commands.handle_camera(self, link, msg, msg.command, params)
            return commands.handle(self, link, msg, msg.command, params, now_s)
        elif kind == "REQUEST_DATA_STREAM":
            if msg.target_system not in (0, self.sysid):
                return IGNORED
            if not self.may_command(src):
                self.statustext(4, f"Denied: only the GCS (sysid {self.gcs_sysid}) may "
                                   "command")
            elif not self.telemetry.streams.request_data_stream(
                    link.link_id, msg.req_stream_id, msg.req_message_rate,
                    bool(msg.start_stop)):
                return INVALID
        elif kind == "SET_MODE":
            if msg.target_system != self.sysid:
                return IGNORED
            if not self.may_command(src):
                self.statustext(4, f"Denied: only the GCS (sysid {self.gcs_sysid}) may "
                                   "command")
            elif not msg.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return INVALID
            else:
                ok, reason = self.emu.set_mode(msg.custom_mode)
                if not ok:
                    self.statustext(4, reason)
        elif kind == "PARAM_REQUEST_LIST":
            if msg.target_system not in (0, self.sysid):
                return IGNORED
            for i in range(len(self.emu.params)):
                link.send(self._param_value(i))
        elif kind == "PARAM_REQUEST_READ":
            return self._param_read(link, msg)
        elif kind == "PARAM_SET":
            return self._param_set(msg)
        elif kind == "TIMESYNC":
            if msg.tc1 != 0:
                return IGNORED  # a reply to someone else's request
            link.send(self.mav.timesync_encode(self.emu.uptime_ns(), msg.ts1))
        elif kind == "FILE_TRANSFER_PROTOCOL":
            return self._ftp(link, msg)
        else:
            return IGNORED
        return HANDLED

    def _tell_not_gcs(self, src: int) -> None:
        """Once per system: its MANUAL_CONTROL is dropped, as ArduSub drops it, but said."""
        if src in self._told_not_gcs:
            return
        self._told_not_gcs.add(src)
        self.statustext(4, f"MANUAL_CONTROL sysid {src} ignored: SYSID_MYGCS="
                           f"{self.gcs_sysid}")  # one chunk (50 characters) at most

    def _for_us(self, msg) -> bool:
        return (msg.target_system in (0, self.sysid)
                and msg.target_component in (0, self.compid))

    def _param_read(self, link: Link, msg) -> str:
        if msg.target_system not in (0, self.sysid):
            return IGNORED
        table = self.emu.params
        index = msg.param_index
        if index < 0:
            name = _param_name(msg.param_id)
            index = table.index_of(name) if name is not None else None
        if index is None or not 0 <= index < len(table):
            return IGNORED  # as ArduPilot: no such parameter, no reply
        link.send(self._param_value(index))
        return HANDLED

    def _param_set(self, msg) -> str:
        if msg.target_system != self.sysid:
            return IGNORED
        name = _param_name(msg.param_id)
        if name is None:
            return INVALID
        index, error = self.emu.params.set(name, msg.param_value, msg.get_srcSystem())
        if error:
            self.statustext(4, error)
        if index is None:
            return INVALID
        self.broadcast(self._param_value(index))  # a change (or its refusal) is told to all
        return HANDLED

    def _ftp(self, link: Link, msg) -> str:
        """MAVLink FTP is not served: NAK at once, so a ground station falls back to the
        parameter protocol without waiting for its FTP time-out."""
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (
                0, self.compid):
            return IGNORED
        p = bytes(msg.payload)
        if len(p) < 12:
            return INVALID
        seq, session, opcode = p[0] | p[1] << 8, p[2], p[3]
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2], reply[5] = session, opcode
        if opcode in (FTP_TERMINATE, FTP_RESET):
            reply[3], reply[4] = FTP_ACK, 0
        else:
            reply[3], reply[4] = FTP_NAK, 1
            reply[12] = (FTP_ERR_FILE_NOT_FOUND if opcode == FTP_OPEN_RO
                         else FTP_ERR_UNKNOWN_COMMAND)
        link.send(self.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(),
                                                         msg.get_srcComponent(), reply))
        return HANDLED

    # ----------------------------------------------------------------- output
    def broadcast(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        """To every link; texts over 50 characters go in MAVLink 2 chunks (``id`` > 0)."""
        data = text.encode("ascii", "replace")[:STATUSTEXT_CHUNK * STATUSTEXT_MAX_CHUNKS]
        if len(data) <= STATUSTEXT_CHUNK:
            self.broadcast(self.mav.statustext_encode(severity, data))
            return
        text_id = next(self._text_ids)
        chunks = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")  # a short (here empty) chunk ends the text
        for seq, chunk in enumerate(chunks):
            self.broadcast(self.mav.statustext_encode(severity, chunk, text_id, seq))

    def send_heartbeat(self) -> None:
        """The autopilot's HEARTBEAT, then the camera component's."""
        self.broadcast(self.telemetry.heartbeat())
        camera = self.telemetry.camera_heartbeat()
        for link in self.links:
            self.camera_send(link, camera)

    def _param_value(self, index: int):
        table = self.emu.params
        row = table.rows[index]
        return self.mav.param_value_encode(row.name.encode("ascii"), table.value(index),
                                           row.param_type, len(table), index)

    def close(self) -> None:
        for link in self.links:
            link.close()


def _param_name(param_id) -> str | None:
    """A PARAM_* name as sent (pymavlink gives str, or bytes it could not decode)."""
    if isinstance(param_id, bytes):
        try:
            param_id = param_id.decode("ascii")
        except UnicodeDecodeError:
            return None
    if not isinstance(param_id, str):
        return None
    name = param_id.split("\0", 1)[0]
    return name if name.isascii() and name.isprintable() else None
