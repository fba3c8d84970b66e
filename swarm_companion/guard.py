"""The separation guard: a follower about to come too close to a UAV of higher priority yields.

Priority already keeps a prioritized formation mostly apart (a follower only ever chases a slot
behind the UAVs it follows), but joins that cross, an overshoot or a gust can still bring two
aircraft together. The guard is a last layer, run by every follower's companion on the states
it already receives, with no message of its own:

- **Detect.** Every cycle it predicts, for each neighbour heard within the state timeout, the
  closest approach over the next ``horizon_s`` seconds with both aircraft flying straight on at
  their present velocities (`closest_approach`). A *conflict* is a neighbour predicted to come
  within ``radius_m`` (the protection radius, 15 m by default).
- **Who yields.** Of a pair in conflict only the UAV of lower priority (later in the formation's
  priority order) yields; the other flies on. Both read the same order from the same formation
  plan, so they agree without talking, as TCAS picks its senses by identity. A UAV never yields
  to a lower-priority one, and the leader never yields.
- **How.** The yielding UAV's slot is moved ``yield_m`` up or down, so it passes above or below.
  The sense is *up* unless it is already more than ``level_band_m`` below the UAV it yields to;
  then *down* (away from it, never across its altitude). Before it commits, both senses are
  tried against every neighbour (of any priority) along the path it would fly (straight on,
  climbing or descending at ``climb_mps`` until ``yield_m`` is reached): if the preferred sense
  would bring it within ``radius_m`` of a third UAV and the other sense keeps it further away,
  it takes the other sense. The sense is then kept until the yield ends.
- **Return.** The yield lasts while a higher-priority neighbour's predicted closest approach
  *in the horizontal* stays within ``radius_m`` (the vertical gap the yield opened does not
  end it), and ``hold_s`` seconds after; then the slot goes back to its place at
  ``return_mps``. Slowly, because a fixed-wing aircraft that dives back 25 m gains the speed
  it loses height for: measured in the simulator (`v2_overtake`), a slot put back at once
  made the follower dive at 6 m/s, overshoot its slot by 12 m and pass 13.5 m from the
  leader it had yielded to. A conflict during the return is a new yield, in the same sense.

`guard_step` does this for a batch of followers at once (arrays, no Python loop over UAVs), for
the batch engine's every follower of every run; `guard_step_one` is the same for one follower
in plain floats, the daemon's path (tests/test_guard.py holds the two to each other).
Pure: no I/O, no clock reads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from swarm_companion.frames import FloatArray

PATH_POINTS = 21
"""Points along the horizon at which a sense is tried against the neighbours."""


@dataclass(frozen=True)
class SeparationGuard:
    """The guard's settings (`[guidance.guard]`); off unless ``enabled``."""

    enabled: bool = False
    radius_m: float = 15.0
    horizon_s: float = 10.0
    yield_m: float = 25.0
    climb_mps: float = 2.5
    hold_s: float = 5.0
    return_mps: float = 1.5
    level_band_m: float = 1.0
    name: str = "guard"

    def __post_init__(self) -> None:
        positive = (self.radius_m, self.horizon_s, self.yield_m, self.climb_mps, self.return_mps)
        others = (self.hold_s, self.level_band_m)
        if not all(math.isfinite(v) for v in (*positive, *others)):
            raise ValueError("SeparationGuard: every setting must be finite")
        if min(positive) <= 0.0:
            raise ValueError(
                "SeparationGuard: radius_m, horizon_s, yield_m, climb_mps and return_mps must"
                " be > 0"
            )
        if min(others) < 0.0:
            raise ValueError("SeparationGuard: hold_s and level_band_m must be >= 0")


