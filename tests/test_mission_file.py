"""Mission files: the shipped paper missions' geometry, round trips, and every rejection reason."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from swarm_companion.gcs import mission_file as mf
from swarm_companion.gcs.mission_file import (
    Mission,
    MissionFileError,
    MissionItem,
    load_mission,
    mission_differences,
    paper_mission,
    parse_plan,
    parse_wpl,
    plan_text,
    save_mission,
    wpl_text,
)

MISSIONS_DIR = Path(__file__).resolve().parents[1] / "mission_files" / "missions"
HOME = (-35.363262, 149.165237, 0.0)


def ne_of(item: MissionItem) -> tuple[float, float]:
    """North/East of an item from home, metres, at home height (as the autopilot converts)."""
    n, e, _ = pymap3d.geodetic2ned(item.lat_deg, item.lon_deg, HOME[2], *HOME)
    return float(n), float(e)


# --- the shipped files ------------------------------------------------------------------------


@pytest.mark.parametrize("name", mf.PAPER_MISSIONS)
def test_shipped_plan_equals_generator(name: str) -> None:
    loaded = load_mission(MISSIONS_DIR / f"{name}.plan")
    assert loaded == paper_mission(name)
    home = loaded.items[0]
    assert (home.lat_dege7, home.lon_dege7, home.alt_m) == (-353632620, 1491652370, 0.0)


def test_square_file_equals_generator() -> None:
    loaded = load_mission(MISSIONS_DIR / "square_4wp.waypoints")
    assert loaded == mf.square_mission()
    assert [it.command for it in loaded.items] == [16, 178, 16, 16, 16, 16, 177]
    corners = np.array([ne_of(it) for it in loaded.items[2:6]])
    assert_allclose(corners, [[0, 2000], [-2000, 2000], [-2000, 0], [0, 0]], atol=0.02)
    jump = loaded.items[6]
    assert (jump.param1, jump.param2) == (2.0, 2.0)  # back to the first corner, twice more


@pytest.mark.parametrize(
    ("name", "ne_alt"),
    [
        ("straight_east", [(0, 6000, 1025), (0, 36000, 1025)]),
        ("climb_east", [(0, 3000, 1025), (0, 6000, 1075), (0, 36000, 1075)]),
        ("straight_north", [(6000, 0, 1025), (36000, 0, 1025)]),
    ],
)
def test_straight_missions_geometry(name: str, ne_alt: list[tuple[float, float, float]]) -> None:
    m = paper_mission(name)
    got = [(*ne_of(it), it.alt_m) for it in m.items[1:]]
    assert_allclose(got, ne_alt, atol=0.02)
    assert all(it.command == 16 and it.frame == 3 for it in m.items[1:])


def test_level_turn_enters_tangentially() -> None:
    (item,) = paper_mission("level_turn").items[1:]
    assert item.command == mf.MavCmd.NAV_LOITER_UNLIM
    assert item.param3 == 4000.0  # radius, positive = clockwise (a right turn from East)
    c_n, c_e = ne_of(item)
    # The leader starts at (0, 0) heading East: on the circle, and East is its clockwise tangent.
    assert_allclose(math.hypot(c_n, c_e), 4000.0, atol=0.02)
    radial = np.array([0.0 - c_n, 0.0 - c_e]) / 4000.0  # centre -> leader, (N, E)
    clockwise_tangent = np.array([-radial[1], radial[0]])  # clockwise seen from above in N-E
    assert_allclose(clockwise_tangent, [0.0, 1.0], atol=1e-5)
    assert item.alt_m == 1025.0


def test_helical_climbs_one_turn_at_half_metre_per_second() -> None:
    turns, unlim = paper_mission("helical").items[1:]
    assert (turns.command, unlim.command) == (18, 17)
    assert turns.param1 == 1.0 and turns.param3 == unlim.param3 == 4000.0
    assert_allclose(ne_of(turns), (-4000.0, 0.0), atol=0.02)
    one_turn_s = 2 * math.pi * 4000.0 / 20.0  # 1256.6 s at the paper's 20 m/s
    climb_s = (turns.alt_m - 1025.0) / 0.5
    assert turns.alt_m == unlim.alt_m == 1650.0
    assert abs(climb_s - one_turn_s) / one_turn_s < 0.01


# --- round trips ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [*mf.PAPER_MISSIONS])
def test_round_trip_both_formats(name: str) -> None:
    m = paper_mission(name)
    assert parse_plan(plan_text(m)) == m
    assert parse_wpl(wpl_text(m)) == m
    assert parse_plan(plan_text(parse_wpl(wpl_text(m)))) == m


def test_do_jump_ids_map_to_sequence_numbers() -> None:
    doc = json.loads(plan_text(mf.square_mission()))
    items = doc["mission"]["items"]
    for k, it in enumerate(items):
        it["doJumpId"] = 10 * (k + 1)  # QGC numbers jump ids independently of seq
    items[-1]["params"][0] = 20  # DO_JUMP to the item whose doJumpId is 20 (seq 2)
    m = parse_plan(json.dumps(doc))
    assert m.items[6].param1 == 2.0
    assert m == mf.square_mission()


_finite = st.floats(-1e4, 1e4, allow_nan=False, width=32)


@st.composite
def missions(draw: st.DrawFn) -> Mission:
    n = draw(st.integers(1, 8))
    items = [
        MissionItem(
            seq=0,
            command=16,
            frame=0,
            lat_dege7=draw(st.integers(-900_000_000, 900_000_000)),
            lon_dege7=draw(st.integers(-1_800_000_000, 1_800_000_000)),
            alt_m=draw(_finite),
        )
    ]
    for seq in range(1, n + 1):
        cmd = draw(st.sampled_from([16, 17, 18, 19, 20]))
        p1 = draw(st.floats(0.5, 100, width=32)) if cmd in (18, 19) else draw(_finite)
        items.append(
            MissionItem(
                seq=seq,
                command=cmd,
                frame=draw(st.sampled_from([0, 3, 5, 6])),
                param1=p1,
                param2=draw(_finite),
                param3=draw(_finite),
                param4=draw(_finite),
                lat_dege7=draw(st.integers(-900_000_000, 900_000_000)),
                lon_dege7=draw(st.integers(-1_800_000_000, 1_800_000_000)),
                alt_m=draw(_finite),
                autocontinue=draw(st.sampled_from([0, 1])),
            )
        )
    return Mission(tuple(items))


@settings(max_examples=60, deadline=None)
@given(missions())
def test_round_trip_any_mission(m: Mission) -> None:
    assert parse_plan(plan_text(m)) == m
    assert parse_wpl(wpl_text(m)) == m


# --- rejections: .plan ------------------------------------------------------------------------


Edit = Callable[[Any], None]


def plan_doc() -> Any:
    return json.loads(plan_text(mf.square_mission()))


def _set(path: list[Any], value: object) -> Edit:
    def edit(doc: Any) -> None:
        node = doc
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    return edit


def _delete(path: list[Any]) -> Edit:
    def edit(doc: Any) -> None:
        node = doc
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]

    return edit


WP: list[Any] = ["mission", "items", 1]  # the first NAV_WAYPOINT (item index 1, seq 2)

PLAN_ERRORS = [
    (_set(["fileType"], "Mission"), None, 'fileType must be "Plan"'),
    (_set(["version"], 2), None, "plan version must be 1"),
    (_set(["mission", "version"], 1), None, "mission version must be 2"),
    (_delete(["mission", "items"]), None, 'missing key "mission.items"'),
    (_delete(["mission", "plannedHomePosition"]), None, "mission.plannedHomePosition"),
    (_set(["mission", "items"], {}), None, "must be a list"),
    (_set(["mission", "plannedHomePosition"], [1, 2]), None, "[latitude, longitude, altitude]"),
    (_set(["mission", "plannedHomePosition"], [95, 2, 0]), None, "latitude 95.0 outside"),
    (_delete([*WP, "command"]), 1, 'missing key "command"'),
    (_delete([*WP, "autoContinue"]), 1, 'missing key "autoContinue"'),
    (_set([*WP, "command"], "16"), 1, "command must be an integer"),
    (_set([*WP, "command"], 16.0), 1, "command must be an integer"),
    (_set([*WP, "frame"], True), 1, "frame must be an integer"),
    (_set([*WP, "autoContinue"], 1), 1, "autoContinue must be true or false"),
    (_set([*WP, "params"], [0, 0, 0, 0, 1, 2]), 1, "list of 7 numbers"),
    (_set([*WP, "params", 3], None), 1, "params[3] is null"),
    (_set([*WP, "params", 2], "x"), 1, "params[2] must be a number"),
    (_set([*WP, "params", 6], math.inf), 1, "altitude is inf"),
    (_set([*WP, "params", 4], -91.0), 1, "latitude -91.0 outside -90..90"),
    (_set([*WP, "params", 5], 180.5), 1, "longitude 180.5 outside -180..180"),
    (_set([*WP, "command"], 22), 1, "unknown command 22"),
    (_set([*WP, "frame"], 10), 1, "unsupported frame 10 for NAV_WAYPOINT"),
    (_set([*WP, "frame"], 2), 1, "unsupported frame 2 for NAV_WAYPOINT"),
    (_set([*WP, "type"], "Waypoint"), 1, 'type must be "SimpleItem"'),
    (_set([*WP, "doJumpId"], 1), 1, "doJumpId 1 already used by mission item 0"),
    (
        _set(WP, {"type": "ComplexItem", "complexItemType": "survey", "version": 5}),
        1,
        'ComplexItem "survey" is not supported',
    ),
    (_set(["mission", "items", 5, "params", 0], 99), 5, "DO_JUMP target doJumpId 99"),
    (_set(["mission", "items", 5, "params", 0], 1.5), 5, "DO_JUMP target 1.5 is not an item"),
    (_set(["mission", "items", 0, "params", 1], 0), 0, "DO_CHANGE_SPEED needs param2"),
]


@pytest.mark.parametrize(("edit", "item", "reason"), PLAN_ERRORS)
def test_plan_rejections(edit: Edit, item: int | None, reason: str) -> None:
    doc = plan_doc()
    edit(doc)
    with pytest.raises(MissionFileError) as info:
        parse_plan(json.dumps(doc), "m.plan")
    e = info.value
    assert reason in e.reason
    assert e.path == "m.plan"
    assert e.item == item
    assert e.line is None
    prefix = f"m.plan: mission item {item}: " if item is not None else "m.plan: "
    assert str(e) == prefix + e.reason


def test_plan_loiter_turns_needs_turns() -> None:
    doc = json.loads(plan_text(paper_mission("helical")))
    doc["mission"]["items"][0]["params"][0] = 0
    with pytest.raises(MissionFileError, match=r"mission item 0: NAV_LOITER_TURNS needs param1"):
        parse_plan(json.dumps(doc), "h.plan")


def test_plan_bad_json_names_the_line() -> None:
    text = plan_text(mf.square_mission()).splitlines()
    text[7] = text[7] + ","  # a stray comma on line 8
    with pytest.raises(MissionFileError) as info:
        parse_plan("\n".join(text), "m.plan")
    assert info.value.line is not None and info.value.line >= 8
    assert str(info.value).startswith(f"m.plan:{info.value.line}: not valid JSON")


@pytest.mark.parametrize("text", ["[]", "NaN", '"Plan"'])
def test_plan_not_an_object(text: str) -> None:
    with pytest.raises(MissionFileError, match="top level must be a JSON object"):
        parse_plan(text, "x.plan")


def test_plan_nan_literal_rejected() -> None:
    text = plan_text(mf.square_mission()).replace(
        '"params": [\n                    0,', '"params": [\n                    NaN,', 1
    )
    assert "NaN" in text
    with pytest.raises(MissionFileError, match=r"mission item 0: param1 is nan"):
        parse_plan(text, "m.plan")


# --- rejections: QGC WPL 110 --------------------------------------------------------------------

GOOD_WPL = wpl_text(mf.square_mission())


def wpl_with(line_no: int, cols: list[str] | str) -> str:
    """GOOD_WPL with line `line_no` (1-based; 1 = header) replaced."""
    lines = GOOD_WPL.splitlines()
    lines[line_no - 1] = cols if isinstance(cols, str) else "\t".join(cols)
    return "\n".join(lines) + "\n"


def cols_of(line_no: int) -> list[str]:
    return GOOD_WPL.splitlines()[line_no - 1].split("\t")


def _cols(line_no: int, **changes: str) -> list[str]:
    names = [
        "index",
        "current",
        "frame",
        "command",
        "p1",
        "p2",
        "p3",
        "p4",
        "lat",
        "lon",
        "alt",
        "auto",
    ]
    c = cols_of(line_no)
    for k, v in changes.items():
        c[names.index(k)] = v
    return c


WPL_ERRORS = [
    (wpl_with(1, "QGC WPL 120"), 1, "first line must be 'QGC WPL 110'"),
    ("", 1, "first line must be 'QGC WPL 110'"),
    ("QGC WPL 110\n\n", 2, "no items"),
    (wpl_with(4, cols_of(4)[:11]), 4, "expected 12 tab-separated columns"),
    (wpl_with(4, [*cols_of(4), "0"]), 4, "got 13"),
    (wpl_with(4, _cols(4, index="3")), 4, "index 3 out of sequence: expected 2"),
    (wpl_with(2, _cols(2, index="1")), 2, "index 1 out of sequence: expected 0"),
    (wpl_with(4, _cols(4, command="16.0")), 4, "command must be an integer, got '16.0'"),
    (wpl_with(4, _cols(4, frame="x")), 4, "frame must be an integer"),
    (wpl_with(4, _cols(4, current="2")), 4, "current must be 0 or 1"),
    (wpl_with(4, _cols(4, auto="5")), 4, "autocontinue must be 0 or 1"),
    (wpl_with(4, _cols(4, p2="fast")), 4, "param2 must be a number, got 'fast'"),
    (wpl_with(4, _cols(4, p4="nan")), 4, "param4 is nan"),
    (wpl_with(4, _cols(4, alt="-inf")), 4, "altitude is -inf"),
    (wpl_with(4, _cols(4, lat="90.5")), 4, "latitude 90.5 outside -90..90"),
    (wpl_with(4, _cols(4, lon="-181")), 4, "longitude -181.0 outside -180..180"),
    (wpl_with(4, _cols(4, command="21")), 4, "unknown command 21"),
    (wpl_with(4, _cols(4, frame="10")), 4, "unsupported frame 10"),
    (wpl_with(2, _cols(2, command="17")), 2, "home must be command 16"),
    (wpl_with(2, _cols(2, frame="2")), 2, "home frame 2 is not a global frame"),
    (wpl_with(8, _cols(8, p1="7")), 8, "DO_JUMP target 7 is not an item 1..6"),
    (wpl_with(3, _cols(3, p2="0")), 3, "DO_CHANGE_SPEED needs param2"),
]


@pytest.mark.parametrize(("text", "line", "reason"), WPL_ERRORS)
def test_wpl_rejections(text: str, line: int, reason: str) -> None:
    with pytest.raises(MissionFileError) as info:
        parse_wpl(text, "m.waypoints")
    e = info.value
    assert reason in e.reason
    assert (e.path, e.line, e.item) == ("m.waypoints", line, None)
    assert str(e) == f"m.waypoints:{line}: {e.reason}"


def test_wpl_accepts_blank_lines_crlf_and_bom() -> None:
    text = "\ufeff" + GOOD_WPL.replace("\n", "\r\n") + "\r\n\r\n"
    assert parse_wpl(text) == mf.square_mission()


# --- files ------------------------------------------------------------------------------------


def test_load_mission_by_extension_and_errors(tmp_path: Path) -> None:
    wpl = tmp_path / "a.txt"
    wpl.write_text(GOOD_WPL)
    assert load_mission(wpl) == mf.square_mission()
    with pytest.raises(MissionFileError, match=r"missing\.plan: cannot read"):
        load_mission(tmp_path / "missing.plan")
    bad = tmp_path / "bin.plan"
    bad.write_bytes(b'{\n"x": "\xff"}')
    with pytest.raises(MissionFileError, match=r"bin\.plan:2: not UTF-8 text"):
        load_mission(bad)


def test_save_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "out.plan"
    target.write_text("old contents\n")

    def failing_replace(src: str, dst: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mf.os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space"):
        save_mission(paper_mission("helical"), target)
    assert target.read_text() == "old contents\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.plan"]
    monkeypatch.undo()
    save_mission(paper_mission("helical"), target)
    assert load_mission(target) == paper_mission("helical")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.plan"]


def test_save_unknown_extension_writes_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"unknown mission file extension '\.json'"):
        save_mission(paper_mission("helical"), tmp_path / "m.json")
    assert list(tmp_path.iterdir()) == []


# --- comparison -------------------------------------------------------------------------------


def test_differences_at_float32_precision() -> None:
    m = mf.square_mission()
    f32 = float(np.float32(0.1))
    a = Mission((*m.items[:1], *(MissionItem(**{**vars(it), "param4": 0.1}) for it in m.items[1:])))
    b = Mission((*m.items[:1], *(MissionItem(**{**vars(it), "param4": f32}) for it in m.items[1:])))
    assert f32 != 0.1
    assert mission_differences(a, b) == []
    moved = list(m.items)
    moved[3] = MissionItem(
        **{**vars(moved[3]), "alt_m": 1026.0, "lat_dege7": moved[3].lat_dege7 + 1}
    )
    assert mission_differences(m, moved) == [
        f"item 3 lat_dege7: sent {m.items[3].lat_dege7}, vehicle has {m.items[3].lat_dege7 + 1}",
        "item 3 alt_m: sent 1025, vehicle has 1026",
    ]
    assert mission_differences(m, m.items[:5]) == ["item count: sent 7, vehicle has 5"]
    new_home = [MissionItem(**{**vars(m.items[0]), "alt_m": 584.0}), *m.items[1:]]
    assert mission_differences(m, new_home, include_home=False) == []
    assert len(mission_differences(m, new_home)) == 1


# --- the missions flown by the simulated autopilot ---------------------------------------------


def fly(name: str, duration_s: float, climb_rate_mps: float | None = None) -> np.ndarray:
    """Fly paper_mission(name) in AUTO from the leader's Table 4 start; rows of
    (t_s, north_m, east_m, alt_rel_m) every 10 s."""
    from sim_autopilot.mission import items_from_plan
    from sim_autopilot.modes import FlightMode
    from sim_autopilot.params import ParamStore
    from sim_autopilot.vehicle import SimVehicle, VehicleConfig

    params = ParamStore()
    if climb_rate_mps is not None:
        params.set("CLIMB_RATE_MPS", climb_rate_mps)
    v = SimVehicle(VehicleConfig(start_ned_m=(0.0, 0.0, -1025.0), heading_deg=90.0), params)
    v.set_mission(items_from_plan(paper_mission(name).items))
    v.arm(True)
    assert v.set_mode(FlightMode.AUTO)
    rows = []
    for _ in range(round(duration_s / 10.0)):
        v.step(round(10.0 / v.dt_s))
        s = v.snapshot()
        rows.append((s.time_s, s.pos_ned_m[0], s.pos_ned_m[1], s.alt_rel_m))
    return np.array(rows)


def test_level_turn_flies_a_4_km_circle() -> None:
    track = fly("level_turn", 600.0)
    radius = np.hypot(track[:, 1] + 4000.0, track[:, 2])
    assert_allclose(radius, 4000.0, atol=5.0)
    assert_allclose(track[:, 3], 1025.0, atol=1.0)
    angle = np.unwrap(np.arctan2(track[:, 2], track[:, 1] + 4000.0))
    assert np.all(np.diff(angle) > 0)  # clockwise seen from above: angle from North grows
    assert_allclose(angle[-1] - angle[0], 20.0 * 590.0 / 4000.0, rtol=0.02)  # 20 m/s


def test_helical_climbs_at_the_set_rate() -> None:
    track = fly("helical", 1300.0, climb_rate_mps=0.5)
    assert_allclose(np.hypot(track[:, 1] + 4000.0, track[:, 2]), 4000.0, atol=5.0)
    mid = (track[:, 0] > 100.0) & (track[:, 0] < 1200.0)
    rate = np.polyfit(track[mid, 0], track[mid, 3], 1)[0]
    assert_allclose(rate, 0.5, atol=0.01)
    assert_allclose(track[-1, 3], 1650.0, atol=1.0)


@pytest.mark.parametrize(
    ("name", "heading_ne", "alt_end_m"),
    [
        ("straight_east", (0, 1), 1025.0),
        ("climb_east", (0, 1), 1075.0),
        ("straight_north", (1, 0), 1025.0),
    ],
)
def test_straight_missions_fly_their_line(
    name: str, heading_ne: tuple[int, int], alt_end_m: float
) -> None:
    track = fly(name, 400.0)
    late = track[track[:, 0] >= 200.0]
    across = late[:, 1] * heading_ne[1] - late[:, 2] * heading_ne[0]  # distance off the line
    assert np.max(np.abs(across)) < 2.0
    along = late[:, 1] * heading_ne[0] + late[:, 2] * heading_ne[1]
    assert_allclose(np.diff(along) / 10.0, 20.0, atol=0.5)
    assert_allclose(late[:, 3], alt_end_m, atol=1.0)
