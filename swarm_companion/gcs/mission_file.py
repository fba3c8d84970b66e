"""Mission files for the ground station: QGroundControl `.plan` JSON and `QGC WPL 110` text.

Both formats become one typed `Mission`: a tuple of `MissionItem`s shaped like MAVLink's
MISSION_ITEM_INT (latitude/longitude as integer degrees·1e7, altitude in metres in the
item's frame), with seq 0 = home (ArduPilot convention: stored, never flown). In a `.plan`
file home is `mission.plannedHomePosition` [lat_deg, lon_deg, alt_amsl_m]; in a WPL file it
is line 0. Every problem in a file raises `MissionFileError` naming the file, the line (WPL
or a JSON syntax error) or the mission item index (.plan), and the reason.

Formats (as QGroundControl writes them):
  - `.plan`: {"fileType": "Plan", "version": 1, "mission": {"version": 2, "items": [...],
    "plannedHomePosition": [...]}, ...}; each item a SimpleItem with "command", "frame",
    "params" (7 numbers: param1-4, latitude deg, longitude deg, altitude m),
    "autoContinue" and "doJumpId" (the id a DO_JUMP's param1 refers to).
  - WPL: first line `QGC WPL 110`, then one line per item, tab-separated: index, current,
    frame, command, param1-4, latitude deg, longitude deg, altitude m, autocontinue.

The paper's leader missions (Haghighi et al., JATM 2019, "Maneuver results") are built by
`paper_mission(name)` from East/North offsets at the home position with pymap3d; the files
in `mission_files/missions/` are its output (`write_paper_missions`).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import pymap3d

from swarm_companion.files import replaced


class MavCmd(IntEnum):
    """The MAV_CMD values a mission file may hold (common.xml numbers)."""

    NAV_WAYPOINT = 16
    NAV_LOITER_UNLIM = 17
    NAV_LOITER_TURNS = 18
    NAV_LOITER_TIME = 19
    NAV_RETURN_TO_LAUNCH = 20
    DO_JUMP = 177
    DO_CHANGE_SPEED = 178


class MavFrame(IntEnum):
    """The MAV_FRAME values accepted in a mission file."""

    GLOBAL = 0  # altitude above mean sea level
    MISSION = 2  # no position (DO_ commands)
    GLOBAL_RELATIVE_ALT = 3  # altitude above home
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6


POSITION_COMMANDS = frozenset(
    {MavCmd.NAV_WAYPOINT, MavCmd.NAV_LOITER_UNLIM, MavCmd.NAV_LOITER_TURNS, MavCmd.NAV_LOITER_TIME}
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
WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = 12

# ArduPilot SITL's default home (CMAC, Canberra), with altitude 0 m as the brief asks.
PAPER_HOME_LAT_DEG = -35.363262
PAPER_HOME_LON_DEG = 149.165237
PAPER_HOME_ALT_M = 0.0


class MissionFileError(ValueError):
    """A mission file that cannot be used: where (file, line or item index) and why."""

    def __init__(
        self, path: str, reason: str, line: int | None = None, item: int | None = None
    ) -> None:
        self.path = path
        self.reason = reason
        self.line = line
        self.item = item
        if line is not None:
            where = f"{path}:{line}"
        elif item is not None:
            where = f"{path}: mission item {item}"
        else:
            where = path
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it.

    lat_dege7 / lon_dege7 are MAVLink's x / y: WGS-84 degrees·1e7 for position frames (0 for
    items without a position); alt_m is z: metres above mean sea level (GLOBAL frames) or
    above home (*_RELATIVE_ALT frames). param1..param4 mean what the command defines
    (e.g. NAV_LOITER_* param3 = loiter radius in m, positive = clockwise).
    """

    seq: int
    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    lat_dege7: int = 0
    lon_dege7: int = 0
    alt_m: float = 0.0
    current: int = 0
    autocontinue: int = 1

    @property
    def lat_deg(self) -> float:
        return self.lat_dege7 * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.lon_dege7 * 1e-7

    @property
    def params(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)


