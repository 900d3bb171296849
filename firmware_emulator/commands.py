"""COMMAND_LONG / COMMAND_INT: each command answered with a COMMAND_ACK (and what it asked
for). Returns the dispatch outcome (see :class:`firmware_emulator.transport.LinkCounters`).

Commands: ARM_DISARM (param1 exactly 1 or 0; param2 = 2989 forces an arm past the
pre-arm checks, as ArduPilot), DO_SET_MODE (ArduSub custom modes, see
:mod:`~firmware_emulator.modes`), SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL,
REQUEST_MESSAGE, REQUEST_CAMERA_INFORMATION, REQUEST_VIDEO_STREAM_INFORMATION,
REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION; others get UNSUPPORTED. Commands to the
camera component (compid 100) are served by :func:`handle_camera`, from that component.
"""

from __future__ import annotations

import math

from firmware_emulator.host import VehicleHost
from firmware_emulator.streams import message_id
from garbi_hil.link import pymavlink_adapter as adapter

m = adapter.mavlink2

HANDLED, IGNORED, INVALID = "handled", "ignored", "invalid"
FORCE_ARM = 2989.0

REQUESTS = {
    m.MAV_CMD_REQUEST_CAMERA_INFORMATION: m.MAVLINK_MSG_ID_CAMERA_INFORMATION,
    m.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION: m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
    m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    m.MAV_CMD_GET_HOME_POSITION: m.MAVLINK_MSG_ID_HOME_POSITION,
}
CHANGES_STATE = {m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE,
                 m.MAV_CMD_SET_MESSAGE_INTERVAL}
"""Commands that change the vehicle (subject to SYSID_ENFORCE); the others only read."""


def handle(vehicle, link, msg, command: int, params, now_s: float) -> str:
    """Serve one command from ``msg`` on ``link``; ``vehicle`` is the MavlinkVehicle."""
    emu: VehicleHost = vehicle.emu
    tel = vehicle.telemetry
    p1, p2 = params[0], params[1]
    result, result_param2 = m.MAV_RESULT_ACCEPTED, 0
    outcome = HANDLED
    follow_up = None
    notes: list[str] = []  # STATUSTEXT sent after the ACK
    src = msg.get_srcSystem()
    disarm = command == m.MAV_CMD_COMPONENT_ARM_DISARM and p1 == 0.0
    if command in CHANGES_STATE and not disarm and not vehicle.may_command(src):
        result = m.MAV_RESULT_DENIED  # anyone may disarm: it is the safe direction
        notes.append(f"Denied: only the GCS (sysid {vehicle.gcs_sysid}) may command")
    elif command == m.MAV_CMD_COMPONENT_ARM_DISARM:
        if not math.isfinite(p1) or p1 not in (0.0, 1.0):
            result, outcome = m.MAV_RESULT_DENIED, INVALID
            notes.append("Arm: param1 must be 1 (arm) or 0 (disarm)")
        elif p1 == 1.0:
            ok, reason = emu.arm(now_s, force=p2 == FORCE_ARM)
            if not ok:
                result = m.MAV_RESULT_DENIED
                notes.append(reason)
        else:
            emu.disarm("Disarmed by command")
    elif command == m.MAV_CMD_DO_SET_MODE:
        if not math.isfinite(p1) or not int(p1) & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = m.MAV_RESULT_UNSUPPORTED  # only custom (ArduSub) modes
        else:
            ok, reason = emu.set_mode(p2)
            if not ok:
                result = m.MAV_RESULT_FAILED
                notes.append(reason)
    elif command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
        msg_id = message_id(p1)
        if msg_id is None or not math.isfinite(p2):
            result, outcome = m.MAV_RESULT_DENIED, INVALID
        else:
            result, result_param2, note = tel.streams.set_interval(link.link_id, msg_id, p2)
            if result == m.MAV_RESULT_DENIED:
                outcome = INVALID
            if note:
                notes.append(note)
    elif command == m.MAV_CMD_GET_MESSAGE_INTERVAL:
        msg_id = message_id(p1)
        if msg_id is None or msg_id > 0xFFFF:
            result, outcome = m.MAV_RESULT_DENIED, INVALID
        else:
            follow_up = tel.mav.message_interval_encode(
                msg_id, tel.streams.interval(link.link_id, msg_id))
    elif command == m.MAV_CMD_REQUEST_MESSAGE or command in REQUESTS:
        msg_id = message_id(p1) if command == m.MAV_CMD_REQUEST_MESSAGE else REQUESTS[command]
        if msg_id is None:
            result, outcome = m.MAV_RESULT_DENIED, INVALID
        else:
            follow_up = requested(tel, command, msg_id, params)
            if not follow_up:
                result = m.MAV_RESULT_UNSUPPORTED
    else:
        result = m.MAV_RESULT_UNSUPPORTED
    link.send(tel.mav.command_ack_encode(command, result, 0, result_param2, src,
                                         msg.get_srcComponent()))
    if isinstance(follow_up, list):
        for reply in follow_up:
            link.send(reply)
    elif follow_up is not None:
        link.send(follow_up)
    for text in notes:
        vehicle.statustext(4, text)
    return outcome


def requested(tel, command: int, msg_id: int, params) -> list:
    """The messages a REQUEST_MESSAGE (or a legacy REQUEST_* command) asks for. For
    VIDEO_STREAM_INFORMATION the stream id is param2 of REQUEST_MESSAGE, param1 of the
    legacy command; 0 (or absent) means every stream."""
    if msg_id == m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION:
        wanted = params[1] if command == m.MAV_CMD_REQUEST_MESSAGE else params[0]
        streams = tel.video_streams()
        if wanted in (0.0, None) or not math.isfinite(wanted):
            return streams
        return [s for s in streams if s.stream_id == wanted]
    if msg_id == m.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
        return tel.named_floats()
    reply = tel.message_by_id(msg_id)
    return [] if reply is None else [reply]


CAMERA_MESSAGES = (m.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                   m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, m.MAVLINK_MSG_ID_HEARTBEAT)


def handle_camera(vehicle, link, msg, command: int, params) -> str:
    """A command addressed to the camera component (compid 100), answered from it: its
    CAMERA_INFORMATION and VIDEO_STREAM_INFORMATION; any other command is UNSUPPORTED."""
    tel = vehicle.telemetry
    result, outcome, replies = m.MAV_RESULT_ACCEPTED, HANDLED, []
    if command == m.MAV_CMD_REQUEST_MESSAGE or command in (
            m.MAV_CMD_REQUEST_CAMERA_INFORMATION, m.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION):
        msg_id = message_id(params[0]) if command == m.MAV_CMD_REQUEST_MESSAGE \
            else REQUESTS[command]
        if msg_id is None:
            result, outcome = m.MAV_RESULT_DENIED, INVALID
        elif msg_id not in CAMERA_MESSAGES:
            result = m.MAV_RESULT_UNSUPPORTED
        elif msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
            replies = [tel.camera_heartbeat()]
        else:
            replies = requested(tel, command, msg_id, params)
            result = m.MAV_RESULT_ACCEPTED if replies else m.MAV_RESULT_UNSUPPORTED
    else:
        result = m.MAV_RESULT_UNSUPPORTED
    vehicle.camera_send(link, tel.mav.command_ack_encode(command, result, 0, 0,
                                                         msg.get_srcSystem(),
                                                         msg.get_srcComponent()))
    for reply in replies:
        vehicle.camera_send(link, reply)
    return outcome
