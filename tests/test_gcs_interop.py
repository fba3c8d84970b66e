"""An independent ground station flies the simulated aircraft: MAVProxy, scripted on stdin.

MAVProxy (PyPI `mavproxy`) knows nothing of this project. It connects over udpout, sees a
fixed-wing ArduPilot vehicle (its prompt shows the ArduPlane mode name), uploads a 4-waypoint
QGC WPL 110 file, arms and switches to AUTO. A pymavlink listener on the same port checks
what the vehicle reports: the upload's MISSION_ACK, the stored items, the armed flag, the
mode, and MISSION_ITEM_REACHED for each waypoint. The waypoints lie along the start heading
(east at 20 m/s), 300 m apart.
"""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import pytest
from mavlink_helpers import Gcs, env_without_display, free_udp_port, sim_autopilot, stop_process

from sim_autopilot.mav import mavlink
from sim_autopilot.modes import FlightMode

pytestmark = pytest.mark.process

HOME_LAT, HOME_LON = -35.363262, 149.165237  # VehicleConfig's default home
ALT_M = 1000.0  # the default start altitude above home
SPACING_M = 300.0
SPEEDUP = 4.0
LISTENER_SYSID = 254


def waypoint_lons() -> list[float]:
    """Longitudes 300, 600, 900, 1200 m east of home (spherical earth, R = 6371 km)."""
    m_per_deg = math.radians(1.0) * 6_371_000.0 * math.cos(math.radians(HOME_LAT))
    return [HOME_LON + SPACING_M * k / m_per_deg for k in range(1, 5)]


def write_wpl(path: Path) -> None:
    """QGC WPL 110: seq, current, frame, command, p1..p4, lat, lon, alt, autocontinue."""
    lines = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{HOME_LAT:.7f}\t{HOME_LON:.7f}\t0\t1"]
    for k, lon in enumerate(waypoint_lons(), start=1):
        lines.append(f"{k}\t0\t3\t16\t0\t0\t0\t0\t{HOME_LAT:.7f}\t{lon:.7f}\t{ALT_M:.1f}\t1")
    path.write_text("\n".join(lines) + "\n")


def _seq_is(k: int) -> Callable[[Any], bool]:
    return lambda m: bool(m.seq == k)


def mavproxy_script() -> Path:
    script = Path(sys.executable).with_name("mavproxy.py")
    assert importlib.util.find_spec("MAVProxy") is not None and script.exists(), (
        "MAVProxy is not installed: `pip install mavproxy` (it belongs in the test extra)"
    )
    return script


class OutputWatcher:
    """Collects a child's output lines in a thread; waits on a condition, not on sleeps."""

    def __init__(self, stream: IO[bytes], copy_to: Path) -> None:
        self.text = ""
        self._cond = threading.Condition()
        self._stream = stream
        self._copy = copy_to
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        with open(self._copy, "w") as f:
            for raw in iter(self._stream.readline, b""):
                line = raw.decode(errors="replace")
                f.write(line)
                with self._cond:
                    self.text += line
                    self._cond.notify_all()
        with self._cond:
            self.text += "\n<eof>"
            self._cond.notify_all()

    def wait_for(self, needle: str, timeout_s: float) -> None:
        with self._cond:
            ok = self._cond.wait_for(lambda: needle in self.text or "<eof>" in self.text, timeout_s)
            assert ok and needle in self.text, f"no {needle!r} from MAVProxy:\n{self.text}"

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


def test_mavproxy_uploads_arms_and_flies_auto(tmp_path: Path) -> None:
    script = mavproxy_script()
    wpl = tmp_path / "route.txt"
    write_wpl(wpl)
    port = free_udp_port()
    mp_log = tmp_path / "mavproxy.txt"
    env = env_without_display()
    env["HOME"] = str(tmp_path)  # MAVProxy keeps its state and logs there
    with (
        sim_autopilot(port, [], tmp_path / "sim.txt", speedup=SPEEDUP) as sim,
        Gcs(port, sysid=LISTENER_SYSID, compid=190, proc=sim) as listener,
    ):
        listener.connect()
        mp = subprocess.Popen(
            [
                sys.executable,
                str(script),
                f"--master=udpout:127.0.0.1:{port}",
                "--target-system=1",
                "--nowait",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            cwd=tmp_path,
            env=env,
        )
        assert mp.stdin is not None and mp.stdout is not None
        stdin = mp.stdin
        watch = OutputWatcher(mp.stdout, mp_log)

        def say(line: str) -> None:
            stdin.write((line + "\n").encode())
            stdin.flush()

        try:
            watch.wait_for("Detected vehicle 1:1", 60.0)
            watch.wait_for("CRUISE>", 30.0)  # the mode named from our HEARTBEAT

            say(f"wp load {wpl}")
            ack = listener.wait(
                "MISSION_ACK", 60.0, lambda m: m.target_system == 255 and m.mission_type == 0
            )
            assert ack.type == mavlink.MAV_MISSION_ACCEPTED
            listener.mav.mission_request_list_send(1, 1, 0)
            assert listener.wait("MISSION_COUNT", 10.0).count == 5
            for k, lon in enumerate(waypoint_lons(), start=1):
                listener.mav.mission_request_int_send(1, 1, k, 0)
                item = listener.wait("MISSION_ITEM_INT", 10.0, _seq_is(k))
                assert (item.command, item.frame) == (16, 3)
                assert abs(item.x - HOME_LAT * 1e7) <= 2 and abs(item.y - lon * 1e7) <= 2
                assert item.z == pytest.approx(ALT_M)
            listener.mav.mission_ack_send(1, 1, 0, 0)

            say("arm throttle")
            listener.wait(
                "HEARTBEAT",
                30.0,
                lambda m: (
                    m.get_srcSystem() == 1 and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                ),
            )
            say("mode AUTO")
            listener.wait(
                "HEARTBEAT",
                30.0,
                lambda m: m.get_srcSystem() == 1 and m.custom_mode == FlightMode.AUTO,
            )

            reached: list[int] = []
            flight_wall_s = 4 * SPACING_M / 20.0 / SPEEDUP
            deadline = time.monotonic() + 3.0 * flight_wall_s + 30.0
            while len(reached) < 4:
                m = listener.wait("MISSION_ITEM_REACHED", max(deadline - time.monotonic(), 0))
                reached.append(m.seq)
            assert reached == [1, 2, 3, 4]
            watch.wait_for("AUTO>", 30.0)  # MAVProxy names the mode it sees
            say("exit")
        finally:
            stdin.close()
            stop_process(mp)
            watch.join(10.0)
            mp.stdout.close()
    text = mp_log.read_text(errors="replace")
    assert "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in text
    assert "COMPONENT_ARM_DISARM: ACCEPTED" in text
