"""Mission items as MAVLink carries them, their validation, and the store the autopilot flies.

ArduPilot convention: item 0 is home (it is stored, returned on download, never flown);
flying starts at item 1. Positions are WGS-84 degrees·1e7 (x = latitude, y = longitude) and
altitude in metres in the item's frame (relative to home for the *_RELATIVE_ALT frames).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any


class MavCmd(IntEnum):
    """The MAV_CMD values a mission may hold here (common.xml numbers)."""

    NAV_WAYPOINT = 16
    NAV_LOITER_UNLIM = 17
    NAV_LOITER_TURNS = 18
    NAV_LOITER_TIME = 19
    NAV_RETURN_TO_LAUNCH = 20
    DO_JUMP = 177
    DO_CHANGE_SPEED = 178


class MavFrame(IntEnum):
    GLOBAL = 0
    MISSION = 2
    GLOBAL_RELATIVE_ALT = 3
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT values used in MISSION_ACK."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


NAV_COMMANDS = frozenset(
    {
        MavCmd.NAV_WAYPOINT,
        MavCmd.NAV_LOITER_UNLIM,
        MavCmd.NAV_LOITER_TURNS,
        MavCmd.NAV_LOITER_TIME,
        MavCmd.NAV_RETURN_TO_LAUNCH,
    }
)
POSITION_FRAMES = frozenset(
    {
        MavFrame.GLOBAL,
        MavFrame.GLOBAL_RELATIVE_ALT,
        MavFrame.GLOBAL_INT,
        MavFrame.GLOBAL_RELATIVE_ALT_INT,
    }
)
RELATIVE_FRAMES = frozenset({MavFrame.GLOBAL_RELATIVE_ALT, MavFrame.GLOBAL_RELATIVE_ALT_INT})
MAX_MISSION_ITEMS = 700


@dataclass(frozen=True)
class MissionItem:
    """One mission item, MISSION_ITEM_INT-shaped. x, y: degE7 for position frames."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7


def validate_item(item: MissionItem, count: int) -> tuple[MissionResult, str]:
    """Check one item of a mission of `count` items; (ACCEPTED, "") or the MISSION_ACK code and why."""
    if not 0 <= item.seq < count:
        return MissionResult.INVALID_SEQUENCE, f"seq {item.seq} outside 0..{count - 1}"
    for i, v in enumerate((item.param1, item.param2, item.param3, item.param4, item.z)):
        if not math.isfinite(v):
            code = (
                MissionResult.INVALID_PARAM7
                if i == 4
                else MissionResult(MissionResult.INVALID_PARAM1 + i)
            )
            return code, f"item {item.seq}: non-finite parameter"
    if item.seq == 0:  # home slot: any position frame, not flown
        return MissionResult.ACCEPTED, ""
    try:
        cmd = MavCmd(item.command)
    except ValueError:
        return MissionResult.UNSUPPORTED, f"item {item.seq}: command {item.command} not supported"
    if cmd in NAV_COMMANDS and cmd != MavCmd.NAV_RETURN_TO_LAUNCH:
        if item.frame not in POSITION_FRAMES:
            return (
                MissionResult.UNSUPPORTED_FRAME,
                f"item {item.seq}: frame {item.frame} not supported",
            )
        if not -900_000_000 <= item.x <= 900_000_000:
            return MissionResult.INVALID_PARAM5_X, f"item {item.seq}: latitude out of range"
        if not -1_800_000_000 <= item.y <= 1_800_000_000:
            return MissionResult.INVALID_PARAM6_Y, f"item {item.seq}: longitude out of range"
        if not -1000.0 <= item.z <= 20000.0:
            return MissionResult.INVALID_PARAM7, f"item {item.seq}: altitude {item.z} out of range"
    if cmd == MavCmd.NAV_LOITER_TURNS and not item.param1 > 0:
        return MissionResult.INVALID_PARAM1, f"item {item.seq}: turns must be > 0"
    if cmd == MavCmd.NAV_LOITER_TIME and not item.param1 >= 0:
        return MissionResult.INVALID_PARAM1, f"item {item.seq}: time must be >= 0"
    if cmd == MavCmd.DO_CHANGE_SPEED and item.param2 != -1 and not 0 < item.param2 <= 60:
        return MissionResult.INVALID_PARAM2, f"item {item.seq}: speed {item.param2} out of range"
    if cmd == MavCmd.DO_JUMP and not (1 <= item.param1 < count):
        return MissionResult.INVALID_PARAM1, f"item {item.seq}: jump target {item.param1} invalid"
    return MissionResult.ACCEPTED, ""


def nav_item(
    seq: int,
    command: int,
    lat_deg: float,
    lon_deg: float,
    alt_rel_m: float,
    param1: float = 0.0,
    param2: float = 0.0,
    param3: float = 0.0,
    param4: float = 0.0,
) -> MissionItem:
    """A position item in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (altitude above home)."""
    return MissionItem(
        seq=seq,
        frame=MavFrame.GLOBAL_RELATIVE_ALT_INT,
        command=command,
        param1=param1,
        param2=param2,
        param3=param3,
        param4=param4,
        x=round(lat_deg * 1e7),
        y=round(lon_deg * 1e7),
        z=alt_rel_m,
    )


def items_from_plan(items: Iterable[Any]) -> list[MissionItem]:
    """The autopilot's items from a mission file's (`swarm_companion.gcs.mission_file`
    ``MissionItem``: lat/lon degE7 and altitude m in x, y, z), as an upload would store them."""
    return [
        MissionItem(
            seq=it.seq,
            frame=it.frame,
            command=it.command,
            current=it.current,
            autocontinue=it.autocontinue,
            param1=it.param1,
            param2=it.param2,
            param3=it.param3,
            param4=it.param4,
            x=it.lat_dege7,
            y=it.lon_dege7,
            z=it.alt_m,
        )
        for it in items
    ]
