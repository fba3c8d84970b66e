"""The frontal UAV as a follower should see it: its motion smoothed, its course turning as it turns.

In calm air the frontal UAV's state is a clean reference. In turbulence it is not: gusts swing
its heading by several degrees (a lateral gust yaws the aircraft into it, while the course it
makes good barely moves), its ground speed by a metre per second or two, and a frontal that is a
follower itself moves about its own slot as it corrects. Placed in that raw frame, the slot
of a follower 42 m behind and beside moves by metres with every gust, and the follower spends
its authority chasing motion its frontal UAV will undo a second later; a second row chases the
first row's corrections and the error grows down the V.

`ReferenceFilter` is a second-order tracking filter on the frontal UAV's measured ground
velocity, one per axis, critically damped with bandwidth ``ω`` (``bandwidth_radps``)::

    r = v_measured − v̂
    v̂' = â + 2ω·r,   â' = ω²·r

It follows a constant acceleration with no steady error in velocity (so the course of v̂
turns with the frontal's in a steady turn, without lag), and its â is the frontal's
acceleration, smoothed. The follower's guidance then uses, in place of the raw frontal state:

- the velocity v̂: the slot frame is the course of v̂ (`SlotFrame.COURSE`), and the slot's
  velocity and the speed feed-forward come from it;
- the course rate ``(v̂ × â)_down / |v̂_h|²`` in place of the body yaw rate, for the turn
  feed-forward of the bank command and the slot's velocity in a turn;
- the frontal's measured position, unfiltered: the slot stays anchored to where the frontal
  UAV *is*, which is what separation depends on.

Why these, measured in the simulator in light turbulence (docs/guidance.md): the body yaw
rate of an aircraft in gusts swings by several degrees per second while its course barely
moves (a lateral gust yaws it into the wind); fed forward into the slot's velocity and the
bank, that noise moved the carrot by metres. And the heading frame itself swung the slot by
the frontal's crab angle. The filter's bandwidth must stay *high* (2 rad/s by default): the
slot moves at the frontal's ground speed, and slow smoothing (a position tracker at 0.4–1
rad/s was tried first) made the followers lag the frontal's gust-driven speed changes by
seconds, metres along the track; on the velocity, 1.5–3 rad/s gave the same figures and 6
rad/s let the frontal's gust noise through to the second row. ``bandwidth_radps = 0`` turns the filter off (the raw state is used). The state is
plain floats (the daemon's path); start again (state None) on a new frontal UAV. Pure: no I/O,
no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from swarm_companion.kinematics import (
    MIN_COURSE_SPEED_MPS,
    ScalarKinematics,
    Vec3,
    scalar_kinematics,
)

MAX_SUBSTEP_S = 0.01
"""The filter is integrated in steps of at most this, s (forward Euler; ω·dt ≤ 0.03 at 3 rad/s)."""


@dataclass(frozen=True)
class ReferenceFilter:
    """Smoothing of the frontal UAV's velocity (see the module docstring). 0 rad/s: off.

    ``leader_velocity`` (default True): in the formation frame (`SlotFrame.FORMATION`), a
    follower whose frontal UAV is not the leader moves its slot with the velocity of the
    frontal's *place* in the V (the leader's filtered velocity along its course, plus the turn
    of that place about the leader, and the leader's climb rate), not with the frontal's own
    ground velocity. The slot stays anchored at the frontal's measured position; only the
    velocity the follower matches changes. With the frontal's own velocity a second-row
    follower copied every speed and climb-rate change its frontal made in its own gusts, on
    top of its own: in moderate turbulence its climb rate varied about 1.5 times as much as the
    first row's, and at idle in an updraft it could not shed the speed its frontal had just
    shed (docs/guidance.md, "The second row's velocity").
    """

    bandwidth_radps: float = 2.0
    leader_velocity: bool = True
    name: str = "reference"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.bandwidth_radps) and 0.0 <= self.bandwidth_radps <= 20.0):
            raise ValueError(
                f"ReferenceFilter.bandwidth_radps must be within 0..20 rad/s (0: off), got "
                f"{self.bandwidth_radps!r}"
            )

    @property
    def enabled(self) -> bool:
        return self.bandwidth_radps > 0.0


class ReferenceState(NamedTuple):
    """Filter memory: velocity and acceleration estimates (NED)."""

    vel_ned_mps: Vec3
    accel_ned_mps2: Vec3


def reference_step(
    frontal: ScalarKinematics,
    state: ReferenceState | None,
    config: ReferenceFilter,
    dt_s: float,
) -> tuple[ScalarKinematics, ReferenceState | None]:
    """The frontal UAV as guidance should use it, and the filter's next state.

    ``state`` None (a new frontal UAV) starts the filter at the measurement (acceleration 0).
    With the filter off the frontal state is returned unchanged. The returned state keeps the
    frontal's position, attitude and airspeed; its velocity is v̂, and its body rates are those
    of a pure turn at the filtered course rate (roll and pitch rates 0), so that the guidance's
    Euler-rate feed-forward is the course rate.
    """
    if not config.enabled:
        return frontal, state
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    vm = frontal.vel_ned_mps
    if state is None:
        v, a = vm, (0.0, 0.0, 0.0)
    else:
        v, a = state
        w = config.bandwidth_radps
        k1, k2 = 2.0 * w, w * w
        n = max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
        h = dt_s / n
        # the measurement is held over the sub-steps (it is the frontal's velocity at t_s)
        v0, v1, v2 = v
        a0, a1, a2 = a
        for _ in range(n):
            r0, r1, r2 = vm[0] - v0, vm[1] - v1, vm[2] - v2
            v0 += h * (a0 + k1 * r0)
            v1 += h * (a1 + k1 * r1)
            v2 += h * (a2 + k1 * r2)
            a0 += h * k2 * r0
            a1 += h * k2 * r1
            a2 += h * k2 * r2
        v, a = (v0, v1, v2), (a0, a1, a2)
    new = ReferenceState(v, a)
    out = scalar_kinematics(
        frontal.pos_ned_m,
        v,
        frontal.q_body_to_ned,
        frontal.airspeed_mps,
        _turn_body_rates(frontal, course_rate_radps(new)),
    )
    return out, new


def course_rate_radps(state: ReferenceState) -> float:
    """The filtered course rate ``(v̂ × â)_down / |v̂_h|²``, rad/s (+ right); 0 below
    `MIN_COURSE_SPEED_MPS` of horizontal speed."""
    v, a = state
    vh2 = v[0] * v[0] + v[1] * v[1]
    return (v[0] * a[1] - v[1] * a[0]) / vh2 if vh2 > MIN_COURSE_SPEED_MPS**2 else 0.0


def _turn_body_rates(k: ScalarKinematics, course_rate: float) -> Vec3:
    """Body rates of a pure turn at ``course_rate`` for the attitude of ``k`` (Euler yaw rate =
    course rate, roll and pitch rates 0)."""
    roll, pitch, _ = k.euler_rad
    cp = math.cos(pitch)
    return (
        -math.sin(pitch) * course_rate,
        math.sin(roll) * cp * course_rate,
        math.cos(roll) * cp * course_rate,
    )


def on_leader_course(
    frontal: ScalarKinematics, leader: ReferenceState, place_frd_m: Vec3 | None = None
) -> ScalarKinematics:
    """The frontal UAV in the formation's frame (`SlotFrame.FORMATION`): its position,
    attitude and airspeed, its horizontal velocity projected on the leader's filtered course
    (what it makes good along the formation's track; its weaving across it dropped) with its
    vertical velocity kept, and the body rates of a turn at the leader's filtered course rate.

    ``place_frd_m``, the frontal's place in the leader's frame (x forward, y right, z down;
    `hierarchy.Assignment.positions_leader_frd_m`), given when `ReferenceFilter.
    leader_velocity` is on: the velocity is then that place's, ``v_h − r·y`` along the course
    (``v_h`` the leader's filtered horizontal speed, ``r`` its course rate: a place outside the
    turn moves faster) and the leader's vertical velocity.

    The guidance reads the result as `SlotFrame.COURSE`. With the leader slower than
    `MIN_COURSE_SPEED_MPS` (no course) the frontal is returned unchanged.
    """
    vl = leader.vel_ned_mps
    vh = math.hypot(vl[0], vl[1])
    if vh < MIN_COURSE_SPEED_MPS:
        return frontal
    un, ue = vl[0] / vh, vl[1] / vh
    vf = frontal.vel_ned_mps
    rate = course_rate_radps(leader)
    if place_frd_m is None:
        along, down = vf[0] * un + vf[1] * ue, vf[2]
    else:
        along, down = vh - rate * place_frd_m[1], vl[2]
    return scalar_kinematics(
        frontal.pos_ned_m,
        (along * un, along * ue, down),
        frontal.q_body_to_ned,
        frontal.airspeed_mps,
        _turn_body_rates(frontal, rate),
    )