@dataclass(frozen=True)
class Mission:
    """A whole mission: items[0] is home, items[1:] are flown in order. seq == index."""

    items: tuple[MissionItem, ...]
    source: str = field(default="", compare=False)  # where it came from, for messages

    def __post_init__(self) -> None:
        for i, it in enumerate(self.items):
            if it.seq != i:
                raise ValueError(f"mission item at index {i} has seq {it.seq}")

    @property
    def home(self) -> MissionItem | None:
        return self.items[0] if self.items else None

    def __len__(self) -> int:
        return len(self.items)


# --- shared checks ------------------------------------------------------------------------


def _deg_to_e7(value_deg: float) -> int:
    return round(value_deg * 1e7)


def _check_item(
    fail: Callable[[str], MissionFileError],
    seq: int,
    command: int,
    frame: int,
    values: Sequence[float],
    count: int,
) -> None:
    """Check one item's command, frame and numbers (params, lat, lon, alt) or raise fail(why)."""
    names = ("param1", "param2", "param3", "param4", "latitude", "longitude", "altitude")
    for name, v in zip(names, values, strict=True):
        if not math.isfinite(v):
            raise fail(f"{name} is {v} (must be a finite number)")
    if seq == 0:
        if command != MavCmd.NAV_WAYPOINT:
            raise fail(
                f"home must be command {int(MavCmd.NAV_WAYPOINT)} (NAV_WAYPOINT), got {command}"
            )
        if frame not in POSITION_FRAMES:
            raise fail(f"home frame {frame} is not a global frame (0, 3, 5 or 6)")
    else:
        try:
            cmd = MavCmd(command)
        except ValueError:
            known = ", ".join(f"{c.name} {int(c)}" for c in MavCmd)
            raise fail(f"unknown command {command} (supported: {known})") from None
        allowed = (
            POSITION_FRAMES if cmd in POSITION_COMMANDS else POSITION_FRAMES | {MavFrame.MISSION}
        )
        if frame not in allowed:
            raise fail(
                f"unsupported frame {frame} for {cmd.name} (supported: "
                + ", ".join(str(int(f)) for f in sorted(allowed))
                + ")"
            )
        if cmd == MavCmd.NAV_LOITER_TURNS and not values[0] > 0:
            raise fail(f"NAV_LOITER_TURNS needs param1 (turns) > 0, got {values[0]}")
        if cmd == MavCmd.NAV_LOITER_TIME and not values[0] >= 0:
            raise fail(f"NAV_LOITER_TIME needs param1 (seconds) >= 0, got {values[0]}")
        if cmd == MavCmd.DO_CHANGE_SPEED and values[1] != -1 and not values[1] > 0:
            raise fail(f"DO_CHANGE_SPEED needs param2 (speed m/s) > 0 or -1, got {values[1]}")
        if cmd == MavCmd.DO_JUMP:
            target = values[0]
            if target != int(target) or not 1 <= target < count:
                raise fail(f"DO_JUMP target {target:g} is not an item 1..{count - 1}")
        if cmd not in POSITION_COMMANDS:
            return
    lat, lon = values[4], values[5]
    if not -90.0 <= lat <= 90.0:
        raise fail(f"latitude {lat} outside -90..90 deg")
    if not -180.0 <= lon <= 180.0:
        raise fail(f"longitude {lon} outside -180..180 deg")


def _make_item(
    seq: int, command: int, frame: int, values: Sequence[float], current: int, autocontinue: int
) -> MissionItem:
    has_pos = seq == 0 or command in POSITION_COMMANDS
    return MissionItem(
        seq=seq,
        command=command,
        frame=frame,
        param1=float(values[0]),
        param2=float(values[1]),
        param3=float(values[2]),
        param4=float(values[3]),
        lat_dege7=_deg_to_e7(values[4]) if has_pos else round(values[4]),
        lon_dege7=_deg_to_e7(values[5]) if has_pos else round(values[5]),
        alt_m=float(values[6]),
        current=current,
        autocontinue=autocontinue,
    )


def _item_xy(item: MissionItem) -> tuple[float, float]:
    """Latitude and longitude as a file stores them (degrees; raw x/y without a position)."""
    if item.seq == 0 or item.command in POSITION_COMMANDS:
        return item.lat_dege7 / 1e7, item.lon_dege7 / 1e7
    return float(item.lat_dege7), float(item.lon_dege7)


