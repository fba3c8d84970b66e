"""`swarm-gcs upload/download/clear` as a user runs it: subprocesses against a real sim-autopilot."""

from __future__ import annotations

import json
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

from sim_autopilot.mission import MissionItem as SimItem
from sim_autopilot.mission_protocol import MissionProtocol
from swarm_companion.gcs import cli as gcs_cli
from swarm_companion.gcs.mission_file import load_mission, paper_mission
from swarm_companion.mav import mavlink

MISSIONS = Path(__file__).resolve().parents[1] / "mission_files" / "missions"
HELICAL = MISSIONS / "helical.plan"
SQUARE = MISSIONS / "square_4wp.waypoints"


def gcs(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarm_companion.gcs.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def start_sim(port: int, log: Path, extra: Sequence[str] = ()) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(
            [
                *(sys.executable, "-m", "sim_autopilot.cli"),
                *("--mavlink", f"udpin:127.0.0.1:{port}", "--speedup", "10", *extra),
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
        )


def stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


@pytest.fixture
def sim(free_udp_port: Callable[[], int], tmp_path: Path) -> Iterator[str]:
    """A sim-autopilot at speedup 10; yields the --mavlink string that reaches it."""
    port = free_udp_port()
    proc = start_sim(port, tmp_path / "sim.log")
    try:
        yield f"udpout:127.0.0.1:{port}"
    finally:
        stop(proc)


@pytest.fixture
def silent_peer() -> Iterator[socket.socket]:
    """A bound UDP socket that never answers: a link with no vehicle on it."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        yield s
    finally:
        s.close()


def drain(s: socket.socket) -> int:
    n = 0
    while True:
        try:
            s.recv(65535)
        except BlockingIOError:
            return n
        n += 1


# --- no vehicle needed ---------------------------------------------------------------------------


def test_help_documents_exit_codes() -> None:
    r = gcs("--help")
    assert r.returncode == 0
    for line in (
        "0  success",
        "1  the vehicle refused",
        "2  bad arguments",
        "3  no link",
        "130 interrupted",
    ):
        assert line in r.stdout
    for name in ("upload", "download", "clear", "formation", "status"):
        assert name in r.stdout


def test_invalid_file_one_line_exit_2_nothing_sent(
    tmp_path: Path, silent_peer: socket.socket
) -> None:
    port = silent_peer.getsockname()[1]
    bad = tmp_path / "bad.waypoints"
    lines = SQUARE.read_text().splitlines()
    lines[2] = "2" + lines[2][1:]  # index 2 where 1 belongs
    bad.write_text("\n".join(lines) + "\n")
    r = gcs("upload", str(bad), "--mavlink", f"udpout:127.0.0.1:{port}")
    assert r.returncode == 2
    assert r.stderr == f"swarm-gcs: error: {bad}:3: index 2 out of sequence: expected 1\n"
    assert r.stdout == ""
    assert drain(silent_peer) == 0

    plan = json.loads(HELICAL.read_text())
    plan["mission"]["items"][1] = {"type": "ComplexItem", "complexItemType": "survey"}
    bad_plan = tmp_path / "bad.plan"
    bad_plan.write_text(json.dumps(plan))
    r = gcs("upload", str(bad_plan), "--mavlink", f"udpout:127.0.0.1:{port}")
    assert r.returncode == 2
    assert r.stderr.startswith(
        f'swarm-gcs: error: {bad_plan}: mission item 1: ComplexItem "survey"'
    )
    assert r.stderr.count("\n") == 1
    assert drain(silent_peer) == 0


def test_no_vehicle_is_exit_3(silent_peer: socket.socket) -> None:
    conn = f"udpout:127.0.0.1:{silent_peer.getsockname()[1]}"
    t0 = time.monotonic()
    r = gcs("clear", "--mavlink", conn, "--timeout-s", "0.5")
    assert r.returncode == 3
    assert r.stderr == f"swarm-gcs: error: nothing heard from system 1 on {conn} in 0.5 s\n"
    assert time.monotonic() - t0 < 20.0
    assert drain(silent_peer) >= 1  # our HEARTBEAT went out; no mission message without a vehicle


def test_formation_invalid_file_is_exit_2_naming_file_and_entry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'swarm = "alpha"\npriority = [1, 2]\n[[slot]]\nuav = 2\nfrontal = 7\noffset_frd_m = [-30.0, 30.0, 0.0]\n'
    )
    assert (
        gcs_cli.main(
            ["formation", str(bad), "--swarm", "alpha", "--zenoh-connect", "tcp/127.0.0.1:9"]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith(f"swarm-gcs: error: {bad}: slot #1")
    assert err.count("\n") == 1


def test_start_without_companions_is_exit_3(
    free_tcp_port: Callable[[], int], capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_tcp_port()
    rc = gcs_cli.main(
        ["start", "--swarm", "alpha", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--timeout-s", "1"]
    )
    assert rc == 3
    assert "no companion of swarm 'alpha' reports" in capsys.readouterr().err


def test_download_bad_out_path_before_connecting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        gcs_cli.main(
            ["download", "--out", str(tmp_path / "m.json"), "--mavlink", "udpout:127.0.0.1:9"]
        )
        == 2
    )
    assert "unknown mission file extension '.json'" in capsys.readouterr().err
    missing = tmp_path / "no" / "m.plan"
    assert gcs_cli.main(["download", "--out", str(missing), "--mavlink", "udpout:127.0.0.1:9"]) == 2
    assert f"directory {missing.parent} does not exist" in capsys.readouterr().err


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        gcs_cli.main(["upload", str(HELICAL), "--mavlink", "udpout:127.0.0.1:9", "--sysid", "0"])
    assert info.value.code == 2
    assert "system id must be 1..255, got '0'" in capsys.readouterr().err


# --- against sim-autopilot -------------------------------------------------------------------------


@pytest.mark.process
def test_upload_download_clear(sim: str, tmp_path: Path) -> None:
    r = gcs("upload", str(HELICAL), "--mavlink", sim)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("\n") == 1
    assert r.stdout.startswith(
        f"uploaded {HELICAL} to system 1: 3 items: home, NAV_LOITER_TURNS, NAV_LOITER_UNLIM; "
        "verified by download in "
    )

    for name in ("got.waypoints", "got.plan"):
        r = gcs("download", "--out", str(tmp_path / name), "--mavlink", sim)
        assert r.returncode == 0, r.stderr
        assert load_mission(tmp_path / name) == paper_mission("helical")
    r = gcs("download", "--mavlink", sim)
    rows = r.stdout.splitlines()
    assert r.returncode == 0 and len(rows) == 4
    assert rows[2].split()[:2] == ["1", "NAV_LOITER_TURNS"]
    assert rows[2].split()[-1] == "1650"

    # a file the parser takes but the autopilot refuses (altitude above its 20 km limit)
    high = tmp_path / "high.waypoints"
    high.write_text(SQUARE.read_text().replace("\t1025\t", "\t30000\t", 1))
    r = gcs("upload", str(high), "--mavlink", sim, "--attempts", "3")
    assert r.returncode == 1
    assert (
        "(attempt 1 of 3) failed: vehicle rejected the mission at item 2: MAV_MISSION_INVALID_PARAM7 (12)"
        in r.stderr
    )
    r = gcs("download", "--out", str(tmp_path / "after.plan"), "--mavlink", sim)
    assert load_mission(tmp_path / "after.plan") == paper_mission("helical")  # the old one stayed

    r = gcs("clear", "--mavlink", sim)
    assert (r.returncode, r.stdout) == (0, "cleared the mission on system 1\n")
    keep = tmp_path / "keep.plan"
    keep.write_text("previous contents\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    r = gcs("download", "--out", str(keep), "--mavlink", sim)
    assert r.returncode == 1
    assert r.stderr == f"swarm-gcs: error: system 1 holds no mission; {keep} not written\n"
    assert keep.read_text() == "previous contents\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.process
def test_listening_ground_station(free_udp_port: Callable[[], int], tmp_path: Path) -> None:
    """udpin: the autopilot streams to the ground station (`--out`), which answers back."""
    sim_port, gcs_port = free_udp_port(), free_udp_port()
    proc = start_sim(sim_port, tmp_path / "sim.log", ["--out", f"udp:127.0.0.1:{gcs_port}"])
    try:
        r = gcs("upload", str(SQUARE), "--mavlink", f"udpin:127.0.0.1:{gcs_port}")
    finally:
        stop(proc)
    assert r.returncode == 0, r.stderr
    assert "7 items: home, DO_CHANGE_SPEED, NAV_WAYPOINT x4, DO_JUMP; verified" in r.stdout


# --- a vehicle that stores something else ---------------------------------------------------------


class _SkewedStore:
    """A mission store that keeps every flown item 1 m higher than it was sent."""

    def __init__(self) -> None:
        self.items: list[SimItem] = []

    def mission_items(self) -> list[SimItem]:
        return list(self.items)

    def set_mission(self, items: Sequence[SimItem]) -> None:
        self.items = [
            it if it.seq == 0 else SimItem(**{**vars(it), "z": it.z + 1.0}) for it in items
        ]

    def set_mission_current(self, seq: int) -> bool:
        return False


@pytest.fixture
def skewed_vehicle() -> Iterator[str]:
    """An in-process MAVLink mission endpoint (system 1) on a free port, with _SkewedStore."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    stop_event = threading.Event()
    proto = MissionProtocol(_SkewedStore())
    packer = mavlink.MAVLink(None, 1, 1)
    parser = mavlink.MAVLink(None, 0, 0)
    parser.robust_parsing = True

    def serve() -> None:
        while not stop_event.is_set():
            ready, _, _ = select.select([sock], [], [], 0.05)
            now = time.monotonic()
            if not ready:
                proto.on_tick(now)
                continue
            data, addr = sock.recvfrom(65535)
            out = [mavlink.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3)]
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() in MissionProtocol.HANDLED:
                    out += proto.on_message(msg, now)
            for m in out:
                sock.sendto(m.pack(packer), addr)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"udpout:127.0.0.1:{sock.getsockname()[1]}"
    finally:
        stop_event.set()
        thread.join(timeout=5)
        sock.close()


def test_mismatch_after_upload_is_exit_1(skewed_vehicle: str) -> None:
    r = gcs("upload", str(SQUARE), "--mavlink", skewed_vehicle)
    assert r.returncode == 1
    err = r.stderr.splitlines()
    assert err[0] == f"swarm-gcs: error: the mission read back from system 1 differs from {SQUARE}:"
    # every flown item 1 m off: the DO_ items carry z = 0, the corners 1025 m above home
    assert err[1:] == [
        "  item 1 alt_m: sent 0, vehicle has 1",
        *(f"  item {k} alt_m: sent 1025, vehicle has 1026" for k in (2, 3, 4, 5)),
        "  item 6 alt_m: sent 0, vehicle has 1",
    ]
