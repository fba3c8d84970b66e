"""The followers' companion cycle in array form (`follow_batch`) against the daemon's own code.

Each array function is checked against the float function it restates, on random states; then
`FollowerBatch` flies four followers of a V at once against four `CompanionCore`s (the daemon's
decision code) fed the same states for 300 cycles: a leader turning, climbing and jittering as
in gusts, one follower ahead of its slot (the widening rule) and one far out (the layering), a
second-row follower reading its frontal on the leader's course (the FORMATION frame).
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from swarm_companion.companion import CompanionCore, OwnSample
from swarm_companion.control import SetpointController
from swarm_companion.follow_batch import (
    FollowerBatch,
    PeerArrays,
    layered_offset_arrays,
    on_leader_course_arrays,
    reference_step_arrays,
    slot_frame_yaw_arrays,
    widened_offset_arrays,
)
from swarm_companion.formation import TrackingMode, v_formation
from swarm_companion.frames import GeoOrigin
from swarm_companion.guidance import (
    JoinRules,
    SlotFrame,
    layered_offset,
    slot_frame_yaw_rad,
    widened_offset,
)
from swarm_companion.hierarchy import assignment
from swarm_companion.kinematics import scalar_kinematics
from swarm_companion.reference import (
    ReferenceFilter,
    ReferenceState,
    on_leader_course,
    reference_step,
)
from swarm_companion.state import Role, VehicleState

HOME = GeoOrigin(-35.363262, 149.165237, 0.0)


def _random_kinematics(rng: np.random.Generator, b: int) -> list:
    out = []
    for _ in range(b):
        roll, pitch, yaw = rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3)
        q = _quat(roll, pitch, yaw)
        out.append(
            scalar_kinematics(
                tuple(rng.uniform(-300, 300, 3)),
                tuple(rng.uniform(-25, 25, 3) * np.array([1, 1, 0.2])),
                q,
                float(rng.uniform(12, 30)),
                tuple(rng.uniform(-0.3, 0.3, 3)),
            )
        )
    return out


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def test_the_array_forms_give_the_float_functions_numbers() -> None:
    rng = np.random.default_rng(5)
    b = 200
    ks = _random_kinematics(rng, b)
    own = np.array(rng.uniform(-300, 300, (b, 3)))
    vel = np.array([k.vel_ned_mps for k in ks])
    pos = np.array([k.pos_ned_m for k in ks])
    euler = np.array([k.euler_rad for k in ks])
    omega = np.array([k.omega_body_radps for k in ks])
    vel[:10, :2] = 0.1  # below the course speed: the yaw is used
    cfg = ReferenceFilter(2.0)
    v_hat = vel + rng.normal(0, 1, (b, 3))
    a_hat = rng.normal(0, 0.5, (b, 3))
    fresh = rng.random(b) < 0.3
    v2, a2 = reference_step_arrays(vel, v_hat, a_hat, fresh, cfg, 0.02)
    offsets = np.column_stack((rng.uniform(-60, 0, b), rng.uniform(-60, 60, b), np.zeros(b)))
    offsets[:20, 1] = 0.0  # on the axis: widened to the right
    rule = JoinRules()
    ranks = rng.integers(0, 5, b).astype(float)
    yaw = slot_frame_yaw_arrays(vel, euler[:, 2], SlotFrame.FORMATION)
    wide = widened_offset_arrays(own, pos, yaw, offsets, rule)
    layer = layered_offset_arrays(own, pos, yaw, offsets, rule, ranks)
    lv = vel[::-1] + 1.0
    la = a_hat[::-1]
    use = rng.random(b) < 0.7
    cvel, comega = on_leader_course_arrays(vel, euler, omega, lv, la, use)
    places = np.column_stack((rng.uniform(-60, 0, b), rng.uniform(-60, 60, b), np.zeros(b)))
    pvel, _ = on_leader_course_arrays(vel, euler, omega, lv, la, use, places)
    widened = layered = 0
    for i, k in enumerate(ks):
        k = k._replace(vel_ned_mps=tuple(vel[i]))
        state = None if fresh[i] else ReferenceState(tuple(v_hat[i]), tuple(a_hat[i]))
        _, st = reference_step(k, state, cfg, 0.02)
        assert st is not None
        np.testing.assert_allclose(v2[i], st.vel_ned_mps, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a2[i], st.accel_ned_mps2, rtol=0, atol=1e-12)
        assert yaw[i] == pytest.approx(slot_frame_yaw_rad(k, SlotFrame.FORMATION), abs=1e-12)
        w = widened_offset(tuple(own[i]), k, SlotFrame.FORMATION, tuple(offsets[i]), rule)
        np.testing.assert_allclose(wide[i], w, rtol=0, atol=1e-9)
        widened += w[1] != offsets[i, 1]
        lo = layered_offset(
            tuple(own[i]), k, SlotFrame.FORMATION, tuple(offsets[i]), rule, int(ranks[i])
        )
        np.testing.assert_allclose(layer[i], lo, rtol=0, atol=1e-9)
        layered += lo[2] != offsets[i, 2]
        if use[i]:
            c = on_leader_course(k, ReferenceState(tuple(lv[i]), tuple(la[i])))
            np.testing.assert_allclose(cvel[i], c.vel_ned_mps, rtol=0, atol=1e-12)
            np.testing.assert_allclose(comega[i], c.omega_body_radps, rtol=0, atol=1e-12)
            cp = on_leader_course(k, ReferenceState(tuple(lv[i]), tuple(la[i])), tuple(places[i]))
            np.testing.assert_allclose(pvel[i], cp.vel_ned_mps, rtol=0, atol=1e-12)
        else:
            np.testing.assert_array_equal(cvel[i], vel[i])
            np.testing.assert_array_equal(pvel[i], vel[i])
    assert widened >= 20 and layered >= 50  # both rules fired on many of the samples


def _state_at(t: float, uid: int, rng: np.random.Generator) -> tuple:
    """UAV ``uid``'s (pos NED, vel NED, q, omega, airspeed) at ``t``: the leader turns right at
    0.03 rad/s and climbs at 1 m/s; the others fly offsets of it; every state jitters as in
    gusts (velocity ±0.8 m/s, attitude ±2°). UAV 3 holds its nose 14° down, as in an updraft:
    its pitch less its flight path, about −17°, is inside `control.ALPHA_MIN_RAD` (−20°) and
    beyond the old −5°."""
    yaw = math.pi / 2 + 0.03 * t
    r = 20.0 / 0.03
    n0, e0 = -r * math.cos(yaw) + r * 0.0, r * math.sin(yaw)
    place = {
        1: (0.0, 0.0, 0.0),
        2: (-30.0, -30.0, 0.0),
        3: (-30.0, 30.0, 0.0),
        4: (-40.0, -70.0, -5.0),  # 20 m ahead of its slot (-60, -60), 5 m above: widened,
        # and at idle too fast: the speed priority drops its descent
        5: (-420.0, 150.0, 20.0),  # far behind and below: layered
    }[uid]
    c, s = math.cos(yaw), math.sin(yaw)
    pos = np.array(
        [
            n0 + c * place[0] - s * place[1],
            e0 + s * place[0] + c * place[1],
            -1000.0 - 1.0 * t + place[2],
        ]
    )
    vel = np.array([20.0 * c, 20.0 * s, -1.0]) + rng.normal(0, 0.8, 3)
    ang = rng.normal(0, math.radians(2), 3)
    pitch = -0.25 if uid == 3 else 0.05
    q = _quat(0.35 + ang[0], pitch + ang[1], yaw + ang[2])
    omega = np.array([0.0, 0.0, 0.03]) + rng.normal(0, 0.05, 3)
    return pos, vel, q, tuple(float(x) for x in omega), float(20.0 + rng.normal(0, 0.5))


class _Compiled:
    """`follow_kernel.follow_step` behind `FollowerBatch.step`'s interface."""

    def __init__(self, guidance: Any, controller: Any, ranks: Any, far: Any, places: Any) -> None:
        from sim_autopilot.swarm import follow_kernel as fk

        self.fk = fk
        self.places = places
        each = guidance if isinstance(guidance, list) else [guidance] * len(ranks)
        self.p = np.array([fk.pack(g, controller) for g in each])
        self.ranks, self.far = ranks, far
        self.mem = np.zeros((len(ranks), fk.MEM_COLS))
        self.out = np.zeros((len(ranks), fk.OUT_COLS))

    def step(self, own: Any, frontal: Any, leader: Any, offsets: Any, dt: float) -> Any:
        def rows(s: PeerArrays) -> np.ndarray:
            return np.concatenate(
                (s.pos, s.vel, s.q, s.omega, s.airspeed[:, None], s.euler), axis=1
            )

        on = np.ones(len(self.ranks), dtype=bool)
        self.fk.follow_step(
            self.p, rows(own), rows(frontal), rows(leader), offsets, self.ranks, self.far,
            on, on, self.places, dt, self.mem, self.out,
        )  # fmt: skip
        o = self.out
        sp = SimpleNamespace(roll_rad=o[:, 0], pitch_rad=o[:, 1], thrust=o[:, 2])
        return SimpleNamespace(setpoint=sp, slot_error_m=o[:, 6])


