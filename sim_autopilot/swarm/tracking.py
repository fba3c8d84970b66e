"""`swarm-sim tracking line|circle`: the paper's Figs. 7-8, each law's answer to a cross-track step.

Haghighi et al. (JATM 2019, Figs. 7-8) show PID, NGL, PN and PP tracking a straight line and a
circle after a 10 m cross-track step and say PN converges first, PP about 5 s later. The paper
gives neither speed, radius nor settling band; this project's choices (the README, "swarm-sim
tracking") are options.

The track is flown by a *virtual target*: a point moving along the line (east) or the circle
(clockwise seen from above) at ``speed_mps``, published to one follower's companion as a
leader's state would be (position, velocity, the attitude and body rates of a coordinated turn
on the circle). The follower is one simulated Aerosonde (`SimVehicle`) and its companion
(`CompanionCore`) with the law under test, in a two-UAV formation whose slot is ``trail_m``
straight behind the target. It starts at its slot's along-track position with the target's
heading and speed, ``step_m`` to the right of its slot (inside the circle, whose centre is on
the right). Its cross-track error is its signed distance from the path its slot traces, + to
the right: the line itself, or the circle of radius
√(R² + trail²) (the slot, a chord ``trail_m`` behind the target, runs inside the target's
circle by that much). It has settled at the first sample from which the error stays within
``band_m`` to the end of the run (`settling_time_s`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

SHAPES = ("line", "circle")
LAWS = ("pid", "ngl", "pn", "pp")
RATE_HZ = 50.0


@dataclass(frozen=True)
class TrackSettings:
    shape: str = "line"
    laws: tuple[str, ...] = LAWS
    speed_mps: float = 20.0
    radius_m: float = 500.0
    step_m: float = 10.0
    trail_m: float = 30.0
    band_m: float = 1.0
    duration_s: float = 60.0
    altitude_m: float = 1000.0

    def check(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"shape must be line or circle, got {self.shape!r}")
        bad = [x for x in self.laws if x not in LAWS]
        if bad or not self.laws or len(set(self.laws)) != len(self.laws):
            raise ValueError(f"laws must be distinct names among {', '.join(LAWS)}")
        for name, lo, hi in (
            ("speed_mps", 15.0, 36.0),
            ("radius_m", 100.0, 20000.0),
            ("step_m", -200.0, 200.0),
            ("trail_m", 10.0, 200.0),
            ("band_m", 0.05, 50.0),
            ("duration_s", 5.0, 3600.0),
            ("altitude_m", 100.0, 5000.0),
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be within {lo:g}..{hi:g}, got {v}")


def settling_time_s(t_s: np.ndarray, error_m: np.ndarray, band_m: float) -> float | None:
    """The first time from which |error| stays within ``band_m`` to the last sample; None when
    the last sample is outside."""
    outside = np.flatnonzero(np.abs(error_m) > band_m)
    if len(outside) == 0:
        return float(t_s[0])
    last = int(outside[-1])
    if last == len(t_s) - 1:
        return None
    return float(t_s[last + 1])


class TargetState(NamedTuple):
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    roll_rad: float  # of a coordinated turn
    yaw_rad: float
    yaw_rate_radps: float


@dataclass(frozen=True)
class Target:
    """The virtual target's motion along the line or the circle of settings ``s``."""

    s: TrackSettings

    def at(self, t: float) -> TargetState:
        """The target at ``t`` s after the start."""
        v, h = self.s.speed_mps, -self.s.altitude_m
        if self.s.shape == "line":  # east along north = 0
            return TargetState(
                np.array([0.0, v * t, h]), np.array([0.0, v, 0.0]), 0.0, math.pi / 2, 0.0
            )
        r = self.s.radius_m
        w = v / r  # clockwise from above: heading increases
        # centre south of the start point, so the target starts at (0, 0) heading east
        th = w * t
        pos = np.array([-r + r * math.cos(th), r * math.sin(th), h])
        vel = np.array([-v * math.sin(th), v * math.cos(th), 0.0])
        bank = math.atan2(v * v, 9.80665 * r)
        return TargetState(pos, vel, bank, math.pi / 2 + th, w)

    def slot_path_error_m(self, pos_ned: np.ndarray) -> np.ndarray:
        """Signed distance (m) from the slot's path, + to the right (inside the circle)."""
        if self.s.shape == "line":
            return -pos_ned[..., 0]  # the line is north = 0, flown east: right is south
        r_slot = math.hypot(self.s.radius_m, self.s.trail_m)
        d = np.hypot(pos_ned[..., 0] + self.s.radius_m, pos_ned[..., 1])
        return np.asarray(r_slot - d)  # the centre is on the right


def start_ned(s: TrackSettings) -> tuple[np.ndarray, float]:
    """The follower's start: its slot at t = 0 moved ``step_m`` to the right (toward the
    circle's centre), and its heading (rad)."""
    if s.shape == "line":
        return np.array([-s.step_m, -s.trail_m, -s.altitude_m]), math.pi / 2
    # the slot at t = 0: trail_m straight behind (west of) the target's start point
    slot = np.array([0.0, -s.trail_m, -s.altitude_m])
    centre = np.array([-s.radius_m, 0.0])
    out = slot[:2] - centre
    out /= np.linalg.norm(out)
    p = slot.copy()
    p[:2] -= out * s.step_m  # right of the direction of travel is toward the centre
    return p, math.pi / 2


