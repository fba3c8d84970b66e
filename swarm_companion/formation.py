"""Formation plans: who follows whom, at which slot offset, read from TOML or generated as a V.

A formation is the paper's hierarchical, prioritized structure (Haghighi et al., JATM 2019,
Eq. 1-2): the UAVs are ranked in a priority order, the first one is the leader (rank 0), and each
follower tracks a virtual leader placed at a slot offset from its *frontal UAV*, a UAV of higher
priority. Following the frontal UAV's chain up always ends at the leader.

Frames and units
----------------
``offset_frd_m`` is the slot position in the frontal UAV's frame: x forward, y right, z down, in
metres. A wingman behind and to the right has x < 0, y > 0. Leader-frame positions
(:meth:`Formation.offset_from_leader_frd_m`) add the offsets along the chain; this is exact for the
steady, level formation, where every aircraft flies the same attitude so all FRD frames are
parallel.

Tracking modes
--------------
``priority``: each follower follows its frontal UAV's actual state (the paper's method, Fig. 3
right). ``leader``: every slot is referenced to the leader (the paper's baseline without
priority, Fig. 3 left); in that mode every slot's ``frontal`` must be the leader.

TOML file format
----------------
Either explicit slots::

    swarm = "alpha"              # Zenoh key chunk: letters, digits, '_', '-', '.'
    tracking = "priority"        # or "leader"; optional, default "priority"
    min_separation_m = 10.0      # optional, default 10 m: the smallest allowed slot spacing
    priority = [1, 2, 3, 4, 5]   # UAV ids, highest priority (the leader) first

    [[slot]]                     # one entry per follower
    uav = 2
    frontal = 1
    offset_frd_m = [-30.0, -30.0, 0.0]

or a generated V (see :func:`v_formation`) instead of ``priority`` and ``[[slot]]``::

    swarm = "alpha"
    [v]
    count = 9
    spacing_back_m = 30.0
    spacing_side_m = 30.0
    ids = [1, 2, 3, 4, 5, 6, 7, 8, 9]   # optional, default 1..count, in priority order

Both forms may carry a ``[guidance]`` table: the guidance law, its parameters, the carrot and
the slot frame every companion flies (format in `swarm_companion.guidance_config`; without
it, pure pursuit at a 2 s carrot in the heading frame).

Loading checks everything and raises :class:`FormationError` naming the file, the key or entry
(``slot #3`` is the third ``[[slot]]`` table) and the reason: bad types, unknown keys, unknown or
duplicate ids, a follower without a slot, a chain that cycles instead of reaching the leader, a
frontal UAV of lower priority than its follower, non-finite offsets, and two UAVs closer than
``min_separation_m`` in the leader frame.

Wire form
---------
:meth:`Formation.to_bytes` gives compact UTF-8 JSON with the same keys plus ``"version": 1``, for
``swarm/<swarm>/formation`` on Zenoh; :func:`from_bytes` validates it the same way and raises only
:class:`FormationError` on any garbage.
"""

from __future__ import annotations

import enum
import json
import math
import re
import tomllib
import types
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarm_companion.guidance_config import DEFAULT_GUIDANCE, GuidanceSpec, GuidanceSpecError

Vec3 = tuple[float, float, float]

DEFAULT_MIN_SEPARATION_M = 10.0
"""Default smallest leader-frame distance between two slots, m: the near-miss distance of the
project's run report (docs/run-report.md), so a held formation never counts as a near miss."""

MAX_UAV_ID = 65535
"""Largest UAV id accepted (fits an unsigned 16-bit field)."""

MAX_FORMATION_SIZE = 1024
"""Largest number of UAVs in one formation; bounds the work done on a received plan."""

MAX_WIRE_BYTES = 1 << 20
"""Largest wire-form payload accepted by :func:`from_bytes`, bytes."""

WIRE_VERSION = 1
"""Schema version of the wire (JSON) form."""

