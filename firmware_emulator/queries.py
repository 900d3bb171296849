"""Answers to the Zenoh queries (``camera/info`` and ``sim/reset``), on the main loop.

A ``sim/reset`` request is parsed by ``contract.messages.ResetRequest.parse`` with bounds
derived from the simulated model (``ResetLimits.for_model``): a refused request gets a
``reply_err`` with ``{"error": ...}``, is counted (``resets_refused``) and changes
nothing. A request's ``query_id`` is echoed in the reply, so that the asker can tell the
reply to its own query from any other queryable's. An exception while answering is the
emulator's own bug (counted and told by :mod:`~firmware_emulator.health`, the asker gets
``{"error": "internal error ..."}``); a reply that cannot be delivered (the asker left) is
counted as a reply failure.
"""

from __future__ import annotations

import json

from firmware_emulator.camera import camera_info
from firmware_emulator.health import Health
from firmware_emulator.host import VehicleHost
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import ResetLimits, ResetRequest


def answer(emu: VehicleHost, key: str, query) -> tuple[bool, dict]:
    """(ok, reply body) for one query."""
    if key == emu.keys.info:
        return True, camera_info(emu.sim, emu.keys)
    try:
        request = ResetRequest.parse(query.payload, ResetLimits.for_model(emu.sim.params))
    except ContractError as exc:
        emu.resets_refused += 1
        return False, {"error": str(exc)}
    state = emu.reset(request)
    if request.query_id is None:
        return True, state
    return True, {**state, "query_id": request.query_id}  # which query this answers


def answer_queries(emu: VehicleHost, pending, health: Health) -> None:
    """Answer each ``(key, query)`` of ``pending`` (``ZenohIO.pending_queries``)."""
    for key, query in pending:
        try:
            ok, body = answer(emu, key, query)
        except Exception as exc:  # noqa: BLE001 - our bug: count, tell, answer, go on
            health.internal_error(f"answering {key}", exc)
            ok, body = False, {"error": "internal error in the emulator"}
        try:
            if ok:
                query.reply(query.key_expr, json.dumps(body).encode())
            else:
                query.reply_err(json.dumps(body).encode())
        except Exception as exc:  # noqa: BLE001 - the asker may be gone
            health.reply_failed(key, exc)
        finally:
            try:
                query.drop()
            except Exception as exc:  # noqa: BLE001
                health.reply_failed(key, exc)
