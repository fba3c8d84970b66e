"""The flight-mode vocabulary: ArduPlane and PX4 numbers, names, swarm commands, wish -> mode.

Every other module takes mode numbers and names from here; none writes one out.

Three layers:

- `FlightMode`: the modes the companion reasons about, whatever the firmware. GUIDED means
  "flying the companion's setpoints": ArduPlane GUIDED or PX4 OFFBOARD.
- The firmware numbers: `ArduPlaneMode` (HEARTBEAT.custom_mode of ArduPlane, from its
  ``mode.h``, ``Mode::Number``) and `PX4_MODES` (PX4's main and sub mode, from
  ``px4_custom_mode.h``; HEARTBEAT.custom_mode carries the main mode in bits 16-23 and the sub
  mode in bits 24-31). `decode_mode` and `set_mode_params` translate.
- The swarm's own words: `SwarmCommand` (the payloads of ``swarm/<swarm>/cmd``), `ModeWish`
  (what the decision core wants its autopilot to do) and `WISH_TO_MODE`. States and statuses
  on the swarm bus carry the mode as an ArduPlane number whatever the firmware
  (`wire_mode_number`), so one table names them for every ground tool (`mode_name`).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from types import MappingProxyType

# --------------------------------------------------------------------------------------------
# firmware families and the companion's modes


class AutopilotKind(enum.Enum):
    """The flight-controller firmware family, from HEARTBEAT.autopilot."""

    ARDUPILOT = "ardupilot"  # MAV_AUTOPILOT_ARDUPILOTMEGA (3); sim-autopilot says this too
    PX4 = "px4"  # MAV_AUTOPILOT_PX4 (12)


MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


def autopilot_kind(heartbeat_autopilot: int) -> AutopilotKind | None:
    """The firmware family of a HEARTBEAT.autopilot value, None if not ArduPilot or PX4."""
    if heartbeat_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return AutopilotKind.ARDUPILOT
    if heartbeat_autopilot == MAV_AUTOPILOT_PX4:
        return AutopilotKind.PX4
    return None


class FlightMode(enum.Enum):
    """The flight modes the companion reasons about, independent of the firmware's numbering.

    GUIDED: the companion's setpoints (ArduPlane GUIDED, PX4 OFFBOARD). AUTO: the uploaded
    mission. LOITER: a circle. RTL: the return home. CRUISE: ArduPlane's course and altitude
    hold (no PX4 equivalent). MANUAL: the pilot's sticks. Any other mode decodes as OTHER.
    """

    GUIDED = "guided"
    AUTO = "auto"
    LOITER = "loiter"
    RTL = "rtl"
    CRUISE = "cruise"
    MANUAL = "manual"
    OTHER = "other"


class ArduPlaneMode(enum.IntEnum):
    """ArduPlane custom-mode numbers (``mode.h``, ``Mode::Number``) of the modes used here."""

    MANUAL = 0
    CRUISE = 7
    AUTO = 10
    RTL = 11
    LOITER = 12
    GUIDED = 15


ARDUPLANE_MODES: Mapping[FlightMode, int] = MappingProxyType(
    {FlightMode[m.name]: int(m) for m in ArduPlaneMode}
)
"""`FlightMode` -> ArduPlane custom mode."""

_ARDUPLANE_BY_NUMBER: Mapping[int, FlightMode] = MappingProxyType(
    {n: mode for mode, n in ARDUPLANE_MODES.items()}
)

# PX4 (main mode, sub mode), px4_custom_mode.h
PX4_MAIN_MANUAL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 1, 4, 6
PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_MISSION, PX4_SUB_AUTO_RTL = 3, 4, 5
PX4_MODES: Mapping[FlightMode, tuple[int, int]] = MappingProxyType(
    {
        FlightMode.MANUAL: (PX4_MAIN_MANUAL, 0),
        FlightMode.AUTO: (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
        FlightMode.LOITER: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
        FlightMode.RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
        FlightMode.GUIDED: (PX4_MAIN_OFFBOARD, 0),
    }
)
"""`FlightMode` -> PX4 (main mode, sub mode)."""


def px4_custom_mode(main_mode: int, sub_mode: int) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode pair."""
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


def decode_mode(kind: AutopilotKind, custom_mode: int) -> FlightMode:
    """The `FlightMode` of a HEARTBEAT custom_mode from an autopilot of this kind."""
    if kind is AutopilotKind.ARDUPILOT:
        return _ARDUPLANE_BY_NUMBER.get(custom_mode, FlightMode.OTHER)
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for mode, (m, s) in PX4_MODES.items():
        if m == main and (s == sub or m != PX4_MAIN_AUTO):
            return mode
    return FlightMode.OTHER