# --- QGroundControl .plan ---------------------------------------------------------------


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def parse_plan(text: str, path: str = "<plan>") -> Mission:
    """Parse QGroundControl .plan JSON text into a Mission; raise MissionFileError."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(
            path, f"not valid JSON: {e.msg} (column {e.colno})", line=e.lineno
        ) from None

    def top(reason: str) -> MissionFileError:
        return MissionFileError(path, reason)

    if not isinstance(doc, dict):
        raise top(f"top level must be a JSON object, got {type(doc).__name__}")
    if doc.get("fileType") != "Plan":
        raise top(f'fileType must be "Plan", got {doc.get("fileType")!r}')
    if doc.get("version") != 1:
        raise top(f"plan version must be 1, got {doc.get('version')!r}")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise top('missing key "mission" (an object)')
    if mission.get("version") != 2:
        raise top(f"mission version must be 2, got {mission.get('version')!r}")
    for key in ("items", "plannedHomePosition"):
        if key not in mission:
            raise top(f'missing key "mission.{key}"')
    items = mission["items"]
    if not isinstance(items, list):
        raise top(f'"mission.items" must be a list, got {type(items).__name__}')
    home = mission["plannedHomePosition"]
    if not (isinstance(home, list) and len(home) == 3 and all(_is_number(v) for v in home)):
        raise top('"mission.plannedHomePosition" must be [latitude, longitude, altitude]')
    lat0, lon0, alt0 = (float(v) for v in home)
    for name, v in (("latitude", lat0), ("longitude", lon0), ("altitude", alt0)):
        if not math.isfinite(v):
            raise top(f"plannedHomePosition {name} is {v} (must be finite)")
    if not -90.0 <= lat0 <= 90.0:
        raise top(f"plannedHomePosition latitude {lat0} outside -90..90 deg")
    if not -180.0 <= lon0 <= 180.0:
        raise top(f"plannedHomePosition longitude {lon0} outside -180..180 deg")

    count = len(items) + 1
    raw: list[tuple[int, int, list[float], int]] = []
    jump_ids: dict[int, int] = {}
    for index, obj in enumerate(items):
        seq = index + 1

        def fail(reason: str, index: int = index) -> MissionFileError:
            return MissionFileError(path, reason, item=index)

        if not isinstance(obj, dict):
            raise fail(f"must be an object, got {type(obj).__name__}")
        kind = obj.get("type")
        if kind == "ComplexItem":
            what = obj.get("complexItemType", "complex item")
            raise fail(
                f'ComplexItem "{what}" is not supported: only SimpleItem; '
                "in QGroundControl, convert the pattern to waypoints before saving"
            )
        if kind != "SimpleItem":
            raise fail(f'type must be "SimpleItem", got {kind!r}')
        for key in ("command", "frame", "params", "autoContinue"):
            if key not in obj:
                raise fail(f'missing key "{key}"')
        command, frame, params, auto = (
            obj["command"],
            obj["frame"],
            obj["params"],
            obj["autoContinue"],
        )
        if not _is_int(command):
            raise fail(f"command must be an integer, got {command!r}")
        if not _is_int(frame):
            raise fail(f"frame must be an integer, got {frame!r}")
        if not isinstance(auto, bool):
            raise fail(f"autoContinue must be true or false, got {auto!r}")
        if not (isinstance(params, list) and len(params) == 7):
            raise fail("params must be a list of 7 numbers (param1-4, lat, lon, alt)")
        values: list[float] = []
        for k, v in enumerate(params):
            if v is None:
                raise fail(
                    f"params[{k}] is null (NaN in QGroundControl); every parameter must be a "
                    "finite number here"
                )
            if not _is_number(v):
                raise fail(f"params[{k}] must be a number, got {v!r}")
            values.append(float(v))
        jump_id = obj.get("doJumpId", seq)
        if not _is_int(jump_id):
            raise fail(f"doJumpId must be an integer, got {jump_id!r}")
        if jump_id in jump_ids:
            raise fail(f"doJumpId {jump_id} already used by mission item {jump_ids[jump_id] - 1}")
        jump_ids[jump_id] = seq
        raw.append((command, frame, values, int(auto)))

    out = [
        _make_item(0, MavCmd.NAV_WAYPOINT, MavFrame.GLOBAL, [0, 0, 0, 0, lat0, lon0, alt0], 0, 1)
    ]
    for index, (command, frame, values, auto) in enumerate(raw):
        seq = index + 1

        def fail_at(reason: str, index: int = index) -> MissionFileError:
            return MissionFileError(path, reason, item=index)

        if command == MavCmd.DO_JUMP and _is_int_valued(values[0]):
            target_id = int(values[0])
            if target_id not in jump_ids:
                raise fail_at(f"DO_JUMP target doJumpId {target_id} is not in the mission")
            values = [float(jump_ids[target_id]), *values[1:]]
        _check_item(fail_at, seq, command, frame, values, count)
        out.append(_make_item(seq, command, frame, values, 0, auto))
    return Mission(tuple(out), source=path)


def _is_int_valued(v: float) -> bool:
    return math.isfinite(v) and v == int(v)


def plan_text(mission: Mission) -> str:
    """The mission as QGroundControl .plan JSON (doJumpId = seq; DO_JUMP param1 = target seq)."""
    if not mission.items:
        raise ValueError("a .plan file needs a home position: the mission has no items")
    home = mission.items[0]
    items = []
    for it in mission.items[1:]:
        lat, lon = _item_xy(it)
        items.append(
            {
                "autoContinue": bool(it.autocontinue),
                "command": int(it.command),
                "doJumpId": it.seq,
                "frame": int(it.frame),
                "params": [_num(v) for v in (*it.params, lat, lon, it.alt_m)],
                "type": "SimpleItem",
            }
        )
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "swarm-gcs",
        "mission": {
            "cruiseSpeed": 20,
            "firmwareType": 3,  # MAV_AUTOPILOT_ARDUPILOTMEGA
            "hoverSpeed": 5,
            "items": items,
            "plannedHomePosition": [_num(home.lat_deg), _num(home.lon_deg), _num(home.alt_m)],
            "vehicleType": 1,  # MAV_TYPE_FIXED_WING
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(doc, indent=4) + "\n"


def _num(v: float) -> int | float:
    """A number for a file: integral values as int, others at full float precision."""
    if math.isfinite(v) and v == int(v) and abs(v) < 2**53:
        return int(v)
    return v


# --- QGC WPL 110 ---------------------------------------------------------------------------


def parse_wpl(text: str, path: str = "<waypoints>") -> Mission:
    """Parse `QGC WPL 110` text (index 0 = home) into a Mission; raise MissionFileError."""
    lines = text.splitlines()
    if not lines or lines[0].lstrip("\ufeff").strip() != WPL_HEADER:
        first = lines[0].strip() if lines else ""
        raise MissionFileError(path, f"first line must be {WPL_HEADER!r}, got {first!r}", line=1)
    rows: list[tuple[int, list[str]]] = []
    for n, line in enumerate(lines[1:], start=2):
        if line.strip():
            rows.append((n, line.split()))
    if not rows:
        raise MissionFileError(path, "no items: line 0 (home) is required", line=len(lines))
    count = len(rows)
    out: list[MissionItem] = []
    for seq, (line_no, cols) in enumerate(rows):

        def fail(reason: str, line_no: int = line_no) -> MissionFileError:
            return MissionFileError(path, reason, line=line_no)

        if len(cols) != WPL_COLUMNS:
            raise fail(
                f"expected {WPL_COLUMNS} tab-separated columns (index, current, frame, command, "
                f"p1-p4, lat, lon, alt, autocontinue), got {len(cols)}"
            )
        ints: list[int] = []
        for name, tok in zip(
            ("index", "current", "frame", "command", "autocontinue"),
            (cols[0], cols[1], cols[2], cols[3], cols[11]),
            strict=True,
        ):
            try:
                ints.append(int(tok))
            except ValueError:
                raise fail(f"{name} must be an integer, got {tok!r}") from None
        index, current, frame, command, auto = ints
        if index != seq:
            raise fail(f"index {index} out of sequence: expected {seq}")
        if current not in (0, 1):
            raise fail(f"current must be 0 or 1, got {current}")
        if auto not in (0, 1):
            raise fail(f"autocontinue must be 0 or 1, got {auto}")
        values: list[float] = []
        for name, tok in zip(
            ("param1", "param2", "param3", "param4", "latitude", "longitude", "altitude"),
            cols[4:11],
            strict=True,
        ):
            try:
                values.append(float(tok))
            except ValueError:
                raise fail(f"{name} must be a number, got {tok!r}") from None
        _check_item(fail, seq, command, frame, values, count)
        out.append(_make_item(seq, command, frame, values, current, auto))
    return Mission(tuple(out), source=path)


def wpl_text(mission: Mission) -> str:
    """The mission as `QGC WPL 110` text (line 0 = home)."""
    lines = [WPL_HEADER]
    for it in mission.items:
        lat, lon = _item_xy(it)
        cols = [
            str(it.seq),
            str(int(it.current)),
            str(int(it.frame)),
            str(int(it.command)),
            *(_wpl_num(v) for v in it.params),
            f"{lat:.7f}" if it.seq == 0 or it.command in POSITION_COMMANDS else _wpl_num(lat),
            f"{lon:.7f}" if it.seq == 0 or it.command in POSITION_COMMANDS else _wpl_num(lon),
            _wpl_num(it.alt_m),
            str(int(it.autocontinue)),
        ]
        lines.append("\t".join(cols))
    return "\n".join(lines) + "\n"


def _wpl_num(v: float) -> str:
    n = _num(v)
    return str(n) if isinstance(n, int) else repr(n)


# --- files -------------------------------------------------------------------------------------


def is_wpl_path(path: str | os.PathLike[str]) -> bool:
    """True for `.waypoints` / `.txt` (WPL), False for `.plan`; ValueError otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix in (".waypoints", ".txt"):
        return True
    if suffix == ".plan":
        return False
    raise ValueError(f"{path}: unknown mission file extension {suffix!r} (use .plan or .waypoints)")


