"""Zenoh with mutual TLS and access control, tried with strangers.

Certificates come from ``deploy/zenoh/make-certs.sh`` (openssl) in a temporary directory; the
sessions are real Zenoh sessions on loopback, with the configurations `secure_config` writes:
peers as on a radio mesh, and clients of a router. Each refused message is sent before a
genuine one on the same session, and the test waits for the genuine one: Zenoh keeps one
session's messages in order on a link, so by then the refused one would have arrived.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from swarm_companion import zenoh_security as zs
from swarm_companion.bus import SwarmBus, formation_key, state_key
from swarm_companion.gcs.cli import main as gcs_main
from swarm_companion.state import VehicleState, encode_state

MAKE_CERTS = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "make-certs.sh"
SWARM = "sec"
UAVS = (1, 2, 3)
WAIT_S = 10.0


def _certs(directory: Path, *names: str) -> str:
    res = subprocess.run(
        ["bash", str(MAKE_CERTS), str(directory), *names],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    return res.stdout


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys")
    _certs(d, "uav-1", "uav-2", "uav-3", "gcs", "router:localhost")
    return d


@pytest.fixture(scope="module")
def foreign_keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A certificate named uav-3 from another CA: a forged identity."""
    d = tmp_path_factory.mktemp("foreign")
    _certs(d, "uav-3")
    return d


def _state(uav_id: int, seq: int) -> VehicleState:
    return VehicleState(
        uav_id=uav_id,
        seq=seq,
        time_s=1.0 + 0.02 * seq,
        lat_deg=-35.36,
        lon_deg=149.16,
        alt_m=600.0,
        vel_ned_mps=(0.0, 20.0, 0.0),
        q_body_to_ned=(1.0, 0.0, 0.0, 0.0),
        omega_body_radps=(0.0, 0.0, 0.0),
        airspeed_mps=20.0,
    )


def _config(layout: zs.Layout, identity: str, keys: Path, **kw: Any) -> zenoh.Config:
    conf = zs.secure_config(layout, SWARM, UAVS, identity, keys, **kw)
    if conf["connect"]["endpoints"]:  # open() returns once connected, or fails
        conf["connect"] |= {"exit_on_failure": True, "timeout_ms": 10000}
    return zenoh.Config.from_json5(json.dumps(conf))


