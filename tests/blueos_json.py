"""BlueOS peers built by hand: MAVLink JSON in the Rust ``mavlink`` crate's serde form, put
on ``mavlink/in``, and a real Zenoh subscriber whose samples a test reads from a queue."""

from __future__ import annotations

import json
import queue
import time

from garbi_hil.contract import zenoh_keys as zk


def gcs_header(seq: int | None = None) -> dict:
    header = {"system_id": 255, "component_id": 190}
    if seq is not None:
        header["sequence"] = seq
    return header


GCS_HEARTBEAT = {"header": gcs_header(), "message": {
    "type": "HEARTBEAT", "custom_mode": 0, "mavtype": {"type": "MAV_TYPE_GCS"},
    "autopilot": {"type": "MAV_AUTOPILOT_INVALID"}, "base_mode": {"bits": 0},
    "system_status": {"type": "MAV_STATE_ACTIVE"}, "mavlink_version": 3}}


def arm_json(value: float, seq: int = 1) -> dict:
    return {"header": gcs_header(seq), "message": {
        "type": "COMMAND_LONG", "target_system": 1, "target_component": 1,
        "command": {"type": "MAV_CMD_COMPONENT_ARM_DISARM"}, "confirmation": 0,
        "param1": value, "param2": 0.0, "param3": 0.0, "param4": 0.0, "param5": 0.0,
        "param6": 0.0, "param7": 0.0}}


class Inbox:
    """A real Zenoh subscriber whose samples the test reads from a queue."""

    def __init__(self, session, key: str):
        self.samples: queue.Queue = queue.Queue()
        self.sub = session.declare_subscriber(
            key, lambda s: self.samples.put((str(s.key_expr), s.payload.to_bytes())))

    def wait(self, cond, timeout: float, keepalive=None):
        end = time.monotonic() + timeout
        next_keep = 0.0
        while (now := time.monotonic()) < end:
            if keepalive is not None and now >= next_keep:
                keepalive()
                next_keep = now + 0.2
            try:
                key, data = self.samples.get(timeout=0.05)
            except queue.Empty:
                continue
            result = cond(key, data)
            if result:
                return result
        return None


def put_json(session, obj) -> None:
    session.put(zk.BLUEOS_JSON_IN, json.dumps(obj).encode())


