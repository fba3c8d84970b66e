"""Formation plans: the V generator, TOML loading and its errors, TOML and wire round trips."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from swarm_companion.formation import (
    DEFAULT_MIN_SEPARATION_M,
    Formation,
    FormationError,
    Slot,
    TrackingMode,
    dumps,
    from_bytes,
    load,
    loads,
    v_formation,
)

FORMATIONS_DIR = Path(__file__).resolve().parents[1] / "mission_files" / "formations"

P = TrackingMode.PRIORITY
L = TrackingMode.LEADER


def slot_table(f: Formation) -> dict[int, tuple[int, tuple[float, float, float]]]:
    return {u: (s.frontal_id, s.offset_frd_m) for u, s in f.slots.items()}


# --- the V generator -------------------------------------------------------------------------


def test_v_of_one_is_a_lone_leader() -> None:
    f = v_formation(1, 30.0, 30.0, "alpha")
    assert f.priority == (1,)
    assert f.leader_id == 1
    assert dict(f.slots) == {}
    assert f.frontal_of(1) is None
    assert f.positions_leader_frd_m() == {1: (0.0, 0.0, 0.0)}


def test_v_of_two_puts_the_wingman_back_left() -> None:
    f = v_formation(2, 30.0, 20.0, "alpha")
    assert f.priority == (1, 2)
    assert slot_table(f) == {2: (1, (-30.0, -20.0, 0.0))}
    assert slot_table(v_formation(2, 30.0, 20.0, "alpha", L)) == {2: (1, (-30.0, -20.0, 0.0))}


def test_v5_priority_mode_follows_the_uav_ahead_on_each_arm() -> None:
    f = v_formation(5, 30.0, 30.0, "alpha", P)
    assert f.priority == (1, 2, 3, 4, 5)
    assert f.tracking is P
    assert slot_table(f) == {
        2: (1, (-30.0, -30.0, 0.0)),
        3: (1, (-30.0, 30.0, 0.0)),
        4: (2, (-30.0, -30.0, 0.0)),
        5: (3, (-30.0, 30.0, 0.0)),
    }
    assert f.positions_leader_frd_m() == {
        1: (0.0, 0.0, 0.0),
        2: (-30.0, -30.0, 0.0),
        3: (-30.0, 30.0, 0.0),
        4: (-60.0, -60.0, 0.0),
        5: (-60.0, 60.0, 0.0),
    }
    assert [f.rank_of(u) for u in (1, 2, 3, 4, 5)] == [0, 1, 2, 3, 4]
    assert f.chain_of(5) == (5, 3, 1)
    assert f.chain_of(4) == (4, 2, 1)


def test_v5_leader_mode_references_every_slot_to_the_leader() -> None:
    f = v_formation(5, 30.0, 25.0, "alpha", L)
    assert slot_table(f) == {
        2: (1, (-30.0, -25.0, 0.0)),
        3: (1, (-30.0, 25.0, 0.0)),
        4: (1, (-60.0, -50.0, 0.0)),
        5: (1, (-60.0, 50.0, 0.0)),
    }
    assert (
        f.positions_leader_frd_m()
        == v_formation(5, 30.0, 25.0, "alpha", P).positions_leader_frd_m()
    )
    assert v_formation(5, 30.0, 25.0, "alpha", P).to_leader_tracking() == f


def test_v5_matches_the_layout_of_the_papers_table_4() -> None:
    # Table 4 (East, North) with the leader heading East: FRD x = East, y = -North.
    table4_en_m = {
        "F1": (-1000.0, 500.0),
        "F2": (-2000.0, 1000.0),
        "F3": (-1000.0, -500.0),
        "F4": (-2000.0, -1000.0),
    }
    ids = {"F1": 2, "F2": 4, "F3": 3, "F4": 5}
    pos = v_formation(5, 30.0, 30.0, "alpha").positions_leader_frd_m()
    for name, (east_m, north_m) in table4_en_m.items():
        x_m, y_m, _ = pos[ids[name]]
        assert np.sign(x_m) == np.sign(east_m)
        assert np.sign(y_m) == np.sign(-north_m)
    # Follower2 and Follower4 sit twice as far back along the arm as Follower1 and Follower3.
    assert_allclose(pos[4], 2.0 * np.array(pos[2]), rtol=0, atol=0)
    assert_allclose(pos[5], 2.0 * np.array(pos[3]), rtol=0, atol=0)


def test_v9_has_four_rows_of_two_behind_the_leader() -> None:
    f = v_formation(9, 40.0, 30.0, "bravo")
    assert f.priority == tuple(range(1, 10))
    assert slot_table(f) == {
        2: (1, (-40.0, -30.0, 0.0)),
        3: (1, (-40.0, 30.0, 0.0)),
        4: (2, (-40.0, -30.0, 0.0)),
        5: (3, (-40.0, 30.0, 0.0)),
        6: (4, (-40.0, -30.0, 0.0)),
        7: (5, (-40.0, 30.0, 0.0)),
        8: (6, (-40.0, -30.0, 0.0)),
        9: (7, (-40.0, 30.0, 0.0)),
    }
    assert f.offset_from_leader_frd_m(8) == (-160.0, -120.0, 0.0)
    assert f.offset_from_leader_frd_m(9) == (-160.0, 120.0, 0.0)
    assert f.chain_of(9) == (9, 7, 5, 3, 1)


def test_v_with_even_count_leaves_the_last_row_right_empty() -> None:
    f = v_formation(6, 30.0, 30.0, "alpha")
    assert f.offset_from_leader_frd_m(6) == (-90.0, -90.0, 0.0)
    assert f.frontal_of(6) == 4
    assert sum(1 for p in f.positions_leader_frd_m().values() if p[0] == -90.0) == 1


def test_v_with_custom_ids_keeps_their_priority_order() -> None:
    f = v_formation(3, 30.0, 30.0, "alpha", ids=[7, 3, 12])
    assert f.leader_id == 7
    assert slot_table(f) == {3: (7, (-30.0, -30.0, 0.0)), 12: (7, (-30.0, 30.0, 0.0))}


@pytest.mark.parametrize(
    ("kwargs", "location", "fragment"),
    [
        ({"count": 0}, "count", "1..1024"),
        ({"count": 2.0}, "count", "integer"),
        ({"spacing_back_m": -1.0}, "spacing_back_m", "positive"),
        ({"spacing_side_m": float("nan")}, "spacing_side_m", "finite"),
        ({"spacing_side_m": 4.0}, "slot of uav 3", "8.000 m apart"),
        ({"ids": [1, 2]}, "ids", "list of 3"),
        ({"ids": [1, 2, 1]}, "ids", "duplicate ids [1]"),
        ({"swarm": "a/b"}, "swarm", "Zenoh key chunk"),
    ],
)
def test_v_generator_rejects_bad_arguments(
    kwargs: dict[str, object], location: str, fragment: str
) -> None:
    args: dict[str, object] = {
        "count": 3,
        "spacing_back_m": 30.0,
        "spacing_side_m": 30.0,
        "swarm": "alpha",
    }
    args.update(kwargs)
    with pytest.raises(FormationError) as info:
        v_formation(**args)  # type: ignore[arg-type]
    assert info.value.location == location
    assert fragment in info.value.reason


# --- the shipped files -------------------------------------------------------------------------


def test_shipped_v5_file_is_the_generated_v5() -> None:
    f = load(FORMATIONS_DIR / "v5.toml")
    assert f == v_formation(5, 30.0, 30.0, "alpha", P)
    assert f.min_separation_m == DEFAULT_MIN_SEPARATION_M


def test_shipped_v9_file_is_a_nine_uav_v_in_five_rows() -> None:
    f = load(FORMATIONS_DIR / "v9.toml")
    assert f == v_formation(9, 30.0, 30.0, "alpha", P)
    rows = {p[0] for p in f.positions_leader_frd_m().values()}
    assert sorted(rows) == [-120.0, -90.0, -60.0, -30.0, 0.0]


# --- loading errors ----------------------------------------------------------------------------

GOOD = """
swarm = "alpha"
priority = [1, 2, 3]