def _until(cond: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not cond():
        assert time.monotonic() < deadline, f"{what} within {WAIT_S} s"
        time.sleep(0.02)


# --- the rules, worked out by hand ----------------------------------------------------------


def test_uav_3s_rules_let_in_each_uav_on_its_own_keys_and_the_gcs_on_the_plan() -> None:
    acl = zs.member_acl("alpha", [1, 2, 3], "uav-3")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["say-own"] == {
        "id": "say-own",
        "permission": "allow",
        "flows": ["egress"],
        "messages": ["put", "delete", "liveliness_token"],
        "key_exprs": ["swarm/alpha/uav/3/**", "swarm/alpha/uav/3"],
    }
    assert rules["from-uav-1"]["flows"] == ["ingress"]
    assert rules["from-uav-1"]["key_exprs"] == ["swarm/alpha/uav/1/**", "swarm/alpha/uav/1"]
    assert rules["from-uav-2"]["key_exprs"] == ["swarm/alpha/uav/2/**", "swarm/alpha/uav/2"]
    assert "from-uav-3" not in rules  # its own keys never come in
    assert rules["from-gcs"]["messages"] == ["put", "delete"]
    assert rules["from-gcs"]["key_exprs"] == ["swarm/alpha/formation", "swarm/alpha/cmd"]
    assert rules["from-gcs-formation"]["messages"] == ["declare_queryable", "reply"]
    assert (
        rules["subscribe"]["key_exprs"] == ["swarm/alpha/**"] and "flows" not in rules["subscribe"]
    )
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects == {
        "member": {"id": "member"},
        "uav-1": {"id": "uav-1", "cert_common_names": ["uav-1"]},
        "uav-2": {"id": "uav-2", "cert_common_names": ["uav-2"]},
        "gcs": {"id": "gcs", "cert_common_names": ["gcs"]},
    }
    assert acl["policies"] == [
        {"rules": ["subscribe", "ask-formation", "say-own"], "subjects": ["member"]},
        {"rules": ["from-uav-1"], "subjects": ["uav-1"]},
        {"rules": ["from-uav-2"], "subjects": ["uav-2"]},
        {"rules": ["from-gcs", "from-gcs-formation"], "subjects": ["gcs"]},
    ]


def test_the_gcs_may_say_the_plan_and_the_router_checks_every_sender() -> None:
    gcs = {r["id"]: r for r in zs.member_acl("alpha", [1, 2], "gcs")["rules"]}
    assert gcs["say-own"]["key_exprs"] == ["swarm/alpha/formation", "swarm/alpha/cmd"]
    assert gcs["serve-formation"]["flows"] == ["egress"]
    assert {"from-uav-1", "from-uav-2"} <= set(gcs) and "from-gcs" not in gcs
    router = zs.router_acl("alpha", [1, 2])
    ids = [r["id"] for r in router["rules"]]
    assert ids == [
        "subscribe", "ask-formation", "relay", "from-gcs", "from-gcs-formation",
        "from-uav-1", "from-uav-2",
    ]  # fmt: skip
    assert [p["subjects"] for p in router["policies"]] == [
        ["member"],
        ["gcs"],
        ["uav-1"],
        ["uav-2"],
    ]


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: zs.member_acl("a/b", [1], "uav-1"), "one key chunk"),
        (lambda: zs.member_acl("a", [], "uav-1"), "at least one UAV id"),
        (lambda: zs.member_acl("a", [1, 1], "uav-1"), "UAV ids repeat"),
        (lambda: zs.member_acl("a", [0], "uav-1"), "1..65535, got [0]"),
        (lambda: zs.member_acl("a", [1], "uav-70000"), "identity must be uav-N"),
        (lambda: zs.member_acl("a", [1], "pilot"), "got 'pilot'"),
        (lambda: zs.secure_config("mesh", "a", [1], "router", "k"), "not for identity"),
        (lambda: zs.secure_config("client", "a", [1], "uav-1", "k"), "needs the router"),
        (
            lambda: zs.secure_config("loopback", "a", [1], "uav-1", "k", listen=["tcp/x:1"]),
            "tls/ endpoints only",
        ),
        (lambda: zs.secure_config("star", "a", [1], "uav-1", "k"), "layout must be one of"),  # type: ignore[arg-type]
    ],
)
def test_bad_inputs_name_what_is_wrong(call: Callable[[], object], message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        call()


@pytest.mark.parametrize("layout", zs.LAYOUTS)
def test_every_layout_loads_as_zenoh_reads_it(layout: zs.Layout, tmp_path: Path) -> None:
    identity = "router" if layout == "router" else "uav-2"
    out = tmp_path / "z.json5"
    argv = [
        "zenoh-config", "--swarm", SWARM, "--uavs", "1-3", "--identity", identity,
        "--layout", layout, "--keys", "/etc/swarm-companion/keys", "--out", str(out),
    ]  # fmt: skip
    if layout == "client":
        argv += ["--connect", "tls/ground.local:7447"]
    if layout == "loopback":
        argv += ["--listen", "tls/127.0.0.1:7448"]
    assert gcs_main(argv) == 0
    zenoh.Config.from_file(str(out))  # Zenoh's own parser takes the file
    conf = json.loads(out.read_text().split("\n", 1)[1])  # after the comment line
    tls = conf["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == "/etc/swarm-companion/keys/ca.pem"
    assert tls["enable_mtls"] is True
    assert ("access_control" in conf) == (layout != "client")
    if layout == "client":
        assert tls["verify_name_on_connect"] is True
        assert tls["connect_certificate"] == "/etc/swarm-companion/keys/uav-2.pem"


def test_make_certs_signs_one_certificate_per_name_and_keeps_keys_private(keys: Path) -> None:
    for name in ("uav-1", "uav-2", "uav-3", "gcs", "router"):
        subject = subprocess.run(
            ["openssl", "x509", "-noout", "-subject", "-in", str(keys / f"{name}.pem")],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        assert subject.strip().replace(" ", "") == f"subject=CN={name}"
        verified = subprocess.run(
            ["openssl", "verify", "-CAfile", str(keys / "ca.pem"), str(keys / f"{name}.pem")],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        assert verified.returncode == 0, verified.stdout + verified.stderr
        assert stat.S_IMODE(os.stat(keys / f"{name}.key").st_mode) == 0o600
    assert stat.S_IMODE(os.stat(keys / "ca.key").st_mode) == 0o600
    again = _certs(keys, "uav-1")
    assert again.strip() == f"kept {keys}/uav-1.pem"
    bad = subprocess.run(
        ["bash", str(MAKE_CERTS), str(keys), "pilot"], capture_output=True, text=True, check=False
    )
    assert bad.returncode == 2 and "pilot: a name is uav-N, gcs or router" in bad.stderr
    assert not any(p.name.startswith(".make-certs") for p in keys.iterdir())


# --- strangers on the wire ------------------------------------------------------------------


@pytest.fixture
def port(free_tcp_port: Callable[[], int]) -> int:
    return free_tcp_port()


def _stranger(layout: zs.Layout, keys: Path, endpoint: str, *, cert: bool) -> zenoh.Config:
    conf = zs.secure_config(layout, SWARM, UAVS, "uav-3", keys, connect=[endpoint])
    conf["connect"]["timeout_ms"] = 2000
    conf["connect"]["exit_on_failure"] = True
    if not cert:
        for k in ("connect_certificate", "connect_private_key"):
            del conf["transport"]["link"]["tls"][k]
    return zenoh.Config.from_json5(json.dumps(conf))


@pytest.fixture
def mesh(keys: Path, port: int) -> Iterator[tuple[SwarmBus, list[bytes], str]]:
    """UAV 1's companion bus, listening as a mesh peer; the formations it was given."""
    endpoint = f"tls/127.0.0.1:{port}"
    plans: list[bytes] = []
    with SwarmBus(SWARM, 1, _config("loopback", "uav-1", keys, listen=[endpoint])) as bus:
        bus.on_formation(plans.append)
        yield bus, plans, endpoint


def test_a_member_cannot_speak_for_another_uav_or_push_a_formation(
    mesh: tuple[SwarmBus, list[bytes], str], keys: Path
) -> None:
    bus, plans, endpoint = mesh
    with (
        zenoh.open(_config("loopback", "uav-2", keys, connect=[endpoint])) as uav2,
        zenoh.open(_config("loopback", "gcs", keys, connect=[endpoint])) as gcs,
    ):
        uav2.put(state_key(SWARM, 3), encode_state(_state(3, 1)))  # as UAV 3: refused
        uav2.put(formation_key(SWARM), b"a plan from uav-2")  # refused: not the gcs
        uav2.put(state_key(SWARM, 2), encode_state(_state(2, 1)))  # its own: taken
        _until(lambda: 2 in bus.latest(), "UAV 2's own state")
        assert set(bus.latest()) == {2}
        gcs.put(formation_key(SWARM), b"the gcs's plan")
        _until(lambda: bool(plans), "the ground station's plan")
        assert plans == [b"the gcs's plan"]
        c = bus.counters()
        assert c.states_accepted == 1 and c.states_dropped == 0  # refused before the bus


@pytest.mark.parametrize("cert", [False, True], ids=["no certificate", "another CA"])
def test_a_stranger_cannot_connect(
    mesh: tuple[SwarmBus, list[bytes], str], keys: Path, foreign_keys: Path, cert: bool
) -> None:
    bus, _, endpoint = mesh
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        with zenoh.open(_stranger("loopback", foreign_keys if cert else keys, endpoint, cert=cert)):
            pass
    # a member with a certificate from the swarm's CA connects at once
    with zenoh.open(_stranger("loopback", keys, endpoint, cert=True)) as member:
        member.put(state_key(SWARM, 3), encode_state(_state(3, 1)))
        _until(lambda: 3 in bus.latest(), "UAV 3's state")
    assert bus.counters().states_accepted == 1


def test_through_a_router_the_same_rules_hold(keys: Path, port: int) -> None:
    endpoint = f"tls/localhost:{port}"  # the router's certificate names localhost
    router = _config("router", "router", keys, listen=[f"tls/127.0.0.1:{port}"])
    plans: list[bytes] = []
    with zenoh.open(router):
        client = _config("client", "uav-1", keys, connect=[endpoint])
        with SwarmBus(SWARM, 1, client) as bus:
            bus.on_formation(plans.append)
            with (
                zenoh.open(_config("client", "uav-2", keys, connect=[endpoint])) as uav2,
                zenoh.open(_config("client", "gcs", keys, connect=[endpoint])) as gcs,
            ):
                uav2.put(state_key(SWARM, 3), encode_state(_state(3, 1)))
                uav2.put(formation_key(SWARM), b"a plan from uav-2")
                uav2.put(state_key(SWARM, 2), encode_state(_state(2, 1)))
                _until(lambda: 2 in bus.latest(), "UAV 2's state through the router")
                assert set(bus.latest()) == {2}
                gcs.put(formation_key(SWARM), b"the gcs's plan")
                _until(lambda: bool(plans), "the plan through the router")
                assert plans == [b"the gcs's plan"]