def set_mode_params(kind: AutopilotKind, mode: FlightMode) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE (param1 base mode, param2, param3) for `mode` on this autopilot.

    ArduPilot: (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom mode number, 0); PX4: (the same
    flag, main mode, sub mode). Raises ValueError for a mode the autopilot does not have.
    """
    flag = float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if kind is AutopilotKind.ARDUPILOT and mode in ARDUPLANE_MODES:
        return flag, float(ARDUPLANE_MODES[mode]), 0.0
    if kind is AutopilotKind.PX4 and mode in PX4_MODES:
        main, sub = PX4_MODES[mode]
        return flag, float(main), float(sub)
    raise ValueError(f"flight mode {mode.name} cannot be commanded on a {kind.value} autopilot")


# --------------------------------------------------------------------------------------------
# the swarm's words


def wire_mode_number(mode: FlightMode, custom_mode: int) -> int:
    """The mode as the swarm bus carries it: its ArduPlane number, whatever the firmware.

    A mode without an ArduPlane number (`FlightMode.OTHER`) travels as the raw custom mode.
    """
    return ARDUPLANE_MODES.get(mode, custom_mode)


def mode_name(number: int) -> str:
    """The name of a mode number from the swarm bus (an ArduPlane number); the digits if unknown."""
    try:
        return ArduPlaneMode(number).name
    except ValueError:
        return str(number)


class SwarmCommand(enum.Enum):
    """Commands on ``swarm/<swarm>/cmd`` (ASCII payloads 'start', 'hold', 'rtl')."""

    START = "start"
    HOLD = "hold"
    RTL = "rtl"

    @classmethod
    def parse(cls, data: bytes) -> SwarmCommand | None:
        """The command in a payload, or None for anything else (dropped and counted)."""
        try:
            return cls(data.decode("ascii").strip().lower())
        except (UnicodeDecodeError, ValueError):
            return None


class ModeWish(enum.Enum):
    """What the decision core wants its autopilot to be doing."""

    NONE = "none"  # leave it alone
    GUIDED = "guided"  # follower, engaged
    AUTO = "auto"  # leader, engaged (fly the mission)
    CRUISE = "cruise"  # acting leader without a mission: hold course and altitude
    LOITER = "loiter"  # HOLD
    RTL = "rtl"


WISH_TO_MODE: Mapping[ModeWish, FlightMode] = MappingProxyType(
    {
        ModeWish.GUIDED: FlightMode.GUIDED,
        ModeWish.AUTO: FlightMode.AUTO,
        ModeWish.CRUISE: FlightMode.CRUISE,
        ModeWish.LOITER: FlightMode.LOITER,
        ModeWish.RTL: FlightMode.RTL,
    }
)
"""The autopilot mode that carries out each wish (`ModeWish.NONE`: none)."""


def wish_mode_number(wish: ModeWish) -> int | None:
    """The ArduPlane (wire) number of the mode a wish asks for; None for `ModeWish.NONE`."""
    mode = WISH_TO_MODE.get(wish)
    return None if mode is None else ARDUPLANE_MODES[mode]


FLYING_LEADER_MODES: frozenset[int] = frozenset({ArduPlaneMode.AUTO, ArduPlaneMode.CRUISE})
"""Wire modes of a leader that is flying the swarm on (its mission, or course hold when promoted)."""


def command_target_modes(cmd: SwarmCommand, is_leader: bool) -> frozenset[int]:
    """Wire modes a UAV of this role should be in once `cmd` has taken effect."""
    if cmd is SwarmCommand.START:
        return FLYING_LEADER_MODES if is_leader else frozenset({ArduPlaneMode.GUIDED})
    if cmd is SwarmCommand.HOLD:
        return frozenset({ArduPlaneMode.LOITER})
    return frozenset({ArduPlaneMode.RTL})


__all__ = [
    "ARDUPLANE_MODES",
    "FLYING_LEADER_MODES",
    "PX4_MODES",
    "WISH_TO_MODE",
    "ArduPlaneMode",
    "AutopilotKind",
    "FlightMode",
    "ModeWish",
    "SwarmCommand",
    "autopilot_kind",
    "command_target_modes",
    "decode_mode",
    "mode_name",
    "px4_custom_mode",
    "set_mode_params",
    "wire_mode_number",
    "wish_mode_number",
]
