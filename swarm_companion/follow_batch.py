"""Many followers' companion cycle at once: the daemon's per-cycle path in array form.

`CompanionCore.step` runs one follower's cycle in floats (the daemon's path). A batch engine
flying hundreds of runs at once needs the same cycle for a whole array of followers: this
module is that cycle, on the companion's own array API (`guidance.guidance_step`,
`SetpointController.step`, the laws' `accel_ned`), plus array forms of the float-only steps
the core takes before guidance:

- `reference_step_arrays`: `reference.reference_step` (the frontal UAV's smoothed velocity);
- `on_leader_course_arrays`: `reference.on_leader_course` (`SlotFrame.FORMATION`);
- `widened_offset_arrays`, `layered_offset_arrays`: the join rules of `guidance.JoinRules`.

Each restates its float original with the same formulas, thresholds and order of branches
(tests/test_follow_batch.py checks them against the originals on random states), so that a
follower flown here meets the same numbers as one flown by the daemon, up to rounding.

`FollowerBatch` holds the memory of B followers (filters, speed-loop and law integrals,
control limiters) and runs one cycle for all of them: given each follower's own state, its
frontal UAV's state, the acting leader's state (for the FORMATION frame), its slot offset and
its priority rank, it returns the SET_ATTITUDE_TARGET fields and the slot error. Every
follower of a batch shares one `GuidanceConfig` and one `SetpointController`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from swarm_companion.control import AttitudeSetpoint, ControlState, SetpointController
from swarm_companion.frames import FloatArray
from swarm_companion.guidance import (
    _COURSE_FRAMES,
    GuidanceConfig,
    GuidanceState,
    JoinRules,
    SlotFrame,
    guidance_step,
)
from swarm_companion.kinematics import MIN_COURSE_SPEED_MPS, KinematicState
from swarm_companion.reference import MAX_SUBSTEP_S, ReferenceFilter


def course_rate_arrays(v_hat: FloatArray, a_hat: FloatArray) -> FloatArray:
    """`reference.course_rate_radps` of (B, 3) filter states: (B,) rad/s."""
    vh2 = v_hat[:, 0] ** 2 + v_hat[:, 1] ** 2
    num = v_hat[:, 0] * a_hat[:, 1] - v_hat[:, 1] * a_hat[:, 0]
    ok = vh2 > MIN_COURSE_SPEED_MPS**2
    return np.where(ok, num / np.where(ok, vh2, 1.0), 0.0)


def turn_body_rates_arrays(euler_rad: FloatArray, course_rate: FloatArray) -> FloatArray:
    """`reference._turn_body_rates` for (B, 3) attitudes and (B,) course rates: (B, 3)."""
    roll, pitch = euler_rad[:, 0], euler_rad[:, 1]
    cp = np.cos(pitch)
    return np.stack(
        (
            -np.sin(pitch) * course_rate,
            np.sin(roll) * cp * course_rate,
            np.cos(roll) * cp * course_rate,
        ),
        axis=1,
    )


def reference_step_arrays(
    vel_meas: FloatArray,
    v_hat: FloatArray,
    a_hat: FloatArray,
    fresh: npt.NDArray[np.bool_],
    config: ReferenceFilter,
    dt_s: float,
) -> tuple[FloatArray, FloatArray]:
    """`reference.reference_step`'s filter for B frontal UAVs: the next (v̂, â), each (B, 3).

    ``fresh`` (B,) bool marks filters that start now (state None in the float code): they
    take the measurement and zero acceleration. The filter must be enabled."""
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    w = config.bandwidth_radps
    k1, k2 = 2.0 * w, w * w
    n = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
    h = dt_s / n
    v = v_hat.copy()
    a = a_hat.copy()
    for _ in range(n):
        r = vel_meas - v
        v = v + h * (a + k1 * r)
        a = a + h * k2 * r
    f = fresh[:, None]
    return np.where(f, vel_meas, v), np.where(f, 0.0, a)


def on_leader_course_arrays(
    frontal_vel: FloatArray,
    frontal_euler: FloatArray,
    frontal_omega: FloatArray,
    leader_v: FloatArray,
    leader_a: FloatArray,
    use: npt.NDArray[np.bool_],
    place_frd_m: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """`reference.on_leader_course` for B frontal UAVs: their (velocity, body rates), (B, 3)
    each; rows where ``use`` (B,) is False, or the leader has no course, are unchanged.
    ``place_frd_m`` (B, 3): the frontal UAVs' places in the leader's frame, for
    `ReferenceFilter.leader_velocity` (None: their own velocity)."""
    vh = np.hypot(leader_v[:, 0], leader_v[:, 1])
    ok = use & (vh >= MIN_COURSE_SPEED_MPS)
    safe = np.where(ok, vh, 1.0)
    un, ue = leader_v[:, 0] / safe, leader_v[:, 1] / safe
    rate = course_rate_arrays(leader_v, leader_a)
    if place_frd_m is None:
        along, down = frontal_vel[:, 0] * un + frontal_vel[:, 1] * ue, frontal_vel[:, 2]
    else:
        along, down = vh - rate * place_frd_m[:, 1], leader_v[:, 2]
    vel = np.stack((along * un, along * ue, down), axis=1)
    omega = turn_body_rates_arrays(frontal_euler, rate)
    k = ok[:, None]
    return np.where(k, vel, frontal_vel), np.where(k, omega, frontal_omega)


def slot_frame_yaw_arrays(
    frontal_vel: FloatArray, frontal_yaw: FloatArray, frame: SlotFrame
) -> FloatArray:
    """`guidance.slot_frame_yaw_rad` for B frontal UAVs: (B,) rad."""
    if frame not in _COURSE_FRAMES:
        return frontal_yaw
    moving = np.hypot(frontal_vel[:, 0], frontal_vel[:, 1]) >= MIN_COURSE_SPEED_MPS
    return np.where(moving, np.arctan2(frontal_vel[:, 1], frontal_vel[:, 0]), frontal_yaw)


def widened_offset_arrays(
    own_pos: FloatArray,
    frontal_pos: FloatArray,
    frame_yaw: FloatArray,
    offset: FloatArray,
    rule: JoinRules,
) -> FloatArray:
    """`guidance.widened_offset` for B followers (slot-frame yaws ``frame_yaw``): (B, 3)."""
    if rule.widen_per_m <= 0.0:
        return offset
    dn = own_pos[:, 0] - frontal_pos[:, 0]
    de = own_pos[:, 1] - frontal_pos[:, 1]
    ahead = dn * np.cos(frame_yaw) + de * np.sin(frame_yaw) - offset[:, 0]
    extra = np.minimum(rule.widen_max_m, rule.widen_per_m * (ahead - rule.ahead_margin_m))
    extra = np.where(extra > 0.0, extra, 0.0)
    out = offset.copy()
    out[:, 1] = np.where(offset[:, 1] >= 0.0, offset[:, 1] + extra, offset[:, 1] - extra)
    return out


def layered_offset_arrays(
    own_pos: FloatArray,
    frontal_pos: FloatArray,
    frame_yaw: FloatArray,
    offset: FloatArray,
    rule: JoinRules,
    rank: FloatArray,
) -> FloatArray:
    """`guidance.layered_offset` for B followers of priority ranks ``rank`` (B,): (B, 3)."""
    if rule.layer_m <= 0.0:
        return offset
    c, s = np.cos(frame_yaw), np.sin(frame_yaw)
    ox, oy = offset[:, 0], offset[:, 1]
    slot_n = frontal_pos[:, 0] + ox * c - oy * s
    slot_e = frontal_pos[:, 1] + ox * s + oy * c
    d = np.hypot(own_pos[:, 0] - slot_n, own_pos[:, 1] - slot_e)
    w = np.clip((d - rule.layer_near_m) / (rule.layer_far_m - rule.layer_near_m), 0.0, 1.0)
    out = offset.copy()
    out[:, 2] = np.where(rank > 0, offset[:, 2] - rank * rule.layer_m * w, offset[:, 2])
    return out


@dataclass(frozen=True)
class PeerArrays:
    """B vehicles' states as the companions use them (local NED, the same origin for all).

    ``pos`` (B, 3) m; ``vel`` (B, 3) m/s; ``q`` (B, 4) body to NED; ``omega`` (B, 3) rad/s body
    rates; ``airspeed`` (B,) m/s; ``euler`` (B, 3) 3-2-1 angles of ``q`` (roll, pitch, yaw)."""

    pos: FloatArray
    vel: FloatArray
    q: FloatArray
    omega: FloatArray
    airspeed: FloatArray
    euler: FloatArray


@dataclass(frozen=True)
class BatchSetpoint:
    """One cycle's output for B followers: the SET_ATTITUDE_TARGET fields and slot figures."""

    setpoint: AttitudeSetpoint
    slot_error_m: FloatArray  # (B,)
    slot_ned_m: FloatArray  # (B, 3)


