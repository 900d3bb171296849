"""garbi_hil.contract.mavlink: the MAVLink side of the contract, written once, agrees with
the MAVLink dialect and is what the agent and the emulator both use."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from garbi_hil.contract import mavlink as contract


def test_message_ids_and_data_streams_are_mavlinks():
    for name in dir(contract):
        value = getattr(contract, name)
        if name.isupper() and isinstance(value, int) and \
                hasattr(mavlink2, f"MAVLINK_MSG_ID_{name}"):
            assert value == getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"), name
    streams = {"RAW_SENS": "RAW_SENSORS", "EXT_STAT": "EXTENDED_STATUS",
               "RC_CHAN": "RC_CHANNELS", "RAW_CTRL": "RAW_CONTROLLER", "POSITION": "POSITION",
               "EXTRA1": "EXTRA1", "EXTRA2": "EXTRA2", "EXTRA3": "EXTRA3"}
    for g in contract.STREAM_GROUPS:
        if g.data_stream is not None:
            assert g.data_stream == getattr(mavlink2, f"MAV_DATA_STREAM_{streams[g.name]}")
    assert contract.DATA_STREAM_ALL == mavlink2.MAV_DATA_STREAM_ALL
    assert len(contract.GROUP_OF) == sum(len(g.messages) for g in contract.STREAM_GROUPS)
    assert set(contract.AGENT_TELEMETRY.values()) <= set(contract.GROUP_OF)
    assert [g.name for g in contract.group_for_data_stream(0)] == [
        "RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION", "EXTRA1", "EXTRA2",
        "EXTRA3"]
    assert contract.group_for_data_stream(77) == []


@pytest.mark.parametrize("command, field", [(0.0, 0), (1.0, 1000), (-1.0, -1000),
                                            (0.3004, 300), (2.0, 1000), (-7.0, -1000)])
def test_manual_control_axes_scale_by_a_thousand_and_clamp(command, field):
    assert contract.axis_to_field(command) == field
    assert contract.field_to_axis(field) == pytest.approx(max(-1.0, min(1.0, command)),
                                                          abs=5e-4)
    x, y, z, r = contract.manual_control_fields(command, -command)
    assert (x, y, z, r) == (field, 0, contract.Z_NEUTRAL, -field)
    assert contract.field_to_axis(30000) == 1.0 and contract.field_to_axis(-30000) == -1.0


def test_the_agents_link_encodes_through_the_contract():
    from garbi_hil.agent import link

    assert link.TELEMETRY is contract.AGENT_TELEMETRY
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    encoder = link.MavLink.__new__(link.MavLink)  # only the message builder is used
    encoder.mav, encoder.target_system = mav, 1
    msg = encoder.manual_control(0.5, -0.25)
    assert (msg.x, msg.y, msg.z, msg.r) == contract.manual_control_fields(0.5, -0.25)


def test_both_ends_read_ardusubs_mode_table_from_the_contract():
    from pymavlink import mavutil

    from firmware_emulator import modes
    from garbi_hil.agent import pump

    assert pump.ARDUSUB_MODES is contract.ARDUSUB_MODES
    assert {n: mode.name for n, mode in modes.MODES.items()} == contract.ARDUSUB_MODES
    assert contract.MODE_NUMBERS["MANUAL"] == modes.MANUAL == 19
    # pymavlink's own table of ArduSub's modes (it lacks the two newest, 20 and 21)
    for number, name in mavutil.mode_mapping_sub.items():
        assert contract.ARDUSUB_MODES[number] == name


@pytest.mark.parametrize("fraction, pwm", [(0.0, 1500), (1.0, 1900), (-1.0, 1100),
                                           (0.25, 1600), (3.0, 1900), (-3.0, 1100)])
def test_pulse_widths_are_1500_plus_400_per_unit_and_clamp(fraction, pwm):
    from firmware_emulator.dispatch import rc_fraction

    assert contract.fraction_to_pwm(fraction) == pwm
    assert contract.pwm_to_fraction(pwm) == max(-1.0, min(1.0, fraction))
    assert rc_fraction(pwm) == contract.pwm_to_fraction(pwm)  # the emulator reads RC so
    assert contract.pwm_to_fraction(2500) == 1.0 and contract.pwm_to_fraction(900) == -1.0
    assert rc_fraction(65535) is None and rc_fraction(0) == 0.0
