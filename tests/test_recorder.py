"""The SITL harness's telemetry recorder takes its own vehicle's frames only.

An autopilot keeps streaming to every peer it heard in the last 10 s, so after a ground
station's connection closes (the harness's mission upload), its local port may be handed by the
OS to another vehicle's recorder, which then receives that autopilot's stream too.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest
from mavlink_helpers import encode

from sim_autopilot.mav import mavlink
from sim_autopilot.swarm.recorder import Recorder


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