@dataclass
class GuardState:
    """Each follower's yield: ``active`` while it yields; ``sense`` +1 up, −1 down, 0 none
    (kept through the return); ``level_m`` how far its slot is moved now; ``until_s`` when
    the yield may end; ``threat`` the index (into the peers given) of the UAV it yields to,
    −1 for none."""

    active: npt.NDArray[np.bool_]
    sense: FloatArray
    level_m: FloatArray
    until_s: FloatArray
    threat: npt.NDArray[np.int64]

    @staticmethod
    def zeros(n: int) -> GuardState:
        return GuardState(
            np.zeros(n, dtype=bool),
            np.zeros(n),
            np.zeros(n),
            np.full(n, -np.inf),
            np.full(n, -1, dtype=np.int64),
        )


def closest_approach(
    rel_pos: FloatArray, rel_vel: FloatArray, horizon_s: float
) -> tuple[FloatArray, FloatArray]:
    """(time, distance) of the closest approach within ``[0, horizon_s]`` of two aircraft flying
    straight on, from the other's position and velocity relative to one's own (``(..., D)``,
    any dimension D): ``t = clip(−r·v / |v|², 0, H)``, ``d = |r + v t|``."""
    vv = np.sum(rel_vel * rel_vel, axis=-1)
    rv = np.sum(rel_pos * rel_vel, axis=-1)
    moving = vv > 1e-12
    t = np.where(moving, np.clip(-rv / np.where(moving, vv, 1.0), 0.0, horizon_s), 0.0)
    d = np.linalg.norm(rel_pos + rel_vel * t[..., None], axis=-1)
    return t, d


@dataclass(frozen=True)
class GuardOutput:
    """What `guard_step` decided: ``offset_down_m`` (B,) to add to each slot's z (NED, so
    −``yield_m`` is up); ``yielding`` (B,) the followers yielding now (not those on their way
    back); ``started``/``ended`` (B,) yields that began or ended this cycle;
    ``closest_m``, ``closest_in_s`` (B,) the predicted approach to the UAV yielded to (NaN
    for none)."""

    offset_down_m: FloatArray
    yielding: npt.NDArray[np.bool_]
    started: npt.NDArray[np.bool_]
    ended: npt.NDArray[np.bool_]
    closest_m: FloatArray
    closest_in_s: FloatArray


def guard_step(
    guard: SeparationGuard,
    state: GuardState,
    t_s: float,
    dt_s: float,
    own_pos: FloatArray,
    own_vel: FloatArray,
    own_rank: FloatArray,
    peer_pos: FloatArray,
    peer_vel: FloatArray,
    peer_rank: FloatArray,
    peer_ok: npt.NDArray[np.bool_],
    enabled: npt.NDArray[np.bool_] | None = None,
) -> GuardOutput:
    """One guard cycle for B followers with K peers each: own (B, 3) positions and velocities
    (local NED) and (B,) priority ranks (0 the leader, smaller first); peers (B, K, 3), ranks
    (B, K) and ``peer_ok`` (B, K) for peers heard (False: absent, stale, or the follower
    itself). ``enabled`` (B,) leaves the others untouched (no yield). Updates ``state`` in
    place."""
    b = own_pos.shape[0]
    on = np.ones(b, dtype=bool) if enabled is None else enabled
    r = guard.radius_m
    h = guard.horizon_s
    rel_p = peer_pos - own_pos[:, None, :]
    rel_v = peer_vel - own_vel[:, None, :]
    t3, d3 = closest_approach(rel_p, rel_v, h)
    _, d2 = closest_approach(rel_p[..., :2], rel_v[..., :2], h)
    higher = peer_ok & (peer_rank < own_rank[:, None]) & on[:, None]
    yielding = state.active & on
    start = higher & (d3 < r)
    keep = higher & (d2 < r)
    conflict = np.where(yielding, (start | keep).any(axis=1), start.any(axis=1))
    state.until_s = np.where(conflict, t_s + guard.hold_s, state.until_s)
    new = conflict & ~yielding
    ended = yielding & ~conflict & (t_s >= state.until_s)
    if new.any():
        # the UAV to yield to: the higher-priority conflict predicted to come closest
        score = np.where(start | keep, d3, np.inf)
        threat = np.argmin(score, axis=1)
        state.threat[new] = threat[new]
        # a follower still on its way back keeps its sense; the others choose one
        rows = np.flatnonzero(new & (state.sense == 0.0))
        if rows.size:
            k = threat[rows]
            below = -own_pos[rows, 2] < -peer_pos[rows, k, 2] - guard.level_band_m
            prefer = np.where(below, -1.0, 1.0)
            clear_up, clear_down = (
                _path_clearance(guard, sense, rel_p[rows], rel_v[rows], peer_ok[rows])
                for sense in (1.0, -1.0)
            )
            pref_clear = np.where(prefer > 0, clear_up, clear_down)
            other_clear = np.where(prefer > 0, clear_down, clear_up)
            flip = (pref_clear < r) & (other_clear > pref_clear)
            state.sense[rows] = np.where(flip, -prefer, prefer)
    state.active = (yielding | new) & ~ended
    # the slot moves out at once, and back at return_mps
    state.level_m = np.where(
        state.active, guard.yield_m, np.maximum(0.0, state.level_m - guard.return_mps * dt_s)
    )
    state.sense = np.where(state.active | (state.level_m > 0.0), state.sense, 0.0)
    state.threat[ended] = -1
    has = state.threat >= 0
    if peer_pos.shape[1]:
        rows_all = np.arange(b)
        idx = np.clip(state.threat, 0, None)
        closest = np.where(has, d3[rows_all, idx], np.nan)
        closest_t = np.where(has, t3[rows_all, idx], np.nan)
    else:
        closest = closest_t = np.full(b, np.nan)
    return GuardOutput(
        -state.sense * state.level_m, state.active.copy(), new, ended, closest, closest_t
    )