[[slot]]
uav = 2
frontal = 1
offset_frd_m = [-30.0, -30.0, 0.0]

[[slot]]
uav = 3
frontal = 1
offset_frd_m = [-30.0, 30.0, 0.0]
"""


def three(
    head: str = 'swarm = "alpha"\npriority = [1, 2, 3]',
    s2: str = "uav = 2\nfrontal = 1\noffset_frd_m = [-30.0, -30.0, 0.0]",
    s3: str = "uav = 3\nfrontal = 1\noffset_frd_m = [-30.0, 30.0, 0.0]",
) -> str:
    return f"{head}\n\n[[slot]]\n{s2}\n\n[[slot]]\n{s3}\n"


def test_good_text_loads() -> None:
    f = loads(GOOD, "good.toml")
    assert f.priority == (1, 2, 3)
    assert slot_table(f) == {2: (1, (-30.0, -30.0, 0.0)), 3: (1, (-30.0, 30.0, 0.0))}
    assert three() == GOOD.lstrip("\n")


ERRORS = [
    # (text, location, reason fragment)
    ("swarm = 'alpha'\npriority = [1, 2", "toml", "not valid TOML"),
    (three(head="priority = [1, 2, 3]"), "swarm", "missing"),
    (three(head="swarm = 3\npriority = [1, 2, 3]"), "swarm", "Zenoh key chunk"),
    (three(head='swarm = "al pha"\npriority = [1, 2, 3]'), "swarm", "got 'al pha'"),
    (
        three(head='swarm = "alpha"\ntracking = "diagonal"\npriority = [1, 2, 3]'),
        "tracking",
        "'diagonal'",
    ),
    (three(head='swarm = "alpha"\nprioirty = [1, 2, 3]'), "prioirty", "unknown key"),
    (three(head='swarm = "alpha"'), "priority", "missing"),
    (three(head='swarm = "alpha"\npriority = "1, 2, 3"'), "priority", "list of ids"),
    (three(head='swarm = "alpha"\npriority = []'), "priority", "non-empty"),
    (three(head='swarm = "alpha"\npriority = [1, 2, 2]'), "priority[2]", "duplicate id 2"),
    (three(head='swarm = "alpha"\npriority = [1, "2", 3]'), "priority[1]", "integer"),
    (three(head='swarm = "alpha"\npriority = [1, true, 3]'), "priority[1]", "integer"),
    (three(head='swarm = "alpha"\npriority = [1, 0, 3]'), "priority[1]", "1..65535"),
    (
        three(head='swarm = "alpha"\nmin_separation_m = -1\npriority = [1, 2, 3]'),
        "min_separation_m",
        "negative",
    ),
    (
        three(s3="uav = 9\nfrontal = 1\noffset_frd_m = [-30.0, 30.0, 0.0]"),
        "slot #2 (uav 9)",
        "uav 9 is not in priority",
    ),
    (
        three(s3="uav = 3\nfrontal = 8\noffset_frd_m = [-30.0, 30.0, 0.0]"),
        "slot #2 (uav 3)",
        "frontal 8 of uav 3 is not in priority",
    ),
    (
        three(s3="uav = '3'\nfrontal = 1\noffset_frd_m = [-30.0, 30.0, 0.0]"),
        "slot #2 uav",
        "integer, got str",
    ),
    (
        three(s3="uav = 3\nfrontal = 1.0\noffset_frd_m = [-30.0, 30.0, 0.0]"),
        "slot #2 frontal",
        "integer, got float",
    ),
    (three(s3="uav = 3\nfrontal = 1"), "slot #2 offset_frd_m", "missing"),
    (
        three(s3="uav = 3\nfrontal = 1\noffset_frd_m = [-30.0, 30.0]"),
        "slot #2 (uav 3) offset_frd_m",
        "3 numbers",
    ),
    (
        three(s3="uav = 3\nfrontal = 1\noffset_frd_m = [-30.0, nan, 0.0]"),
        "slot #2 (uav 3) offset_frd_m",
        "y component must be a finite number",
    ),
    (
        three(s3="uav = 3\nfrontal = 1\noffset_frd_m = [-inf, 30.0, 0.0]"),
        "slot #2 (uav 3) offset_frd_m",
        "x component must be a finite number",
    ),
    (
        three(s3="uav = 3\nfrontal = 1\noffset_frd_m = [-30.0, 30.0, '0']"),
        "slot #2 (uav 3) offset_frd_m",
        "z component must be a number",
    ),
    (
        three(s3="uav = 3\nfrontal = 3\noffset_frd_m = [-30.0, 30.0, 0.0]"),
        "slot #2 (uav 3)",
        "its own frontal",
    ),
    (
        three(s3="uav = 3\nfrontal = 1\noffset_frd_m = [-30.0, 30.0, 0.0]\nside = 'right'"),
        "slot #2 side",
        "unknown key",
    ),
    (
        three(s3="uav = 2\nfrontal = 1\noffset_frd_m = [-30.0, 30.0, 0.0]"),
        "slot #2 (uav 2)",
        "duplicate slot for uav 2 (already in slot #1 (uav 2))",
    ),
    (
        three(s3="uav = 1\nfrontal = 2\noffset_frd_m = [30.0, 30.0, 0.0]"),
        "slot #2 (uav 1)",
        "is the leader",
    ),
    (
        three(head='swarm = "alpha"\npriority = [1, 2, 3, 4]'),
        "slot",
        "follower 4 (in priority) has no slot",
    ),
    (
        three(
            s2="uav = 2\nfrontal = 3\noffset_frd_m = [-30.0, -30.0, 0.0]",
            s3="uav = 3\nfrontal = 2\noffset_frd_m = [-30.0, 30.0, 0.0]",
        ),
        "slot #1 (uav 2)",
        "frontal chain of uav 2 cycles (2 -> 3 -> 2) and never reaches the leader 1",
    ),
    (
        three(s2="uav = 2\nfrontal = 3\noffset_frd_m = [-30.0, -60.0, 0.0]"),
        "slot #1 (uav 2)",
        "frontal 3 (rank 2) has lower priority than its follower 2 (rank 1)",
    ),
    (
        three(s3="uav = 3\nfrontal = 2\noffset_frd_m = [0.0, 4.0, 0.0]"),
        "slot #2 (uav 3)",
        "uav 2 and uav 3 are 4.000 m apart in the leader frame, closer than min_separation_m = 10",
    ),
    (
        three(
            head='swarm = "alpha"\ntracking = "leader"\npriority = [1, 2, 3]',
            s3="uav = 3\nfrontal = 2\noffset_frd_m = [-30.0, 60.0, 0.0]",
        ),
        "slot #2 (uav 3)",
        "tracking 'leader' references every slot to the leader 1, but uav 3 has frontal 2",
    ),
    (GOOD + "\n[v]\ncount = 3\nspacing_back_m = 30\nspacing_side_m = 30\n", "priority", "not both"),
    ('swarm = "alpha"\n[v]\ncount = 3\nspacing_back_m = 30\n', "v.spacing_side_m", "missing"),
    (
        'swarm = "alpha"\n[v]\ncount = 3.5\nspacing_back_m = 30\nspacing_side_m = 30\n',
        "v.count",
        "integer",
    ),
    (
        'swarm = "alpha"\n[v]\ncount = 3\nspacing_back_m = 0\nspacing_side_m = 30\n',
        "v.spacing_back_m",
        "positive",
    ),
    (
        'swarm = "alpha"\n[v]\ncount = 3\nspacing_back_m = 30\nspacing_side_m = 30\nrows = 2\n',
        "v.rows",
        "unknown key",
    ),
    (
        'swarm = "alpha"\n[v]\ncount = 3\nspacing_back_m = 30\nspacing_side_m = 30\nids = [1, 2]\n',
        "v.ids",
        "list of 3",
    ),
    (
        'swarm = "alpha"\n[v]\ncount = 5\nspacing_back_m = 30\nspacing_side_m = 3\n',
        "v (uav 3)",
        "6.000 m apart",
    ),
    ('swarm = "alpha"\nv = 5\n', "v", "must be a table"),
]


@pytest.mark.parametrize(("text", "location", "fragment"), ERRORS)
def test_each_loading_error_names_file_entry_and_reason(
    text: str, location: str, fragment: str
) -> None:
    with pytest.raises(FormationError) as info:
        loads(text, "plans/bad.toml")
    err = info.value
    assert err.source == "plans/bad.toml"
    assert err.location == location
    assert fragment in err.reason
    assert str(err) == f"plans/bad.toml: {location}: {err.reason}"


def test_load_names_the_file_it_could_not_read(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(FormationError) as info:
        load(missing)
    assert info.value.source == str(missing)
    assert info.value.location == "file"
    bad = tmp_path / "bad.toml"
    bad.write_text(three(head='swarm = "alpha"\npriority = [1, 2, 3, 4]'), encoding="utf-8")
    with pytest.raises(FormationError, match=r"bad\.toml: slot: follower 4 \(in priority\)"):
        load(bad)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(FormationError) as info:
        load(binary)
    assert (info.value.source, info.value.location) == (str(binary), "file")


def test_in_memory_construction_validates_too() -> None:
    with pytest.raises(FormationError, match="its own frontal"):
        Slot(2, 2, (-30.0, 0.0, 0.0))
    with pytest.raises(FormationError, match="x component must be a finite number"):
        Slot(2, 1, (float("inf"), 0.0, 0.0))
    with pytest.raises(FormationError, match="key differs"):
        Formation("alpha", (1, 2), {3: Slot(2, 1, (-30.0, 0.0, 0.0))})
    with pytest.raises(FormationError, match=r"follower 2 .* has no slot"):
        Formation("alpha", (1, 2), {})
    with pytest.raises(FormationError, match=r"uav 9.*not in formation"):
        v_formation(3, 30.0, 30.0, "alpha").rank_of(9)


# --- round trips -------------------------------------------------------------------------------


def odd_formation() -> Formation:
    slots = {
        5: Slot(5, 9, (-12.5, 0.1, -3.0000000000000004)),
        2: Slot(2, 9, (-40.0, 1e-05, 1.5e3)),
        7: Slot(7, 5, (-0.0, 22.25, 0.0)),
    }
    return Formation("bravo-2.x_y", (9, 5, 2, 7), slots, P, 2.5)


@pytest.mark.parametrize(
    "formation",
    [v_formation(9, 30.0, 30.0, "alpha"), v_formation(4, 35.0, 15.0, "alpha", L), odd_formation()],
)
def test_toml_and_bytes_round_trips_are_exact(formation: Formation) -> None:
    assert loads(dumps(formation)) == formation
    assert loads(formation.to_toml()).positions_leader_frd_m() == formation.positions_leader_frd_m()
    wire = formation.to_bytes()
    assert from_bytes(wire) == formation
    assert from_bytes(bytearray(wire)) == formation
    assert from_bytes(memoryview(wire)) == formation
    assert hash(from_bytes(wire)) == hash(formation)


def test_wire_form_is_versioned_compact_json() -> None:
    doc = json.loads(v_formation(2, 30.0, 30.0, "alpha").to_bytes())
    assert doc == {
        "version": 1,
        "swarm": "alpha",
        "tracking": "priority",
        "min_separation_m": 10.0,
        "priority": [1, 2],
        "slot": [{"uav": 2, "frontal": 1, "offset_frd_m": [-30.0, -30.0, 0.0]}],
    }


GARBAGE = [
    b"",
    b"\xff\xfe\xfd",
    b"null",
    b"[]",
    b"{}",
    b'{"version": 2, "swarm": "alpha", "priority": [1]}',
    b'{"version": true, "swarm": "alpha", "priority": [1]}',
    b'{"version": 1, "swarm": "alpha", "priority": [1, 2], "slot": [{"uav": 2, "frontal": 1, "offset_frd_m": [NaN, 0, 0]}]}',
    b'{"version": 1, "swarm": "alpha", "priority": [1, 2], "slot": [{"uav": 2, "frontal": 1, "offset_frd_m": [1e999, 0, 0]}]}',
    b'{"version": 1, "swarm": "alpha", "priority": [' + b"9" * 5000 + b"]}",
    b'{"version": 1, "swarm": "alpha", "priority": [1], "slot": {"uav": 2}}',
    b'{"version": 1, "swarm": "alpha", "priority": [1, 2], "slot": [7]}',
    b"[" * 100_000,
    b" " * (1 << 20) + b"{}",
]


@pytest.mark.parametrize("payload", GARBAGE, ids=range(len(GARBAGE)))
def test_garbage_bytes_raise_formation_error_only(payload: bytes) -> None:
    with pytest.raises(FormationError) as info:
        from_bytes(payload, "swarm/alpha/formation")
    assert info.value.source == "swarm/alpha/formation"


def test_every_truncation_of_a_valid_payload_is_rejected() -> None:
    wire = v_formation(5, 30.0, 30.0, "alpha").to_bytes()
    rejected = 0
    for n in range(len(wire)):
        with pytest.raises(FormationError):
            from_bytes(wire[:n])
        rejected += 1
    assert rejected == len(wire) == 325  # the compact wire form of the paper's V is 325 bytes


SOURCE = "swarm/alpha/formation"
V5_WIRE = v_formation(5, 30.0, 30.0, "alpha").to_bytes()
_SWARM_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-.")
_CLOSEST_V5_M = 30.0 * math.sqrt(2.0)  # uav 1 to uav 2 (and 1-3, 2-4, 3-5) in the leader frame
# the V5 wire form's slots: (label, uav, frontal), in the order they are sent
_V5_SLOTS = [
    ("slot #1 (uav 2)", 2, 1),
    ("slot #2 (uav 3)", 3, 1),
    ("slot #3 (uav 4)", 4, 2),
    ("slot #4 (uav 5)", 5, 3),
]

Outcome = Formation | tuple[str, str] | None
"""What decoding must give: the formation, or (location, a fragment of the reason), or None
when the test does not predict it (then only the postconditions every outcome has apply)."""


def _decode_checked(payload: bytes, expected: Outcome) -> Formation | FormationError:
    """Decode ``payload``; check the outcome against ``expected`` and the postconditions every
    outcome has: an error names the source, a location and a reason; a decoded plan is valid
    and goes through the wire and TOML encoders and back unchanged."""
    try:
        f = from_bytes(payload, SOURCE)
    except FormationError as err:
        assert err.source == SOURCE
        assert err.location and err.reason
        assert str(err) == f"{SOURCE}: {err.location}: {err.reason}"
        if expected is not None:
            assert not isinstance(expected, Formation), f"rejected: {err}"
            assert err.location == expected[0], str(err)
            assert expected[1] in err.reason, str(err)
        return err
    assert isinstance(f, Formation)
    if expected is not None:
        assert expected == f
    wire = f.to_bytes()
    assert from_bytes(wire) == f
    assert from_bytes(wire).to_bytes() == wire
    assert loads(f.to_toml()) == f
    return f


def _json_outcome(payload: bytes) -> Outcome:
    """The outcome fixed by the document's outline, checked before its fields: not JSON, not
    an object, not version 1, an unknown top-level key, no swarm, an unknown tracking mode
    (None past that)."""
    try:
        doc = json.loads(payload.decode("utf-8"), parse_constant=lambda c: float("nan"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return ("payload", "not a JSON formation")
    if _has_non_finite(doc):  # NaN, Infinity: JSON extensions the decoder refuses
        return ("payload", "not a JSON formation")
    if not isinstance(doc, dict):
        return ("payload", f"must be a JSON object, got {type(doc).__name__}")
    version = doc.get("version")
    if isinstance(version, bool) or version != 1:
        return ("version", f"unsupported wire version {version!r} (expected 1)")
    if "guidance" in doc:  # a table of its own, checked by its own module: not predicted here
        return None
    for key in doc:
        if key not in ("version", "swarm", "tracking", "min_separation_m", "priority", "slot", "v"):
            return (key, "unknown key")
    if "swarm" not in doc:
        return ("swarm", "missing")
    if doc.get("tracking", "priority") not in ("priority", "leader"):
        return ("tracking", "must be 'priority' or 'leader'")
    return None


def _has_non_finite(value: object) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, list):
        return any(_has_non_finite(v) for v in value)
    if isinstance(value, dict):
        return any(_has_non_finite(v) for v in value.values())
    return False


def _mutated_wire(wire: bytes, position: int, op: str, byte: int) -> bytes:
    position %= len(wire)
    if op == "replace":
        return wire[:position] + bytes([byte]) + wire[position + 1 :]
    if op == "delete":
        return wire[:position] + wire[position + 1 :]
    return wire[:position] + bytes([byte]) + wire[position:]


def _check_decoded_is_the_document_sent(payload: bytes, f: Formation) -> None:
    """A mutated payload that decodes is the plan its JSON says, field by field."""
    doc = json.loads(payload)
    got = json.loads(f.to_bytes())
    sent = {"tracking": "priority", "min_separation_m": DEFAULT_MIN_SEPARATION_M, **doc}
    for k in ("slot", "priority"):
        assert isinstance(sent[k], list)
    by_uav = sorted(sent["slot"], key=lambda d: d["uav"])
    assert sorted(got.pop("slot"), key=lambda d: d["uav"]) == by_uav
    sent.pop("slot")
    assert got == sent  # JSON numbers compare by value: 30 == 30.0


BYTES = st.one_of(
    st.binary(max_size=400),
    st.builds(
        _mutated_wire,
        st.just(V5_WIRE),
        st.integers(0, len(V5_WIRE) - 1),
        st.sampled_from(["replace", "delete", "insert"]),
        st.one_of(st.integers(0, 255), st.sampled_from(b'0123456789.-,"[]{}')),
    ),
)


@settings(max_examples=400, deadline=None)
@given(BYTES)
def test_random_and_mutated_bytes_are_rejected_with_a_reason_or_decode_exactly(
    payload: bytes,
) -> None:
    got = _decode_checked(payload, _json_outcome(payload))
    if isinstance(got, Formation):
        _check_decoded_is_the_document_sent(payload, got)


def test_every_single_byte_deletion_and_digit_replacement_of_the_v5_wire_form() -> None:
    outcomes = {"decoded": 0, "rejected": 0}
    for position in range(len(V5_WIRE)):
        for op, byte in [("delete", 0), *(("replace", c) for c in b"0123456789")]:
            payload = _mutated_wire(V5_WIRE, position, op, byte)
            if payload == V5_WIRE:
                continue
            got = _decode_checked(payload, _json_outcome(payload))
            if isinstance(got, Formation):
                _check_decoded_is_the_document_sent(payload, got)
                outcomes["decoded"] += 1
            else:
                outcomes["rejected"] += 1
    # both branches are exercised: offsets, ids and the spacing are digits
    assert outcomes["decoded"] >= 100 and outcomes["rejected"] >= 100, outcomes


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**1100), 2**1100)  # past float's range (2**1024), within int-to-str limits
    | st.floats()
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)

FIELD_VALUES = st.one_of(
    JSON_VALUES,
    st.sampled_from([1, 1.0, True, "priority", "leader", 0, -0.0, 42.4, 42.5, 1e308]),
    st.text(alphabet=sorted(_SWARM_CHARS), min_size=0, max_size=70),
    st.floats(-100.0, 100.0),
    st.lists(st.integers(-1, 7), max_size=7),
    st.permutations([1, 2, 3, 4, 5]),
    st.permutations([1, 2, 3, 4, 5]).map(lambda p: [*p, 6]),
)


def _priority_outcome(value: object) -> Outcome:
    """The V5 plan with ``priority`` replaced, by the loader's documented order of checks."""
    if not isinstance(value, list):
        return ("priority", "must be a list of ids")
    if not value:
        return ("priority", "must be a non-empty list of ids")
    rank: dict[int, int] = {}
    for i, uav in enumerate(value):
        if isinstance(uav, bool) or not isinstance(uav, int):
            return (f"priority[{i}]", "a UAV id must be an integer")
        if not 1 <= uav <= 65535:
            return (f"priority[{i}]", f"a UAV id must be in 1..65535, got {uav}")
        if uav in rank:
            return (f"priority[{i}]", f"duplicate id {uav} (already at [{rank[uav]}])")
        rank[uav] = i
    leader = value[0]
    for label, uav, frontal in _V5_SLOTS:
        if uav not in rank:
            return (label, f"uav {uav} is not in priority")
        if frontal not in rank:
            return (label, f"frontal {frontal} of uav {uav} is not in priority")
        if uav == leader:
            return (label, f"uav {leader} is the leader")
    for uav in value[1:]:
        if uav not in (2, 3, 4, 5):
            return ("slot", f"follower {uav} (in priority) has no slot")
    frontal_of = {uav: (label, frontal) for label, uav, frontal in _V5_SLOTS}
    for uav in value[1:]:
        label, frontal = frontal_of[uav]
        if rank[frontal] > rank[uav]:
            return (label, f"frontal {frontal} (rank {rank[frontal]}) has lower priority")
    v5 = v_formation(5, 30.0, 30.0, "alpha")
    return Formation("alpha", tuple(value), dict(v5.slots))