# the four laws at once, each off its defaults (`swarm-sim sensitivity`'s Table 1 runs)
_MIXED = {
    2: {"law": "pid", "pid": {"kp_per_s2": 0.11, "ki_per_s3": 0.004, "kd_per_s": 0.5}},
    3: {"law": "ngl", "ngl": {"l1_min_m": 26.0}, "lead_time_s": 1.7},
    4: {"law": "pn", "pn": {"nav_gain": 3.6, "pursuit_gain_per_s": 0.4}},
    5: {"law": "pp", "pp": {"gain_per_s": 1.2}, "lead_time_s": 2.4},
}


@pytest.mark.parametrize(
    ("compiled", "overrides"),
    [(False, None), (True, None), (True, _MIXED)],
    ids=["numpy", "compiled", "compiled-four-laws"],
)
def test_a_batch_of_followers_decides_as_the_companion_cores_do(
    compiled: bool, overrides: dict[int, dict[str, Any]] | None
) -> None:
    """`FollowerBatch` (the companion's numpy array code) and the batch engine's compiled
    kernel (`follow_kernel`), each against four `CompanionCore`s; the kernel also with each
    follower flying another law and coefficients (a configuration row per follower)."""
    v5 = v_formation(5, 30.0, 30.0, "alpha", TrackingMode.PRIORITY)
    followers = (2, 3, 4, 5)
    ovr = overrides or {}
    cores = {
        u: CompanionCore(u, v5, autostart=True, guidance_overrides=ovr.get(u)) for u in followers
    }
    a = assignment(v5, (1, 2, 3, 4, 5))
    order = list(a.uavs)
    places = [a.get(u) for u in followers]
    assert all(p is not None and p.role is Role.FOLLOWER for p in places)
    make = _Compiled if compiled else FollowerBatch
    batch = make(
        [cores[u].guidance for u in followers] if overrides else v5.guidance.config(),
        SetpointController(),
        np.array([order.index(u) for u in followers], dtype=float),
        np.array([p.frontal_id != 1 for p in places if p is not None]),
        np.array([a.positions_leader_frd_m()[p.frontal_id] for p in places if p is not None]),
    )
    offsets = np.array([p.offset_frd_m for p in places if p is not None])
    frontal = [p.frontal_id for p in places if p is not None]
    rng = np.random.default_rng(11)
    origins: dict[int, GeoOrigin] = {}
    worst = {"roll": 0.0, "pitch": 0.0, "thrust": 0.0, "slot": 0.0}
    widened = layered = nose_down = 0
    for i in range(300):
        t = 0.02 * i
        raw = {u: _state_at(t, u, rng) for u in (1, 2, 3, 4, 5)}
        geo = {u: HOME.point_to_geodetic(*raw[u][0]) for u in raw}
        for u in followers:
            _, v, q, w, va = raw[u]
            lat, lon, alt = geo[u]
            cores[u].on_own(OwnSample(t, lat, lon, alt, tuple(v), q, w, va, True, 15))
            origins.setdefault(u, GeoOrigin(lat, lon, 0.0))
            for peer in (1, 2, 3, 4, 5):
                if peer != u:
                    _, pv, pq, pw, pva = raw[peer]
                    plat, plon, palt = geo[peer]
                    s = VehicleState(peer, i, t, plat, plon, palt, tuple(pv), pq, pw, pva, True, 15)
                    cores[u].on_peer_state(s, t)
        # each follower's rows in its own core's frame (NED at its first fix, as the core's)
        rows = {}
        for u in followers:
            o = origins[u]
            rows[u] = {k: (np.array(o.point_to_ned(*geo[k])), raw[k]) for k in (1, 2, 3, 4, 5)}

        def arrays(pick: list[int], rows: dict = rows) -> PeerArrays:
            ps = [rows[u][k] for u, k in zip(followers, pick, strict=True)]
            qs = np.array([r[1][2] for r in ps])
            return PeerArrays(
                pos=np.array([r[0] for r in ps]),
                vel=np.array([r[1][1] for r in ps]),
                q=qs,
                omega=np.array([r[1][3] for r in ps]),
                airspeed=np.array([r[1][4] for r in ps]),
                euler=np.array(
                    [
                        scalar_kinematics((0, 0, 0), (0, 0, 0), tuple(q), 1.0, None).euler_rad
                        for q in qs
                    ]
                ),
            )

        out = batch.step(arrays(list(followers)), arrays(frontal), arrays([1] * 4), offsets, 0.02)
        for j, u in enumerate(followers):
            d = cores[u].step(t)
            assert d.setpoint is not None and d.slot_error_m is not None, (u, d.reason)
            sp = out.setpoint
            assert sp.thrust is not None and d.setpoint.thrust is not None
            worst["roll"] = max(worst["roll"], abs(sp.roll_rad[j] - d.setpoint.roll_rad))
            worst["pitch"] = max(worst["pitch"], abs(sp.pitch_rad[j] - d.setpoint.pitch_rad))
            worst["thrust"] = max(worst["thrust"], abs(sp.thrust[j] - d.setpoint.thrust))
            worst["slot"] = max(worst["slot"], abs(out.slot_error_m[j] - d.slot_error_m))
        widened += out.slot_error_m[2] > 10.0
        layered += out.slot_error_m[3] > 300.0
        own3 = arrays(list(followers))
        gamma3 = math.atan2(-own3.vel[1, 2], math.hypot(own3.vel[1, 0], own3.vel[1, 1]))
        nose_down += -20.0 < math.degrees(own3.euler[1, 1] - gamma3) < -5.0
    assert worst["roll"] < 1e-6 and worst["pitch"] < 1e-6, worst
    assert worst["thrust"] < 1e-6 and worst["slot"] < 1e-6, worst
    assert widened > 100 and layered > 100  # the join rules were at work throughout
    assert nose_down > 250  # and UAV 3's measured angle below the old floor of -5 degrees
