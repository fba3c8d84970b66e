"""The run report measured while the runs fly, in memory that does not grow with the run.

`metrics.build_report` reads whole tracks. The batch engine instead hands `OnlineMetrics` each
companion cycle's states (`update`) and setpoint arrivals (`arrive`); at the end `report`
gives each run the report `build_report` would give for the same samples, field for field,
by the definitions of `metrics` (every distance still exact for straight-line motion between
samples). What is kept per run instead of its tracks:

- per follower, the sums of its slot and shape errors since it last left its radius (its
  convergence time is the start of that stretch, its rms and max those sums'), the first time
  it was within its radius and its largest slot error since, its start
  position and the first time its shape slot came within reach (`convergence_bound_s`,
  searched interval by interval), its first GUIDED sample and its setpoint stream (count,
  first second, longest gap, deadline misses, and the arrivals of the last second, for the
  fewest in any second);
- per run, the same sums over every follower since any of them last left its radius (the
  formation's convergence is the start of that stretch; the holds and breaks are counted as
  such stretches end), and their histogram for the 95th
  percentile: those errors are all within the convergence radius, so `HIST_BINS` bins over
  [0, radius] give it to within radius / `HIST_BINS` (0.5 mm for 5 m); ``slot_error_p95_m``
  is the one figure not exact;
- per pair, its last relative position, the smallest distance of each interval, split into
  gathering and holding as the formation's convergence moves (intervals after its current
  start are holding until a follower leaves its radius), and its open collision and near-miss
  episodes; an episode is written down when it ends (or when the run does) and given its
  phase at the end;
- per vehicle, its LOITER entries (failsafes).

Optionally (`Window`), per follower from a given time on: the slot error's sum of squares and
max, and its frontal UAV's place in a nose camera (azimuth mean and spread, share of samples
outside the field of view), for the noise study.

The kernels loop over runs in parallel (each run's followers and pairs are contiguous).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from swarm_companion.clock import MISS_TOLERANCE
from swarm_companion.formation import Formation
from swarm_companion.guidance import SlotFrame
from swarm_companion.kinematics import MIN_COURSE_SPEED_MPS
from swarm_companion.modes import ArduPlaneMode

from ..jit_cache import keep_fresh
from .metrics import (
    COLLISION_RADIUS_M,
    CONVERGE_HOLD_S,
    CONVERGE_RADIUS_M,
    NEAR_MISS_M,
    SETPOINT_PERIOD_S,
    Figures,
    Tracks,
    check_fov,
    phase_figures,
    report_from_figures,
)

_SETPOINT_FIELDS = (
    "setpoints_received",
    "setpoint_rate_hz",
    "setpoint_rate_min_1s_hz",
    "setpoint_gap_max_s",
    "setpoint_deadline_misses",
)

HIST_BINS = 10_000
"""Bins of the per-run histogram of slot errors after convergence, over [0, radius]."""

_GUIDED = int(ArduPlaneMode.GUIDED)
_LOITER = int(ArduPlaneMode.LOITER)
_FRAME_RULE = {SlotFrame.HEADING: 0, SlotFrame.COURSE: 1, SlotFrame.FORMATION: 1, SlotFrame.BODY: 2}

# the sums of a stretch, in the same columns of a follower's floats (ff) and a run's (rf)
_SUM2, _MAX, _SSUM2, _SMAX, _T0 = range(5)
# follower columns, integers (fi) and floats (ff)
_I_N_OWN, _I_GUIDED_K, _I_N_WIN, _I_HIDDEN = 0, 1, 2, 3
_I_COLS = 4
(
    _F_SUM2,
    _F_MAX,
    _F_SSUM2,
    _F_SMAX,
    _F_T0,
    _F_INITIAL,
    _F_BOUND,
    _F_GUIDED_T,
    _F_W_SUM2,
    _F_W_MAX,
    _F_W_AZ_MEAN,
    _F_W_AZ_M2,
) = range(12)
_F_P0, _F_QREL = 12, 15  # start position (3), last shape slot - start (3)
_F_REACHED_T, _F_SINCE_MAX = 18, 19  # first time within the radius (nan: never), max since
_F_COLS = 20
# run columns: integers (ri) and floats (rf)
_R_START, _R_N, _R_MIN_PAIR, _R_BREAKS = range(4)
_R_ICOLS = 4
_R_SUM2, _R_MAX, _R_SSUM2, _R_SMAX, _R_T0, _R_MIN, _R_GATHER, _R_HOLD, _R_MIN_T = range(9)
_R_HELD, _R_FIRST_HELD = 9, 10  # summed length of the holds, start of the first (nan: none)
_R_FCOLS = 11
assert (_F_SUM2, _F_MAX, _F_SSUM2, _F_SMAX, _F_T0) == (_SUM2, _MAX, _SSUM2, _SMAX, _T0)
assert (_R_SUM2, _R_MAX, _R_SSUM2, _R_SMAX, _R_T0) == (_SUM2, _MAX, _SSUM2, _SMAX, _T0)
# setpoint columns: integers (si) and floats (sf)
_S_COUNT, _S_FIRST, _S_HEAD, _S_LEN, _S_MIN, _S_MISSES = range(6)
_S_PREV, _S_GAP = 0, 1


@dataclass(frozen=True)
class Window:
    """Figures per follower from ``from_s`` on, with a nose camera ``fov_h_deg`` wide and
    ``fov_v_deg`` high (`metrics.frontal_out_of_view`'s)."""

    from_s: float
    fov_h_deg: float
    fov_v_deg: float


@dataclass(frozen=True)
class RunPlan:
    """One run as `OnlineMetrics` measures it: vehicle rows ``rows[j]`` of ``ids[j]``."""

    formation: Formation
    rows: tuple[int, ...]
    ids: tuple[int, ...]
    slot_frame: SlotFrame
    top_speed_mps: float


@numba.njit(cache=True, inline="always")
def _turn(rule: int, vel: np.ndarray, eul: np.ndarray, j: int, o: np.ndarray) -> tuple:
    """Slot offset ``o`` (x forward, y right, z down) in NED by vehicle ``j``'s slot frame
    (rule 0 heading, 1 course, 2 body; `metrics.slot_frame_dcm`)."""
    yaw = eul[j, 2]
    if rule == 1 and math.hypot(vel[j, 0], vel[j, 1]) >= MIN_COURSE_SPEED_MPS:
        yaw = math.atan2(vel[j, 1], vel[j, 0])
    cp, sp = math.cos(yaw), math.sin(yaw)
    if rule != 2:
        return (cp * o[0] - sp * o[1], sp * o[0] + cp * o[1], o[2])
    cf, sf = math.cos(eul[j, 0]), math.sin(eul[j, 0])
    ct, st = math.cos(eul[j, 1]), math.sin(eul[j, 1])
    return (
        ct * cp * o[0] + (sf * st * cp - cf * sp) * o[1] + (cf * st * cp + sf * sp) * o[2],
        ct * sp * o[0] + (sf * st * sp + cf * cp) * o[1] + (cf * st * sp - sf * cp) * o[2],
        -st * o[0] + sf * ct * o[1] + cf * ct * o[2],
    )


@numba.njit(cache=True)
def _first_within(
    r0x: float, r0y: float, r0z: float, dx: float, dy: float, dz: float, radius: float
) -> float:
    """Smallest s in [0, 1] with |r0 + s d| <= radius (the segment dips below it;
    `metrics._first_below`)."""
    c = r0x * r0x + r0y * r0y + r0z * r0z - radius * radius
    if c <= 0.0:
        return 0.0
    a = dx * dx + dy * dy + dz * dz
    b = r0x * dx + r0y * dy + r0z * dz
    disc = b * b - a * c
    if a <= 0.0 or disc < 0.0:
        return 0.0
    return min(max((-b - math.sqrt(disc)) / a, 0.0), 1.0)


@numba.njit(cache=True)
def _earliest(
    ax: float, ay: float, az: float, bx: float, by: float, bz: float, c: float, dt: float, v: float
) -> float:
    """The smallest tau in [0, dt] with |a + b tau| <= c + v tau, or inf (one segment of
    `metrics._earliest_on_segments`)."""
    if v > 0.0:
        lo = max(0.0, -c / v)
    else:
        lo = 0.0 if c >= 0.0 else math.inf
    bb = bx * bx + by * by + bz * bz
    ab = ax * bx + ay * by + az * bz
    aa = ax * ax + ay * ay + az * az
    qa = bb - v * v
    qb = 2.0 * (ab - c * v)
    qc = aa - c * c
    if math.isfinite(lo) and lo <= dt and qa * lo * lo + qb * lo + qc <= 0.0:
        return lo
    linear = abs(qa) <= 1e-12 * max(bb + v * v, 1e-300)
    if linear:
        cand = -qc / qb if qb < 0.0 else math.inf
    else:
        disc = qb * qb - 4.0 * qa * qc
        if disc < 0.0:
            return math.inf
        sq = math.sqrt(disc)
        qq = -0.5 * (qb + (sq if qb >= 0.0 else -sq))
        r1 = qq / qa if qa != 0.0 else math.inf
        r2 = qc / qq if qq != 0.0 else math.inf
        small, large = min(r1, r2), max(r1, r2)
        if qa > 0.0:
            cand = small if small >= lo else math.inf
        else:
            cand = large
    if math.isfinite(cand) and lo <= cand <= dt:
        return cand
    return math.inf


@numba.njit(cache=True, parallel=True)
def _step(
    k: int,
    t: float,
    t_prev: float,
    pos: np.ndarray,  # (n, 3)
    vel: np.ndarray,  # (n, 3)
    eul: np.ndarray,  # (n, 3) roll, pitch, yaw
    mode: np.ndarray,  # (n,) ArduPlane custom mode
    run_rule: np.ndarray,  # (R,)
    run_speed: np.ndarray,  # (R,) top ground speed
    fol_lo: np.ndarray,  # (R + 1,)
    fol: np.ndarray,  # (F, 4) self, frontal, turner, leader rows
    off: np.ndarray,  # (F, 3) slot offset
    loff: np.ndarray,  # (F, 3) offset from the leader
    pair_lo: np.ndarray,  # (R + 1,)
    pairs: np.ndarray,  # (P, 2) rows
    radii: np.ndarray,  # converge, collision, near miss, hold (s)
    window: np.ndarray,  # from_s, half width, half height (rad); from_s inf: none
    fi: np.ndarray,
    ff: np.ndarray,
    ri: np.ndarray,
    rf: np.ndarray,
    hist: np.ndarray,  # (R, HIST_BINS)
    rel: np.ndarray,  # (P, 3) last relative position
    ep_on: np.ndarray,  # (P, 2) bool, episode open (collision, near miss)
    ep_k0: np.ndarray,  # (P, 2) its first interval
    ep_f: np.ndarray,  # (P, 2, 3) start time, min, time of min
    ep_end: np.ndarray,  # (P, 2) bool, ended in this step
    loiter: np.ndarray,  # (n, 2) int: in LOITER at the last sample, entries
    err: np.ndarray,  # (F, 2) scratch: slot and shape error at this sample
    got: np.ndarray,  # (n,) bool: a setpoint reached this vehicle's autopilot at t
    period: float,
    si: np.ndarray,
    sf: np.ndarray,
    buf: np.ndarray,
    counts: np.ndarray,  # (R, 2) out: episodes ended, rings overflowed
) -> None:
    """Sample ``k`` (time ``t``, the previous at ``t_prev``) of every run, and the setpoints
    that arrived at ``t``. Counts per run the episodes that ended at it (flagged in
    ``ep_end``) and the setpoint rings that overflowed."""
    n_runs = len(run_rule)
    counts[:] = 0
    rc = radii[0]
    for r in numba.prange(n_runs):
        rule = run_rule[r]
        # 1. every pair over the interval k-1 .. k
        for p in range(pair_lo[r], pair_lo[r + 1]):
            a, b = pairs[p, 0], pairs[p, 1]
            x1, y1, z1 = pos[a, 0] - pos[b, 0], pos[a, 1] - pos[b, 1], pos[a, 2] - pos[b, 2]
            if k > 0:
                x0, y0, z0 = rel[p, 0], rel[p, 1], rel[p, 2]
                dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
                dd = dx * dx + dy * dy + dz * dz
                s = 0.0
                if dd > 0.0:
                    s = min(max(-(x0 * dx + y0 * dy + z0 * dz) / dd, 0.0), 1.0)
                m = math.sqrt((x0 + s * dx) ** 2 + (y0 + s * dy) ** 2 + (z0 + s * dz) ** 2)
                dt = t - t_prev
                if m < rf[r, _R_MIN] or (m == rf[r, _R_MIN] and p < ri[r, _R_MIN_PAIR]):
                    rf[r, _R_MIN] = m
                    rf[r, _R_MIN_T] = t_prev + s * dt
                    ri[r, _R_MIN_PAIR] = p
                if k - 1 >= ri[r, _R_START]:
                    rf[r, _R_HOLD] = min(rf[r, _R_HOLD], m)
                else:
                    rf[r, _R_GATHER] = min(rf[r, _R_GATHER], m)
                for kind in range(2):
                    radius = radii[1 + kind]
                    if m < radius:
                        if not ep_on[p, kind]:
                            ep_on[p, kind] = True
                            ep_k0[p, kind] = k - 1
                            s0 = _first_within(x0, y0, z0, dx, dy, dz, radius)
                            ep_f[p, kind, 0] = t_prev + s0 * dt
                            ep_f[p, kind, 1] = m
                            ep_f[p, kind, 2] = t_prev + s * dt
                        elif m < ep_f[p, kind, 1]:
                            ep_f[p, kind, 1] = m
                            ep_f[p, kind, 2] = t_prev + s * dt
                    elif ep_on[p, kind]:
                        ep_on[p, kind] = False
                        ep_end[p, kind] = True
                        counts[r, 0] += 1
            rel[p, 0], rel[p, 1], rel[p, 2] = x1, y1, z1
        # 2. every follower at sample k
        out = False
        v = run_speed[r]
        for f in range(fol_lo[r], fol_lo[r + 1]):
            me, fr, turner, ld = fol[f, 0], fol[f, 1], fol[f, 2], fol[f, 3]
            ox, oy, oz = _turn(rule, vel, eul, turner, off[f])
            e = math.sqrt(
                (pos[me, 0] - pos[fr, 0] - ox) ** 2
                + (pos[me, 1] - pos[fr, 1] - oy) ** 2
                + (pos[me, 2] - pos[fr, 2] - oz) ** 2
            )
            lx, ly, lz = _turn(rule, vel, eul, ld, loff[f])
            qx, qy, qz = pos[ld, 0] + lx, pos[ld, 1] + ly, pos[ld, 2] + lz
            sh = math.sqrt((pos[me, 0] - qx) ** 2 + (pos[me, 1] - qy) ** 2 + (pos[me, 2] - qz) ** 2)
            err[f, 0] = e
            err[f, 1] = sh
            if k == 0:
                ff[f, _F_INITIAL] = e
                ff[f, _F_P0], ff[f, _F_P0 + 1], ff[f, _F_P0 + 2] = (
                    pos[me, 0],
                    pos[me, 1],
                    pos[me, 2],
                )
            # the convergence bound: the first time the shape slot is within reach
            q1x, q1y, q1z = qx - ff[f, _F_P0], qy - ff[f, _F_P0 + 1], qz - ff[f, _F_P0 + 2]
            if math.isnan(ff[f, _F_BOUND]):
                if k == 0:
                    if math.sqrt(q1x * q1x + q1y * q1y + q1z * q1z) - rc <= v * t:
                        ff[f, _F_BOUND] = t
                else:
                    q0x, q0y, q0z = ff[f, _F_QREL], ff[f, _F_QREL + 1], ff[f, _F_QREL + 2]
                    dt = t - t_prev
                    tau = _earliest(
                        q0x, q0y, q0z, (q1x - q0x) / dt, (q1y - q0y) / dt, (q1z - q0z) / dt,
                        rc + v * t_prev, dt, v,
                    )  # fmt: skip
                    if math.isfinite(tau):
                        ff[f, _F_BOUND] = t_prev + tau
            ff[f, _F_QREL], ff[f, _F_QREL + 1], ff[f, _F_QREL + 2] = q1x, q1y, q1z
            # reached: the first sample within the radius, and the largest error since
            if math.isnan(ff[f, _F_REACHED_T]):
                if e <= rc:
                    ff[f, _F_REACHED_T] = t
                    ff[f, _F_SINCE_MAX] = e
            else:
                ff[f, _F_SINCE_MAX] = max(ff[f, _F_SINCE_MAX], e)
            # convergence: sums since the follower last left its radius
            if e <= rc:
                _add_errors(ff[f], fi[f, _I_N_OWN], t, e, sh)
                fi[f, _I_N_OWN] += 1
            else:
                fi[f, _I_N_OWN] = 0
                out = True
            if fi[f, _I_GUIDED_K] < 0 and mode[me] == _GUIDED:
                fi[f, _I_GUIDED_K] = k
                ff[f, _F_GUIDED_T] = t
                sf[f, _S_PREV] = t  # the first gap starts there
            if got[me]:
                counts[r, 1] += _arrive_one(f, t, period, fi, ff, si, sf, buf)
            if t >= window[0] - 1e-9:  # as `Tracks.since`
                _window_sample(f, me, fr, e, pos, eul, window, fi, ff)
        # 3. the formation: sums over every follower since any last left its radius
        if out:
            # the stretch that ends here (its last sample k - 1) was a hold if long enough
            if ri[r, _R_N] > 0 and t_prev - rf[r, _R_T0] >= radii[3]:
                ri[r, _R_BREAKS] += 1
                rf[r, _R_HELD] += t_prev - rf[r, _R_T0]
                if math.isnan(rf[r, _R_FIRST_HELD]):
                    rf[r, _R_FIRST_HELD] = rf[r, _R_T0]
            ri[r, _R_START] = k + 1
            ri[r, _R_N] = 0
            rf[r, _R_GATHER] = min(rf[r, _R_GATHER], rf[r, _R_HOLD])
            rf[r, _R_HOLD] = math.inf
        elif fol_lo[r + 1] > fol_lo[r]:
            if ri[r, _R_N] == 0:
                hist[r, :] = 0
            nb = hist.shape[1]
            for f in range(fol_lo[r], fol_lo[r + 1]):
                e, sh = err[f, 0], err[f, 1]
                _add_errors(rf[r], ri[r, _R_N], t, e, sh)
                ri[r, _R_N] += 1
                hist[r, min(int(e / rc * nb), nb - 1)] += 1
    # 4. failsafes: LOITER entries of every vehicle
    for i in numba.prange(len(mode)):
        now = mode[i] == _LOITER
        if now and not loiter[i, 0]:
            loiter[i, 1] += 1
        loiter[i, 0] = now


@numba.njit(cache=True, inline="always")
def _add_errors(row: np.ndarray, n: int, t: float, e: float, sh: float) -> None:
    """A sample's slot error ``e`` and shape error ``sh`` into the sums of a stretch (a
    follower's or a run's: the same columns, `_SUM2` .. `_T0`) that has ``n`` samples; the
    first one starts it at ``t``."""
    if n == 0:
        row[_SUM2] = row[_MAX] = row[_SSUM2] = row[_SMAX] = 0.0
        row[_T0] = t
    row[_SUM2] += e * e
    row[_MAX] = max(row[_MAX], e)
    row[_SSUM2] += sh * sh
    row[_SMAX] = max(row[_SMAX], sh)


@numba.njit(cache=True, inline="always")
def _window_sample(
    f: int,
    me: int,
    fr: int,
    e: float,
    pos: np.ndarray,
    eul: np.ndarray,
    window: np.ndarray,
    fi: np.ndarray,
    ff: np.ndarray,
) -> None:
    """The window's figures of follower row ``f`` (vehicle ``me``, frontal ``fr``)."""
    cf, sf = math.cos(eul[me, 0]), math.sin(eul[me, 0])
    ct, st = math.cos(eul[me, 1]), math.sin(eul[me, 1])
    cp, sp = math.cos(eul[me, 2]), math.sin(eul[me, 2])
    dn, de, dd = pos[fr, 0] - pos[me, 0], pos[fr, 1] - pos[me, 1], pos[fr, 2] - pos[me, 2]
    # the line of sight in body axes: the transpose of Rz(yaw) Ry(pitch) Rx(roll)
    x = ct * cp * dn + ct * sp * de - st * dd
    y = (sf * st * cp - cf * sp) * dn + (sf * st * sp + cf * cp) * de + sf * ct * dd
    z = (cf * st * cp + sf * sp) * dn + (cf * st * sp - sf * cp) * de + cf * ct * dd
    az = math.atan2(y, x)
    el = math.atan2(-z, math.hypot(x, y))
    n = fi[f, _I_N_WIN] + 1
    fi[f, _I_N_WIN] = n
    if abs(az) > window[1] or abs(el) > window[2]:
        fi[f, _I_HIDDEN] += 1
    ff[f, _F_W_SUM2] += e * e
    ff[f, _F_W_MAX] = max(ff[f, _F_W_MAX], e)
    delta = az - ff[f, _F_W_AZ_MEAN]  # Welford's running mean and sum of squares
    ff[f, _F_W_AZ_MEAN] += delta / n
    ff[f, _F_W_AZ_M2] += delta * (az - ff[f, _F_W_AZ_MEAN])


@numba.njit(cache=True, inline="always")
def _arrive_one(
    f: int,
    a: float,
    period: float,
    fi: np.ndarray,
    ff: np.ndarray,
    si: np.ndarray,
    sf: np.ndarray,
    buf: np.ndarray,
) -> int:
    """A setpoint at follower row ``f``'s autopilot at ``a`` (`metrics.setpoint_stats` over
    [its first GUIDED sample, end]). Returns 1 if its ring of the last second overflowed."""
    if fi[f, _I_GUIDED_K] < 0:
        return 0
    start = ff[f, _F_GUIDED_T]
    if a < start:
        return 0
    si[f, _S_COUNT] += 1
    if a < start + 1.0:
        si[f, _S_FIRST] += 1
    gap = a - sf[f, _S_PREV]
    sf[f, _S_GAP] = max(sf[f, _S_GAP], gap)
    si[f, _S_MISSES] += max(0, math.ceil(gap / period - 1.5 - MISS_TOLERANCE))
    sf[f, _S_PREV] = a
    # the window (s, s + 1] of every arrival s is complete once an arrival passes s + 1
    cap = buf.shape[1]
    while si[f, _S_LEN] > 0 and a > buf[f, si[f, _S_HEAD]] + 1.0:
        count = si[f, _S_LEN] - 1
        if si[f, _S_MIN] < 0 or count < si[f, _S_MIN]:
            si[f, _S_MIN] = count
        si[f, _S_HEAD] = (si[f, _S_HEAD] + 1) % cap
        si[f, _S_LEN] -= 1
    if si[f, _S_LEN] == cap:
        return 1
    buf[f, (si[f, _S_HEAD] + si[f, _S_LEN]) % cap] = a
    si[f, _S_LEN] += 1
    return 0


@numba.njit(cache=True, parallel=True)
def _arrive(
    a: float,
    got: np.ndarray,  # (n,) bool, a setpoint reached this vehicle's autopilot at a
    fol: np.ndarray,
    period: float,
    fi: np.ndarray,
    ff: np.ndarray,
    si: np.ndarray,
    sf: np.ndarray,
    buf: np.ndarray,  # (F, CAP) the arrivals of the last second, a ring
) -> int:
    """One arrival time ``a`` at the followers flagged in ``got``. Returns the number of
    followers whose ring overflowed."""
    overflow = np.zeros(fol.shape[0], dtype=np.int64)
    for f in numba.prange(fol.shape[0]):
        if got[fol[f, 0]]:
            overflow[f] = _arrive_one(f, a, period, fi, ff, si, sf, buf)
    return int(overflow.sum())


class OnlineMetrics:
    """Run reports of runs measured sample by sample (see the module docstring).

    ``n_rows`` vehicles in all; each run's `RunPlan` names its rows. Every run shares the radii,
    the hold time and the setpoint period. Call `update` at every sample (t >= 0, increasing),
    then `arrive` for the setpoints that reached autopilots up to that sample; `report` at the
    end.
    """

    def __init__(
        self,
        plans: Sequence[RunPlan],
        n_rows: int,
        *,
        converge_radius_m: float = CONVERGE_RADIUS_M,
        converge_hold_s: float = CONVERGE_HOLD_S,
        collision_radius_m: float = COLLISION_RADIUS_M,
        near_miss_m: float = NEAR_MISS_M,
        setpoint_period_s: float = SETPOINT_PERIOD_S,
        window: Window | None = None,
    ) -> None:
        for name, value in (
            ("converge_radius_m", converge_radius_m),
            ("collision_radius_m", collision_radius_m),
            ("near_miss_m", near_miss_m),
            ("setpoint_period_s", setpoint_period_s),
        ):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"OnlineMetrics: {name} must be finite and > 0, got {value}")
        if not (math.isfinite(converge_hold_s) and converge_hold_s >= 0.0):
            raise ValueError(f"OnlineMetrics: converge_hold_s must be >= 0, got {converge_hold_s}")
        self.plans = list(plans)
        self.radii = np.array([converge_radius_m, collision_radius_m, near_miss_m, converge_hold_s])
        self.setpoint_period_s = setpoint_period_s
        self.window = window
        if window is None:
            self._window = np.array([math.inf, 0.0, 0.0])
        else:
            check_fov(window.fov_h_deg, window.fov_v_deg)
            self._window = np.array(
                [
                    window.from_s,
                    math.radians(window.fov_h_deg) / 2,
                    math.radians(window.fov_v_deg) / 2,
                ]
            )
        fol, off, loff, fol_lo, pairs, pair_lo = [], [], [], [0], [], [0]
        self._fol_ids: list[list[int]] = []
        self._pair_ids: list[tuple[int, int]] = []
        for plan in self.plans:
            fm = plan.formation
            row = dict(zip(plan.ids, plan.rows, strict=True))
            ids = []
            for fid, slot in fm.slots.items():
                for who, what in (
                    (slot.frontal_id, "frontal"),
                    (fm.leader_id, "leader"),
                    (fid, ""),
                ):
                    if who not in row:
                        raise ValueError(
                            f"OnlineMetrics: follower {fid}: its {what + ' ' if what else ''}"
                            f"UAV {who} is not among the run's vehicles {list(plan.ids)}"
                        )
                turner = fm.leader_id if plan.slot_frame is SlotFrame.FORMATION else slot.frontal_id
                fol.append((row[fid], row[slot.frontal_id], row[turner], row[fm.leader_id]))
                off.append(slot.offset_frd_m)
                loff.append(fm.offset_from_leader_frd_m(fid))
                ids.append(fid)
            self._fol_ids.append(ids)
            fol_lo.append(len(fol))
            for a in range(len(plan.ids)):
                for b in range(a + 1, len(plan.ids)):
                    pairs.append((plan.rows[a], plan.rows[b]))
                    self._pair_ids.append((plan.ids[a], plan.ids[b]))
            pair_lo.append(len(pairs))
        n_f, n_p, n_r = len(fol), len(pairs), len(self.plans)
        self._fol = np.array(fol, dtype=np.int64).reshape(n_f, 4)
        self._off = np.array(off, dtype=np.float64).reshape(n_f, 3)
        self._loff = np.array(loff, dtype=np.float64).reshape(n_f, 3)
        self._fol_lo = np.array(fol_lo, dtype=np.int64)
        self._pairs = np.array(pairs, dtype=np.int64).reshape(n_p, 2)
        self._pair_lo = np.array(pair_lo, dtype=np.int64)
        self._rule = np.array([_FRAME_RULE[p.slot_frame] for p in self.plans], dtype=np.int64)
        self._speed = np.array([p.top_speed_mps for p in self.plans], dtype=np.float64)
        self._fi = np.zeros((n_f, _I_COLS), dtype=np.int64)
        self._fi[:, _I_GUIDED_K] = -1
        self._ff = np.zeros((n_f, _F_COLS))
        self._ff[:, _F_BOUND] = np.nan
        self._ff[:, _F_REACHED_T] = np.nan
        self._ri = np.zeros((n_r, _R_ICOLS), dtype=np.int64)
        self._rf = np.zeros((n_r, _R_FCOLS))
        self._rf[:, _R_FIRST_HELD] = np.nan
        self._rf[:, _R_MIN : _R_HOLD + 1] = math.inf
        self._hist = np.zeros((n_r, HIST_BINS), dtype=np.int32)
        self._rel = np.zeros((n_p, 3))
        self._ep_on = np.zeros((n_p, 2), dtype=np.bool_)
        self._ep_k0 = np.zeros((n_p, 2), dtype=np.int64)
        self._ep_f = np.zeros((n_p, 2, 3))
        self._ep_end = np.zeros((n_p, 2), dtype=np.bool_)
        self._loiter = np.zeros((n_rows, 2), dtype=np.int64)
        self._err = np.zeros((n_f, 2))
        cap = math.ceil(1.0 / setpoint_period_s) + 3
        self._si = np.zeros((n_f, 6), dtype=np.int64)
        self._si[:, _S_MIN] = -1
        self._sf = np.zeros((n_f, 2))
        self._buf = np.zeros((n_f, cap))
        self._episodes: list[list[dict[str, Any]]] = [[] for _ in self.plans]
        self._counts = np.zeros((n_r, 2), dtype=np.int64)
        self._no_arrivals = np.zeros(n_rows, dtype=np.bool_)
        self._k = 0
        self._t: float | None = None
        self._t_first = 0.0

    def update(
        self,
        t: float,
        pos: np.ndarray,
        vel: np.ndarray,
        eul: np.ndarray,
        mode: np.ndarray,
        got: np.ndarray | None = None,
    ) -> None:
        """The sample at ``t`` s of every vehicle: position and velocity NED (n, 3), roll,
        pitch, yaw (n, 3) rad, ArduPlane custom mode (n,); ``got`` (n,) flags the vehicles
        whose autopilots received a setpoint at ``t`` (as `arrive` after the sample)."""
        if self._t is not None and not t > self._t:
            raise ValueError(f"OnlineMetrics.update: time {t} after {self._t} does not increase")
        if self._t is None:
            if t < 0.0:
                raise ValueError(f"OnlineMetrics.update: samples start at t >= 0, got {t}")
            self._t_first = t
        t_prev = self._t if self._t is not None else t
        # one layout and type for every caller (one compiled kernel)
        pos, vel, eul = (np.ascontiguousarray(a, dtype=np.float64) for a in (pos, vel, eul))
        mode = np.ascontiguousarray(mode, dtype=np.int16)
        if got is not None:
            got = np.ascontiguousarray(got, dtype=np.bool_)
        _step(
            self._k, t, t_prev, pos, vel, eul, mode, self._rule, self._speed,
            self._fol_lo, self._fol, self._off, self._loff, self._pair_lo, self._pairs,
            self.radii, self._window, self._fi, self._ff, self._ri, self._rf, self._hist,
            self._rel, self._ep_on, self._ep_k0, self._ep_f, self._ep_end, self._loiter,
            self._err, self._no_arrivals if got is None else got, self.setpoint_period_s,
            self._si, self._sf, self._buf, self._counts,
        )  # fmt: skip
        self._k += 1
        self._t = t
        ended, over = self._counts.sum(axis=0)
        if ended:
            for p, kind in np.argwhere(self._ep_end):
                self._write_episode(int(p), int(kind))
            self._ep_end[:] = False
        if over:
            self._overflow(int(over))

    def arrive(self, t: float, got: np.ndarray) -> None:
        """Setpoints that reached the autopilots of the vehicles flagged in ``got`` (n,) at
        ``t`` s (at most the last sample's time; arrivals in time order)."""
        over = _arrive(
            t, got, self._fol, self.setpoint_period_s, self._fi, self._ff, self._si, self._sf,
            self._buf,
        )  # fmt: skip
        if over:
            self._overflow(over)

    def _overflow(self, followers: int) -> None:
        raise ValueError(
            f"OnlineMetrics: more than {self._buf.shape[1]} setpoints within 1 s at {followers} "
            f"followers (setpoint_period_s {self.setpoint_period_s:g})"
        )

    def _write_episode(self, p: int, kind: int) -> None:
        r = int(np.searchsorted(self._pair_lo, p, side="right")) - 1
        uav, other = self._pair_ids[p]
        t0, m, tm = self._ep_f[p, kind]
        self._episodes[r].append(
            {
                "kind": ("collision", "near_miss")[kind],
                "uav": uav,
                "other": other,
                "t_s": float(t0),
                "min_m": float(m),
                "min_t_s": float(tm),
                "k0": int(self._ep_k0[p, kind]),
            }
        )

    def figures(self, r: int) -> Figures:
        """Run ``r``'s figures up to the last sample."""
        if self._t is None:
            raise ValueError("OnlineMetrics: no samples")
        t_end, t_first = self._t, self._t_first
        rc, hold = float(self.radii[0]), float(self.radii[3])
        plan = self.plans[r]
        lo = int(self._fol_lo[r])
        followers: dict[int, dict[str, Any]] = {}
        for j, fid in enumerate(self._fol_ids[r]):
            f = lo + j
            fi, ff = self._fi[f], self._ff[f]
            n_own = int(fi[_I_N_OWN])
            conv = float(ff[_F_T0]) if n_own and t_end - ff[_F_T0] >= hold else None
            never = math.isnan(ff[_F_REACHED_T])  # never within its radius
            entry: dict[str, Any] = {
                "convergence_time_s": conv,
                "convergence_bound_s": None if math.isnan(ff[_F_BOUND]) else float(ff[_F_BOUND]),
                "slot_error_rms_m": math.sqrt(ff[_F_SUM2] / n_own) if conv is not None else None,
                "slot_error_max_m": float(ff[_F_MAX]) if conv is not None else None,
                "shape_error_rms_m": math.sqrt(ff[_F_SSUM2] / n_own) if conv is not None else None,
                "shape_error_max_m": float(ff[_F_SMAX]) if conv is not None else None,
                "initial_slot_distance_m": float(ff[_F_INITIAL]),
                "reached_slot_s": None if never else float(ff[_F_REACHED_T]),
                "slot_error_max_since_reached_m": None if never else float(ff[_F_SINCE_MAX]),
                "guided_from_s": float(ff[_F_GUIDED_T]) if fi[_I_GUIDED_K] >= 0 else None,
            }
            if fi[_I_GUIDED_K] >= 0:
                entry.update(self._setpoints(f, t_end))
            followers[fid] = entry
        converged = bool(followers) and all(
            e["convergence_time_s"] is not None for e in followers.values()
        )
        n_form = int(self._ri[r, _R_N])
        rf = self._rf[r]
        slot_after: tuple[float | None, float | None, float | None]
        if converged and n_form:
            slot_after = (
                math.sqrt(rf[_R_SUM2] / n_form),
                float(rf[_R_MAX]),
                _percentile(self._hist[r], 95.0, rc),
            )
            shape_after: tuple[float | None, float | None] = (
                math.sqrt(rf[_R_SSUM2] / n_form),
                float(rf[_R_SMAX]),
            )
        else:
            slot_after, shape_after = (None, None, None), (None, None)
        t_conv = float(rf[_R_T0]) if converged else None
        # the holds: those that ended, and the stretch open at the end if it is one
        first_held, held = float(rf[_R_FIRST_HELD]), float(rf[_R_HELD])
        if n_form and t_end - rf[_R_T0] >= hold:
            held += t_end - float(rf[_R_T0])
            first_held = float(rf[_R_T0]) if math.isnan(first_held) else first_held
        holds = (None if math.isnan(first_held) else first_held, held, int(self._ri[r, _R_BREAKS]))
        leader = plan.formation.leader_id
        failsafes = {
            uid: int(self._loiter[row, 1]) if uid != leader else 0
            for uid, row in zip(plan.ids, plan.rows, strict=True)
        }
        return Figures(
            ids=plan.ids,
            sim_time_s=t_end - t_first,
            followers=followers,
            failsafes=failsafes,
            slot_after=slot_after,
            shape_after=shape_after,
            separation=self._separation(r, t_conv, t_first, t_end),
            holds=holds,
        )

    def _setpoints(self, f: int, t_end: float) -> dict[str, Any]:
        si, sf = self._si[f], self._sf[f]
        start = float(self._ff[f, _F_GUIDED_T])
        duration = t_end - start
        last_gap = t_end - sf[_S_PREV]
        misses = int(si[_S_MISSES]) + max(
            0, math.ceil(last_gap / self.setpoint_period_s - 1.5 - MISS_TOLERANCE)
        )
        rate_min: float | None = None
        if duration >= 1.0:
            counts = [int(si[_S_FIRST])]
            if si[_S_MIN] >= 0:
                counts.append(int(si[_S_MIN]))
            cap = self._buf.shape[1]
            n = int(si[_S_LEN])
            for i in range(n):  # windows still open at the end, of arrivals before end - 1 s
                if self._buf[f, (int(si[_S_HEAD]) + i) % cap] < t_end - 1.0:
                    counts.append(n - i - 1)
            rate_min = float(min(counts))
        return {
            "setpoints_received": int(si[_S_COUNT]),
            "setpoint_rate_hz": si[_S_COUNT] / duration if duration > 0.0 else None,
            "setpoint_rate_min_1s_hz": rate_min,
            "setpoint_gap_max_s": float(max(sf[_S_GAP], last_gap)),
            "setpoint_deadline_misses": misses,
        }

    def _separation(
        self, r: int, t_conv: float | None, t_first: float, t_end: float
    ) -> dict[str, Any]:
        rf = self._rf[r]
        start = int(self._ri[r, _R_START])
        for p in range(int(self._pair_lo[r]), int(self._pair_lo[r + 1])):
            for kind in range(2):
                if self._ep_on[p, kind]:  # still open at the end
                    self._write_episode(p, kind)
                    self._ep_on[p, kind] = False
        episodes = self._episodes[r]
        counts = {(p, k): 0 for p in ("gathering", "holding") for k in ("collision", "near_miss")}
        out = []
        for ep in episodes:
            e = {k: v for k, v in ep.items() if k != "k0"}
            e["phase"] = "holding" if t_conv is not None and ep["k0"] >= start else "gathering"
            counts[(e["phase"], e["kind"])] += 1
            out.append(e)
        out.sort(key=lambda e: (e["t_s"], e["kind"] != "near_miss"))

        def finite(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        if t_conv is None:
            mins = {"gathering": finite(min(rf[_R_GATHER], rf[_R_HOLD])), "holding": None}
        else:
            mins = {"gathering": finite(rf[_R_GATHER]), "holding": finite(rf[_R_HOLD])}
        phases = phase_figures(mins, counts, t_first, t_end, t_conv)
        closest = None
        if math.isfinite(rf[_R_MIN]):
            uav, other = self._pair_ids[int(self._ri[r, _R_MIN_PAIR])]
            closest = {"uav": uav, "other": other, "t_s": float(rf[_R_MIN_T])}
        return {
            "min_separation_m": finite(rf[_R_MIN]),
            "closest": closest,
            "collisions": counts[("gathering", "collision")] + counts[("holding", "collision")],
            "near_misses": counts[("gathering", "near_miss")] + counts[("holding", "near_miss")],
            "gathering": phases["gathering"],
            "holding": phases["holding"],
            "episodes": out,
        }

    def window_figures(self, r: int) -> dict[int, dict[str, float]]:
        """Run ``r``'s `Window` figures per follower: ``slot_error_rms_m``,
        ``slot_error_max_m``, ``out_of_view_share``, ``frontal_azimuth_sd_rad`` (population
        SD, as `numpy.std`), ``samples``."""
        if self.window is None:
            raise ValueError("OnlineMetrics: no window was asked for")
        lo = int(self._fol_lo[r])
        out: dict[int, dict[str, float]] = {}
        for j, fid in enumerate(self._fol_ids[r]):
            fi, ff = self._fi[lo + j], self._ff[lo + j]
            n = int(fi[_I_N_WIN])
            if n == 0:
                raise ValueError(f"OnlineMetrics: no sample from {self.window.from_s:g} s on")
            out[fid] = {
                "slot_error_rms_m": math.sqrt(ff[_F_W_SUM2] / n),
                "slot_error_max_m": float(ff[_F_W_MAX]),
                "out_of_view_share": fi[_I_HIDDEN] / n,
                "frontal_azimuth_sd_rad": math.sqrt(max(ff[_F_W_AZ_M2], 0.0) / n),
                "samples": float(n),
            }
        return out

    def report(self, r: int, *, measured: set[int] | None = None, **kw: Any) -> dict[str, Any]:
        """Run ``r``'s report: `metrics.report_from_figures` of its `figures`, with this
        object's radii (``kw``: scenario, mode, seed, wall_time_s, guidance, per_vehicle,
        events). ``measured``: the followers whose setpoint streams count (default: all)."""
        plan = self.plans[r]
        fig = self.figures(r)
        if measured is not None:
            for fid, entry in fig.followers.items():
                if fid not in measured:
                    for key in _SETPOINT_FIELDS:
                        entry.pop(key, None)
        return report_from_figures(
            fig,
            plan.formation,
            slot_frame=plan.slot_frame,
            converge_radius_m=float(self.radii[0]),
            collision_radius_m=float(self.radii[1]),
            near_miss_m=float(self.radii[2]),
            converge_hold_s=float(self.radii[3]),
            **kw,
        )


def _percentile(counts: np.ndarray, q: float, top: float) -> float:
    """The q-th percentile (numpy's linear reading) of values binned into ``counts`` over
    [0, top]; each value taken at the middle of its share of its bin."""
    n = int(counts.sum())
    width = top / len(counts)
    cum = np.cumsum(counts)

    def order_stat(i: int) -> float:  # the i-th smallest (0-based)
        b = int(np.searchsorted(cum, i, side="right"))
        below = int(cum[b - 1]) if b else 0
        return (b + (i - below + 0.5) / int(counts[b])) * width

    h = (n - 1) * q / 100.0
    lo = math.floor(h)
    x0 = order_stat(lo)
    if lo + 1 >= n:
        return x0
    return x0 + (h - lo) * (order_stat(lo + 1) - x0)


def report_from_tracks(
    tracks: Tracks,
    formation: Formation,
    *,
    top_speed_mps: float,
    slot_frame: SlotFrame = SlotFrame.HEADING,
    setpoint_arrivals_s: dict[int, np.ndarray] | None = None,
    setpoint_period_s: float = SETPOINT_PERIOD_S,
    converge_radius_m: float = CONVERGE_RADIUS_M,
    converge_hold_s: float = CONVERGE_HOLD_S,
    collision_radius_m: float = COLLISION_RADIUS_M,
    near_miss_m: float = NEAR_MISS_M,
    window: Window | None = None,
    **kw: Any,
) -> tuple[dict[str, Any], OnlineMetrics]:
    """`metrics.build_report`'s report of ``tracks`` (t >= 0), measured sample by sample as
    the batch engine measures (arrivals fed after the sample at or after them). For checking
    the online figures against `build_report`'s on the same samples."""
    tr = tracks.since(0.0)
    n = len(tr.ids)
    if tr.roll_rad is None or tr.pitch_rad is None:
        if slot_frame is SlotFrame.BODY or window is not None:
            raise ValueError("the BODY slot frame and the window need roll and pitch")
        zeros = np.zeros((n, len(tr.t_s)))
        roll, pitch = zeros, zeros
    else:
        roll, pitch = tr.roll_rad, tr.pitch_rad
    om = OnlineMetrics(
        [RunPlan(formation, tuple(range(n)), tr.ids, slot_frame, top_speed_mps)],
        n,
        converge_radius_m=converge_radius_m,
        converge_hold_s=converge_hold_s,
        collision_radius_m=collision_radius_m,
        near_miss_m=near_miss_m,
        setpoint_period_s=setpoint_period_s,
        window=window,
    )
    events: list[tuple[float, int]] = sorted(
        (float(a), tr.index(uid))
        for uid, arr in (setpoint_arrivals_s or {}).items()
        for a in np.asarray(arr, dtype=np.float64)
    )
    e = 0
    for k, t in enumerate(tr.t_s):
        om.update(
            float(t),
            np.ascontiguousarray(tr.pos_ned_m[:, k]),
            np.ascontiguousarray(tr.vel_ned_mps[:, k]),
            np.ascontiguousarray(np.stack([roll[:, k], pitch[:, k], tr.yaw_rad[:, k]], axis=-1)),
            tr.mode[:, k],
        )
        while e < len(events) and events[e][0] <= t:
            got = np.zeros(n, dtype=np.bool_)
            a = events[e][0]
            while e < len(events) and events[e][0] == a:
                got[events[e][1]] = True
                e += 1
            om.arrive(a, got)
    return om.report(0, measured=set(setpoint_arrivals_s or {}), **kw), om


keep_fresh(globals())  # `jit_cache`: recompile when a source this module imports changed
