"""The real daemon counts the deadlines it misses, an outage of its own included.

A `swarm-companion` process flies beside a fake ArduPlane (the benchmark's), with this process as
its frontal UAV putting states at 50 Hz. The daemon is then frozen for 0.6 s (SIGSTOP, as a
companion computer that hangs) while the states keep coming, and thawed (SIGCONT). The fake
autopilot's clock is the wall clock, so the daemon's autopilot seconds are wall seconds: its
longest gap is the freeze, and every deadline of it is missed. (A frontal UAV that goes silent
is a loss, handled by the hierarchy: the follower re-attaches up the chain or takes the lead,
and setpoints are then no longer due.)
"""

from __future__ import annotations

import itertools
import signal
import sys
import tempfile
import threading
from collections.abc import Callable
from contextlib import closing
from pathlib import Path
from typing import Any

import pytest

from swarm_companion.bench.fake_autopilot import FakeAutopilot
from swarm_companion.bench.geometry import FOLLOWER_ID, HOME, BenchGeometry
from swarm_companion.bench.runner import (
    _await_first_setpoint,
    _daemon,
    _daemon_counters,
    _open_listening_bus,
)
from swarm_companion.clock import missed_deadlines
from swarm_companion.mav import mavlink

FREEZE_S = 0.6
PERIOD_S = 0.02


class _Flight:
    """The frontal UAV's paced states to a daemon beside the fake ArduPlane (`_beside_fake`)."""

    def __init__(self, bus: Any, ap: FakeAutopilot, proc: Any, geometry: BenchGeometry) -> None:
        self.bus, self.ap, self.proc, self.geometry = bus, ap, proc, geometry
        self.seq = 0
        self._idle = threading.Event()  # never set: paced puts

    def put_for(self, duration_s: float) -> None:
        t_end = self.ap.time_boot_s() + duration_s
        while (now := self.ap.time_boot_s()) < t_end:
            self.bus.publish_state(self.geometry.frontal_state(self.seq, now))
            self.seq += 1
            self._idle.wait(PERIOD_S)


def _beside_fake(
    swarm: str, extra: list[str], fly: Callable[[_Flight], None]
) -> tuple[FakeAutopilot, dict[str, Any]]:
    """A follower daemon (`swarm-companion`, a real process) beside the bench's fake ArduPlane,
    with this process as its frontal UAV: ``fly`` once its first setpoint came; the fake
    (closed) and the daemon's counters from its last log line."""
    geometry = BenchGeometry()
    with tempfile.TemporaryDirectory(prefix="swarm-daemon-test-") as tmp:
        tmp_dir = Path(tmp)
        formation = tmp_dir / "formation.toml"
        formation.write_text(geometry.formation_toml(swarm))
        log_path = tmp_dir / "daemon.log"
        with FakeAutopilot(FOLLOWER_ID, geometry) as ap:
            bus, port = _open_listening_bus(swarm)
            with closing(bus):
                cmd = [
                    sys.executable, "-m", "swarm_companion.cli",
                    "--uav-id", str(FOLLOWER_ID), "--swarm", swarm,
                    "--mavlink", f"udpout:127.0.0.1:{ap.port}",
                    "--zenoh-connect", f"tcp/127.0.0.1:{port}",
                    "--formation", str(formation), "--autostart", "--log-format", "json",
                    *extra,
                ]  # fmt: skip
                with _daemon(cmd, tmp_dir, log_path) as proc:
                    flight = _Flight(bus, ap, proc, geometry)
                    flight.seq = _await_first_setpoint(
                        bus, ap, proc, log_path, geometry, PERIOD_S, 60.0
                    )
                    fly(flight)
                    assert proc.poll() is None
                counters = _daemon_counters(log_path)
    assert counters is not None, "the daemon wrote no counters when it stopped"
    return ap, counters


def test_a_silent_frontal_uav_costs_every_deadline_of_the_outage() -> None:
    def fly(f: _Flight) -> None:
        f.put_for(1.0)
        f.proc.send_signal(signal.SIGSTOP)
        try:
            f.put_for(FREEZE_S)  # the states keep coming; nobody answers
        finally:
            f.proc.send_signal(signal.SIGCONT)
        f.put_for(1.0)

    _, counters = _beside_fake("deadlines", [], fly)
    # the longest gap is the freeze, give or take a period and the signals' delivery
    gap = counters["setpoint_gap_max_s"]
    assert FREEZE_S - PERIOD_S <= gap <= FREEZE_S + 0.15, gap
    # that gap alone misses ceil(gap / period - 1.5) deadlines (29 for 0.6 s); the rest of the
    # two seconds of flight a few more at most
    assert missed_deadlines(FREEZE_S, PERIOD_S) == 29
    assert missed_deadlines(gap, PERIOD_S) <= counters["deadline_misses"]
    assert counters["deadline_misses"] <= missed_deadlines(gap, PERIOD_S) + 20


def test_a_follower_keeps_arduplanes_guided_waypoint_at_its_escape_point() -> None:
    """Following in GUIDED, the daemon moves the guided waypoint once a second (DO_REPOSITION,
    COMMAND_INT, frame GLOBAL) to its escape point. Worked by hand for the bench geometry:
    UAV 2 is rank 1, so 20 m up (100 + 20 = 120 m AMSL, home at 0 m) and, at 20 m/s east,
    20 × (20 / 2 + 10) + 2 × 100 = 600 m ahead of where it was, due east (north 0, as it
    flies)."""
    geometry = BenchGeometry()
    ap, counters = _beside_fake("escape", [], lambda f: f.put_for(3.5))
    points = ap.repositions
    assert 3 <= len(points) <= 5, points  # 1 Hz over 3.5 s (and the wait for the first setpoint)
    assert counters["escape_points"] == {"ACCEPTED": len(points)}
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(points)]
    assert all(0.95 <= g <= 1.3 for g in gaps), gaps
    for t_rx, lat, lon, alt, frame in points:
        assert frame == mavlink.MAV_FRAME_GLOBAL
        assert alt == pytest.approx(120.0, abs=0.01)
        north, east, _ = HOME.point_to_ned(lat, lon, alt)
        assert abs(north) < 0.5
        # the point is made from the latest own state (under 0.1 s old when it is sent)
        ahead = east - geometry.follower_ned_m(t_rx)[1]
        assert 598.0 <= ahead <= 600.5, ahead


def test_guided_escape_off_sends_no_reposition() -> None:
    ap, counters = _beside_fake("escape", ["--guided-escape", "off"], lambda f: f.put_for(1.5))
    assert ap.repositions == []
    assert counters["escape_points"] == {}
    assert counters["setpoints_sent"] > 50  # it did follow