_SWARM_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_TOP_KEYS = ("swarm", "tracking", "min_separation_m", "priority", "slot", "v", "guidance")
_SLOT_KEYS = ("uav", "frontal", "offset_frd_m")
_V_KEYS = ("count", "spacing_back_m", "spacing_side_m", "ids")
_IN_MEMORY = "<formation>"


class FormationError(ValueError):
    """A formation plan is invalid: ``source`` (file), ``location`` (key or entry), ``reason``."""

    def __init__(self, source: str, location: str, reason: str) -> None:
        self.source = source
        self.location = location
        self.reason = reason
        super().__init__(f"{source}: {location}: {reason}")


class TrackingMode(enum.Enum):
    """Which UAV's state a follower's slot is referenced to."""

    PRIORITY = "priority"
    """Follow the frontal UAV's actual state (the paper's prioritized method)."""
    LEADER = "leader"
    """Every slot referenced to the leader (the paper's baseline without priority)."""


def _id_problem(value: object) -> str | None:
    if isinstance(value, bool) or not isinstance(value, int):
        return f"a UAV id must be an integer, got {type(value).__name__} {value!r}"
    if not 1 <= value <= MAX_UAV_ID:
        return f"a UAV id must be in 1..{MAX_UAV_ID}, got {value}"
    return None


