"""ArduSub's flight modes (HEARTBEAT ``custom_mode``) and what each means for GARBI.

GARBI is a 2-DOF vehicle: two horizontal thrusters give surge and yaw; there is no roll,
pitch, depth, heave or sway to hold. Ground stations set modes by their ArduSub numbers
(``SET_MODE`` or ``MAV_CMD_DO_SET_MODE`` with ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``), and
the vehicle reports the current one in HEARTBEAT ``custom_mode``:

* pilot modes: MANUAL, STABILIZE, ACRO, ALT_HOLD, POSHOLD, SURFTRAK. The pilot's surge and
  yaw reach the thrusters exactly as in MANUAL: the axes these modes stabilise or hold
  (attitude, depth, altitude above the bottom) do not exist in the model, and with the
  sticks centred the vehicle coasts to rest under drag (there is no current to hold
  position against).
* SURFACE: thrusters neutral whatever the pilot sends (the real vehicle would rise to the
  surface; the model has no depth axis). Pilot input still feeds the failsafe.
* AUTO, GUIDED, CIRCLE, MOTOR_DETECT: refused (MAV_RESULT_FAILED and a STATUSTEXT): the
  emulator runs no missions, guided targets or motor detection.
"""

from __future__ import annotations

from dataclasses import dataclass

from garbi_hil.contract.mavlink import ARDUSUB_MODES, MODE_NUMBERS

PILOT, NEUTRAL = "pilot", "neutral"


@dataclass(frozen=True)
class Mode:
    number: int
    name: str
    thrusters: str | None
    """PILOT (pilot input drives), NEUTRAL (thrusters held at neutral) or None
    (refused: not available on the emulator)."""


THRUSTERS = {
    "STABILIZE": PILOT, "ACRO": PILOT, "ALT_HOLD": PILOT, "POSHOLD": PILOT, "MANUAL": PILOT,
    "SURFTRAK": PILOT, "SURFACE": NEUTRAL,
    "AUTO": None, "GUIDED": None, "CIRCLE": None, "MOTOR_DETECT": None,
}
"""What each of ArduSub's modes (by name) means for the thrusters here."""
MODES = {number: Mode(number, name, THRUSTERS[name]) for number, name in ARDUSUB_MODES.items()}
"""ArduSub's modes (the contract's table, the one both ends read) by number."""
MANUAL = MODE_NUMBERS["MANUAL"]
"""The mode at start-up (as ArduSub)."""


def check(number) -> tuple[Mode | None, str]:
    """(the mode, "") if ``number`` names an available mode, else (None, the reason)."""
    if isinstance(number, float):
        if not number.is_integer():
            return None, "Mode: not an integer mode number"
        number = int(number)
    mode = MODES.get(number)
    if mode is None:
        return None, f"Mode {number} is not an ArduSub mode"
    if mode.thrusters is None:
        return None, f"Mode change to {mode.name} failed: not emulated"
    return mode, ""
