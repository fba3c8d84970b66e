"""Formation metrics and the run report, shared by the SITL harness and the batch engine.

Input is `Tracks`: every vehicle's state resampled on one time grid (common simulated time,
seconds from the start of formation flight), in local NED at the scenario's home. Output is
the run report of ARCHITECTURE.md (a JSON-ready dict).

Definitions:
- slot of a follower at time t: its frontal UAV's position plus the slot offset rotated by the
  frontal UAV's heading (the companion's default heading-only slot frame);
- `convergence_time_s` of a follower: the first time its slot error is within
  `converge_radius_m` (5 m) and stays there for `converge_hold_s` (10 s);
- `convergence_bound_s` (ARCHITECTURE.md): the follower's initial distance to its slot in the
  formation (referenced to the leader along the chain) divided by (its top speed − the leader's
  speed); the formation's is the largest;
- a collision is a pair closer than `collision_radius_m` (3 m, about one wingspan), counted once
  per episode; a near miss is a pair closer than `near_miss_m` (10 m) after convergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm_companion.formation import Formation
from swarm_companion.modes import ArduPlaneMode

COLLISION_RADIUS_M = 3.0
NEAR_MISS_M = 10.0
CONVERGE_RADIUS_M = 5.0
CONVERGE_HOLD_S = 10.0


@dataclass(frozen=True)
class Tracks:
    """States of N vehicles on a common time grid. Arrays (N, T, ...) in vehicle order `ids`."""

    ids: tuple[int, ...]
    t_s: np.ndarray  # (T,)
    pos_ned_m: np.ndarray  # (N, T, 3)
    vel_ned_mps: np.ndarray  # (N, T, 3)
    yaw_rad: np.ndarray  # (N, T)
    airspeed_mps: np.ndarray  # (N, T)
    mode: np.ndarray  # (N, T) int, ArduPlane custom mode
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. surfaces (N, T, 4)

    def index(self, uav_id: int) -> int:
        return self.ids.index(uav_id)

    def since(self, t0_s: float) -> Tracks:
        """The part of the tracks at t >= t0_s."""
        k = int(np.searchsorted(self.t_s, t0_s - 1e-9))
        return Tracks(
            ids=self.ids,
            t_s=self.t_s[k:],
            pos_ned_m=self.pos_ned_m[:, k:],
            vel_ned_mps=self.vel_ned_mps[:, k:],
            yaw_rad=self.yaw_rad[:, k:],
            airspeed_mps=self.airspeed_mps[:, k:],
            mode=self.mode[:, k:],
            extra={name: a[:, k:] for name, a in self.extra.items()},
        )


def slot_positions(tracks: Tracks, formation: Formation) -> dict[int, np.ndarray]:
    """Each follower's slot (T, 3) in NED from its frontal UAV's track and heading."""
    out: dict[int, np.ndarray] = {}
    for fid, slot in formation.slots.items():
        if fid not in tracks.ids or slot.frontal_id not in tracks.ids:
            continue
        j = tracks.index(slot.frontal_id)
        x, y, z = slot.offset_frd_m
        c, s = np.cos(tracks.yaw_rad[j]), np.sin(tracks.yaw_rad[j])
        off = np.stack([c * x - s * y, s * x + c * y, np.full_like(c, z)], axis=-1)
        out[fid] = tracks.pos_ned_m[j] + off
    return out


def slot_errors(tracks: Tracks, formation: Formation) -> dict[int, np.ndarray]:
    """Distance (T,) from each follower to its slot, m."""
    return {
        fid: np.linalg.norm(tracks.pos_ned_m[tracks.index(fid)] - slot, axis=-1)
        for fid, slot in slot_positions(tracks, formation).items()
    }


def pair_distances(tracks: Tracks) -> tuple[list[tuple[int, int]], np.ndarray]:
    """All vehicle pairs and their distances (P, T), m."""
    n = len(tracks.ids)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    if not pairs:
        return [], np.zeros((0, len(tracks.t_s)))
    d = np.stack(
        [np.linalg.norm(tracks.pos_ned_m[a] - tracks.pos_ned_m[b], axis=-1) for a, b in pairs]
    )
    return [(tracks.ids[a], tracks.ids[b]) for a, b in pairs], d


def convergence_time(
    t_s: np.ndarray, err_m: np.ndarray, radius_m: float, hold_s: float
) -> float | None:
    """First time the error is ≤ radius and stays so for hold_s (or to the end, if shorter)."""
    inside = err_m <= radius_m
    if not inside.any():
        return None
    # index of the start of each run of True
    n = len(t_s)
    k = 0
    while k < n:
        if not inside[k]:
            k += 1
            continue
        j = k
        while j < n and inside[j]:
            j += 1
        if t_s[j - 1] - t_s[k] >= hold_s or j == n:
            return float(t_s[k])
        k = j
    return None


def _episodes(mask: np.ndarray) -> int:
    """Number of runs of True in a boolean array."""
    if mask.size == 0:
        return 0
    m = mask.astype(np.int8)
    return int(np.count_nonzero(np.diff(m, prepend=0) == 1))


def build_report(
    tracks: Tracks,
    formation: Formation,
    *,
    scenario: str,
    mode: str,
    seed: int,
    wall_time_s: float,
    top_speed_mps: float,
    per_vehicle: dict[int, dict[str, Any]] | None = None,
    events: list[dict[str, Any]] | None = None,
    collision_radius_m: float = COLLISION_RADIUS_M,
    near_miss_m: float = NEAR_MISS_M,
    converge_radius_m: float = CONVERGE_RADIUS_M,
    converge_hold_s: float = CONVERGE_HOLD_S,
) -> dict[str, Any]:
    """The run report (ARCHITECTURE.md) from resampled tracks."""
    t = tracks.t_s
    sim_time = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    errs = slot_errors(tracks, formation)
    leader = formation.leader_id
    li = tracks.index(leader) if leader in tracks.ids else 0
    v_leader = float(
        np.median(np.linalg.norm(tracks.vel_ned_mps[li, : max(2, len(t) // 10)], axis=-1))
    )
    conv: dict[int, float | None] = {}
    bounds: dict[int, float] = {}
    for fid, e in errs.items():
        conv[fid] = convergence_time(t, e, converge_radius_m, converge_hold_s)
        # the slot in the formation, referenced to the leader along the chain, at the start
        x, y, z = formation.offset_from_leader_frd_m(fid)
        cy, sy = math.cos(tracks.yaw_rad[li, 0]), math.sin(tracks.yaw_rad[li, 0])
        slot0 = tracks.pos_ned_m[li, 0] + np.array([cy * x - sy * y, sy * x + cy * y, z])
        d0 = float(np.linalg.norm(tracks.pos_ned_m[tracks.index(fid), 0] - slot0))
        bounds[fid] = d0 / max(top_speed_mps - v_leader, 1e-3)
    converged = bool(errs) and all(c is not None for c in conv.values())
    t_conv = max((c for c in conv.values() if c is not None), default=None) if converged else None
    after = t >= t_conv if t_conv is not None else np.zeros_like(t, dtype=bool)
    all_after = (
        np.concatenate([e[after] for e in errs.values()]) if errs and after.any() else np.zeros(0)
    )
    pairs, dist = pair_distances(tracks)
    min_sep = float(dist.min()) if dist.size else math.inf
    min_sep_after = float(dist[:, after].min()) if dist.size and after.any() else None
    collisions = sum(_episodes(row < collision_radius_m) for row in dist)
    near = sum(_episodes((row < near_miss_m) & after) for row in dist) if dist.size else 0
    ev = list(events or [])
    for (a, b), row in zip(pairs, dist, strict=True):
        for k in np.flatnonzero(
            np.diff((row < collision_radius_m).astype(np.int8), prepend=0) == 1
        ):
            ev.append(
                {
                    "t_s": float(t[k]),
                    "kind": "collision",
                    "uav": a,
                    "detail": f"with {b}, {row[k]:.1f} m",
                }
            )
    for fid, c in conv.items():
        if c is not None:
            ev.append(
                {
                    "t_s": c,
                    "kind": "converged",
                    "uav": fid,
                    "detail": f"within {converge_radius_m:g} m",
                }
            )
    ev.sort(key=lambda e: e["t_s"])
    vehicles: list[dict[str, Any]] = []
    for uid in tracks.ids:
        entry: dict[str, Any] = {"id": uid, "role": "leader" if uid == leader else "follower"}
        slot = formation.slots.get(uid)
        entry["frontal_id"] = slot.frontal_id if slot is not None else None
        if uid in errs:
            e = errs[uid]
            c = conv[uid]
            sel = e[t >= c] if c is not None else np.zeros(0)
            entry.update(
                convergence_time_s=c,
                convergence_bound_s=round(bounds[uid], 2),
                slot_error_rms_m=_rms(sel),
                slot_error_max_m=float(sel.max()) if sel.size else None,
                initial_slot_distance_m=round(float(e[0]), 1),
            )
        modes = tracks.mode[tracks.index(uid)]
        entry["failsafes"] = (
            _episodes(modes == ArduPlaneMode.LOITER) if uid != leader else 0
        )  # LOITER fallbacks
        entry.update((per_vehicle or {}).get(uid, {}))
        vehicles.append(entry)
    return {
        "scenario": scenario,
        "mode": mode,
        "seed": seed,
        "sim_time_s": round(sim_time, 3),
        "wall_time_s": round(wall_time_s, 3),
        "realtime_factor": round(sim_time / wall_time_s, 3) if wall_time_s > 0 else None,
        "min_separation_m": round(min_sep, 3),
        "collisions": int(collisions),
        "near_misses": int(near),
        "collision_radius_m": collision_radius_m,
        "formation": {
            "converged": converged,
            "convergence_time_s": t_conv,
            "convergence_bound_s": round(max(bounds.values()), 2) if bounds else None,
            "slot_error_rms_m": _rms(all_after),
            "slot_error_max_m": float(all_after.max()) if all_after.size else None,
            "slot_error_p95_m": float(np.percentile(all_after, 95)) if all_after.size else None,
            "min_separation_after_convergence_m": min_sep_after,
            "converge_radius_m": converge_radius_m,
            "tracking": formation.tracking.value,
        },
        "vehicles": vehicles,
        "events": ev,
    }


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None
