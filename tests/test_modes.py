"""The one mode vocabulary against pymavlink's own tables (an independent source of the numbers)."""

from __future__ import annotations

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega

from swarm_companion.modes import (
    ARDUPLANE_MODES,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    PX4_MODES,
    ArduPlaneMode,
    AutopilotKind,
    FlightMode,
    ModeWish,
    SwarmCommand,
    autopilot_kind,
    command_target_modes,
    decode_mode,
    mode_name,
    px4_custom_mode,
    set_mode_params,
    wire_mode_number,
    wish_mode_number,
)


def test_arduplane_numbers_are_pymavlinks_plane_modes() -> None:
    for mode in ArduPlaneMode:
        assert getattr(ardupilotmega, f"PLANE_MODE_{mode.name}") == mode.value
        assert mavutil.mode_mapping_apm[mode.value] == mode.name


def test_px4_pairs_are_pymavlinks_px4_map() -> None:
    names = {
        FlightMode.MANUAL: "MANUAL",
        FlightMode.AUTO: "MISSION",
        FlightMode.LOITER: "LOITER",
        FlightMode.RTL: "RTL",
        FlightMode.GUIDED: "OFFBOARD",
    }
    assert set(PX4_MODES) == set(names)
    for mode, name in names.items():
        _base, main, sub = mavutil.px4_map[name]
        assert PX4_MODES[mode] == (main, sub)


def test_mavlink_enum_numbers_match_the_dialect() -> None:
    assert MAV_AUTOPILOT_ARDUPILOTMEGA == ardupilotmega.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert MAV_AUTOPILOT_PX4 == ardupilotmega.MAV_AUTOPILOT_PX4
    assert MAV_MODE_FLAG_CUSTOM_MODE_ENABLED == ardupilotmega.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert autopilot_kind(3) is AutopilotKind.ARDUPILOT
    assert autopilot_kind(12) is AutopilotKind.PX4
    assert autopilot_kind(8) is None


@pytest.mark.parametrize("mode", [m for m in FlightMode if m is not FlightMode.OTHER])
def test_commanded_mode_decodes_back(mode: FlightMode) -> None:
    _, number, _ = set_mode_params(AutopilotKind.ARDUPILOT, mode)
    assert decode_mode(AutopilotKind.ARDUPILOT, int(number)) is mode
    if mode in PX4_MODES:
        _, main, sub = set_mode_params(AutopilotKind.PX4, mode)
        assert decode_mode(AutopilotKind.PX4, px4_custom_mode(int(main), int(sub))) is mode
    else:
        with pytest.raises(ValueError, match="cannot be commanded on a px4"):
            set_mode_params(AutopilotKind.PX4, mode)


def test_unknown_numbers_decode_as_other_and_travel_raw() -> None:
    assert decode_mode(AutopilotKind.ARDUPILOT, 5) is FlightMode.OTHER  # FBWA
    assert decode_mode(AutopilotKind.PX4, px4_custom_mode(2, 0)) is FlightMode.OTHER  # ALTCTL
    assert wire_mode_number(FlightMode.OTHER, 5) == 5
    assert wire_mode_number(FlightMode.GUIDED, px4_custom_mode(6, 0)) == 15
    assert (mode_name(15), mode_name(5)) == ("GUIDED", "5")


def test_wishes_commands_and_their_target_modes() -> None:
    assert wish_mode_number(ModeWish.GUIDED) == ARDUPLANE_MODES[FlightMode.GUIDED] == 15
    assert wish_mode_number(ModeWish.NONE) is None
    assert command_target_modes(SwarmCommand.START, is_leader=True) == {10, 7}
    assert command_target_modes(SwarmCommand.START, is_leader=False) == {15}
    assert command_target_modes(SwarmCommand.HOLD, is_leader=True) == {12}
    assert command_target_modes(SwarmCommand.RTL, is_leader=False) == {11}
    assert SwarmCommand.parse(b" Start\n") is SwarmCommand.START
    assert SwarmCommand.parse(b"\xff") is None
    assert SwarmCommand.parse(b"land") is None