def load_mission(path: str | os.PathLike[str]) -> Mission:
    """Read a .plan or .waypoints file (by extension; by content if neither)."""
    name = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise MissionFileError(name, f"cannot read: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise MissionFileError(name, "not UTF-8 text", line=line) from None
    suffix = Path(path).suffix.lower()
    if suffix == ".plan":
        return parse_plan(text, name)
    if suffix in (".waypoints", ".txt") or text.lstrip("\ufeff").startswith("QGC WPL"):
        return parse_wpl(text, name)
    return parse_plan(text, name)


def mission_text(mission: Mission, path: str | os.PathLike[str]) -> str:
    """The file text for `path`'s extension (.plan JSON or QGC WPL 110)."""
    return wpl_text(mission) if is_wpl_path(path) else plan_text(mission)


def save_mission(mission: Mission, path: str | os.PathLike[str]) -> None:
    """Write atomically (`swarm_companion.files.replaced`): a temporary file beside `path`,
    flushed to disk and renamed over it. On any failure `path` is left as it was."""
    text = mission_text(mission, path)
    with replaced(Path(path)) as f:
        f.write(text)


# --- comparison ------------------------------------------------------------------------------


def _f32(v: float) -> float:
    """v as MAVLink carries it (IEEE float32)."""
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def mission_differences(
    sent: Mission | Sequence[MissionItem],
    got: Mission | Sequence[MissionItem],
    include_home: bool = True,
) -> list[str]:
    """What differs between two missions, one line per field; [] if equal over MAVLink.

    Parameters and altitude are compared after rounding to float32 (their wire type); the
    `current` flag is not compared. With include_home False, item 0 is skipped (ArduPilot
    replaces it with the vehicle's own home on upload).
    """
    a = sent.items if isinstance(sent, Mission) else tuple(sent)
    b = got.items if isinstance(got, Mission) else tuple(got)
    diffs: list[str] = []
    if len(a) != len(b):
        diffs.append(f"item count: sent {len(a)}, vehicle has {len(b)}")
    fields = ("command", "frame", "autocontinue", "lat_dege7", "lon_dege7")
    floats = ("param1", "param2", "param3", "param4", "alt_m")
    for x, y in zip(a, b, strict=False):
        if x.seq == 0 and not include_home:
            continue
        for name in fields:
            if getattr(x, name) != getattr(y, name):
                diffs.append(
                    f"item {x.seq} {name}: sent {getattr(x, name)}, vehicle has {getattr(y, name)}"
                )
        for name in floats:
            u, v = getattr(x, name), getattr(y, name)
            if _f32(u) != _f32(v):
                diffs.append(f"item {x.seq} {name}: sent {u:g}, vehicle has {v:g}")
    return diffs


# --- the paper's leader missions ----------------------------------------------------------


def item_at_ne(
    seq: int,
    command: MavCmd,
    north_m: float,
    east_m: float,
    alt_rel_m: float,
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
    home: tuple[float, float, float] = (PAPER_HOME_LAT_DEG, PAPER_HOME_LON_DEG, PAPER_HOME_ALT_M),
) -> MissionItem:
    """A GLOBAL_RELATIVE_ALT item at north_m / east_m of home, alt_rel_m above home.

    North/East are local NED at home (pymap3d, WGS-84), for the point at home's ellipsoidal
    height, so that `pymap3d.geodetic2ned(lat, lon, h_home, *home)` gives back (north_m,
    east_m) exactly; the point on the tangent plane would drift by e²·tan(lat)/(2R), ~70 m
    at 36 km East of a home at 35° S.
    """
    lat0, lon0, h0 = home
    down_m = 0.0
    for _ in range(5):  # the down offset that puts the point at height h0 (converges fast)
        lat, lon, h = pymap3d.ned2geodetic(north_m, east_m, down_m, lat0, lon0, h0)
        down_m += float(h) - h0
    return MissionItem(
        seq=seq,
        command=int(command),
        frame=int(MavFrame.GLOBAL_RELATIVE_ALT),
        param1=params[0],
        param2=params[1],
        param3=params[2],
        param4=params[3],
        lat_dege7=_deg_to_e7(float(lat)),
        lon_dege7=_deg_to_e7(float(lon)),
        alt_m=alt_rel_m,
    )


def _home_item(home: tuple[float, float, float]) -> MissionItem:
    return MissionItem(
        seq=0,
        command=int(MavCmd.NAV_WAYPOINT),
        frame=int(MavFrame.GLOBAL),
        lat_dege7=_deg_to_e7(home[0]),
        lon_dege7=_deg_to_e7(home[1]),
        alt_m=home[2],
    )


# Leader start (paper Table 4): East 0, North 0, 1025 m above home, 20 m/s, heading East.
LEADER_ALT_M = 1025.0
TURN_RADIUS_M = 4000.0  # "a radius of about 4 km" (paper, Nonlinear Maneuver)
HELIX_CLIMB_MPS = 0.5  # the paper's helical rate of climb; set CLIMB_RATE_MPS to this
STRAIGHT_LEG_M = 6000.0  # the extent of the paper's Figs. 9-11
LINE_END_M = 36000.0  # the line goes on: 30 min at 20 m/s before the end-of-mission loiter


def _helix_alt_m() -> float:
    """Altitude reached after one full circle at HELIX_CLIMB_MPS and 20 m/s, rounded to 50 m."""
    turn_s = 2 * math.pi * TURN_RADIUS_M / 20.0
    return round((LEADER_ALT_M + HELIX_CLIMB_MPS * turn_s) / 50.0) * 50.0


def paper_mission(
    name: str,
    home: tuple[float, float, float] = (PAPER_HOME_LAT_DEG, PAPER_HOME_LON_DEG, PAPER_HOME_ALT_M),
) -> Mission:
    """One of the paper's leader missions by file stem (see PAPER_MISSIONS)."""
    wp, unlim, turns = MavCmd.NAV_WAYPOINT, MavCmd.NAV_LOITER_UNLIM, MavCmd.NAV_LOITER_TURNS
    alt = LEADER_ALT_M
    # Right-hand (clockwise, param3 > 0) circle whose northernmost point is the leader's start:
    # flying East there is tangent to it, so the leader enters the circle without a turn-in.
    c_n, c_e = -TURN_RADIUS_M, 0.0
    specs: dict[str, list[tuple[MavCmd, float, float, float, tuple[float, float, float, float]]]]
    z4 = (0.0, 0.0, 0.0, 0.0)
    specs = {
        "straight_east": [
            (wp, 0.0, STRAIGHT_LEG_M, alt, z4),
            (wp, 0.0, LINE_END_M, alt, z4),
        ],
        "climb_east": [  # level while the V gathers, then the pull-up to +50 m (paper Eq. 8)
            (wp, 0.0, 3000.0, alt, z4),
            (wp, 0.0, STRAIGHT_LEG_M, alt + 50.0, z4),
            (wp, 0.0, LINE_END_M, alt + 50.0, z4),
        ],
        "straight_north": [
            (wp, STRAIGHT_LEG_M, 0.0, alt, z4),
            (wp, LINE_END_M, 0.0, alt, z4),
        ],
        "level_turn": [(unlim, c_n, c_e, alt, (0.0, 0.0, TURN_RADIUS_M, 0.0))],
        "helical": [
            (turns, c_n, c_e, _helix_alt_m(), (1.0, 0.0, TURN_RADIUS_M, 0.0)),
            (unlim, c_n, c_e, _helix_alt_m(), (0.0, 0.0, TURN_RADIUS_M, 0.0)),
        ],
    }
    if name not in specs:
        raise ValueError(f"unknown paper mission {name!r}; known: {', '.join(specs)}")
    items = [_home_item(home)]
    for seq, (cmd, n, e, a, p) in enumerate(specs[name], start=1):
        items.append(item_at_ne(seq, cmd, n, e, a, p, home))
    return Mission(tuple(items), source=name)


PAPER_MISSIONS = ("straight_east", "climb_east", "straight_north", "level_turn", "helical")


def square_mission(
    side_m: float = 2000.0,
    home: tuple[float, float, float] = (PAPER_HOME_LAT_DEG, PAPER_HOME_LON_DEG, PAPER_HOME_ALT_M),
) -> Mission:
    """A clockwise square of side_m from the leader start (East first), at 20 m/s, flown 3 times
    (DO_CHANGE_SPEED, four waypoints, DO_JUMP back to the first waypoint with repeat 2)."""
    alt = LEADER_ALT_M
    corners = [(0.0, side_m), (-side_m, side_m), (-side_m, 0.0), (0.0, 0.0)]
    items = [_home_item(home)]
    items.append(
        MissionItem(
            seq=1,
            command=int(MavCmd.DO_CHANGE_SPEED),
            frame=int(MavFrame.MISSION),
            param1=0.0,  # airspeed
            param2=20.0,
            param3=-1.0,  # throttle unchanged
        )
    )
    for k, (n, e) in enumerate(corners):
        items.append(item_at_ne(2 + k, MavCmd.NAV_WAYPOINT, n, e, alt, home=home))
    items.append(
        MissionItem(
            seq=6,
            command=int(MavCmd.DO_JUMP),
            frame=int(MavFrame.MISSION),
            param1=2.0,
            param2=2.0,
        )
    )
    return Mission(tuple(items), source="square_4wp")


def write_paper_missions(directory: str | os.PathLike[str]) -> list[Path]:
    """Write the paper's missions as .plan files and the square as .waypoints into directory."""
    d = Path(directory)
    written: list[Path] = []
    for name in PAPER_MISSIONS:
        p = d / f"{name}.plan"
        save_mission(paper_mission(name), p)
        written.append(p)
    p = d / "square_4wp.waypoints"
    save_mission(square_mission(), p)
    written.append(p)
    return written


def items_summary(items: Iterable[MissionItem]) -> str:
    """A short human description: '5 items: home, NAV_WAYPOINT x3, DO_JUMP'."""
    names: list[str] = []
    for it in items:
        if it.seq == 0:
            names.append("home")
            continue
        try:
            names.append(MavCmd(it.command).name)
        except ValueError:
            names.append(f"command {it.command}")
    out: list[str] = []
    for n in names:
        if out and out[-1].split(" x")[0] == n:
            head, _, k = out[-1].partition(" x")
            out[-1] = f"{head} x{int(k or 1) + 1}"
        else:
            out.append(n)
    return f"{len(names)} items: " + ", ".join(out)