def fly_law(s: TrackSettings, law: str) -> dict[str, Any]:
    """One law's step response: the time series and its figures."""
    from swarm_companion.companion import CompanionCore
    from swarm_companion.formation import loads
    from swarm_companion.frames import GeoOrigin, euler_to_unit_quat
    from swarm_companion.modes import ArduPlaneMode
    from swarm_companion.state import Role, VehicleState

    from ..vehicle import SimVehicle, VehicleConfig
    from .engine import apply_wish, own_sample

    formation = loads(
        f"""swarm = "track"
priority = [1, 2]
[[slot]]
uav = 2
frontal = 1
offset_frd_m = [{-s.trail_m}, 0.0, 0.0]
[guidance]
law = "{law}"
""",
        "<tracking>",
    )
    target = Target(s)
    p0, hdg = start_ned(s)
    cfg = VehicleConfig(
        start_ned_m=(float(p0[0]), float(p0[1]), float(p0[2])),
        heading_deg=math.degrees(hdg),
        airspeed_mps=s.speed_mps,
    )
    v = SimVehicle(cfg)
    origin = GeoOrigin(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)
    core = CompanionCore(2, formation, autostart=True)
    steps = round((1.0 / RATE_HZ) / v.dt_s)
    n = math.floor(s.duration_s * RATE_HZ + 1e-9) + 1
    t_log, pos_log = np.empty(n), np.empty((n, 3))
    for k in range(n):
        if k:
            v.step(steps)
        t = k / RATE_HZ
        snap = v.snapshot()
        core.on_own(own_sample(snap, v.armed, int(v.mode)))
        tp, tv, bank, yaw, yaw_rate = target.at(t)  # NED m, m/s; rad, rad, rad/s
        lat, lon, alt = origin.point_to_geodetic(float(tp[0]), float(tp[1]), float(tp[2]))
        # a level coordinated turn: body rates (0, psi' sin(roll), psi' cos(roll))
        rates = (0.0, yaw_rate * math.sin(bank), yaw_rate * math.cos(bank))
        core.on_peer_state(
            VehicleState(
                uav_id=1,
                seq=k + 1,
                time_s=t,
                lat_deg=lat,
                lon_deg=lon,
                alt_m=alt,
                vel_ned_mps=(float(tv[0]), float(tv[1]), float(tv[2])),
                q_body_to_ned=euler_to_unit_quat(bank, 0.0, yaw),
                omega_body_radps=rates,
                airspeed_mps=s.speed_mps,
                armed=True,
                mode=int(ArduPlaneMode.AUTO),  # the target flies "its mission"
                role=Role.LEADER,
            ),
            t,
        )
        d = core.step(t)
        apply_wish(v, d)
        if d.setpoint is not None:
            sp = d.setpoint
            v.set_attitude_target(sp.q_body_to_ned, sp.body_rates_radps, sp.thrust)
        t_log[k] = t
        pos_log[k] = snap.pos_ned_m
    err = target.slot_path_error_m(pos_log)
    settle = settling_time_s(t_log, err, s.band_m)
    opposite = -np.sign(s.step_m) * err
    return {
        "law": law,
        "settling_time_s": settle,
        "overshoot_m": float(max(0.0, float(np.max(opposite)))),
        "error_rms_after_settling_m": None
        if settle is None
        else float(np.sqrt(np.mean(err[t_log >= settle] ** 2))),
        "t_s": t_log,
        "error_m": err,
        "pos_ned_m": pos_log,
    }


def run(s: TrackSettings) -> list[dict[str, Any]]:
    s.check()
    return [fly_law(s, law) for law in s.laws]


def summary(results: Sequence[dict[str, Any]], s: TrackSettings) -> str:
    where = "a straight line" if s.shape == "line" else f"a circle of radius {s.radius_m:g} m"
    lines = [
        f"{s.step_m:g} m cross-track step on {where} at {s.speed_mps:g} m/s "
        f"(settled within {s.band_m:g} m)",
        f"{'law':<6}{'settling s':>12}{'overshoot m':>13}{'rms after m':>13}",
    ]
    for r in results:
        st = "-" if r["settling_time_s"] is None else f"{r['settling_time_s']:.1f}"
        rms = r["error_rms_after_settling_m"]
        lines.append(
            f"{r['law'].upper():<6}{st:>12}{r['overshoot_m']:>13.2f}"
            f"{'-' if rms is None else f'{rms:.2f}':>13}"
        )
    return "\n".join(lines)


def to_json(results: Sequence[dict[str, Any]], s: TrackSettings) -> dict[str, Any]:
    import dataclasses

    return {
        "settings": {**dataclasses.asdict(s), "laws": list(s.laws)},
        "laws": [
            {k: v for k, v in r.items() if k not in ("t_s", "error_m", "pos_ned_m")}
            for r in results
        ],
    }


def plot(results: Sequence[dict[str, Any]], s: TrackSettings, path: Path) -> None:
    """The cross-track error against time per law, the band marked, and the tracks flown."""
    from .plots import pyplot, save_png

    plt = pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11.0, 4.0))
    for r in results:
        ax.plot(r["t_s"], r["error_m"], lw=1.0, label=r["law"].upper())
        p = r["pos_ned_m"]
        ax2.plot(p[:, 1], p[:, 0], lw=0.8, label=r["law"].upper())
    for y in (s.band_m, -s.band_m):
        ax.axhline(y, color="0.5", lw=0.7, ls="--")
    ax.set_xlabel("time, s")
    ax.set_ylabel("cross-track error, m")
    ax.set_title(f"{s.step_m:g} m step, {s.shape}")
    ax.legend(fontsize=8)
    t = np.linspace(0.0, s.duration_s, 400)
    ref = np.array([Target(s).at(float(x)).pos_ned_m for x in t])
    ax2.plot(ref[:, 1], ref[:, 0], color="k", lw=0.6, ls=":", label="target")
    ax2.set_xlabel("east, m")
    ax2.set_ylabel("north, m")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)