def _slot_outcome(value: object) -> Outcome:
    if not isinstance(value, list):
        return ("slot", "must be an array of tables ([[slot]] entries)")
    if not value:
        return ("slot", "follower 2 (in priority) has no slot")
    for n, entry in enumerate(value, start=1):
        if not isinstance(entry, dict):
            return (f"slot #{n}", f"must be a table, got {type(entry).__name__}")
        for key in entry:
            if key not in ("uav", "frontal", "offset_frd_m"):
                return (f"slot #{n} {key}", "unknown key")
        for key in ("uav", "frontal", "offset_frd_m"):
            if key not in entry:
                return (f"slot #{n} {key}", "missing")
        return None  # a whole slot entry: these keys are out of the strategy's reach
    return None


def _min_separation_outcome(value: object) -> Outcome:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return ("min_separation_m", "must be a number")
    try:
        float(value)
    except OverflowError:  # an integer past float's range
        return ("min_separation_m", "must be a finite number")
    if value < 0:
        return ("min_separation_m", "must not be negative")
    if value > _CLOSEST_V5_M:
        return (
            "slot #1 (uav 2)",
            "uav 1 and uav 2 are 42.426 m apart in the leader frame, closer than min_separation_m",
        )
    return v_formation(5, 30.0, 30.0, "alpha", min_separation_m=float(value))