class FollowerBatch:
    """The memory and the cycle of B followers that share one guidance and one controller.

    ``ranks`` (B,) are the followers' priority ranks (1 = the first follower after the
    leader; `JoinRules` layers); ``formation_frame`` (B,) bool marks the followers whose
    frontal UAV is not the acting leader (they read their frontal on the leader's filtered
    course when the slot frame is FORMATION, as `CompanionCore._in_formation_frame` does).
    A follower's filters start at its first active cycle (as the core's do when it becomes a
    follower); a follower left out of a cycle (``active`` False: no fresh frontal state, the
    core's "frontal state stale") keeps its memory as it was. The leader's filter of a
    FORMATION-frame follower restarts whenever the leader's state comes back after being
    missing (``leader_ok`` False: the core's frontal's own course meanwhile).
    ``frontal_place_frd_m`` (B, 3): each frontal UAV's place in the leader's frame
    (`hierarchy.Assignment.positions_leader_frd_m`), for `ReferenceFilter.leader_velocity`.
    """

    def __init__(
        self,
        guidance: GuidanceConfig,
        controller: SetpointController,
        ranks: FloatArray,
        formation_frame: FloatArray,
        frontal_place_frd_m: FloatArray,
    ) -> None:
        self.guidance = guidance
        self.controller = controller
        self.ranks = np.asarray(ranks, dtype=np.float64)
        self.b = len(self.ranks)
        self.formation_frame = np.asarray(formation_frame, dtype=bool)
        self.frontal_place_frd_m = np.asarray(frontal_place_frd_m, dtype=np.float64).reshape(
            self.b, 3
        )
        self._started = np.zeros(self.b, dtype=bool)
        self._leader_on = np.zeros(self.b, dtype=bool)
        self._v = np.zeros((self.b, 3))
        self._a = np.zeros((self.b, 3))
        self._lv = np.zeros((self.b, 3))
        self._la = np.zeros((self.b, 3))
        self._gstate = GuidanceState.zeros((self.b,))
        self._cstate: ControlState | None = None

    def step(
        self,
        own: PeerArrays,
        frontal: PeerArrays,
        leader: PeerArrays,
        offset_frd_m: FloatArray,
        dt_s: float,
        active: npt.NDArray[np.bool_] | None = None,
        leader_ok: npt.NDArray[np.bool_] | None = None,
    ) -> BatchSetpoint:
        """One companion cycle of ``dt_s`` for every follower (`CompanionCore.step`'s
        follower branch). Rows where ``active`` is False are computed but their memory is
        left as it was (their output is not to be sent); ``leader_ok`` False: the leader's
        state is missing for that follower."""
        cfg = self.guidance
        on = np.ones(self.b, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        fresh = ~self._started
        fvel, fomega = frontal.vel, frontal.omega
        if cfg.reference.enabled:
            v, a = reference_step_arrays(frontal.vel, self._v, self._a, fresh, cfg.reference, dt_s)
            self._v, self._a = _keep(on, v, self._v), _keep(on, a, self._a)
            fvel = v
            fomega = turn_body_rates_arrays(frontal.euler, course_rate_arrays(v, a))
        use_leader = self.formation_frame & (cfg.slot_frame is SlotFrame.FORMATION)
        if leader_ok is not None:
            use_leader = use_leader & leader_ok
        if use_leader.any():
            if cfg.reference.enabled:
                lv, la = reference_step_arrays(
                    leader.vel, self._lv, self._la, ~self._leader_on, cfg.reference, dt_s
                )
            else:  # raw velocity, and the turn from the leader's yaw rate (a = r x v)
                r = _euler_yaw_rate(leader.euler, leader.omega)
                lv = leader.vel
                la = np.stack(
                    (-r * leader.vel[:, 1], r * leader.vel[:, 0], np.zeros(self.b)), axis=1
                )
            self._lv, self._la = _keep(on, lv, self._lv), _keep(on, la, self._la)
            place = self.frontal_place_frd_m if cfg.reference.leader_velocity else None
            fvel, fomega = on_leader_course_arrays(
                fvel, frontal.euler, fomega, lv, la, use_leader, place
            )
        self._leader_on = np.where(on, use_leader, self._leader_on)
        yaw = slot_frame_yaw_arrays(fvel, frontal.euler[:, 2], cfg.slot_frame)
        offset = widened_offset_arrays(own.pos, frontal.pos, yaw, offset_frd_m, cfg.join)
        offset = layered_offset_arrays(own.pos, frontal.pos, yaw, offset, cfg.join, self.ranks)
        own_k = KinematicState(own.pos, own.vel, own.q, own.airspeed, own.omega)
        frontal_k = KinematicState(frontal.pos, fvel, frontal.q, frontal.airspeed, fomega)
        start = ControlState.initial(own_k)
        if self._cstate is None:
            self._cstate = start
        elif fresh.any():  # a follower's first cycle: its limiters start at its attitude
            self._cstate = _keep_tree(fresh, start, self._cstate)
        gstate = self._gstate
        if fresh.any():
            gstate = _keep_tree(fresh, GuidanceState.zeros((self.b,)), gstate)
        out, gnext = guidance_step(own_k, frontal_k, offset, cfg, gstate, dt_s)
        gamma_ref = np.arctan2(-fvel[:, 2], np.hypot(fvel[:, 0], fvel[:, 1]))
        sp, cnext = self.controller.step(
            out.accel_ned_mps2,
            own_k,
            out.airspeed_cmd_mps,
            dt_s,
            self._cstate,
            turn_rate_ff_radps=out.turn_rate_ff_radps,
            gamma_ref_rad=gamma_ref,
            euler_rate_cmd_radps=out.euler_rate_cmd_radps if cfg.coordination.enabled else None,
            along_error_m=out.along_error_m,
        )
        self._gstate = _keep_tree(on, gnext, gstate)
        self._cstate = _keep_tree(on, cnext, self._cstate)
        self._started = self._started | on
        return BatchSetpoint(sp, out.slot_error_m, out.slot_ned_m)


def _keep(on: npt.NDArray[np.bool_], new: FloatArray, old: FloatArray) -> FloatArray:
    """Rows of ``new`` where ``on``, of ``old`` elsewhere (any trailing shape)."""
    return np.where(on.reshape(on.shape + (1,) * (new.ndim - 1)), new, old)


def _keep_tree(on: npt.NDArray[np.bool_], new: Any, old: Any) -> Any:
    """`_keep` through a (nested) dataclass of arrays."""
    if dataclasses.is_dataclass(new) and not isinstance(new, type):
        return type(new)(
            **{
                f.name: _keep_tree(on, getattr(new, f.name), getattr(old, f.name))
                for f in dataclasses.fields(new)
            }
        )
    return _keep(on, np.asarray(new), np.asarray(old))


def _euler_yaw_rate(euler: FloatArray, omega: FloatArray) -> FloatArray:
    """`guidance.euler_yaw_rate_radps` for (B, 3) attitudes and body rates: (B,)."""
    theta = np.clip(euler[:, 1], -1.5690509, 1.5690509)
    sf, cf = np.sin(euler[:, 0]), np.cos(euler[:, 0])
    return (omega[:, 1] * sf + omega[:, 2] * cf) / np.cos(theta)
