"""Formation metrics and the run report, shared by the SITL harness and the batch engine.

Input is `Tracks`: every vehicle's state resampled on one time grid of common simulated time,
seconds since START (t = 0), in local NED metres at the scenario's home. Between two samples a
vehicle is taken to move in a straight line at constant speed (the track is piecewise linear);
every distance below is exact for that motion. `build_report` uses only the samples at t >= 0.
Output is the run report, a JSON-ready dict (see `build_report`).

Definitions
-----------
Slot frame (`SlotFrame`, as the companion flies it): the rotation that turns a slot offset
(x forward, y right, z down, m) into NED. HEADING: yaw only, z unchanged. COURSE: yaw replaced
by the ground course atan2(v_east, v_north) when the horizontal ground speed is at least
`MIN_COURSE_SPEED_MPS` (1 m/s), else the yaw. FORMATION: COURSE, of the planned leader for
every follower. BODY: the full 3-2-1 rotation of roll, pitch and yaw (needs `Tracks.roll_rad`
and `Tracks.pitch_rad`).

Slot of a follower at t (`slot_positions`): its frontal UAV's position plus its slot offset
rotated by the frontal UAV's slot frame (the leader's in FORMATION); this is the point the
companion steers to (the companion's leader course is filtered, the report's raw).
`slot_error_*`: the follower's distance to it.

Shape slot of a follower at t (`shape_slot_positions`): the leader's position plus the
follower's offset from the leader (the slot offsets summed along its chain of frontal UAVs)
rotated by the leader's slot frame: where the follower belongs in the whole V. `shape_error_*`:
the distance to it. In a steady level V the two slots coincide; down a chain the distortions of
each frontal UAV add up in the shape error, never in the slot error.

Convergence: a follower has converged at `convergence_time_s` if its slot error is at most
`converge_radius_m` (5 m) at every sample from then to the end of the recording, and that final
stretch lasts at least `converge_hold_s` (10 s). A follower at its slot from 100 s to 150 s of a
300 s run has not converged. The formation has converged when every follower has, at the latest
of their times.

Holds and breaks: the V holds over a stretch of consecutive samples at which every follower is
within `converge_radius_m` of its slot, if the stretch lasts at least `converge_hold_s` (from its
first sample to its last). `first_held_s` is the start of the first such stretch (None without
one); `held_s` the summed length of all of them; `breaks` the number of them that ended before
the recording did, each at a sample with some follower outside its radius. A V that has
converged ends in a hold that starts at its convergence time, which is not a break. In a long
flight `held_s / breaks` is the mean time the V holds between two breaks.

Reached: a follower first reached its slot at `reached_slot_s`, its first sample with a slot
error of at most `converge_radius_m`, whether it stayed or not. `slot_error_max_since_reached_m`
is its largest slot error from then to the end: how far a follower that once had its slot was
thrown from it again (None for both when it never got there). The formation's is the largest
over the followers that reached their slots.

`convergence_bound_s` of a follower: the earliest time at which an aircraft leaving the
follower's position at t = 0 in a straight line at `top_speed_mps` could be within
`converge_radius_m` of the follower's shape slot, moving as it moved with the leader's recorded
track: the first t with |shape_slot(t) − p(0)| − radius <= top_speed · t. No aircraft of that top
speed can be within the radius of that slot sooner, whatever it flies, so this is a lower bound
(for the slot of the steady V; the frontal-referenced slot coincides with it there), provided
`top_speed_mps` is the top ground speed: in wind, the top airspeed plus the wind speed. None when
the slot is out of reach within the recording. The formation's bound is the largest of the
followers' (None if any is None). `convergence_ratio` = convergence_time_s / convergence_bound_s
(None when either is None or the bound is 0).

Separation: for every pair of vehicles and every interval between two samples, the minimum
distance of the linearly interpolated relative position (two aircraft that pass 2 m apart
between two samples 10 m apart count as 2 m). `min_separation_m` is the smallest. A collision is
a pair closer than `collision_radius_m` (3 m, about one wingspan); a near miss a pair closer than
`near_miss_m` (10 m). An episode is a maximal run of consecutive intervals of one pair whose
minimum is below the radius; each is counted once, at its start (the time the interpolated
distance first drops below the radius). A collision episode lies inside a near-miss episode, so a
collision is also counted as a near miss. Counted over the whole run, and per phase: gathering
(intervals that start before the formation's convergence time) and holding (from it on); an
episode belongs to the phase in which it starts. Each phase also has its own `min_separation_m`
and `duration_s`. When the V never forms, the whole run is gathering and holding is empty
(min_separation_m None, no episodes, duration 0). An interval counts only while both vehicles
of the pair are alive at both its ends (`Tracks.alive`): a lost vehicle is no obstacle.

Lost vehicles (`Tracks.alive` False from a time on): the slot, shape and convergence figures
are those of the formation as planned, so they are measured up to the first loss (the samples
before it); separation is measured over the whole run among the vehicles alive. Each vehicle
entry says when it was lost (`lost_at_s`). The V the survivors fly after the last loss is judged
in ``replanned``: each live follower behind its first live UAV up its planned chain with the
offsets summed, the highest-priority survivor leading (`replanned_formation`, the companions'
own re-planning), from `replan_settle_s` (30 s) after the last loss to the end: slot error rms
and max over those followers (None without samples; the block is None without a loss, or with
fewer than two survivors).

Setpoint stream of a follower (`setpoint_stats`): from the times, on the common time base, at
which its AUTOPILOT received each SET_ATTITUDE_TARGET, over the interval during which the follower
was meant to be in GUIDED: from `guided_from_s` (by default its first sample at t >= 0 in
ArduPlane GUIDED; a later fall to LOITER is a failure and still counts as meant-to-be-GUIDED) to
the end of the recording, or its own loss, or its promotion to leader for good (`guided_until_s`;
in SITL from its companion's event log). `setpoint_rate_hz`: arrivals in the interval / its duration.
`setpoint_rate_min_1s_hz`: the fewest arrivals in any window [t, t + 1 s) inside the interval
(None if it is shorter than 1 s). `setpoint_gap_max_s`: the longest stretch of the interval
without an arrival, the stretches before the first and after the last arrival included.
`setpoint_deadline_misses`: a setpoint is due every `setpoint_period_s` (0.02 s) with one and a
half periods of tolerance, so a gap g misses max(0, ceil(g / period − 1.5)) deadlines; summed over
the gaps.

`failsafes` of a follower: the number of times its mode track enters LOITER.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm_companion.clock import MISS_TOLERANCE, missed_deadlines
from swarm_companion.formation import Formation, Slot
from swarm_companion.frames import euler_to_dcm, heading_dcm
from swarm_companion.guidance import SlotFrame
from swarm_companion.hierarchy import assignment
from swarm_companion.kinematics import MIN_COURSE_SPEED_MPS
from swarm_companion.modes import ArduPlaneMode

COLLISION_RADIUS_M = 3.0
NEAR_MISS_M = 10.0
CONVERGE_RADIUS_M = 5.0
CONVERGE_RADIUS_BY_TURBULENCE_M = {"none": 5.0, "light": 5.0, "moderate": 10.0, "severe": 10.0}
"""The convergence radius a flight in each turbulence level is judged with, m (the floors of
formation flight in real air): what `swarm-sim run`, `batch`, `sitl` and `envelope` use when no
radius is given."""
CONVERGE_HOLD_S = 10.0
REPLAN_SETTLE_S = 30.0
SETPOINT_PERIOD_S = 0.02


@dataclass(frozen=True)
class Tracks:
    """States of N vehicles on a common time grid. Arrays (N, T, ...) in vehicle order `ids`.

    ``t_s`` (T,) strictly increasing, s since START; ``pos_ned_m``, ``vel_ned_mps`` (N, T, 3);
    ``yaw_rad``, ``airspeed_mps``, ``mode`` (ArduPlane custom mode, int) (N, T); ``roll_rad``
    and ``pitch_rad`` (N, T) or None (needed only for the BODY slot frame); ``alive`` (N, T)
    bool or None (every vehicle alive throughout): False from a lost vehicle's loss on, where
    its other arrays hold its last known state; ``extra`` any other (N, T, ...) arrays, e.g.
    control surfaces. Shapes are checked on construction.
    """

    ids: tuple[int, ...]
    t_s: np.ndarray  # (T,)
    pos_ned_m: np.ndarray  # (N, T, 3)
    vel_ned_mps: np.ndarray  # (N, T, 3)
    yaw_rad: np.ndarray  # (N, T)
    airspeed_mps: np.ndarray  # (N, T)
    mode: np.ndarray  # (N, T) int, ArduPlane custom mode
    roll_rad: np.ndarray | None = None  # (N, T), for the BODY slot frame
    pitch_rad: np.ndarray | None = None  # (N, T), for the BODY slot frame
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. surfaces (N, T, 4)
    alive: np.ndarray | None = None  # (N, T) bool; None: every vehicle alive throughout

    def __post_init__(self) -> None:
        n = len(self.ids)
        if len(set(self.ids)) != n:
            raise ValueError(f"Tracks.ids: duplicate ids in {self.ids}")
        if np.ndim(self.t_s) != 1:
            raise ValueError(f"Tracks.t_s: must be 1-D, got shape {np.shape(self.t_s)}")
        t = np.asarray(self.t_s, dtype=np.float64)
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0.0):
            raise ValueError("Tracks.t_s: must be finite and strictly increasing")
        nt = len(t)
        shapes: dict[str, np.ndarray | None] = {
            "pos_ned_m": self.pos_ned_m,
            "vel_ned_mps": self.vel_ned_mps,
            "yaw_rad": self.yaw_rad,
            "airspeed_mps": self.airspeed_mps,
            "mode": self.mode,
            "roll_rad": self.roll_rad,
            "pitch_rad": self.pitch_rad,
            "alive": self.alive,
        }
        if self.alive is not None and np.asarray(self.alive).dtype != np.bool_:
            raise ValueError(f"Tracks.alive: must be bool, got {np.asarray(self.alive).dtype}")
        for name, arr in shapes.items():
            if arr is None:
                continue
            want = (n, nt, 3) if name in ("pos_ned_m", "vel_ned_mps") else (n, nt)
            if np.shape(arr) != want:
                raise ValueError(f"Tracks.{name}: shape {np.shape(arr)}, expected {want}")
        for name, arr in self.extra.items():
            if np.shape(arr)[:2] != (n, nt):
                raise ValueError(
                    f"Tracks.extra[{name!r}]: shape {np.shape(arr)}, expected ({n}, {nt}, ...)"
                )

    def index(self, uav_id: int) -> int:
        return self.ids.index(uav_id)

    def since(self, t0_s: float) -> Tracks:
        """The part of the tracks at t >= t0_s."""
        return self._cut(int(np.searchsorted(self.t_s, t0_s - 1e-9)), len(self.t_s))

    def before(self, t1_s: float) -> Tracks:
        """The part of the tracks at t < t1_s (the first sample at least)."""
        return self._cut(0, max(1, int(np.searchsorted(self.t_s, t1_s - 1e-9))))

    def _cut(self, k0: int, k1: int) -> Tracks:
        def part(a: np.ndarray | None) -> Any:
            return None if a is None else a[:, k0:k1]

        return Tracks(
            ids=self.ids,
            t_s=self.t_s[k0:k1],
            pos_ned_m=part(self.pos_ned_m),
            vel_ned_mps=part(self.vel_ned_mps),
            yaw_rad=part(self.yaw_rad),
            airspeed_mps=part(self.airspeed_mps),
            mode=part(self.mode),
            roll_rad=part(self.roll_rad),
            pitch_rad=part(self.pitch_rad),
            extra={name: a[:, k0:k1] for name, a in self.extra.items()},
            alive=part(self.alive),
        )

    def lost_at_s(self) -> dict[int, float]:
        """Each lost vehicle's loss: the time of its first sample not alive, s."""
        if self.alive is None:
            return {}
        out = {}
        for i, uid in enumerate(self.ids):
            dead = np.flatnonzero(~self.alive[i])
            if dead.size:
                out[uid] = float(self.t_s[dead[0]])
        return out