def _path_clearance(
    guard: SeparationGuard,
    sense: float,
    rel_p: FloatArray,
    rel_v: FloatArray,
    peer_ok: npt.NDArray[np.bool_],
) -> FloatArray:
    """The smallest distance (n,) to any heard peer along the path a yield of ``sense`` would
    fly: straight on, the height changing at ``climb_mps`` up to ``yield_m``, over the horizon;
    +inf with no peer heard."""
    tau = np.arange(PATH_POINTS) * (guard.horizon_s / (PATH_POINTS - 1))  # (M,)
    lift = np.minimum(guard.yield_m, guard.climb_mps * tau)  # (M,)
    # the peer relative to the yielding UAV at each point: r + v τ, less the own lift (z down)
    rel = rel_p[:, :, None, :] + rel_v[:, :, None, :] * tau[None, None, :, None]
    rel[..., 2] += sense * lift[None, None, :]
    d = np.linalg.norm(rel, axis=-1).min(axis=2)  # (n, K)
    return np.where(peer_ok, d, np.inf).min(axis=1, initial=np.inf)


class GuardOne(NamedTuple):
    """`GuardOutput` of one follower, in floats."""

    offset_down_m: float
    yielding: bool
    started: bool
    ended: bool
    closest_m: float
    closest_in_s: float


def _closest_floats(
    r: tuple[float, ...], v: tuple[float, ...], horizon_s: float
) -> tuple[float, float]:
    """`closest_approach` of one pair in floats."""
    vv = sum(c * c for c in v)
    t = 0.0
    if vv > 1e-12:
        t = min(max(-sum(a * b for a, b in zip(r, v, strict=True)) / vv, 0.0), horizon_s)
    return t, math.sqrt(sum((a + b * t) ** 2 for a, b in zip(r, v, strict=True)))


def layer_share(guard: SeparationGuard, offset_down_m: Any) -> Any:
    """How much of its join layer (`guidance.JoinRules.layer_m`) a follower keeps given its
    yield ``offset_down_m`` (a float or an array): all of it unless it yields down; none while
    it yields down in full, and back in step with the return. The layer lifts a follower far
    from its slot by its rank's share of height; a follower yielding down to a UAV above it
    that kept its layer would be lifted back toward it (two followers meeting head-on in a
    gathering, each climbing to its layer, met 9.5 m apart that way)."""
    down = np.maximum(np.asarray(offset_down_m, dtype=np.float64), 0.0)
    share = np.clip(1.0 - down / guard.yield_m, 0.0, 1.0)
    return float(share) if np.ndim(share) == 0 else share


