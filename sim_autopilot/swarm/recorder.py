"""Telemetry of a SITL flight: one recorder per autopilot, tlogs, and tracks on one time base.

A `Recorder` is a MAVLink client of one `sim-autopilot` (the autopilots serve several clients on
one port): it asks for the streams the tracks need, keeps every position report with the
attitude, air data, mode and servo outputs last seen, and writes a tlog that pymavlink's tools
read. `align_tracks` puts the recordings of the separate simulators on one grid of common
simulated time (`Tracks`, the input of `sim_autopilot.swarm.metrics`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pymap3d
from scipy.ndimage import median_filter

from swarm_companion import signing
from swarm_companion.frames import euler_from_unit_quat, unit_quat

from ..mav import mavlink, mavutil
from .metrics import Tracks
from .scenario import Scenario

log = logging.getLogger(__name__)

RESAMPLE_HZ = 50.0
"""Rate of the common time grid, Hz: the rate of the position stream, so nothing is lost."""
RECORDED_STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
}


@dataclass
class _Sample:
    wall: list[float] = field(default_factory=list)
    boot: list[float] = field(default_factory=list)
    lat: list[float] = field(default_factory=list)
    lon: list[float] = field(default_factory=list)
    alt: list[float] = field(default_factory=list)
    vel: list[tuple[float, float, float]] = field(default_factory=list)
    roll: list[float] = field(default_factory=list)
    pitch: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    airspeed: list[float] = field(default_factory=list)
    mode: list[int] = field(default_factory=list)
    surfaces: list[tuple[float, float, float, float]] = field(default_factory=list)


class Recorder(threading.Thread):
    """Reads one autopilot's telemetry: positions for the tracks, everything into the tlog."""

    def __init__(
        self, uav_id: int, port: int, tlog: Path | None, signing_key: bytes | None = None
    ) -> None:
        super().__init__(name=f"rec-{uav_id}", daemon=True)
        self.uav_id = uav_id
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=254, source_component=mavlink.MAV_COMP_ID_LOG
        )
        # with the vehicle's key its stream requests are signed and only its signed frames read
        self.signing = (
            None
            if signing_key is None
            else signing.install(self.conn.mav, signing_key, accept_unsigned=lambda _msg_id: False)
        )
        # tlog: each message as pymavlink's tools read it (8-byte big-endian Unix µs + frame);
        # written here since pymavlink's UDP reader does not feed its own logfile. Unbuffered,
        # one write per record: whatever happens to this process, the file holds every record
        # it received. A failed write (a full disk) ends the tlog, named in `tlog_error`, and
        # not the recording of the tracks.
        self._tlog: BinaryIO | None = None
        self.tlog_path = tlog
        self.tlog_error: str | None = None
        self.tlog_error_wall_s = math.nan  # time.monotonic() of the failed write
        if tlog is not None:
            tlog.parent.mkdir(parents=True, exist_ok=True)
            self._tlog = tlog.open("wb", buffering=0)
        self.data = _Sample()
        self._halt = threading.Event()
        self._euler = (0.0, 0.0, 0.0)  # roll, pitch, yaw of the last ATTITUDE_QUATERNION, rad
        self._airspeed = 0.0
        self._mode = 0
        self._surfaces = (0.0, 0.0, 0.0, 0.0)
        self.lock = threading.Lock()
        self.last_boot_s = -math.inf
        self.statustexts: list[tuple[float, str]] = []
        self.foreign_frames = 0  # frames from other systems, dropped

    def stop(self) -> None:
        self._halt.set()

    def request_streams(self) -> None:
        """The streams the tracks need (rates are per vehicle: the companion asks the same)."""
        for msg_id, hz in RECORDED_STREAMS_HZ.items():
            self.conn.mav.command_long_send(
                self.uav_id,
                1,
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                0,
                msg_id,
                1e6 / hz,
                0,
                0,
                0,
                0,
                0,
            )

    def run(self) -> None:
        next_hb = 0.0
        try:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
            self.request_streams()
            while not self._halt.is_set():
                now = time.monotonic()
                if now >= next_hb:  # a ground station heartbeats, so the autopilot keeps us
                    self.conn.mav.heartbeat_send(
                        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                    )
                    next_hb = now + 1.0
                m = self.conn.recv_match(blocking=True, timeout=0.2)
                if m is None or m.get_type() == "BAD_DATA":
                    continue
                if m.get_srcSystem() != self.uav_id:
                    # another vehicle's stream, on a local port it still remembers as a peer's
                    # (a closed connection's, handed to this socket again by the OS): not ours
                    self.foreign_frames += 1
                    continue
                if self._tlog is not None:
                    usec = int(time.time() * 1e6)
                    try:
                        self._tlog.write(struct.pack(">Q", usec) + m.get_msgbuf())
                    except OSError as e:
                        self.tlog_error = f"{self.tlog_path}: {e.strerror or e}"
                        self.tlog_error_wall_s = time.monotonic()
                        log.error("UAV %d: tlog stopped: %s", self.uav_id, self.tlog_error)
                        with contextlib.suppress(OSError):
                            self._tlog.close()
                        self._tlog = None
                self._on(m, time.monotonic())
        finally:
            self.conn.close()
            if self._tlog is not None:
                with contextlib.suppress(OSError):
                    self._tlog.close()

    def _on(self, m: Any, wall: float) -> None:
        t = m.get_type()
        if t == "ATTITUDE_QUATERNION":
            self._euler = euler_from_unit_quat(*unit_quat(m.q1, m.q2, m.q3, m.q4))
        elif t == "VFR_HUD":
            self._airspeed = m.airspeed
        elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
            self._mode = int(m.custom_mode)
        elif t == "SERVO_OUTPUT_RAW":
            # ArduPlane outputs: 1 aileron, 2 elevator, 3 throttle, 4 rudder
            self._surfaces = (m.servo1_raw, m.servo2_raw, m.servo4_raw, m.servo3_raw)
        elif t == "STATUSTEXT":
            self.statustexts.append((self.last_boot_s, m.text))
        elif t == "GLOBAL_POSITION_INT":
            boot = m.time_boot_ms * 1e-3
            d = self.data
            with self.lock:
                d.wall.append(wall)
                d.boot.append(boot)
                d.lat.append(m.lat * 1e-7)
                d.lon.append(m.lon * 1e-7)
                d.alt.append(m.relative_alt * 1e-3)
                d.vel.append((m.vx * 0.01, m.vy * 0.01, m.vz * 0.01))
                roll, pitch, yaw = self._euler
                d.roll.append(roll)
                d.pitch.append(pitch)
                d.yaw.append(yaw)
                d.airspeed.append(self._airspeed)
                d.mode.append(self._mode)
                d.surfaces.append(self._surfaces)
                self.last_boot_s = boot