# --------------------------------------------------------------------------- slots


def slot_frame_dcm(
    tracks: Tracks, uav_id: int, slot_frame: SlotFrame = SlotFrame.HEADING
) -> np.ndarray:
    """Rotation (T, 3, 3) from `uav_id`'s slot frame to NED at every sample."""
    j = tracks.index(uav_id)
    yaw = np.asarray(tracks.yaw_rad[j], dtype=np.float64)
    if slot_frame is SlotFrame.BODY:
        if tracks.roll_rad is None or tracks.pitch_rad is None:
            raise ValueError(
                "the BODY slot frame needs Tracks.roll_rad and Tracks.pitch_rad "
                f"(roll_rad is {'set' if tracks.roll_rad is not None else 'None'}, "
                f"pitch_rad is {'set' if tracks.pitch_rad is not None else 'None'})"
            )
        return euler_to_dcm(tracks.roll_rad[j], tracks.pitch_rad[j], yaw)
    if slot_frame in (SlotFrame.COURSE, SlotFrame.FORMATION):
        v = np.asarray(tracks.vel_ned_mps[j], dtype=np.float64)
        moving = np.hypot(v[:, 0], v[:, 1]) >= MIN_COURSE_SPEED_MPS
        yaw = np.where(moving, np.arctan2(v[:, 1], v[:, 0]), yaw)
    return heading_dcm(np.atleast_1d(yaw))