def _field_outcome(key: str, value: object) -> Outcome:
    """The V5 wire form with ``doc[key] = value``: what decoding must give, worked out from
    the documented checks."""
    if _has_non_finite(value):  # json.dumps writes NaN / Infinity, which are not JSON
        return ("payload", "not a JSON formation")
    v5 = v_formation(5, 30.0, 30.0, "alpha")
    if key == "x":
        return ("x", "unknown key")
    if key == "v":
        return ("priority", "give either a [v] generator or priority and [[slot]], not both")
    if key == "version":
        ok = not isinstance(value, bool) and value == 1
        return v5 if ok else ("version", f"unsupported wire version {value!r}")
    if key == "swarm":
        ok = isinstance(value, str) and 1 <= len(value) <= 64 and set(value) <= _SWARM_CHARS
        return v_formation(5, 30.0, 30.0, value) if ok else ("swarm", "Zenoh key chunk")  # type: ignore[arg-type]
    if key == "tracking":
        if value == "priority" and isinstance(value, str):
            return v5
        if value == "leader" and isinstance(value, str):
            return ("slot #3 (uav 4)", "tracking 'leader' references every slot to the leader 1")
        return ("tracking", f"must be 'priority' or 'leader', got {value!r}")
    if key == "min_separation_m":
        return _min_separation_outcome(value)
    if key == "priority":
        return _priority_outcome(value)
    assert key == "slot"
    return _slot_outcome(value)


