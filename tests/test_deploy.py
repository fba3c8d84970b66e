"""`deploy/`: the systemd units and the daemon's side of systemd (READY, the watchdog).

The notification protocol is checked on a real Unix datagram socket standing in for
systemd's; the units are read as systemd reads them (`systemd-analyze verify`, where the
machine has it) and checked for the settings the README promises.
"""

from __future__ import annotations

import configparser
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from mavlink_helpers import free_udp_port, sim_autopilot, stop_process

from swarm_companion.sdnotify import Notifier

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
FORMATION = Path(__file__).resolve().parents[1] / "mission_files" / "formations" / "trail2.toml"


@pytest.fixture
def systemd_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sock.bind(path)
        sock.settimeout(20.0)
        yield sock, path
    finally:
        sock.close()


def _messages(sock: socket.socket) -> Iterator[str]:
    while True:
        yield sock.recv(4096).decode()


def test_ready_status_and_stopping_reach_the_socket(
    systemd_socket: tuple[socket.socket, str],
) -> None:
    sock, path = systemd_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled and n.watchdog_s is None
    n.ready("flying")
    n.watchdog()  # no watchdog asked for: nothing
    n.stopping()
    got = _messages(sock)
    assert next(got) == "READY=1\nSTATUS=flying"
    assert next(got) == "STOPPING=1"


def test_the_watchdog_pings_at_most_every_half_interval() -> None:
    now = [0.0]
    name = f"@swarm-test-{time.monotonic_ns()}"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        server.bind(b"\0" + name[1:].encode())  # the abstract namespace, as systemd may use
        server.settimeout(5.0)
        n = Notifier({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "1000000"}, clock=lambda: now[0])
        assert n.watchdog_s == 1.0
        for t in (0.0, 0.2, 0.49, 0.5, 0.9, 0.99, 1.0):  # pings at 0, 0.5 and 1.0
            now[0] = t
            n.watchdog()
        n.stopping()
        got = _messages(server)
        assert [next(got) for _ in range(4)] == ["WATCHDOG=1"] * 3 + ["STOPPING=1"]
    finally:
        server.close()


def test_outside_systemd_and_for_another_pid_it_does_nothing(tmp_path: Path) -> None:
    quiet = Notifier({})
    assert not quiet.enabled
    quiet.ready()
    quiet.watchdog()
    other = Notifier({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None  # meant for process 1, not us
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody")})
    gone.ready()  # a socket nobody listens on: logged, not raised


# --- the units ------------------------------------------------------------------------------


def _unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=False)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(DEPLOY / "systemd" / name)
    return parser


def test_the_companion_unit_notifies_watches_and_does_not_retry_configuration_errors() -> None:
    s = _unit("swarm-companion@.service")["Service"]
    assert (s["Type"], s["NotifyAccess"], s["WatchdogSec"]) == ("notify", "main", "5s")
    assert (s["Restart"], s["RestartPreventExitStatus"]) == ("on-failure", "2")
    assert s["ExecStart"].endswith("swarm-companion --config /etc/swarm-companion/%i.toml")
    sim = _unit("sim-autopilot@.service")["Service"]
    assert (sim["Restart"], sim["RestartPreventExitStatus"]) == ("on-failure", "2")
    assert sim["ExecStart"].endswith("sim-autopilot $SIM_AUTOPILOT_ARGS")


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here"
)
def test_systemd_reads_the_units(tmp_path: Path) -> None:
    bin_dir = Path(sys.executable).parent
    for name in ("swarm-companion@.service", "sim-autopilot@.service"):
        text = (DEPLOY / "systemd" / name).read_text()
        (tmp_path / name).write_text(text.replace("/opt/swarm-companion/.venv/bin", str(bin_dir)))
    res = subprocess.run(
        ["systemd-analyze", "verify", *(str(p) for p in sorted(tmp_path.iterdir()))],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stdout + res.stderr


# --- the daemon under a watchdog ------------------------------------------------------------


@pytest.mark.process
def test_the_daemon_is_ready_once_flying_pings_the_watchdog_and_says_when_it_stops(
    tmp_path: Path,
    systemd_socket: tuple[socket.socket, str],
    free_tcp_port: Callable[[], int],
) -> None:
    sock, path = systemd_socket
    port = free_udp_port()
    with sim_autopilot(port, ["--sysid", "1"], tmp_path / "sim.log") as ap:
        zport = free_tcp_port()
        env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000", "PATH": "/usr/bin:/bin"}
        cmd = [
            sys.executable, "-m", "swarm_companion.cli", "--uav-id", "1", "--swarm", "alpha2",
            "--mavlink", f"udpout:127.0.0.1:{port}", "--formation", str(FORMATION),
            "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
        ]  # fmt: skip
        with open(tmp_path / "companion.log", "wb") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            try:
                got = _messages(sock)
                first = next(got)
                assert first.startswith("READY=1\nSTATUS=UAV 1: flying with swarm alpha2"), first
                t0 = time.monotonic()
                assert [next(got) for _ in range(5)] == ["WATCHDOG=1"] * 5
                # five pings, at most one per 0.2 s after the first: at least 0.8 s of wall time
                assert time.monotonic() - t0 >= 0.75
                proc.send_signal(signal.SIGTERM)
                rest = list(_until_stopping(got))
                assert rest[-1] == "STOPPING=1" and set(rest[:-1]) <= {"WATCHDOG=1"}
                assert proc.wait(timeout=20) == 0
            finally:
                stop_process(proc)
        assert ap.poll() is None


def _until_stopping(got: Iterator[str]) -> Iterator[str]:
    for m in got:
        yield m
        if m == "STOPPING=1":
            return
