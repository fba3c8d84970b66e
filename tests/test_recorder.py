"""The SITL harness's telemetry recorder takes its own vehicle's frames only, and puts the
vehicles' stamps on one time base as they flew.

An autopilot keeps streaming to every peer it heard in the last 10 s, so after a ground
station's connection closes (the harness's mission upload), its local port may be handed by the
OS to another vehicle's recorder, which then receives that autopilot's stream too.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pymap3d
import pytest
from mavlink_helpers import encode

from sim_autopilot.mav import mavlink
from sim_autopilot.swarm.recorder import BootClock, Recorder, _Sample, align_tracks


def _position(ms: int, lat_e7: int) -> object:
    return mavlink.MAVLink_global_position_int_message(
        ms, lat_e7, 1491652370, 1000000, 1000000, 2000, 0, 0, 9000
    )


def test_frames_of_another_system_are_dropped_and_counted(tmp_path: Path) -> None:
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        ap.bind(("127.0.0.1", 0))
        ap.settimeout(10.0)
        rec = Recorder(4, ap.getsockname()[1], tmp_path / "uav4.tlog")
        rec.start()
        try:
            _, addr = ap.recvfrom(4096)  # its first heartbeat: where it listens
            for i in range(3):  # interleaved: UAV 1's stream on this port, and UAV 4's
                ap.sendto(encode(_position(1000 + i, -353600000), src=(1, 1)), addr)
                ap.sendto(encode(_position(1000 + i, -353632620), src=(4, 1)), addr)
            deadline = time.monotonic() + 10.0
            while (len(rec.data.lat) < 3 or rec.foreign_frames < 3) and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            rec.stop()
            rec.join(timeout=5.0)
    finally:
        ap.close()
    assert rec.foreign_frames == 3
    assert rec.data.lat == [-35.363262] * 3
    assert rec.data.boot == pytest.approx([1.0, 1.001, 1.002])


def _stamps(
    wall0: float, n: int, lag_s: Callable[[float], float], speedup: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """A simulator at ``speedup`` stepping 20 ms of its time each, from 0 s at wall ``wall0``:
    its stamps and their arrivals, ``lag_s(stamp)`` wall s after their schedule."""
    boot = np.arange(n) * 0.02
    return boot, wall0 + boot / speedup + np.array([lag_s(b) for b in boot])


def test_the_clock_follows_a_resynchronised_simulator_and_ignores_the_recorders_delays() -> None:
    """At speed-up 2, 20 s of stamps (1000). Every 10th arrives 20 ms late (the recorder's
    delay): it is left out, each stamp happened on its schedule, to the µs. Another simulator
    falls 0.6 s behind at its 10 s and goes on from there (a resynchronisation): its stamps
    from then on happened 0.6 s of wall time later than the schedule (1.2 s of common time),
    those before on it; 2 s of wall time after START (wall 105 s) is common time 4 s."""
    boot, arrival = _stamps(100.0, 1000, lambda b: 0.0)
    arrival[::10] += 0.020
    clock = BootClock.fit(boot, arrival, 101.0, 2.0)
    assert clock.wall_of(boot) == pytest.approx(100.0 + boot / 2.0, abs=1e-6)
    assert clock.common_s(np.array([2.0, 10.0])) == pytest.approx([0.0, 8.0], abs=1e-6)
    # past its last stamp (19.98 s) and before its first: carried on at the speed-up
    assert clock.common_s(np.array([-2.0, 21.98])) == pytest.approx([-4.0, 19.98], abs=1e-6)
    boot, arrival = _stamps(100.0, 1000, lambda b: 0.6 if b >= 10.0 else 0.0)
    clock = BootClock.fit(boot, arrival, 101.0, 2.0)
    assert clock.common_s(np.array([9.98, 10.0, 19.98])) == pytest.approx(
        [7.98, 9.2, 19.18], abs=1e-6
    )
    # a single line cannot: least squares puts the first stamp 0.16 s of wall time early
    k, c = np.polyfit(arrival, boot, 1)
    assert abs((boot[0] - c) / k - 100.0) > 0.1


def test_tracks_put_each_vehicle_where_it_was_when_the_others_flew_beside_it() -> None:
    """Two vehicles flying north at 20 m/s of their own time, at speed-up 2, START at wall
    101 s. UAV 1 keeps its schedule; UAV 2 keeps it for its first 4 s, then runs 25 ms of wall
    time behind it (a simulator starved from then on), so when UAV 1 has flown t s of common
    time UAV 2 has flown t − 0.05 s: 1 m less. On the tracks the two fly side by side until
    common time 2 s and UAV 2 is 1 m behind after it. (A line through UAV 2's arrivals, fitted
    by least squares or as their upper envelope, would give it one lag for the whole flight.)"""
    home = (-35.36, 149.16, 600.0)
    recorders = {}
    for uid, lag in ((1, 0.0), (2, 0.025)):
        boot, arrival = _stamps(100.0, 1500, lambda b, lag=lag: lag if b >= 4.0 else 0.0)
        data = _Sample()
        for b, w in zip(boot, arrival, strict=True):
            lat, lon, alt = pymap3d.ned2geodetic(20.0 * b, 10.0 * uid, 0.0, *home)
            data.wall.append(float(w))
            data.boot.append(float(b))
            data.lat.append(float(lat))
            data.lon.append(float(lon))
            data.alt.append(float(alt) - home[2])
            data.vel.append((20.0, 0.0, 0.0))
            for angle in (data.roll, data.pitch, data.yaw, data.airspeed):
                angle.append(0.0)
            data.mode.append(0)
            data.surfaces.append((1500.0, 1500.0, 1500.0, 1000.0))
        recorders[uid] = SimpleNamespace(data=data, lock=threading.Lock())
    sc = SimpleNamespace(ids=(1, 2), home=home)
    tracks, _ = align_tracks(cast(Any, recorders), cast(Any, sc), 101.0, 2.0, 20.0)
    assert tracks.t_s[0] == pytest.approx(-2.0) and tracks.t_s[-1] == pytest.approx(19.98)
    north, t = tracks.pos_ned_m[:, :, 0], tracks.t_s
    inside = t < 19.9  # UAV 2's last stamp is at common time 19.93 s
    assert north[0, inside] == pytest.approx(20.0 * (t[inside] + 2.0), abs=1e-3)
    gap = north[0] - north[1]
    assert gap[t < 2.0] == pytest.approx(0.0, abs=1e-3)
    assert gap[(t >= 2.06) & inside] == pytest.approx(1.0, abs=1e-3)