CLOCK_WINDOW_WALL_S = 2.0
"""Span of the running median that follows an autopilot's lag behind its own schedule, wall s:
long against the recorder's delays (a few ms, tens now and then), short against a change of
the simulator's pace (a resynchronisation after it fell behind is a step)."""


@dataclass(frozen=True, eq=False)
class BootClock:
    """One autopilot's clock on the common time base: its stamps and the wall times at which
    they happened, ``wall = boot / speedup + lag`` with the lag the running median
    (`CLOCK_WINDOW_WALL_S`) of the stamps' arrival after their own schedule.

    A simulator paces its steps on the wall clock at the run's speed-up, so between
    resynchronisations its stamps advance exactly as fast as its arrivals; what varies is its lag
    (behind its schedule on a loaded machine, a step when it gives up and resynchronises) and the
    recorder's own delay. A single line through all the stamps (least squares, or its upper
    envelope) puts a vehicle whose lag changed during the flight, or differs from the others',
    where it was not when the others flew beside it; the running median follows the lag and
    leaves out the recorder's short delays. Stamps outside the recorded ones are carried on at
    the speed-up.
    """

    boot_s: np.ndarray  # the recorded stamps, s since the autopilot's boot (increasing)
    wall_s: np.ndarray  # when each happened, time.monotonic() (non-decreasing)
    t_start_wall_s: float  # wall time of START: common time 0
    speedup: float  # common (simulated) seconds per wall second

    @classmethod
    def fit(
        cls, boot_s: np.ndarray, arrival_wall_s: np.ndarray, t_start_wall_s: float, speedup: float
    ) -> BootClock:
        """The clock of stamps ``boot_s`` received at ``arrival_wall_s`` (one per stamp)."""
        boot = np.asarray(boot_s, dtype=float)
        arrival = np.asarray(arrival_wall_s, dtype=float)
        if boot.shape != arrival.shape or boot.ndim != 1 or len(boot) < 2:
            raise ValueError("a clock needs two or more stamps, each with its arrival")
        lag = arrival - boot / speedup
        span = float(arrival[-1] - arrival[0])
        per_s = (len(boot) - 1) / span if span > 0.0 else 1.0
        size = min(max(1, round(CLOCK_WINDOW_WALL_S * per_s)), len(lag))
        size -= 1 - size % 2  # odd: centred on each stamp
        smooth = median_filter(lag, size=size, mode="mirror")
        wall = np.maximum.accumulate(boot / speedup + smooth)
        return cls(boot, wall, t_start_wall_s, speedup)

    def wall_of(self, boot_s: np.ndarray) -> np.ndarray:
        """When stamps ``boot_s`` happened, wall s (time.monotonic())."""
        b = np.asarray(boot_s, dtype=float)
        wall = np.interp(b, self.boot_s, self.wall_s)
        before, after = b < self.boot_s[0], b > self.boot_s[-1]
        wall[before] = self.wall_s[0] + (b[before] - self.boot_s[0]) / self.speedup
        wall[after] = self.wall_s[-1] + (b[after] - self.boot_s[-1]) / self.speedup
        return np.asarray(wall, dtype=float)

    def common_s(self, boot_s: np.ndarray) -> np.ndarray:
        """Autopilot times (s since its boot) as common simulated time since START, s."""
        wall = self.wall_of(np.atleast_1d(boot_s))
        return np.asarray(self.speedup * (wall - self.t_start_wall_s), dtype=float)


