"""Files and signals: SIGTERM stops `swarm-sim` and everything it started, as Ctrl-C does; a
full disk ends a tlog with an error, not the recording; a report that cannot be written is an
error naming the file."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from sim_autopilot.mav import mavutil
from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.recorder import Recorder

SCENARIOS = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def _children(pid: int) -> set[int]:
    """The live child processes of ``pid`` (from every one of its threads)."""
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            continue
    return {c for c in out if _alive(c)}


def _alive(pid: int) -> bool:
    """Running, not a zombie waiting for a parent that is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _until(what: Callable[[], Any], timeout_s: float, why: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.05)
    pytest.fail(f"not within {timeout_s:g} s: {why}")


def _terminate_once_started(argv: list[str], children: int, tmp_path: Path) -> set[int]:
    """Start ``swarm-sim argv``, SIGTERM it once it has ``children`` child processes, and
    check that it exits 143 saying so; returns the children it had."""
    log = (tmp_path / "swarm-sim.err").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_autopilot.swarm.cli", *argv],
        stdout=subprocess.DEVNULL,
        stderr=log,
        stdin=subprocess.DEVNULL,
    )
    try:
        kids = _until(
            lambda: k if len(k := _children(proc.pid)) >= children else None,
            120.0,
            f"{children} child processes of swarm-sim {argv[0]}",
        )
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60.0) == 143
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    assert "interrupted" in (tmp_path / "swarm-sim.err").read_text()
    return set(kids)


@pytest.mark.sitl
def test_sigterm_stops_a_sitl_run_and_every_process_it_started(tmp_path: Path) -> None:
    """`swarm-sim sitl` of a pair: two autopilots and two companions; on SIGTERM all four are
    gone by the time it exits (143)."""
    argv = ["sitl", str(SCENARIOS / "v2_formed.toml"), "--no-progress"]
    kids = _terminate_once_started(argv, 4, tmp_path)
    assert len(kids) == 4
    assert not [k for k in kids if _alive(k)]


@pytest.mark.sitl
def test_sigterm_stops_a_study_and_its_worker_processes(tmp_path: Path) -> None:
    """`swarm-sim montecarlo` on two worker processes: SIGTERM ends it (143) without waiting
    for the workers' chunks, and the workers are gone."""
    argv = ["montecarlo", "--runs", "8", "--maneuvers", "cruise", "--workers", "2"]
    kids = _terminate_once_started([*argv, "--no-progress"], 2, tmp_path)
    _until(lambda: not [k for k in kids if _alive(k)], 10.0, "the workers gone")


@pytest.mark.sitl
def test_the_tlogs_of_a_killed_harness_hold_every_record_to_the_kill(tmp_path: Path) -> None:
    """`swarm-sim sitl --tlog DIR` SIGKILLed (no clean-up at all) once both tlogs hold 200
    records: each tlog reads to its end with pymavlink, every record whole, the last one
    written within the last second before the kill."""
    tlogs = tmp_path / "tlogs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_autopilot.swarm.cli", "sitl",
         str(SCENARIOS / "v2_formed.toml"), "--tlog", str(tlogs), "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    kids: set[int] = set()
    try:
        paths = [tlogs / "uav1.tlog", tlogs / "uav2.tlog"]
        _until(
            lambda: all(p.is_file() and p.stat().st_size > 200 * 80 for p in paths),
            120.0,
            "both tlogs past 200 records",
        )
        kids = _children(proc.pid)
        proc.kill()
        proc.wait(timeout=10.0)
        killed_unix = time.time()
    finally:
        for k in kids | _children(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for path in paths:
        log = mavutil.mavlink_connection(str(path))
        n, bad, last = 0, 0, 0.0
        while (m := log.recv_msg()) is not None:
            n += 1
            bad += m.get_type() == "BAD_DATA"
            last = getattr(m, "_timestamp", last)
        log.close()
        assert n >= 200 and bad == 0, (path, n, bad)
        assert killed_unix - 1.0 <= last <= killed_unix, (path, last, killed_unix)


def test_a_full_disk_ends_the_tlog_not_the_recording(free_udp_port: Callable[[], int]) -> None:
    """A recorder whose tlog is /dev/full (every write fails: no space left): the error is
    named, and the 20 positions sent to it are all recorded."""
    port = free_udp_port()
    ap = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1)
    rec = Recorder(1, port, Path("/dev/full"))
    rec.start()
    try:
        assert ap.recv_match(type="HEARTBEAT", blocking=True, timeout=10.0) is not None
        for k in range(20):
            ap.mav.global_position_int_send(20 * k, 0, 0, 0, 100_000, 2000, 0, 0, 0)
        _until(lambda: len(rec.data.boot) == 20, 10.0, "20 positions recorded")
        assert rec.tlog_error == "/dev/full: No space left on device"
        assert rec.is_alive()
    finally:
        rec.stop()
        rec.join(timeout=5.0)
        ap.close()


def test_a_replaced_file_is_whole_or_absent(tmp_path: Path) -> None:
    from sim_autopilot.swarm.files import replaced

    path = tmp_path / "out" / "a.txt"
    with replaced(path) as f:
        f.write("one")
    assert path.read_text() == "one" and (path.stat().st_mode & 0o777) == 0o644
    with pytest.raises(RuntimeError), replaced(path) as f:
        f.write("two")
        raise RuntimeError("half-way")
    assert path.read_text() == "one"  # the old file stands, no temporary file beside it
    assert [p.name for p in path.parent.iterdir()] == ["a.txt"]
    with pytest.raises(ValueError, match="mode"):
        with replaced(path, "a"):
            pass


def test_a_report_that_cannot_be_written_is_an_error_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The report's write fails as on a full disk: exit 1, the file named, nothing left
    behind (neither the report nor its temporary file)."""
    import errno

    real = os.fdopen

    class Full:
        def __init__(self, fd: int, *args: Any, **kw: Any) -> None:
            self.f = real(fd, *args, **kw)

        def __enter__(self) -> Full:
            return self

        def __exit__(self, *exc: object) -> None:
            self.f.close()

        def write(self, text: str) -> int:  # as a full disk fails it: no file named
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    out = tmp_path / "r.json"
    monkeypatch.setattr(os, "fdopen", Full)
    argv = ["batch", str(SCENARIOS / "v2_formed.toml"), "--runs", "1", "--duration-s", "1"]
    assert main([*argv, "--report", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert f"swarm-sim: error: {out}: No space left on device" in err
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    assert main([*argv, "--report", str(out), "--no-progress"]) == 0  # and with room, it is
    assert json.loads(out.read_text())["runs"] == 1
