"""Test helpers for the MAVLink endpoint: sim-autopilot processes, a pymavlink ground station,
bounded waits on messages, and wire round trips for in-process tests."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from sim_autopilot.mav import mavlink, mavutil

GCS_SYSID = 255
GCS_COMPID = 190
HEARTBEAT_PERIOD_S = 1.0  # wall seconds between the test ground station's heartbeats


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def sim_autopilot_cmd() -> list[str]:
    """The installed console script if there is one next to this interpreter, else -m."""
    script = Path(sys.executable).with_name("sim-autopilot")
    if script.exists():
        return [str(script)]
    found = shutil.which("sim-autopilot")
    return [found] if found else [sys.executable, "-m", "sim_autopilot.cli"]


@contextlib.contextmanager
def sim_autopilot(
    port: int, args: Sequence[str], log_path: Path, speedup: float = 10.0
) -> Iterator[subprocess.Popen[bytes]]:
    """Run `sim-autopilot --mavlink udpin:127.0.0.1:PORT --speedup K ARGS`; always stopped."""
    cmd = [
        *sim_autopilot_cmd(),
        "--mavlink",
        f"udpin:127.0.0.1:{port}",
        "--speedup",
        str(speedup),
        *args,
    ]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            yield proc
        finally:
            stop_process(proc)


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """SIGTERM, wait up to timeout_s, then SIGKILL; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


class Gcs:
    """A pymavlink ground station (sysid 255) talking to one sim-autopilot over udpout."""

    def __init__(
        self,
        port: int,
        sysid: int = GCS_SYSID,
        compid: int = GCS_COMPID,
        target: int = 1,
        proc: subprocess.Popen[bytes] | None = None,
    ) -> None:
        self.proc = proc  # if given, waits fail at once when this process has exited
        self.conn: Any = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}",
            source_system=sysid,
            source_component=compid,
            dialect="ardupilotmega",
        )
        self.mav: Any = self.conn.mav
        _grow_receive_buffer(self.conn.port)
        self.target = target
        self._next_heartbeat = 0.0
        self.last_boot_ms = 0

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> Gcs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
        )
        self._next_heartbeat = time.monotonic() + HEARTBEAT_PERIOD_S

    def wait(
        self,
        mtype: str | Sequence[str],
        timeout_s: float = 10.0,
        pred: Callable[[Any], bool] | None = None,
    ) -> Any:
        """The first message of `mtype` (satisfying pred) within timeout_s wall seconds."""
        deadline = time.monotonic() + timeout_s
        types = [mtype] if isinstance(mtype, str) else list(mtype)
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise AssertionError(f"no {types} within {timeout_s} s")
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"sim-autopilot exited with {self.proc.returncode}")
            if now >= self._next_heartbeat:
                self.heartbeat()
            m = self.conn.recv_match(blocking=True, timeout=min(0.2, deadline - now))
            if m is None:
                continue
            boot = getattr(m, "time_boot_ms", None)
            if boot is not None and m.get_srcSystem() == self.target:
                self.last_boot_ms = int(boot)
            if m.get_type() in types and (pred is None or pred(m)):
                return m

    def connect(self, timeout_s: float = 30.0) -> Any:
        """Heartbeat until the autopilot answers with its own HEARTBEAT."""
        return self.wait("HEARTBEAT", timeout_s, lambda m: m.get_srcSystem() == self.target)

    def collect(self, mtype: str, sim_duration_s: float, timeout_s: float = 30.0) -> list[Any]:
        """Every `mtype` seen while simulated time advances by sim_duration_s."""
        out: list[Any] = []
        self.wait("ATTITUDE", timeout_s)
        t_end = self.last_boot_ms + sim_duration_s * 1000.0
        deadline = time.monotonic() + timeout_s
        while self.last_boot_ms < t_end:
            m = self.wait([mtype, "ATTITUDE"], max(deadline - time.monotonic(), 0.01))
            if m.get_type() == mtype:
                out.append(m)
        return out

    def sim_time_ms(self, timeout_s: float = 10.0) -> int:
        return int(self.wait("ATTITUDE", timeout_s).time_boot_ms)

    def command(self, cmd: int, *params: float, timeout_s: float = 10.0) -> Any:
        """COMMAND_LONG to the autopilot and its COMMAND_ACK."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.mav.command_long_send(self.target, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)

    def sys_status(self, timeout_s: float = 10.0) -> Any:
        return self.wait("SYS_STATUS", timeout_s)


def _grow_receive_buffer(sock: socket.socket, size: int = 8 << 20) -> None:
    """Room for seconds of telemetry while a test is busy elsewhere (root may exceed rmem_max)."""
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    try:
        if force is None:
            raise PermissionError
        sock.setsockopt(socket.SOL_SOCKET, force, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


def wire(msg: Any, src: tuple[int, int] = (GCS_SYSID, GCS_COMPID)) -> Any:
    """Encode `msg` as a MAVLink 2 frame from `src` and decode it again (headers filled in)."""
    return decode(encode(msg, src))


def encode(msg: Any, src: tuple[int, int] = (GCS_SYSID, GCS_COMPID)) -> bytes:
    packer = mavlink.MAVLink(None, src[0], src[1])
    return bytes(msg.pack(packer))


def decode(data: bytes) -> Any:
    parser = mavlink.MAVLink(None, 0, 0)
    msgs = parser.parse_buffer(data)
    assert msgs is not None and len(msgs) == 1, f"expected one frame in {data!r}"
    return msgs[0]


def env_without_display() -> dict[str, str]:
    """The environment for a headless child (no X display, no pager)."""
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env["MAVLINK20"] = "1"
    return env