def align_tracks(
    recorders: dict[int, Recorder],
    sc: Scenario,
    t_start_wall: float,
    speedup: float,
    duration_s: float,
    lost: Iterable[int] = (),
) -> tuple[Tracks, dict[int, BootClock]]:
    """Put every vehicle's samples on one grid of common simulated time since START.

    Each autopilot's clock started when its process did; its `BootClock` (returned too, for
    anything else it stamped) maps its stamps onto the wall clock, and so onto the common time
    `speedup · (wall − t_start_wall)`. Samples are then interpolated on the grid by their own
    stamps (not by the jittery receive times). A vehicle in ``lost`` (its processes killed) is
    alive (`Tracks.alive`) up to its last report and not after.
    """
    # the grid starts with the recording (before START, while the V had not begun to gather)
    first = []
    for uid in sc.ids:
        d = recorders[uid].data
        with recorders[uid].lock:
            if d.wall:
                first.append(speedup * (d.wall[0] - t_start_wall))
    t0 = min(0.0, max(first)) if first else 0.0
    # whole multiples of the period (no float drift: START is exactly t = 0)
    k0, k1 = math.ceil(t0 * RESAMPLE_HZ), math.ceil(duration_s * RESAMPLE_HZ - 1e-9)
    grid = np.arange(k0, k1) / RESAMPLE_HZ
    ids = sc.ids
    n, tn = len(ids), len(grid)
    pos = np.zeros((n, tn, 3))
    vel = np.zeros((n, tn, 3))
    euler = np.zeros((3, n, tn))
    va = np.zeros((n, tn))
    mode = np.zeros((n, tn), dtype=int)
    surf = np.zeros((n, tn, 4))
    alive = np.ones((n, tn), dtype=bool)
    lost_set = set(lost)
    clocks: dict[int, BootClock] = {}
    h = sc.home
    for i, uid in enumerate(ids):
        d = recorders[uid].data
        with recorders[uid].lock:
            wall = np.array(d.wall)
            boot = np.array(d.boot)
            lat, lon, alt = np.array(d.lat), np.array(d.lon), np.array(d.alt)
            v = np.array(d.vel)
            angles = [np.unwrap(np.array(a)) for a in (d.roll, d.pitch, d.yaw)]
            a = np.array(d.airspeed)
            md = np.array(d.mode)
            sf = np.array(d.surfaces, dtype=float)
        if len(boot) < 10:
            raise RuntimeError(f"autopilot {uid}: only {len(boot)} position reports recorded")
        clocks[uid] = BootClock.fit(boot, wall, t_start_wall, speedup)
        common = clocks[uid].common_s(boot)
        n_, e_, d_ = pymap3d.geodetic2ned(lat, lon, alt + h[2], h[0], h[1], h[2])
        pos[i] = np.stack([np.interp(grid, common, c) for c in (n_, e_, d_)], axis=-1)
        vel[i] = np.stack([np.interp(grid, common, v[:, j]) for j in range(3)], axis=-1)
        for j in range(3):
            euler[j, i] = np.interp(grid, common, angles[j])
        va[i] = np.interp(grid, common, a)
        if uid in lost_set:
            alive[i] = grid <= common[-1] + 1e-9
        idx = np.clip(np.searchsorted(common, grid), 0, len(md) - 1)
        mode[i] = md[idx]
        surf[i] = sf[idx]
    tracks = Tracks(
        ids=ids,
        t_s=grid,
        pos_ned_m=pos,
        vel_ned_mps=vel,
        yaw_rad=euler[2],
        airspeed_mps=va,
        mode=mode,
        roll_rad=euler[0],
        pitch_rad=euler[1],
        extra={"servo_pwm": surf},
        alive=alive if lost_set else None,
    )
    return tracks, clocks