def _require_tracked(tracks: Tracks, follower: int, uav: int, what: str) -> None:
    if uav not in tracks.ids:
        raise ValueError(
            f"follower {follower}: its {what} UAV {uav} has no track (tracked: {list(tracks.ids)})"
        )


def _rotate(dcm: np.ndarray, offset: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(np.einsum("tij,j->ti", dcm, np.asarray(offset, dtype=np.float64)))


def slot_positions(
    tracks: Tracks, formation: Formation, slot_frame: SlotFrame = SlotFrame.HEADING
) -> dict[int, np.ndarray]:
    """Each follower's slot (T, 3) in NED: frontal position + offset in the frontal's slot frame
    (for `SlotFrame.FORMATION`, the planned leader's course frame).

    Raises ValueError naming the follower and its frontal UAV (or the leader) when it has no
    track.
    """
    out: dict[int, np.ndarray] = {}
    frames: dict[int, np.ndarray] = {}
    for fid, slot in formation.slots.items():
        _require_tracked(tracks, fid, slot.frontal_id, "frontal")
        turner = slot.frontal_id
        if slot_frame is SlotFrame.FORMATION:
            turner = formation.leader_id
            _require_tracked(tracks, fid, turner, "leader")
        if turner not in frames:
            frames[turner] = slot_frame_dcm(tracks, turner, slot_frame)
        j = tracks.index(slot.frontal_id)
        out[fid] = tracks.pos_ned_m[j] + _rotate(frames[turner], slot.offset_frd_m)
    return out


def shape_slot_positions(
    tracks: Tracks, formation: Formation, slot_frame: SlotFrame = SlotFrame.HEADING
) -> dict[int, np.ndarray]:
    """Each follower's place (T, 3) in the whole V: leader position + its offset from the leader
    (`Formation.offset_from_leader_frd_m`) in the leader's slot frame.

    Raises ValueError naming the follower and the leader when the leader has no track.
    """
    leader = formation.leader_id
    out: dict[int, np.ndarray] = {}
    if not formation.slots:
        return out
    _require_tracked(tracks, next(iter(formation.slots)), leader, "leader")
    dcm = slot_frame_dcm(tracks, leader, slot_frame)
    p_leader = tracks.pos_ned_m[tracks.index(leader)]
    for fid in formation.slots:
        out[fid] = p_leader + _rotate(dcm, formation.offset_from_leader_frd_m(fid))
    return out


def _distances_to(tracks: Tracks, slots: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    for fid, slot in slots.items():
        if fid not in tracks.ids:
            raise ValueError(f"follower {fid} has no track (tracked: {list(tracks.ids)})")
        out[fid] = np.linalg.norm(tracks.pos_ned_m[tracks.index(fid)] - slot, axis=-1)
    return out


def slot_errors(
    tracks: Tracks, formation: Formation, slot_frame: SlotFrame = SlotFrame.HEADING
) -> dict[int, np.ndarray]:
    """Distance (T,) from each follower to its slot (`slot_positions`), m."""
    return _distances_to(tracks, slot_positions(tracks, formation, slot_frame))


def shape_errors(
    tracks: Tracks, formation: Formation, slot_frame: SlotFrame = SlotFrame.HEADING
) -> dict[int, np.ndarray]:
    """Distance (T,) from each follower to its place in the whole V (`shape_slot_positions`), m."""
    return _distances_to(tracks, shape_slot_positions(tracks, formation, slot_frame))


def frontal_in_camera(
    tracks: Tracks, formation: Formation
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per follower, where its frontal UAV appears to a camera on its nose: (azimuth,
    elevation) (T,) each, rad. The line of sight is taken into body axes with the follower's
    roll, pitch and yaw; the azimuth is positive to the right of the nose, the elevation above
    it (a target behind has |azimuth| > 90°).

    Raises ValueError when the tracks have no roll and pitch, or a frontal UAV has no track."""
    if tracks.roll_rad is None or tracks.pitch_rad is None:
        raise ValueError("the field of view needs Tracks.roll_rad and Tracks.pitch_rad")
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for fid, slot in formation.slots.items():
        _require_tracked(tracks, fid, slot.frontal_id, "frontal")
        j, f = tracks.index(fid), tracks.index(slot.frontal_id)
        dcm = euler_to_dcm(tracks.roll_rad[j], tracks.pitch_rad[j], tracks.yaw_rad[j])
        los = np.einsum("tji,tj->ti", dcm, tracks.pos_ned_m[f] - tracks.pos_ned_m[j])
        az = np.arctan2(los[:, 1], los[:, 0])
        el = np.arctan2(-los[:, 2], np.hypot(los[:, 0], los[:, 1]))
        out[fid] = (az, el)
    return out


def check_fov(fov_h_deg: float, fov_v_deg: float) -> None:
    """A camera's field of view: each side within (0, 360] degrees, or ValueError naming it."""
    for name, v in (("fov_h_deg", fov_h_deg), ("fov_v_deg", fov_v_deg)):
        if not (math.isfinite(v) and 0.0 < v <= 360.0):
            raise ValueError(f"{name} must be within (0, 360] degrees, got {v!r}")


def frontal_out_of_view(
    tracks: Tracks, formation: Formation, fov_h_deg: float, fov_v_deg: float
) -> dict[int, np.ndarray]:
    """Per follower, a mask (T,): its frontal UAV outside the field of view of a camera on its
    nose (boresight along the body x axis, rectangular, ``fov_h_deg`` wide and ``fov_v_deg``
    high, centred). The line of sight is taken into body axes with the follower's roll, pitch
    and yaw; out of view when its azimuth off the nose exceeds half the width or its elevation
    half the height (a target behind the camera is out whatever the width below 360°).

    Raises ValueError when the tracks have no roll and pitch, or a frontal UAV has no track.
    """
    check_fov(fov_h_deg, fov_v_deg)
    half_h, half_v = math.radians(fov_h_deg) / 2.0, math.radians(fov_v_deg) / 2.0
    return {
        fid: (np.abs(az) > half_h) | (np.abs(el) > half_v)
        for fid, (az, el) in frontal_in_camera(tracks, formation).items()
    }


# --------------------------------------------------------------------------- separation


def pair_distances(tracks: Tracks) -> tuple[list[tuple[int, int]], np.ndarray]:
    """All vehicle pairs and their distances at the samples (P, T), m."""
    n = len(tracks.ids)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    if not pairs:
        return [], np.zeros((0, len(tracks.t_s)))
    d = np.stack(
        [np.linalg.norm(tracks.pos_ned_m[a] - tracks.pos_ned_m[b], axis=-1) for a, b in pairs]
    )
    return [(tracks.ids[a], tracks.ids[b]) for a, b in pairs], d


def _closest_on_segments(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum |r0 + s (r1 − r0)| over s in [0, 1] for consecutive rows of rel (T, 3).

    Returns (min distance (S,), s at the minimum (S,)); one degenerate segment when T == 1.
    """
    if len(rel) == 1:
        return np.linalg.norm(rel, axis=-1), np.zeros(1)
    r0, d = rel[:-1], np.diff(rel, axis=0)
    dd = np.einsum("ti,ti->t", d, d)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(dd > 0.0, -np.einsum("ti,ti->t", r0, d) / dd, 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.linalg.norm(r0 + s[:, None] * d, axis=-1), s


def _first_below(r0: np.ndarray, d: np.ndarray, radius: float) -> float:
    """Smallest s in [0, 1] with |r0 + s d| <= radius (called when the segment dips below)."""
    c = float(r0 @ r0) - radius * radius
    if c <= 0.0:
        return 0.0
    a, b = float(d @ d), float(r0 @ d)
    disc = b * b - a * c
    if a <= 0.0 or disc < 0.0:
        return 0.0
    return min(max((-b - math.sqrt(disc)) / a, 0.0), 1.0)


def separation_summary(
    tracks: Tracks,
    split_s: float | None,
    collision_radius_m: float = COLLISION_RADIUS_M,
    near_miss_m: float = NEAR_MISS_M,
) -> dict[str, Any]:
    """Separation over the whole run and split at `split_s` (the formation's convergence time).

    An interval [t_k, t_k+1] is in the gathering phase if t_k < split_s, else in holding
    (split_s None: everything is gathering). Returns ``{"min_separation_m", "closest",
    "collisions", "near_misses", "gathering": {...}, "holding": {...}, "episodes": [...]}``;
    ``closest`` is ``{"uav", "other", "t_s"}`` of the smallest distance (the first pair in
    vehicle order, the earliest time, on a tie; None without pairs); each phase holds
    ``min_separation_m`` (None without intervals or pairs), ``collisions``, ``near_misses`` and
    ``duration_s``; each episode is ``{"kind": "collision" | "near_miss", "uav", "other",
    "t_s" (start), "min_m", "min_t_s", "phase"}``. See the module docstring.
    """
    t = np.asarray(tracks.t_s, dtype=np.float64)
    if len(t) == 0:
        raise ValueError("separation_summary: the tracks have no samples")
    n = len(tracks.ids)
    seg_t0 = t[:-1] if len(t) > 1 else t[:1]
    dt = np.diff(t) if len(t) > 1 else np.zeros(1)
    holding = seg_t0 >= split_s - 1e-9 if split_s is not None else np.zeros(len(seg_t0), dtype=bool)
    phase_mask = {"gathering": ~holding, "holding": holding}
    phase_min: dict[str, float | None] = {"gathering": None, "holding": None}
    counts = {(p, k): 0 for p in phase_mask for k in ("collision", "near_miss")}
    episodes: list[dict[str, Any]] = []
    overall: float | None = None
    closest: dict[str, Any] | None = None
    alive = tracks.alive
    for a in range(n):
        for b in range(a + 1, n):
            rel = tracks.pos_ned_m[a] - tracks.pos_ned_m[b]
            mins, s_at = _closest_on_segments(rel)
            if alive is not None:  # a lost vehicle is no obstacle: its intervals do not count
                both = alive[a] & alive[b]
                ok = both[:-1] & both[1:] if len(t) > 1 else both
                if not ok.all():
                    mins = np.where(ok, mins, np.inf)
                if not ok.any():
                    continue
            k = int(np.argmin(mins))
            if overall is None or float(mins[k]) < overall:
                closest = {
                    "uav": tracks.ids[a],
                    "other": tracks.ids[b],
                    "t_s": float(seg_t0[k] + s_at[k] * dt[k]),
                }
            overall = float(mins.min()) if overall is None else min(overall, float(mins.min()))
            for p, m in phase_mask.items():
                if m.any() and np.isfinite(v := float(mins[m].min())):
                    cur = phase_min[p]
                    phase_min[p] = v if cur is None else min(cur, v)
            for kind, radius in (("collision", collision_radius_m), ("near_miss", near_miss_m)):
                below = (mins < radius).astype(np.int8)
                edges = np.diff(below, prepend=0, append=0)
                for k0, k1 in zip(
                    np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True
                ):
                    # episode over intervals k0 .. k1 - 1
                    kmin = k0 + int(np.argmin(mins[k0:k1]))
                    if len(t) > 1:
                        s0 = _first_below(rel[k0], rel[k0 + 1] - rel[k0], radius)
                    else:
                        s0 = 0.0
                    phase = "holding" if holding[k0] else "gathering"
                    counts[(phase, kind)] += 1
                    episodes.append(
                        {
                            "kind": kind,
                            "uav": tracks.ids[a],
                            "other": tracks.ids[b],
                            "t_s": float(seg_t0[k0] + s0 * dt[k0]),
                            "min_m": float(mins[kmin]),
                            "min_t_s": float(seg_t0[kmin] + s_at[kmin] * dt[kmin]),
                            "phase": phase,
                        }
                    )
    phases = phase_figures(phase_min, counts, float(t[0]), float(t[-1]), split_s)
    episodes.sort(key=lambda e: (e["t_s"], e["kind"] != "near_miss"))
    return {
        "min_separation_m": overall,
        "closest": closest,
        "collisions": sum(counts[(p, "collision")] for p in phase_mask),
        "near_misses": sum(counts[(p, "near_miss")] for p in phase_mask),
        "gathering": phases["gathering"],
        "holding": phases["holding"],
        "episodes": episodes,
    }


def phase_figures(
    mins: dict[str, float | None],
    counts: dict[tuple[str, str], int],
    t_first: float,
    t_last: float,
    split_s: float | None,
) -> dict[str, dict[str, Any]]:
    """The ``gathering`` and ``holding`` blocks of `separation_summary`: each phase's
    ``min_separation_m`` (``mins``), ``collisions`` and ``near_misses`` (``counts`` by
    (phase, kind)) and ``duration_s`` (split at ``split_s``; None: all of it gathering)."""
    if split_s is None:
        durations = {"gathering": t_last - t_first, "holding": 0.0}
    else:
        cut = min(max(float(split_s), t_first), t_last)
        durations = {"gathering": cut - t_first, "holding": t_last - cut}
    return {
        p: {
            "min_separation_m": mins[p],
            "collisions": counts[(p, "collision")],
            "near_misses": counts[(p, "near_miss")],
            "duration_s": durations[p],
        }
        for p in ("gathering", "holding")
    }


# --------------------------------------------------------------------------- convergence


def convergence_time(
    t_s: np.ndarray, err_m: np.ndarray, radius_m: float, hold_s: float
) -> float | None:
    """Start of the final run of samples with err <= radius, if it reaches the last sample and
    lasts at least hold_s (t[last] − t[start] >= hold_s); else None."""
    t = np.asarray(t_s, dtype=np.float64)
    inside = np.asarray(err_m, dtype=np.float64) <= radius_m
    if len(t) != len(inside):
        raise ValueError(f"convergence_time: {len(t)} times but {len(inside)} errors")
    if len(t) == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    start = int(outside[-1]) + 1 if outside.size else 0
    if t[-1] - t[start] >= hold_s:
        return float(t[start])
    return None


def _earliest_on_segments(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, dt: np.ndarray, v: float
) -> np.ndarray:
    """Per segment the smallest tau in [0, dt] with |a + b tau| <= c + v tau (right side >= 0),
    or inf. a, b (S, 3); c, dt (S,)."""
    inf = np.full(len(c), np.inf)
    if v > 0.0:
        lo = np.maximum(0.0, -c / v)
    else:
        lo = np.where(c >= 0.0, 0.0, np.inf)
    qa = np.einsum("si,si->s", b, b) - v * v
    qb = 2.0 * (np.einsum("si,si->s", a, b) - c * v)
    qc = np.einsum("si,si->s", a, a) - c * c
    with np.errstate(invalid="ignore", over="ignore"):
        q_lo = np.where(np.isfinite(lo), qa * lo * lo + qb * lo + qc, np.inf)
    holds_at_lo = np.isfinite(lo) & (lo <= dt) & (q_lo <= 0.0)
    disc = qb * qb - 4.0 * qa * qc
    sq = np.sqrt(np.maximum(disc, 0.0))
    # numerically stable roots of qa τ² + qb τ + qc
    qq = -0.5 * (qb + np.where(qb >= 0.0, sq, -sq))
    with np.errstate(invalid="ignore", divide="ignore"):
        r_1 = np.where(qa != 0.0, qq / qa, np.inf)
        r_2 = np.where(qq != 0.0, qc / qq, np.inf)
        linear_root = np.where(qb < 0.0, -qc / qb, np.inf)
    r_small = np.minimum(r_1, r_2)
    r_large = np.maximum(r_1, r_2)
    scale = np.einsum("si,si->s", b, b) + v * v
    linear = np.abs(qa) <= 1e-12 * np.maximum(scale, 1e-300)
    # q(lo) > 0 here. Upward parabola: the first root after lo; downward: lo lies between the
    # roots, so the later one; linear: the root of a falling line.
    cand = np.where(
        linear,
        linear_root,
        np.where(qa > 0.0, np.where(r_small >= lo, r_small, np.inf), r_large),
    )
    cand = np.where((disc >= 0.0) | linear, cand, np.inf)
    ok = np.isfinite(cand) & (cand >= lo) & (cand <= dt)
    return np.where(holds_at_lo, lo, np.where(ok, cand, inf))


def convergence_bound_s(
    t_s: np.ndarray,
    slot_ned_m: np.ndarray,
    start_ned_m: np.ndarray,
    top_speed_mps: float,
    radius_m: float,
) -> float | None:
    """Earliest t at which an aircraft leaving start_ned_m at t = 0 in a straight line at
    top_speed_mps could be within radius_m of the slot: the first t with
    |slot(t) − start| − radius <= top_speed · t, the slot track (T, 3) taken piecewise linear
    between samples and solved exactly. t_s[0] if it holds there; None if never in the recording.
    """
    t = np.asarray(t_s, dtype=np.float64)
    slot = np.asarray(slot_ned_m, dtype=np.float64)
    p0 = np.asarray(start_ned_m, dtype=np.float64)
    if t.ndim != 1 or len(t) == 0 or slot.shape != (len(t), 3) or p0.shape != (3,):
        raise ValueError(
            f"convergence_bound_s: need t_s (T,), slot_ned_m (T, 3), start_ned_m (3,); got "
            f"{t.shape}, {slot.shape}, {p0.shape}"
        )
    v, r = float(top_speed_mps), float(radius_m)
    if not (math.isfinite(v) and v >= 0.0 and math.isfinite(r) and r >= 0.0):
        raise ValueError(
            f"convergence_bound_s: top_speed_mps and radius_m must be finite and >= 0, got {v}, {r}"
        )
    rel = slot - p0
    if float(np.linalg.norm(rel[0])) - r <= v * float(t[0]):
        return float(t[0])
    if len(t) == 1:
        return None
    dt = np.diff(t)
    b = np.diff(rel, axis=0) / dt[:, None]
    tau = _earliest_on_segments(rel[:-1], b, r + v * t[:-1], dt, v)
    hit = np.flatnonzero(np.isfinite(tau))
    if not hit.size:
        return None
    k = int(hit[0])
    return float(t[k] + tau[k])


# --------------------------------------------------------------------------- setpoint stream


def setpoint_stats(
    arrivals_s: np.ndarray, start_s: float, end_s: float, period_s: float
) -> dict[str, Any]:
    """The setpoint stream over [start_s, end_s] from the autopilot's receive times (s).

    Returns ``setpoints_received``, ``setpoint_rate_hz``, ``setpoint_rate_min_1s_hz``,
    ``setpoint_gap_max_s`` and ``setpoint_deadline_misses`` as the module docstring defines
    them. Arrivals outside the interval are ignored. Rates are None for an empty interval.
    """
    if not (math.isfinite(start_s) and math.isfinite(end_s) and end_s >= start_s):
        raise ValueError(f"setpoint_stats: need finite start_s <= end_s, got {start_s}, {end_s}")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"setpoint_stats: period_s must be finite and > 0, got {period_s}")
    arr = np.sort(np.asarray(arrivals_s, dtype=np.float64).ravel())
    if not np.all(np.isfinite(arr)):
        raise ValueError("setpoint_stats: arrival times must be finite")
    arr = arr[(arr >= start_s) & (arr <= end_s)]
    duration = end_s - start_s
    rate = len(arr) / duration if duration > 0.0 else None
    rate_min: float | None = None
    if duration >= 1.0:
        # the count of [t, t + 1) is smallest at t = start_s or just after an arrival s_i,
        # where it is the count of (s_i, s_i + 1]
        first = int(
            np.searchsorted(arr, start_s + 1.0, "left") - np.searchsorted(arr, start_s, "left")
        )
        cand = arr[arr < end_s - 1.0]
        after = np.searchsorted(arr, cand + 1.0, "right") - np.searchsorted(arr, cand, "right")
        rate_min = float(min(first, int(after.min()) if after.size else first))
    edges = np.concatenate([[start_s], arr, [end_s]])
    gaps = np.diff(edges)
    missed_deadlines(0.0, period_s)  # checks the period
    # `missed_deadlines` of every gap at once (the same formula, the same tolerance)
    misses = int(np.maximum(0.0, np.ceil(gaps / period_s - 1.5 - MISS_TOLERANCE)).sum())
    return {
        "setpoints_received": len(arr),
        "setpoint_rate_hz": rate,
        "setpoint_rate_min_1s_hz": rate_min,
        "setpoint_gap_max_s": float(gaps.max()),
        "setpoint_deadline_misses": misses,
    }


def guided_start_s(tracks: Tracks, uav_id: int) -> float | None:
    """Time of `uav_id`'s first sample at t >= 0 in ArduPlane GUIDED, None if there is none."""
    i = tracks.index(uav_id)
    k = np.flatnonzero((tracks.t_s >= -1e-9) & (tracks.mode[i] == ArduPlaneMode.GUIDED))
    return float(tracks.t_s[k[0]]) if k.size else None


# --------------------------------------------------------------------------- report


_FOLLOWER_FIELDS = (
    "convergence_time_s",
    "convergence_bound_s",
    "convergence_ratio",
    "slot_error_rms_m",
    "slot_error_max_m",
    "shape_error_rms_m",
    "shape_error_max_m",
    "initial_slot_distance_m",
    "reached_slot_s",
    "slot_error_max_since_reached_m",
    "guided_from_s",
    "setpoints_received",
    "setpoint_rate_hz",
    "setpoint_rate_min_1s_hz",
    "setpoint_gap_max_s",
    "setpoint_deadline_misses",
)
"""Vehicle fields that only a follower has; None in the leader's (and any other's) entry."""


def _episodes(mask: np.ndarray) -> int:
    """Number of runs of True in a boolean array."""
    if mask.size == 0:
        return 0
    m = mask.astype(np.int8)
    return int(np.count_nonzero(np.diff(m, prepend=0) == 1))


def _ratio(num: float | None, den: float | None) -> float | None:
    if num is None or den is None or abs(den) < 1e-9:  # (a bound of 0: no ratio)
        return None
    return num / den


def _max(x: np.ndarray) -> float | None:
    return float(x.max()) if x.size else None


def reached_figures(t: np.ndarray, e: np.ndarray, radius_m: float) -> dict[str, float | None]:
    """A follower's ``reached_slot_s`` (its first sample within ``radius_m`` of its slot) and
    ``slot_error_max_since_reached_m`` (its largest slot error from that sample to the end,
    however briefly it stayed); both None when it never came within the radius."""
    inside = np.flatnonzero(e <= radius_m)
    if not inside.size:
        return {"reached_slot_s": None, "slot_error_max_since_reached_m": None}
    k = int(inside[0])
    return {"reached_slot_s": float(t[k]), "slot_error_max_since_reached_m": float(e[k:].max())}


def hold_figures(
    t_s: np.ndarray, inside: np.ndarray, hold_s: float
) -> tuple[float | None, float, int]:
    """(`first_held_s`, `held_s`, `breaks`) of the samples at times ``t_s`` at which every
    follower was within its radius (``inside``); see the module docstring."""
    t = np.asarray(t_s, dtype=np.float64)
    ok = np.asarray(inside, dtype=np.bool_)
    if len(t) != len(ok):
        raise ValueError(f"hold_figures: {len(t)} times but {len(ok)} flags")
    edges = np.diff(ok.astype(np.int8), prepend=0, append=0)
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    first: float | None = None
    held, breaks = 0.0, 0
    for a, b in zip(starts, ends, strict=True):
        length = float(t[b] - t[a])
        if length >= hold_s:
            first = float(t[a]) if first is None else first
            held += length
            breaks += int(b < len(t) - 1)
    return first, held, breaks


def build_report(
    tracks: Tracks,
    formation: Formation,
    *,
    scenario: str,
    mode: str,
    seed: int,
    wall_time_s: float,
    top_speed_mps: float,
    slot_frame: SlotFrame = SlotFrame.HEADING,
    setpoint_arrivals_s: dict[int, np.ndarray] | None = None,
    setpoint_period_s: float = SETPOINT_PERIOD_S,
    guided_from_s: dict[int, float] | None = None,
    guided_until_s: dict[int, float] | None = None,
    guidance: dict[str, Any] | None = None,
    per_vehicle: dict[int, dict[str, Any]] | None = None,
    events: list[dict[str, Any]] | None = None,
    collision_radius_m: float = COLLISION_RADIUS_M,
    near_miss_m: float = NEAR_MISS_M,
    converge_radius_m: float = CONVERGE_RADIUS_M,
    converge_hold_s: float = CONVERGE_HOLD_S,
    replan_settle_s: float = REPLAN_SETTLE_S,
) -> dict[str, Any]:
    """The run report (JSON-ready dict) from resampled tracks; see the module docstring.

        Uses the samples at t >= 0. ``setpoint_arrivals_s`` maps a follower to the times its
        autopilot received a setpoint (a follower missing from it has no setpoint figures, an empty
        array means none arrived); ``guided_until_s`` ends it for the followers given (a follower
    promoted to leader, whose stream stops by design); ``guided_from_s`` overrides the start of a follower's
        meant-to-be-GUIDED interval; ``guidance`` is recorded as flown; ``per_vehicle`` extras are
        added to the vehicle entries and may not replace a computed field; ``events`` (dicts with
        ``t_s``, ``kind``, ``uav``, ``detail``) join the computed ones.

        Keys: scenario, mode, seed, sim_time_s, wall_time_s, realtime_factor, min_separation_m,
        closest_approach {uav, other, t_s} (None without pairs), collisions, near_misses, collision_radius_m, near_miss_m (whole run); replanned {from_s, leader_id, frontal_ids, duration_s, slot_error_rms_m, slot_error_max_m} or None; gathering and holding
        {min_separation_m, collisions, near_misses, duration_s}; formation {converged,
        convergence_time_s, convergence_bound_s, convergence_ratio, converge_radius_m,
        converge_hold_s, slot_error_rms_m, slot_error_max_m, slot_error_p95_m, shape_error_rms_m,
        shape_error_max_m (all followers, t >= the formation's convergence),
        slot_error_max_since_reached_m, min_separation_after_convergence_m, first_held_s,
        held_s, breaks, tracking, slot_frame, guidance}; vehicles [{id, role,
        frontal_id, guided_from_s, convergence_time_s, convergence_bound_s, convergence_ratio,
        slot_error_rms_m, slot_error_max_m, shape_error_rms_m, shape_error_max_m (t >= its own
        convergence), initial_slot_distance_m, reached_slot_s,
        slot_error_max_since_reached_m, setpoints_received, setpoint_rate_hz,
        setpoint_rate_min_1s_hz, setpoint_gap_max_s, setpoint_deadline_misses, failsafes,
        lost_at_s (None unless `Tracks.alive` has it lost), extras}]
        (the same keys in every entry, None where they do not apply: the leader has no slot and
        no setpoint stream);
        events [{t_s, kind, uav, detail}] sorted by t_s: collision and near_miss episode starts,
        converged, and the given ones.
    """
    whole = tracks.since(0.0)
    if len(whole.t_s) == 0:
        raise ValueError("build_report: the tracks have no samples at t >= 0")
    lost = whole.lost_at_s()
    # the formation's figures are of the V as planned: up to the first loss, if any
    tracks = whole.before(min(lost.values())) if lost else whole
    t = tracks.t_s
    errs = slot_errors(tracks, formation, slot_frame)
    shape_slots = shape_slot_positions(tracks, formation, slot_frame)
    shapes = _distances_to(tracks, shape_slots)

    followers: dict[int, dict[str, Any]] = {}
    for fid, e in errs.items():
        followers[fid] = {
            "convergence_time_s": convergence_time(t, e, converge_radius_m, converge_hold_s),
            "convergence_bound_s": convergence_bound_s(
                t,
                shape_slots[fid],
                tracks.pos_ned_m[tracks.index(fid), 0],
                top_speed_mps,
                converge_radius_m,
            ),
        }
    conv = {fid: f["convergence_time_s"] for fid, f in followers.items()}
    converged = bool(errs) and all(c is not None for c in conv.values())
    t_conv = max(c for c in conv.values() if c is not None) if converged else None

    after = t >= t_conv - 1e-9 if t_conv is not None else np.zeros(len(t), dtype=bool)
    all_after = np.concatenate([e[after] for e in errs.values()]) if errs else np.zeros(0)
    shape_after = np.concatenate([e[after] for e in shapes.values()]) if shapes else np.zeros(0)
    for fid, f in followers.items():
        e, sh, c = errs[fid], shapes[fid], conv[fid]
        own = t >= c - 1e-9 if c is not None else np.zeros(len(t), dtype=bool)
        f.update(
            slot_error_rms_m=_rms(e[own]),
            slot_error_max_m=_max(e[own]),
            shape_error_rms_m=_rms(sh[own]),
            shape_error_max_m=_max(sh[own]),
            initial_slot_distance_m=float(e[0]),
            **reached_figures(t, e, converge_radius_m),
        )
        g0 = (guided_from_s or {}).get(fid)
        if g0 is None:
            g0 = guided_start_s(tracks, fid)
        f["guided_from_s"] = g0
        arrivals = (setpoint_arrivals_s or {}).get(fid)
        # to the end of the run, its loss, or its promotion to leader (`guided_until_s`)
        end_s = min(lost.get(fid, math.inf), float(whole.t_s[-1]))
        end_s = min(end_s, (guided_until_s or {}).get(fid, math.inf))
        if arrivals is not None and g0 is not None and end_s > g0:
            f.update(setpoint_stats(arrivals, g0, end_s, setpoint_period_s))
    leader = formation.leader_id
    failsafes = {
        uid: _episodes(whole.mode[whole.index(uid)] == ArduPlaneMode.LOITER) if uid != leader else 0
        for uid in tracks.ids
    }
    figures = Figures(
        ids=tracks.ids,
        sim_time_s=float(whole.t_s[-1] - whole.t_s[0]),
        followers=followers,
        failsafes=failsafes,
        slot_after=(_rms(all_after), _max(all_after), _p95(all_after)),
        shape_after=(_rms(shape_after), _max(shape_after)),
        holds=hold_figures(
            t, np.all([e <= converge_radius_m for e in errs.values()], axis=0), converge_hold_s
        )
        if errs
        else (None, 0.0, 0),
        separation=separation_summary(whole, t_conv, collision_radius_m, near_miss_m),
        lost_at_s=lost,
        replanned=_replanned(whole, formation, lost, slot_frame, replan_settle_s) if lost else None,
    )
    return report_from_figures(
        figures,
        formation,
        scenario=scenario,
        mode=mode,
        seed=seed,
        wall_time_s=wall_time_s,
        slot_frame=slot_frame,
        guidance=guidance,
        per_vehicle=per_vehicle,
        events=events,
        collision_radius_m=collision_radius_m,
        near_miss_m=near_miss_m,
        converge_radius_m=converge_radius_m,
        converge_hold_s=converge_hold_s,
    )


def replanned_formation(formation: Formation, live_ids: Any) -> Formation:
    """The formation the companions fly with only ``live_ids`` alive: each follower behind its
    first live UAV up its chain, the offsets summed (`swarm_companion.hierarchy.assignment`)."""
    a = assignment(formation, live_ids)
    slots = {
        u: Slot(u, e.frontal_id, e.offset_frd_m)
        for u, e in a.uavs.items()
        if e.frontal_id is not None
    }
    return dataclasses.replace(formation, priority=tuple(a.uavs), slots=slots)


def _replanned(
    tracks: Tracks,
    formation: Formation,
    lost: dict[int, float],
    slot_frame: SlotFrame,
    settle_s: float,
) -> dict[str, Any] | None:
    """The report's ``replanned`` block: the V of the UAVs still alive after the last loss,
    ``settle_s`` after it, to the end (None when fewer than two are left)."""
    live = [u for u in tracks.ids if u not in lost]
    if len(live) < 2:
        return None
    rf = replanned_formation(formation, live)
    from_s = max(lost.values()) + settle_s
    after = tracks.since(from_s)
    errs = slot_errors(after, rf, slot_frame) if len(after.t_s) else {}
    e = np.concatenate(list(errs.values())) if errs else np.zeros(0)
    return {
        "from_s": from_s,
        "leader_id": rf.leader_id,
        "frontal_ids": {str(u): s.frontal_id for u, s in rf.slots.items()},
        "duration_s": float(after.t_s[-1] - after.t_s[0]) if len(after.t_s) > 1 else 0.0,
        "slot_error_rms_m": _rms(e),
        "slot_error_max_m": _max(e),
    }


@dataclass(frozen=True)
class Figures:
    """What a run report is made of, however it was measured (`build_report` from tracks,
    `online.OnlineMetrics` while the run flies).

    ``followers``: per follower the `_FOLLOWER_FIELDS` it has (a missing one is None);
    ``failsafes``: per vehicle; ``slot_after`` (rms, max, p95) and ``shape_after`` (rms, max)
    of every follower's errors from the formation's convergence on (None when it never
    forms); ``separation``: `separation_summary`'s dict, split at the formation's convergence;
    ``holds``: `hold_figures`'.
    """

    ids: tuple[int, ...]
    sim_time_s: float
    followers: dict[int, dict[str, Any]]
    failsafes: dict[int, int]
    slot_after: tuple[float | None, float | None, float | None]
    shape_after: tuple[float | None, float | None]
    separation: dict[str, Any]
    lost_at_s: dict[int, float] = field(default_factory=dict)  # lost vehicles: when
    replanned: dict[str, Any] | None = None  # the V re-planned after the last loss
    holds: tuple[float | None, float, int] = (None, 0.0, 0)  # first_held_s, held_s, breaks


def report_from_figures(
    figures: Figures,
    formation: Formation,
    *,
    scenario: str,
    mode: str,
    seed: int,
    wall_time_s: float,
    slot_frame: SlotFrame = SlotFrame.HEADING,
    guidance: dict[str, Any] | None = None,
    per_vehicle: dict[int, dict[str, Any]] | None = None,
    events: list[dict[str, Any]] | None = None,
    collision_radius_m: float = COLLISION_RADIUS_M,
    near_miss_m: float = NEAR_MISS_M,
    converge_radius_m: float = CONVERGE_RADIUS_M,
    converge_hold_s: float = CONVERGE_HOLD_S,
) -> dict[str, Any]:
    """The run report (`build_report`'s keys) from its `Figures`."""
    leader = formation.leader_id
    fol = figures.followers
    conv = {fid: f.get("convergence_time_s") for fid, f in fol.items()}
    bounds = {fid: f.get("convergence_bound_s") for fid, f in fol.items()}
    converged = bool(fol) and all(c is not None for c in conv.values())
    t_conv = max(c for c in conv.values() if c is not None) if converged else None
    if not bounds or any(b is None for b in bounds.values()):
        f_bound: float | None = None
    else:
        f_bound = max(b for b in bounds.values() if b is not None)
    sep = figures.separation

    ev = [dict(e) for e in (events or [])]
    for ep in sep["episodes"]:
        ev.append(
            {
                "t_s": ep["t_s"],
                "kind": ep["kind"],
                "uav": ep["uav"],
                "detail": f"with {ep['other']}, closest {ep['min_m']:.2f} m "
                f"at {ep['min_t_s']:.2f} s",
            }
        )
    for fid, c in conv.items():
        if c is not None:
            ev.append(
                {
                    "t_s": c,
                    "kind": "converged",
                    "uav": fid,
                    "detail": f"within {converge_radius_m:g} m of its slot to the end",
                }
            )
    ev.sort(key=lambda e: e["t_s"])

    vehicles: list[dict[str, Any]] = []
    for uid in figures.ids:
        entry: dict[str, Any] = {
            "id": uid,
            "role": "leader" if uid == leader else "follower" if uid in formation else "other",
        }
        slot = formation.slots.get(uid)
        entry["frontal_id"] = slot.frontal_id if slot is not None else None
        entry.update(dict.fromkeys(_FOLLOWER_FIELDS))  # None unless a follower's, below
        if uid in fol:
            f = fol[uid]
            entry.update({k: f[k] for k in _FOLLOWER_FIELDS if k in f})
            entry["convergence_ratio"] = _ratio(conv[uid], bounds[uid])
        entry["failsafes"] = figures.failsafes[uid]
        entry["lost_at_s"] = figures.lost_at_s.get(uid)
        extras = (per_vehicle or {}).get(uid, {})
        clash = sorted(set(extras) & set(entry))
        if clash:
            raise ValueError(
                f"per_vehicle[{uid}] would replace computed fields {clash}; give them other names"
            )
        entry.update(extras)
        vehicles.append(entry)

    sim_time = figures.sim_time_s
    rms, mx, p95 = figures.slot_after
    return {
        "scenario": scenario,
        "mode": mode,
        "seed": seed,
        "sim_time_s": sim_time,
        "wall_time_s": round(wall_time_s, 3),
        "realtime_factor": round(sim_time / wall_time_s, 3) if wall_time_s > 0 else None,
        "min_separation_m": sep["min_separation_m"],
        "closest_approach": sep["closest"],
        "collisions": sep["collisions"],
        "near_misses": sep["near_misses"],
        "collision_radius_m": collision_radius_m,
        "near_miss_m": near_miss_m,
        "gathering": sep["gathering"],
        "holding": sep["holding"],
        "formation": {
            "converged": converged,
            "convergence_time_s": t_conv,
            "convergence_bound_s": f_bound,
            "convergence_ratio": _ratio(t_conv, f_bound),
            "converge_radius_m": converge_radius_m,
            "converge_hold_s": converge_hold_s,
            "slot_error_rms_m": rms,
            "slot_error_max_m": mx,
            "slot_error_p95_m": p95,
            "shape_error_rms_m": figures.shape_after[0],
            "shape_error_max_m": figures.shape_after[1],
            "slot_error_max_since_reached_m": _max_of(
                f.get("slot_error_max_since_reached_m") for f in fol.values()
            ),
            "min_separation_after_convergence_m": sep["holding"]["min_separation_m"],
            "first_held_s": figures.holds[0],
            "held_s": figures.holds[1],
            "breaks": figures.holds[2],
            "tracking": formation.tracking.value,
            "slot_frame": slot_frame.value,
            "guidance": dict(guidance) if guidance is not None else None,
        },
        "vehicles": vehicles,
        "replanned": figures.replanned,
        "events": ev,
    }


def _max_of(values: Any) -> float | None:
    """The largest of the values that are not None; None when all are."""
    got = [v for v in values if v is not None]
    return max(got) if got else None


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _p95(x: np.ndarray) -> float | None:
    return float(np.percentile(x, 95)) if x.size else None