def guard_step_one(
    guard: SeparationGuard,
    state: GuardState,
    t_s: float,
    dt_s: float,
    own_pos: tuple[float, float, float],
    own_vel: tuple[float, float, float],
    own_rank: float,
    peers: list[tuple[tuple[float, float, float], tuple[float, float, float], float]],
) -> GuardOne:
    """`guard_step` for one follower in plain floats (the daemon's path: numpy's per-call cost
    on a handful of 3-vectors is most of `guard_step`'s time), with the same formulas in the
    same order; ``peers`` are (position, velocity, rank), every one heard. ``state`` is a
    `GuardState` of one."""
    r_m, h = guard.radius_m, guard.horizon_s
    rel = []
    best_k, best_d = -1, math.inf
    conflict_start = conflict_keep = False
    for k, (p, v, rank) in enumerate(peers):
        rp = (p[0] - own_pos[0], p[1] - own_pos[1], p[2] - own_pos[2])
        rv = (v[0] - own_vel[0], v[1] - own_vel[1], v[2] - own_vel[2])
        t3, d3 = _closest_floats(rp, rv, h)
        _, d2 = _closest_floats(rp[:2], rv[:2], h)
        rel.append((rp, rv, t3, d3))
        if rank < own_rank:
            start, keep = d3 < r_m, d2 < r_m
            conflict_start |= start
            conflict_keep |= keep
            if (start or keep) and d3 < best_d:
                best_k, best_d = k, d3
    yielding = bool(state.active[0])
    conflict = (conflict_start or conflict_keep) if yielding else conflict_start
    if conflict:
        state.until_s[0] = t_s + guard.hold_s
    new = conflict and not yielding
    ended = yielding and not conflict and t_s >= state.until_s[0]
    if new:
        state.threat[0] = best_k
        if state.sense[0] == 0.0:
            below = -own_pos[2] < -peers[best_k][0][2] - guard.level_band_m
            prefer = -1.0 if below else 1.0
            clear_up = _path_clearance_floats(guard, 1.0, rel)
            clear_down = _path_clearance_floats(guard, -1.0, rel)
            pref_clear = clear_up if prefer > 0 else clear_down
            other_clear = clear_down if prefer > 0 else clear_up
            flip = pref_clear < r_m and other_clear > pref_clear
            state.sense[0] = -prefer if flip else prefer
    active = (yielding or new) and not ended
    state.active[0] = active
    if active:
        state.level_m[0] = guard.yield_m
    else:
        state.level_m[0] = max(0.0, state.level_m[0] - guard.return_mps * dt_s)
    if not (active or state.level_m[0] > 0.0):
        state.sense[0] = 0.0
    if ended:
        state.threat[0] = -1
    k = int(state.threat[0])
    closest = rel[k][3] if 0 <= k < len(rel) else math.nan
    closest_t = rel[k][2] if 0 <= k < len(rel) else math.nan
    return GuardOne(
        float(-state.sense[0] * state.level_m[0]), active, new, ended, closest, closest_t
    )


def _path_clearance_floats(
    guard: SeparationGuard,
    sense: float,
    rel: Sequence[tuple[tuple[float, ...], tuple[float, ...], float, float]],
) -> float:
    """`_path_clearance` for one follower in floats."""
    step = guard.horizon_s / (PATH_POINTS - 1)
    best = math.inf
    for j in range(PATH_POINTS):
        tau = j * step
        lift = min(guard.yield_m, guard.climb_mps * tau)
        for rp, rv, _, _ in rel:
            x = rp[0] + rv[0] * tau
            y = rp[1] + rv[1] * tau
            z = rp[2] + rv[2] * tau + sense * lift
            best = min(best, math.sqrt(x * x + y * y + z * z))
    return best
