"""`make demo` (until the swarm demo lands): one simulated Aerosonde flies a 4-waypoint AUTO mission.

A real `sim-autopilot` process is started on a free UDP port at a speed-up; a plain pymavlink
ground station uploads the mission, arms, switches to AUTO and records the track until every
waypoint has been reported reached. Prints a summary and writes out/demo_track.png.
"""

from __future__ import annotations

import argparse
import itertools
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import pymap3d

from .mav import mavlink, mavutil
from .modes import FlightMode

HOME = (-35.363262, 149.165237, 0.0)
ROUTE_NED = [
    (0.0, 1500.0, 1000.0),
    (1200.0, 2500.0, 1040.0),
    (1200.0, 4500.0, 1040.0),
    (0.0, 5500.0, 1000.0),
]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(conn: mavutil.mavfile, types: list[str], timeout_s: float, cond=lambda m: True):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(type=types, blocking=True, timeout=min(0.5, end - time.monotonic()))
        if m is not None and cond(m):
            return m
    raise TimeoutError(f"no {types} within {timeout_s} s")


def _upload(conn: mavutil.mavfile, sysid: int) -> None:
    items = [(HOME[0], HOME[1], 0.0)]
    for n, e, alt in ROUTE_NED:
        lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *HOME)
        items.append((float(lat), float(lon), alt))
    conn.mav.mission_count_send(sysid, 1, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
    while True:
        m = _wait(conn, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 10.0)
        if m.get_type() == "MISSION_ACK":
            if m.type != mavlink.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"mission rejected: MISSION_ACK type {m.type}")
            return
        lat, lon, alt = items[m.seq]
        conn.mav.mission_item_int_send(
            sysid,
            1,
            m.seq,
            mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mavlink.MAV_CMD_NAV_WAYPOINT,
            0,
            1,
            0,
            0,
            0,
            0,
            round(lat * 1e7),
            round(lon * 1e7),
            alt,
            mavlink.MAV_MISSION_TYPE_MISSION,
        )


def run(speedup: float, out_dir: Path) -> int:
    port = _free_udp_port()
    cmd = [
        sys.executable,
        "-m",
        "sim_autopilot.cli",
        "--sysid",
        "1",
        "--mavlink",
        f"udpin:127.0.0.1:{port}",
        "--home=" + ",".join(str(v) for v in HOME),
        "--start",
        "0,-300,1000",
        "--heading-deg",
        "90",
        "--airspeed-mps",
        "20",
        "--speedup",
        str(speedup),
    ]
    proc = subprocess.Popen(cmd)
    conn = None
    try:
        conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=255, source_component=190
        )
        end = time.monotonic() + 30.0
        hb = None
        while hb is None and time.monotonic() < end:
            if proc.poll() is not None:
                raise RuntimeError(f"sim-autopilot exited with code {proc.returncode}")
            conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if hb is None:
            raise TimeoutError("sim-autopilot sent no HEARTBEAT within 30 s")
        print(
            f"connected: system {hb.get_srcSystem()}, type {hb.type} (fixed wing = 1), mode {conn.flightmode}"
        )
        _upload(conn, 1)
        print(f"uploaded {len(ROUTE_NED)} waypoints")
        conn.mav.command_long_send(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
        _wait(
            conn, ["COMMAND_ACK"], 10.0, lambda m: m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        )
        conn.set_mode("AUTO")
        _wait(conn, ["HEARTBEAT"], 10.0, lambda m: m.custom_mode == FlightMode.AUTO)
        print("armed, AUTO")
        track: list[tuple[float, float, float, float]] = []
        reached: dict[int, float] = {}
        t_end = time.monotonic() + 900.0 / speedup + 30.0
        last_hb = 0.0
        while len(reached) < len(ROUTE_NED) and time.monotonic() < t_end:
            if time.monotonic() - last_hb > 1.0:  # a ground station heartbeats at 1 Hz
                conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
                last_hb = time.monotonic()
            m = conn.recv_match(
                type=["GLOBAL_POSITION_INT", "MISSION_ITEM_REACHED"], blocking=True, timeout=1.0
            )
            if m is None:
                continue
            if m.get_type() == "GLOBAL_POSITION_INT":
                n, e, _ = pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, 0.0, *HOME)
                track.append((m.time_boot_ms * 1e-3, float(n), float(e), m.relative_alt * 1e-3))
            elif m.seq not in reached:
                reached[m.seq] = track[-1][0] if track else 0.0
                print(f"  waypoint {m.seq} reached at t = {reached[m.seq]:.1f} s")
        ok = sorted(reached) == list(range(1, len(ROUTE_NED) + 1))
        _summary(track, reached)
        _plot(track, out_dir / "demo_track.png")
        return 0 if ok else 1
    finally:
        if conn is not None:
            conn.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _summary(track: list[tuple[float, float, float, float]], reached: dict[int, float]) -> None:
    if len(track) < 2:
        print("no track recorded")
        return
    dist = sum(math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in itertools.pairwise(track))
    alts = [p[3] for p in track]
    print()
    print(f"{'simulated time':<22}{track[-1][0] - track[0][0]:>10.1f} s")
    print(f"{'distance flown':<22}{dist / 1000:>10.2f} km")
    print(f"{'altitude min/max':<22}{min(alts):>6.1f} / {max(alts):.1f} m")
    print(f"{'waypoints reached':<22}{len(reached):>10d} of {len(ROUTE_NED)}")
    for seq, (n, e, alt) in enumerate(ROUTE_NED, start=1):
        if seq in reached:
            i = min(range(len(track)), key=lambda k: abs(track[k][0] - reached[seq]))
            miss = math.hypot(track[i][1] - n, track[i][2] - e)
            print(
                f"  wp {seq}: N {n:7.0f} E {e:7.0f} alt {alt:5.0f}  at {reached[seq]:6.1f} s, {miss:5.1f} m from it"
            )


def _plot(track: list[tuple[float, float, float, float]], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot (pip install '.[plot]')")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax1.plot([p[2] for p in track], [p[1] for p in track], label="track")
    ax1.plot([e for _, e, _ in ROUTE_NED], [n for n, _, _ in ROUTE_NED], "o--", label="waypoints")
    ax1.set_xlabel("East (m)")
    ax1.set_ylabel("North (m)")
    ax1.set_aspect("equal")
    ax1.legend()
    ax2.plot([p[0] for p in track], [p[3] for p in track])
    ax2.set_xlabel("simulated time (s)")
    ax2.set_ylabel("altitude above home (m)")
    fig.suptitle("sim-autopilot: 4-waypoint AUTO mission")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    print(f"plot: {path}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--speedup", type=float, default=20.0)
    p.add_argument("--out", type=Path, default=Path("out"))
    a = p.parse_args(argv)
    return run(a.speedup, a.out)


if __name__ == "__main__":
    sys.exit(main())
