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

import signal
import sys
import tempfile
import threading
from contextlib import closing
from pathlib import Path

from swarm_companion.bench.fake_autopilot import FakeAutopilot
from swarm_companion.bench.geometry import FOLLOWER_ID, BenchGeometry
from swarm_companion.bench.runner import (
    _await_first_setpoint,
    _daemon,
    _daemon_counters,
    _open_listening_bus,
)
from swarm_companion.clock import missed_deadlines

FREEZE_S = 0.6
PERIOD_S = 0.02


def test_a_silent_frontal_uav_costs_every_deadline_of_the_outage() -> None:
    geometry = BenchGeometry()
    swarm = "deadlines"
    idle = threading.Event()  # never set: paced puts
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
                ]  # fmt: skip
                with _daemon(cmd, tmp_dir, log_path) as proc:
                    seq = _await_first_setpoint(bus, ap, proc, log_path, geometry, PERIOD_S, 60.0)

                    def put_for(duration_s: float) -> None:
                        nonlocal seq
                        t_end = ap.time_boot_s() + duration_s
                        while (now := ap.time_boot_s()) < t_end:
                            bus.publish_state(geometry.frontal_state(seq, now))
                            seq += 1
                            idle.wait(PERIOD_S)

                    put_for(1.0)
                    proc.send_signal(signal.SIGSTOP)
                    try:
                        put_for(FREEZE_S)  # the states keep coming; nobody answers
                    finally:
                        proc.send_signal(signal.SIGCONT)
                    put_for(1.0)
                    assert proc.poll() is None
                counters = _daemon_counters(log_path)
    assert counters is not None, "the daemon wrote no counters when it stopped"
    # the longest gap is the freeze, give or take a period and the signals' delivery
    gap = counters["setpoint_gap_max_s"]
    assert FREEZE_S - PERIOD_S <= gap <= FREEZE_S + 0.15, gap
    # that gap alone misses ceil(gap / period - 1.5) deadlines (29 for 0.6 s); the rest of the
    # two seconds of flight a few more at most
    assert missed_deadlines(FREEZE_S, PERIOD_S) == 29
    assert missed_deadlines(gap, PERIOD_S) <= counters["deadline_misses"]
    assert counters["deadline_misses"] <= missed_deadlines(gap, PERIOD_S) + 20