def _finite(value: object) -> float | str:
    """The value as a float, or the reason it is not a finite number."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"must be a number, got {type(value).__name__} {value!r}"
    try:
        as_float = float(value)
    except OverflowError:
        return f"must be a finite number, got {value!r}"
    if not math.isfinite(as_float):
        return f"must be a finite number, got {value!r}"
    return as_float


def _number_problem(value: object) -> str | None:
    got = _finite(value)
    return got if isinstance(got, str) else None


def _offset_problem(value: object) -> str | None:
    if not isinstance(value, list | tuple) or len(value) != 3:
        return f"must be 3 numbers [x_fwd, y_right, z_down] in metres, got {value!r}"
    for axis, component in zip("xyz", value, strict=True):
        problem = _number_problem(component)
        if problem is not None:
            return f"{axis} component {problem}"
    return None


@dataclass(frozen=True)
class Slot:
    """One follower's place: the UAV it follows and the slot offset in that UAV's FRD frame, m."""

    uav_id: int
    frontal_id: int
    offset_frd_m: Vec3

    def __post_init__(self) -> None:
        where = f"slot of uav {self.uav_id!r}"
        for name, value in (("uav_id", self.uav_id), ("frontal_id", self.frontal_id)):
            problem = _id_problem(value)
            if problem is not None:
                raise FormationError(_IN_MEMORY, f"{where} {name}", problem)
        problem = _offset_problem(self.offset_frd_m)
        if problem is not None:
            raise FormationError(_IN_MEMORY, f"{where} offset_frd_m", problem)
        if self.frontal_id == self.uav_id:
            raise FormationError(_IN_MEMORY, where, "a UAV cannot be its own frontal UAV")
        x, y, z = (float(c) for c in self.offset_frd_m)
        object.__setattr__(self, "offset_frd_m", (x, y, z))


def _add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _validate(
    swarm: object,
    priority: object,
    slots: Sequence[tuple[str, Slot]],
    tracking: object,
    min_separation_m: object,
    source: str,
) -> None:
    """Check a whole plan; each slot comes with the location label used in messages."""
    if not isinstance(swarm, str) or _SWARM_RE.fullmatch(swarm) is None:
        raise FormationError(
            source,
            "swarm",
            "must be 1-64 characters of letters, digits, '_', '-' or '.' "
            f"(it becomes a Zenoh key chunk), got {swarm!r}",
        )
    if not isinstance(tracking, TrackingMode):
        raise FormationError(source, "tracking", f"must be a TrackingMode, got {tracking!r}")
    min_sep_m = _finite(min_separation_m)
    if isinstance(min_sep_m, str):
        raise FormationError(source, "min_separation_m", min_sep_m)
    if min_sep_m < 0.0:
        raise FormationError(
            source, "min_separation_m", f"must not be negative, got {min_separation_m!r}"
        )
    if not isinstance(priority, tuple | list) or not priority:
        raise FormationError(
            source, "priority", f"must be a non-empty list of ids, got {priority!r}"
        )
    if len(priority) > MAX_FORMATION_SIZE:
        raise FormationError(
            source, "priority", f"{len(priority)} UAVs, more than the {MAX_FORMATION_SIZE} allowed"
        )
    rank: dict[int, int] = {}
    for index, uav in enumerate(priority):
        problem = _id_problem(uav)
        if problem is not None:
            raise FormationError(source, f"priority[{index}]", problem)
        if uav in rank:
            raise FormationError(
                source, f"priority[{index}]", f"duplicate id {uav} (already at [{rank[uav]}])"
            )
        rank[uav] = index
    leader = priority[0]

    by_uav: dict[int, tuple[str, Slot]] = {}
    for label, slot in slots:
        if slot.uav_id not in rank:
            raise FormationError(source, label, f"uav {slot.uav_id} is not in priority")
        if slot.frontal_id not in rank:
            raise FormationError(
                source, label, f"frontal {slot.frontal_id} of uav {slot.uav_id} is not in priority"
            )
        if slot.uav_id == leader:
            raise FormationError(
                source, label, f"uav {leader} is the leader (first in priority) and takes no slot"
            )
        if slot.uav_id in by_uav:
            raise FormationError(
                source,
                label,
                f"duplicate slot for uav {slot.uav_id} (already in {by_uav[slot.uav_id][0]})",
            )
        by_uav[slot.uav_id] = (label, slot)
    for uav in priority[1:]:
        if uav not in by_uav:
            raise FormationError(source, "slot", f"follower {uav} (in priority) has no slot")

    for uav in priority[1:]:
        label, _ = by_uav[uav]
        chain = [uav]
        current = uav
        while current != leader:
            current = by_uav[current][1].frontal_id
            if current in chain:
                loop = " -> ".join(str(u) for u in [*chain[chain.index(current) :], current])
                raise FormationError(
                    source,
                    label,
                    f"frontal chain of uav {uav} cycles ({loop}) and never reaches the leader {leader}",
                )
            chain.append(current)

    for uav in priority[1:]:
        label, slot = by_uav[uav]
        if rank[slot.frontal_id] > rank[uav]:
            raise FormationError(
                source,
                label,
                f"frontal {slot.frontal_id} (rank {rank[slot.frontal_id]}) has lower priority than "
                f"its follower {uav} (rank {rank[uav]}); a UAV may only follow a higher-priority UAV",
            )
        if tracking is TrackingMode.LEADER and slot.frontal_id != leader:
            raise FormationError(
                source,
                label,
                f"tracking 'leader' references every slot to the leader {leader}, "
                f"but uav {uav} has frontal {slot.frontal_id}",
            )

    positions = _leader_frame_positions(priority, {u: s for u, (_, s) in by_uav.items()})
    if len(priority) > 1 and min_sep_m > 0.0:
        pos = np.array([positions[u] for u in priority], dtype=np.float64)
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        dist[np.tril_indices(len(priority))] = np.inf
        i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
        closest = float(dist[i, j])
        if closest < min_sep_m:
            first, second = priority[int(i)], priority[int(j)]
            label = by_uav[second][0]
            raise FormationError(
                source,
                label,
                f"uav {first} and uav {second} are {closest:.3f} m apart in the leader frame, "
                f"closer than min_separation_m = {min_sep_m:g}",
            )


def _leader_frame_positions(priority: Sequence[int], slots: Mapping[int, Slot]) -> dict[int, Vec3]:
    """Leader-frame FRD position of each UAV, m; needs frontal UAVs ranked before followers."""
    positions: dict[int, Vec3] = {priority[0]: (0.0, 0.0, 0.0)}
    for uav in priority[1:]:
        slot = slots[uav]
        positions[uav] = _add(positions[slot.frontal_id], slot.offset_frd_m)
    return positions


@dataclass(frozen=True)
class Formation:
    """A validated formation plan: priority order (leader first), follower slots, tracking mode.

    ``slots`` maps each follower id to its :class:`Slot` (the leader has none). Construction
    validates the plan and raises :class:`FormationError` when it is inconsistent.
    """

    swarm: str
    priority: tuple[int, ...]
    slots: Mapping[int, Slot]
    tracking: TrackingMode = TrackingMode.PRIORITY
    min_separation_m: float = DEFAULT_MIN_SEPARATION_M
    guidance: GuidanceSpec = DEFAULT_GUIDANCE
    _rank: Mapping[int, int] = field(init=False, repr=False, compare=False)
    _pos_leader_frd_m: Mapping[int, Vec3] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.slots, Mapping):
            raise FormationError(_IN_MEMORY, "slots", f"must be a mapping, got {self.slots!r}")
        labelled: list[tuple[str, Slot]] = []
        for key, slot in self.slots.items():
            if not isinstance(slot, Slot):
                raise FormationError(_IN_MEMORY, f"slots[{key!r}]", f"not a Slot: {slot!r}")
            if key != slot.uav_id:
                raise FormationError(
                    _IN_MEMORY, f"slots[{key!r}]", f"key differs from the slot's uav {slot.uav_id}"
                )
            labelled.append((f"slot of uav {slot.uav_id}", slot))
        _validate(
            self.swarm,
            self.priority,
            labelled,
            self.tracking,
            self.min_separation_m,
            _IN_MEMORY,
        )
        priority = tuple(self.priority)
        ordered = {u: self.slots[u] for u in priority[1:]}
        object.__setattr__(self, "priority", priority)
        object.__setattr__(self, "min_separation_m", float(self.min_separation_m))
        object.__setattr__(self, "slots", types.MappingProxyType(ordered))
        object.__setattr__(
            self, "_rank", types.MappingProxyType({u: i for i, u in enumerate(priority)})
        )
        object.__setattr__(
            self,
            "_pos_leader_frd_m",
            types.MappingProxyType(_leader_frame_positions(priority, ordered)),
        )

    def __hash__(self) -> int:
        return hash(
            (
                self.swarm,
                self.priority,
                tuple(self.slots.values()),
                self.tracking,
                self.min_separation_m,
                self.guidance,
            )
        )

    @property
    def leader_id(self) -> int:
        """The leader's UAV id (rank 0)."""
        return self.priority[0]

    @property
    def followers(self) -> tuple[int, ...]:
        """Follower ids in priority order."""
        return self.priority[1:]

    def __contains__(self, uav_id: object) -> bool:
        return uav_id in self._rank

    def _require(self, uav_id: int) -> None:
        if uav_id not in self._rank:
            raise FormationError(
                _IN_MEMORY, f"uav {uav_id!r}", f"not in formation of swarm {self.swarm!r}"
            )

    def rank_of(self, uav_id: int) -> int:
        """Position in the priority order: 0 for the leader, 1 for the highest-priority follower."""
        self._require(uav_id)
        return self._rank[uav_id]

    def frontal_of(self, uav_id: int) -> int | None:
        """The UAV this one follows, or None for the leader."""
        self._require(uav_id)
        slot = self.slots.get(uav_id)
        return None if slot is None else slot.frontal_id

    def chain_of(self, uav_id: int) -> tuple[int, ...]:
        """The UAV, its frontal UAV, that one's frontal UAV, ..., up to and including the leader."""
        self._require(uav_id)
        chain = [uav_id]
        while chain[-1] != self.leader_id:
            chain.append(self.slots[chain[-1]].frontal_id)
        return tuple(chain)

    def offset_from_leader_frd_m(self, uav_id: int) -> Vec3:
        """Slot position in the leader's FRD frame, m: the offsets summed along the chain."""
        self._require(uav_id)
        return self._pos_leader_frd_m[uav_id]

    def positions_leader_frd_m(self) -> dict[int, Vec3]:
        """Every UAV's slot position in the leader's FRD frame, m (the leader at the origin)."""
        return dict(self._pos_leader_frd_m)

    def to_leader_tracking(self) -> Formation:
        """The same shape with every slot referenced to the leader (tracking mode LEADER)."""
        slots = {u: Slot(u, self.leader_id, self._pos_leader_frd_m[u]) for u in self.priority[1:]}
        return Formation(
            self.swarm,
            self.priority,
            slots,
            TrackingMode.LEADER,
            self.min_separation_m,
            self.guidance,
        )

    def _document(self) -> dict[str, object]:
        doc: dict[str, object] = {
            "swarm": self.swarm,
            "tracking": self.tracking.value,
            "min_separation_m": self.min_separation_m,
            "priority": list(self.priority),
            "slot": [
                {"uav": s.uav_id, "frontal": s.frontal_id, "offset_frd_m": list(s.offset_frd_m)}
                for s in self.slots.values()
            ],
        }
        if self.guidance != DEFAULT_GUIDANCE:
            doc["guidance"] = self.guidance.to_table()
        return doc

    def to_toml(self) -> str:
        """The plan as a TOML document with explicit slots, readable by :func:`loads`."""
        lines = [
            "# Formation plan for swarm-companion; format: swarm_companion/formation.py.",
            "# offset_frd_m: slot in the frontal UAV's frame, x forward, y right, z down, metres.",
            f'swarm = "{self.swarm}"',
            f'tracking = "{self.tracking.value}"',
            f"min_separation_m = {self.min_separation_m!r}",
            f"priority = [{', '.join(str(u) for u in self.priority)}]",
        ]
        for s in self.slots.values():
            x, y, z = s.offset_frd_m
            lines += [
                "",
                "[[slot]]",
                f"uav = {s.uav_id}",
                f"frontal = {s.frontal_id}",
                f"offset_frd_m = [{x!r}, {y!r}, {z!r}]",
            ]
        if self.guidance != DEFAULT_GUIDANCE:
            lines += ["", *self.guidance.toml_lines()]
        return "\n".join(lines) + "\n"

    def to_bytes(self) -> bytes:
        """Compact UTF-8 JSON wire form with ``"version"``, readable by :func:`from_bytes`."""
        document = {"version": WIRE_VERSION, **self._document()}
        return json.dumps(document, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _v_slots(
    ids: Sequence[int], spacing_back_m: float, spacing_side_m: float, tracking: TrackingMode
) -> dict[int, Slot]:
    slots: dict[int, Slot] = {}
    leader = ids[0]
    for k in range(1, len(ids)):
        row = (k + 1) // 2
        side_sign = -1.0 if k % 2 == 1 else 1.0  # odd index: left arm (y < 0)
        if tracking is TrackingMode.PRIORITY:
            frontal = leader if row == 1 else ids[k - 2]
            offset = (-spacing_back_m, side_sign * spacing_side_m, 0.0)
        else:
            frontal = leader
            offset = (-row * spacing_back_m, side_sign * row * spacing_side_m, 0.0)
        slots[ids[k]] = Slot(ids[k], frontal, offset)
    return slots


def _check_v_args(
    count: object, spacing_back_m: object, spacing_side_m: object, ids: object, source: str, at: str
) -> None:
    if (
        isinstance(count, bool)
        or not isinstance(count, int)
        or not 1 <= count <= MAX_FORMATION_SIZE
    ):
        raise FormationError(
            source, f"{at}count", f"must be an integer in 1..{MAX_FORMATION_SIZE}, got {count!r}"
        )
    for name, value in (("spacing_back_m", spacing_back_m), ("spacing_side_m", spacing_side_m)):
        spacing_m = _finite(value)
        if isinstance(spacing_m, str):
            raise FormationError(source, f"{at}{name}", spacing_m)
        if spacing_m <= 0.0:
            raise FormationError(source, f"{at}{name}", f"must be positive, got {value!r}")
    if ids is not None:
        if not isinstance(ids, list | tuple) or len(ids) != count:
            raise FormationError(
                source, f"{at}ids", f"must be a list of {count} UAV ids (count), got {ids!r}"
            )
        for index, uav in enumerate(ids):
            problem = _id_problem(uav)
            if problem is not None:
                raise FormationError(source, f"{at}ids[{index}]", problem)
        duplicates = sorted({u for u in ids if ids.count(u) > 1})
        if duplicates:
            raise FormationError(source, f"{at}ids", f"duplicate ids {duplicates}")


def v_formation(
    count: int,
    spacing_back_m: float,
    spacing_side_m: float,
    swarm: str,
    tracking: TrackingMode = TrackingMode.PRIORITY,
    *,
    ids: Sequence[int] | None = None,
    min_separation_m: float = DEFAULT_MIN_SEPARATION_M,
) -> Formation:
    """A V of ``count`` UAVs, the leader at the apex and followers row behind row.

    Priority order (and the default ids 1..count) runs by rows: leader, row 1 left, row 1 right,
    row 2 left, row 2 right, ...; with an even count the last row has only its left UAV. Row r
    sits at (-r * spacing_back_m, -/+ r * spacing_side_m, 0) in the leader's FRD frame, m (left is
    y < 0). In PRIORITY mode each follower's frontal UAV is the one directly ahead on its own arm
    (row 1 follows the leader) at offset (-spacing_back_m, -/+ spacing_side_m, 0): the paper's
    "virtual leader for a follower at each row is formed within the reference distance from the
    direct frontal UAV". In LEADER mode every frontal is the leader and the offset is the
    accumulated one.

    For five UAVs this is the paper's Table 4 layout (leader heading along X/East, left = North):
    id 1 = Leader, 2 = Follower1 (row 1 left), 3 = Follower3 (row 1 right), 4 = Follower2 (row 2
    left, behind Follower1), 5 = Follower4 (row 2 right, behind Follower3).
    """
    _check_v_args(count, spacing_back_m, spacing_side_m, ids, _IN_MEMORY, "")
    id_list = tuple(ids) if ids is not None else tuple(range(1, count + 1))
    slots = _v_slots(id_list, float(spacing_back_m), float(spacing_side_m), tracking)
    return Formation(swarm, id_list, slots, tracking, min_separation_m)


def _reject_unknown(
    table: Mapping[str, object], allowed: Iterable[str], source: str, at: str
) -> None:
    allowed = tuple(allowed)
    for key in table:
        if key not in allowed:
            raise FormationError(
                source, f"{at}{key}", f"unknown key (allowed: {', '.join(allowed)})"
            )


def _from_document(doc: object, source: str) -> Formation:
    """Build and validate a formation from a parsed TOML/JSON document."""
    if not isinstance(doc, dict):
        raise FormationError(
            source, "document", f"must be a table/object, got {type(doc).__name__}"
        )
    _reject_unknown(doc, _TOP_KEYS, source, "")
    if "swarm" not in doc:
        raise FormationError(source, "swarm", "missing (the swarm name is required)")
    swarm = doc["swarm"]
    tracking_text = doc.get("tracking", TrackingMode.PRIORITY.value)
    try:
        tracking = TrackingMode(tracking_text)
    except ValueError:
        raise FormationError(
            source, "tracking", f"must be 'priority' or 'leader', got {tracking_text!r}"
        ) from None
    min_sep = doc.get("min_separation_m", DEFAULT_MIN_SEPARATION_M)
    guidance = DEFAULT_GUIDANCE
    if "guidance" in doc:
        try:
            guidance = GuidanceSpec.from_table(doc["guidance"], "guidance")
        except GuidanceSpecError as exc:
            location, _, reason = str(exc).partition(": ")  # "guidance.pn: unknown key ..."
            raise FormationError(source, location, reason) from None

    if "v" in doc:
        extra = [k for k in ("priority", "slot") if k in doc]
        if extra:
            raise FormationError(
                source, extra[0], "give either a [v] generator or priority and [[slot]], not both"
            )
        v = doc["v"]
        if not isinstance(v, dict):
            raise FormationError(source, "v", f"must be a table, got {type(v).__name__}")
        _reject_unknown(v, _V_KEYS, source, "v.")
        for key in ("count", "spacing_back_m", "spacing_side_m"):
            if key not in v:
                raise FormationError(source, f"v.{key}", "missing")
        count, back, side, ids = v["count"], v["spacing_back_m"], v["spacing_side_m"], v.get("ids")
        _check_v_args(count, back, side, ids, source, "v.")
        id_list = tuple(ids) if ids is not None else tuple(range(1, count + 1))
        slots = _v_slots(id_list, float(back), float(side), tracking)
        labelled = [(f"v (uav {u})", s) for u, s in slots.items()]
        _validate(swarm, id_list, labelled, tracking, min_sep, source)
        return Formation(swarm, id_list, slots, tracking, min_sep, guidance)

    if "priority" not in doc:
        raise FormationError(source, "priority", "missing (or give a [v] generator table)")
    priority = doc["priority"]
    if not isinstance(priority, list):
        raise FormationError(source, "priority", f"must be a list of ids, got {priority!r}")
    raw_slots = doc.get("slot", [])
    if not isinstance(raw_slots, list):
        raise FormationError(source, "slot", "must be an array of tables ([[slot]] entries)")
    labelled = []
    for number, entry in enumerate(raw_slots, start=1):
        label = f"slot #{number}"
        if not isinstance(entry, dict):
            raise FormationError(source, label, f"must be a table, got {type(entry).__name__}")
        _reject_unknown(entry, _SLOT_KEYS, source, f"{label} ")
        for key in _SLOT_KEYS:
            if key not in entry:
                raise FormationError(source, f"{label} {key}", "missing")
        for key in ("uav", "frontal"):
            problem = _id_problem(entry[key])
            if problem is not None:
                raise FormationError(source, f"{label} {key}", problem)
        label = f"slot #{number} (uav {entry['uav']})"
        problem = _offset_problem(entry["offset_frd_m"])
        if problem is not None:
            raise FormationError(source, f"{label} offset_frd_m", problem)
        try:
            slot = Slot(entry["uav"], entry["frontal"], tuple(entry["offset_frd_m"]))
        except FormationError as exc:
            raise FormationError(source, label, exc.reason) from None
        labelled.append((label, slot))
    _validate(swarm, priority, labelled, tracking, min_sep, source)
    return Formation(
        swarm,
        tuple(priority),
        {s.uav_id: s for _, s in labelled},
        tracking,
        min_sep,
        guidance,
    )


def loads(text: str, source: str = "<string>") -> Formation:
    """Parse a formation from TOML text; ``source`` names it in error messages."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FormationError(source, "toml", f"not valid TOML: {exc}") from None
    return _from_document(doc, source)


def load(path: str | Path) -> Formation:
    """Read and validate a formation TOML file."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise FormationError(source, "file", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise FormationError(source, "file", f"not UTF-8 text: {exc.reason}") from None
    return loads(text, source)


def dumps(formation: Formation) -> str:
    """The formation as TOML text (same as :meth:`Formation.to_toml`)."""
    return formation.to_toml()


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name}")


def from_bytes(data: bytes | bytearray | memoryview, source: str = "<bytes>") -> Formation:
    """Decode and validate the wire form; raises :class:`FormationError` and nothing else."""
    try:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise FormationError(source, "payload", f"must be bytes, got {type(data).__name__}")
        if len(data) > MAX_WIRE_BYTES:
            raise FormationError(
                source, "payload", f"{len(data)} bytes, more than the {MAX_WIRE_BYTES} allowed"
            )
        try:
            doc = json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise FormationError(source, "payload", f"not a JSON formation: {exc}") from None
        if not isinstance(doc, dict):
            raise FormationError(
                source, "payload", f"must be a JSON object, got {type(doc).__name__}"
            )
        version = doc.pop("version", None)
        if isinstance(version, bool) or version != WIRE_VERSION:
            raise FormationError(
                source, "version", f"unsupported wire version {version!r} (expected {WIRE_VERSION})"
            )
        return _from_document(doc, source)
    except FormationError:
        raise
    except Exception as exc:  # a received plan must never take the daemon down
        raise FormationError(
            source, "payload", f"unreadable ({type(exc).__name__}: {exc})"
        ) from None
