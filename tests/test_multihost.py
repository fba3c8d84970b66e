"""Two aircraft on two hosts: each vehicle in its own network namespace, with its own address.

UAV 2 flies 30 m behind and 30 m to the left of UAV 1. Host A (10.201.X.1) runs UAV 1's sim-autopilot and companion and the ground station; host B
(10.201.X.2) runs UAV 2's. Every autopilot requires MAVLink signing with its own key, and the
companions and the ground station speak Zenoh with mutual TLS and access control across the
veth link between the hosts (`swarm-gcs zenoh-config`, `deploy/zenoh/make-certs.sh`): the
deployment of `deploy/README.md`, with the simulator for the aircraft. In flight, host B's end
of the link is set down (`ip link set down`) and later up again. Judged from UAV 2's event log,
in its autopilot's time, and from the ground station's status:

- UAV 2 notices its frontal UAV gone within the state timeout + 0.1 s of its last state;
- it hears no one (isolated), dead-reckons, then climbs to its fallback layer;
- once the link is up it hears UAV 1 again, rejoins, and is back within 5 m of its slot;
- no frame refused by signing on either link.

This needs root and iproute2 (network namespaces); elsewhere it is skipped, with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from swarm_companion.companion import IsolationFallback
from swarm_companion.zenoh_security import secure_config

ROOT = Path(__file__).resolve().parents[1]
MAKE_CERTS = ROOT / "deploy" / "zenoh" / "make-certs.sh"
FORMATION = ROOT / "mission_files" / "formations" / "v2.toml"  # 30 m back, 30 m left
MISSION = ROOT / "mission_files" / "missions" / "straight_east.plan"
SWARM = "alpha2"
SPEEDUP = 2.0
STATE_TIMEOUT_S = 0.5
WAIT_S = 90.0

pytestmark = pytest.mark.sitl


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    if check and res.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)}: {res.returncode}: {res.stderr.strip()}")
    return res


def _why_not() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "network namespaces need iproute2 (ip)"
    probe = f"swprobe{os.getpid()}"
    res = _run("ip", "netns", "add", probe, check=False)
    if res.returncode != 0:
        return f"ip netns add failed here: {res.stderr.strip()}"
    _run("ip", "netns", "delete", probe, check=False)
    return None


class Hosts:
    """Two namespaces joined by a veth pair; every process started in them is stopped."""

    def __init__(self) -> None:
        tag = os.getpid() % 100000
        self.ns = (f"swa{tag}", f"swb{tag}")
        self.dev = (f"vea{tag}", f"veb{tag}")
        net = 10 + tag % 240
        self.addr = (f"10.201.{net}.1", f"10.201.{net}.2")
        self.procs: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> Hosts:
        try:
            for ns in self.ns:
                _run("ip", "netns", "add", ns)
                _run("ip", "-n", ns, "link", "set", "lo", "up")
            _run("ip", "link", "add", self.dev[0], "type", "veth", "peer", "name", self.dev[1])
            for ns, dev, addr in zip(self.ns, self.dev, self.addr, strict=True):
                _run("ip", "link", "set", dev, "netns", ns)
                _run("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                _run("ip", "-n", ns, "link", "set", dev, "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for ns in self.ns:  # the veth pair goes with them
            _run("ip", "netns", "delete", ns, check=False)

    def start(self, host: int, log: Path, *cmd: str) -> subprocess.Popen[bytes]:
        with open(log, "wb") as f:
            p = subprocess.Popen(
                ["ip", "netns", "exec", self.ns[host], *cmd], stdout=f, stderr=subprocess.STDOUT
            )
        self.procs.append(p)
        return p

    def run(self, host: int, *cmd: str) -> subprocess.CompletedProcess[str]:
        return _run("ip", "netns", "exec", self.ns[host], *cmd)

    def link(self, up: bool) -> None:
        _run("ip", "-n", self.ns[1], "link", "set", self.dev[1], "up" if up else "down")


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    reason = _why_not()
    if reason is not None:
        pytest.skip(reason)
    with Hosts() as h:
        yield h


def _events(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _until(
    cond: Callable[[], Any], what: str, procs: list[subprocess.Popen[bytes]], seen: object = None
) -> Any:
    deadline = time.monotonic() + WAIT_S
    while True:
        got = cond()
        if got:
            return got
        dead = [p.args for p in procs if p.poll() is not None]
        assert not dead, f"exited while waiting for {what}: {dead}"
        assert time.monotonic() < deadline, f"no {what} within {WAIT_S} s (seen: {seen})"
        time.sleep(0.1)


def _first(events: list[dict[str, Any]], pred: Callable[[dict[str, Any]], bool]) -> Any:
    return next((e for e in events if pred(e)), None)


def test_two_hosts_signed_and_over_tls_ride_out_a_cut_link(hosts: Hosts, tmp_path: Path) -> None:
    py = sys.executable
    keys = tmp_path / "keys"
    _run("bash", str(MAKE_CERTS), str(keys), "uav-1", "uav-2", "gcs")
    ports = (f"tls/{hosts.addr[0]}:7447", f"tls/{hosts.addr[1]}:7447")
    configs = {
        "uav-1": secure_config("loopback", SWARM, [1, 2], "uav-1", keys, listen=[ports[0]]),
        "uav-2": secure_config(
            "loopback", SWARM, [1, 2], "uav-2", keys, listen=[ports[1]], connect=[ports[0]]
        ),
        "gcs": secure_config("loopback", SWARM, [1, 2], "gcs", keys, connect=list(ports)),
    }
    for name, conf in configs.items():
        (tmp_path / f"{name}.json5").write_text(json.dumps(conf))
    events = {u: tmp_path / f"events-{u}.jsonl" for u in (1, 2)}
    starts = {1: "0,0,1025", 2: "-30,30,1025"}  # east, north, altitude: UAV 2 in its slot
    keys_mav = {u: tmp_path / f"uav{u}.key" for u in (1, 2)}
    for uid in (1, 2):  # both autopilots first: they fly from their starts at once
        _run(py, "-m", "swarm_companion.gcs.cli", "keygen", str(keys_mav[uid]))
        hosts.start(
            uid - 1, tmp_path / f"autopilot-{uid}.log",
            py, "-m", "sim_autopilot.cli", "--sysid", str(uid),
            "--mavlink", "udpin:127.0.0.1:14560", f"--start={starts[uid]}", "--heading-deg", "90",
            "--airspeed-mps", "20", "--speedup", str(SPEEDUP), "--log-level", "INFO",
            "--signing-key", str(keys_mav[uid]), "--require-signing",
        )  # fmt: skip
    for uid in (1, 2):
        hosts.run(
            uid - 1, py, "-m", "swarm_companion.gcs.cli", "upload", str(MISSION),
            "--mavlink", "udpout:127.0.0.1:14560", "--sysid", str(uid),
            "--signing-key", str(keys_mav[uid]), "--timeout-s", "30",
        )  # fmt: skip
        hosts.start(
            uid - 1, tmp_path / f"companion-{uid}.log",
            py, "-m", "swarm_companion.cli", "--uav-id", str(uid), "--swarm", SWARM,
            "--mavlink", "udpout:127.0.0.1:14560", "--zenoh-config", str(tmp_path / f"uav-{uid}.json5"),
            "--signing-key", str(keys_mav[uid]), "--event-log", str(events[uid]),
            "--state-timeout-s", str(STATE_TIMEOUT_S),
        )  # fmt: skip
    gcs = ["--swarm", SWARM, "--zenoh-config", str(tmp_path / "gcs.json5")]
    hosts.start(
        0, tmp_path / "formation.log", py, "-m", "swarm_companion.gcs.cli", "formation",
        str(FORMATION), *gcs,
    )  # fmt: skip
    hosts.run(0, py, "-m", "swarm_companion.gcs.cli", "start", *gcs, "--timeout-s", "60")
    procs = hosts.procs

    def slot_error() -> float | None:
        res = hosts.run(
            0, py, "-m", "swarm_companion.gcs.cli", "status", *gcs, "--once", "--json",
            "--count", "2", "--wait-s", "5",
        )  # fmt: skip
        row = _first(json.loads(res.stdout), lambda r: r["id"] == 2)
        return None if row is None else row["slot_error_m"]

    errors: list[float | None] = []

    def in_slot() -> bool:
        err = slot_error()
        errors.append(err)
        return err is not None and err < 5.0

    _until(in_slot, "UAV 2 in its slot", procs, errors)
    ev2 = lambda: _events(events[2])  # noqa: E731
    hosts.link(up=False)
    lost = _until(
        lambda: _first(
            ev2(), lambda e: e["kind"] == "peer" and e["uav"] == 1 and e["to"] == "lost"
        ),
        "UAV 2 losing UAV 1",
        procs,
    )
    fallback = _until(
        lambda: _first(ev2(), lambda e: e["kind"] == "fallback"), "UAV 2's fallback climb", procs
    )
    hosts.link(up=True)
    back = _until(
        lambda: _first(
            ev2(),
            lambda e: (
                e["kind"] == "peer"
                and e["uav"] == 1
                and e["to"] == "alive"
                and e["t_s"] > lost["t_s"]
            ),
        ),
        "UAV 2 hearing UAV 1 again",
        procs,
    )
    rejoined = _until(
        lambda: _first(ev2(), lambda e: e["kind"] == "rejoined"), "UAV 2 rejoining", procs
    )
    _until(in_slot, "UAV 2 back in its slot", procs, errors)
    # detected within the state timeout + 0.1 s of UAV 1's last state, in autopilot time
    assert lost["cause"] == "state_timeout"
    assert lost["t_s"] - lost["last_sample_t_s"] <= STATE_TIMEOUT_S + 0.1
    isolated = _first(ev2(), lambda e: e["kind"] == "isolated")
    assert isolated is not None and isolated["frontal_id"] == 1
    fb = IsolationFallback()
    assert fallback["raise_m"] == fb.layer_m  # rank 1: one layer up
    assert fallback["frontal_age_s"] >= fb.dead_reckon_s
    assert lost["t_s"] <= isolated["t_s"] <= fallback["t_s"] < back["t_s"] <= rejoined["t_s"]
    for p in procs:
        p.terminate()
    for p in procs:
        p.wait(timeout=20)
    for uid in (1, 2):
        log = (tmp_path / f"companion-{uid}.log").read_text()
        stopped = json.loads(log.split("stopped: ", 1)[1].splitlines()[0])
        assert stopped["mavlink_signing_refused"] == 0, uid