@settings(max_examples=600, deadline=None)
@given(
    key=st.sampled_from(
        ["version", "swarm", "tracking", "min_separation_m", "priority", "slot", "v", "x"]
    ),
    value=FIELD_VALUES,
)
def test_a_mutated_field_is_rejected_naming_it_or_decodes_to_the_plan_it_says(
    key: str, value: object
) -> None:
    if key == "min_separation_m" and type(value) in (int, float):
        assume(not 42.0 < value < 43.0 or abs(value - _CLOSEST_V5_M) > 1e-9)  # not on its last bits
    doc = json.loads(V5_WIRE)
    doc[key] = value
    payload = json.dumps(doc).encode("utf-8")
    _decode_checked(payload, _field_outcome(key, value))


@settings(max_examples=200, deadline=None)
@given(order=st.permutations(range(4)), keep=st.sets(st.integers(0, 3), min_size=1))
def test_slots_in_any_order_decode_to_the_same_plan_and_a_missing_one_is_named(
    order: list[int], keep: set[int]
) -> None:
    doc = json.loads(V5_WIRE)
    doc["slot"] = [doc["slot"][i] for i in order if i in keep]
    payload = json.dumps(doc).encode("utf-8")
    missing = [uav for i, (_, uav, _) in enumerate(_V5_SLOTS) if i not in keep]
    expected: Outcome = (
        ("slot", f"follower {missing[0]} (in priority) has no slot")
        if missing
        else v_formation(5, 30.0, 30.0, "alpha")
    )
    got = _decode_checked(payload, expected)
    if isinstance(got, Formation):
        assert got.to_bytes() == V5_WIRE  # sent in priority order, whatever order it came in
