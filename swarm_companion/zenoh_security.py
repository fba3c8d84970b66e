"""Zenoh with mutual TLS and access control: who may join the swarm, and what each may say.

Every member has a certificate signed by the swarm's CA (``deploy/zenoh/make-certs.sh``); its
common name is its identity: ``uav-N`` for UAV N, ``gcs`` for the ground station, ``router``
for a ``zenohd`` the vehicles are clients of. With ``enable_mtls`` both ends of every link
prove theirs, so a node without a certificate from the CA cannot open a link at all.

Zenoh's access control (``access_control`` in the configuration, Zenoh >= 1.0; the liveliness
message kinds used below are in the releases this project is tested with, 1.10) then filters
each message by the common name of the link it crosses, deny by default:

- UAV N may put (and delete) only under ``swarm/<swarm>/uav/N/**`` and declare only the
  liveliness token ``swarm/<swarm>/uav/N``;
- only the ground station may put formations and commands, declare the formation queryable
  and answer its queries;
- every member may subscribe to anything of the swarm's, watch liveliness and ask for the
  formation.

Who enforces it depends on the layout. On a radio mesh of peers every node checks what comes in
(``ingress``) against the certificate of the link it came by, and lets out (``egress``) only
its own keys: `member_acl`. With a router, every message crosses it, so the router checks both
directions (`router_acl`) and the clients need no rules of their own: all they hear comes by
the router's link.

`secure_config` writes a whole configuration for one node: ``swarm-gcs zenoh-config`` prints
it. The keys directory holds ``ca.pem`` and the node's ``<identity>.pem`` and
``<identity>.key``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "LAYOUTS",
    "Layout",
    "member_acl",
    "parse_identity",
    "router_acl",
    "secure_config",
    "tls_section",
]

Layout = Literal["mesh", "loopback", "client", "router"]
LAYOUTS: tuple[Layout, ...] = ("mesh", "loopback", "client", "router")
GCS = "gcs"
ROUTER = "router"
DEFAULT_PORT = 7447
_IDENTITY = re.compile(r"^(uav-([1-9][0-9]{0,4})|gcs|router)$")

_SUBSCRIBE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_OWN = ["put", "delete", "liveliness_token"]
_GCS_SAYS = ["put", "delete"]
_FORMATION_SERVICE = ["declare_queryable", "reply"]


def parse_identity(text: str) -> str:
    """``uav-N`` (N in 1..65535), ``gcs`` or ``router``; ValueError naming anything else."""
    m = _IDENTITY.match(text)
    if m is None or (m.group(2) is not None and not 1 <= int(m.group(2)) <= 65535):
        raise ValueError(f"identity must be uav-N (N = 1..65535), gcs or router, got {text!r}")
    return text


def _uav_keys(swarm: str, uav_id: int) -> list[str]:
    return [f"swarm/{swarm}/uav/{uav_id}/**", f"swarm/{swarm}/uav/{uav_id}"]


def _gcs_keys(swarm: str) -> list[str]:
    return [f"swarm/{swarm}/formation", f"swarm/{swarm}/cmd"]


def _check(swarm: str, uav_ids: Sequence[int]) -> None:
    if not swarm or any(c in swarm for c in "/*$?#"):
        raise ValueError(f"swarm name must be one key chunk (no / * $ ? #), got {swarm!r}")
    if not uav_ids:
        raise ValueError("at least one UAV id is needed")
    bad = [u for u in uav_ids if not 1 <= u <= 65535]
    if bad:
        raise ValueError(f"UAV ids must be 1..65535, got {bad}")
    if len(set(uav_ids)) != len(uav_ids):
        raise ValueError(f"UAV ids repeat: {list(uav_ids)}")


def _acl(rules: list[dict[str, Any]], policies: list[tuple[str, list[str]]]) -> dict[str, Any]:
    subjects: list[dict[str, Any]] = []
    for subject, _ in policies:
        if subject == "member":
            subjects.append({"id": "member"})  # any node on a link: mTLS let only members in
        else:
            subjects.append({"id": subject, "cert_common_names": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": [{"rules": r, "subjects": [s]} for s, r in policies],
    }


def _shared_rules(swarm: str) -> list[dict[str, Any]]:
    """What every member may do, on every layout: subscribe, and ask for the formation."""
    return [
        {"id": "subscribe", "permission": "allow", "messages": _SUBSCRIBE,
         "key_exprs": [f"swarm/{swarm}/**"]},
        {"id": "ask-formation", "permission": "allow", "messages": ["query"],
         "key_exprs": [f"swarm/{swarm}/formation"]},
    ]  # fmt: skip


def _from_gcs_rules(swarm: str) -> list[dict[str, Any]]:
    """What comes in from the ground station: the plan and commands, the formation service."""
    return [
        {"id": "from-gcs", "permission": "allow", "flows": ["ingress"],
         "messages": _GCS_SAYS, "key_exprs": _gcs_keys(swarm)},
        {"id": "from-gcs-formation", "permission": "allow", "flows": ["ingress"],
         "messages": _FORMATION_SERVICE, "key_exprs": [f"swarm/{swarm}/formation"]},
    ]  # fmt: skip


_FROM_GCS = ["from-gcs", "from-gcs-formation"]


def _from_uav_rule(swarm: str, uav_id: int) -> dict[str, Any]:
    """What comes in from UAV ``uav_id``: its own keys only."""
    return {"id": f"from-uav-{uav_id}", "permission": "allow", "flows": ["ingress"],
            "messages": _OWN, "key_exprs": _uav_keys(swarm, uav_id)}  # fmt: skip


def member_acl(swarm: str, uav_ids: Sequence[int], identity: str) -> dict[str, Any]:
    """The ``access_control`` section of a peer (a UAV's companion or the ground station)."""
    _check(swarm, uav_ids)
    identity = parse_identity(identity)
    if identity == ROUTER:
        raise ValueError("a router's rules are router_acl's")
    rules = _shared_rules(swarm)
    member_rules = ["subscribe", "ask-formation", "say-own"]
    if identity == GCS:
        rules += [
            {"id": "say-own", "permission": "allow", "flows": ["egress"],
             "messages": _GCS_SAYS, "key_exprs": _gcs_keys(swarm)},
            {"id": "serve-formation", "permission": "allow", "flows": ["egress"],
             "messages": _FORMATION_SERVICE, "key_exprs": [f"swarm/{swarm}/formation"]},
        ]  # fmt: skip
        member_rules.append("serve-formation")
    else:
        own = int(identity.removeprefix("uav-"))
        rules.append(
            {"id": "say-own", "permission": "allow", "flows": ["egress"], "messages": _OWN,
             "key_exprs": _uav_keys(swarm, own)}
        )  # fmt: skip
    policies: list[tuple[str, list[str]]] = [("member", member_rules)]
    for uid in uav_ids:
        if f"uav-{uid}" != identity:  # (its own keys never come in)
            rules.append(_from_uav_rule(swarm, uid))
            policies.append((f"uav-{uid}", [f"from-uav-{uid}"]))
    if identity != GCS:
        rules += _from_gcs_rules(swarm)
        policies.append((GCS, _FROM_GCS))
    return _acl(rules, policies)


def router_acl(swarm: str, uav_ids: Sequence[int]) -> dict[str, Any]:
    """The ``access_control`` section of the router the vehicles and the ground station are
    clients of: what comes in is checked against the sender's certificate; what goes out may
    be anything of the swarm's (it was checked on the way in)."""
    _check(swarm, uav_ids)
    rules = _shared_rules(swarm)
    rules.append(
        {"id": "relay", "permission": "allow", "flows": ["egress"],
         "messages": [*_OWN, *_FORMATION_SERVICE], "key_exprs": [f"swarm/{swarm}/**"]}
    )  # fmt: skip
    rules += _from_gcs_rules(swarm)
    policies: list[tuple[str, list[str]]] = [
        ("member", ["subscribe", "ask-formation", "relay"]),
        (GCS, _FROM_GCS),
    ]
    for uid in uav_ids:
        rules.append(_from_uav_rule(swarm, uid))
        policies.append((f"uav-{uid}", [f"from-uav-{uid}"]))
    return _acl(rules, policies)


def tls_section(keys_dir: str | Path, identity: str, *, listen: bool, connect: bool,
                verify_name: bool) -> dict[str, Any]:  # fmt: skip
    """``transport/link/tls`` for ``identity``: the CA, its own pair on the sides it uses,
    mutual TLS on. ``verify_name``: check the server's name against its certificate (a router
    has a stable name; mesh peers are reached by address, trusted by the CA's signature)."""
    d = Path(keys_dir)
    pem, key = str(d / f"{identity}.pem"), str(d / f"{identity}.key")
    out: dict[str, Any] = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True}
    if listen:
        out |= {"listen_certificate": pem, "listen_private_key": key}
    if connect:
        out |= {"connect_certificate": pem, "connect_private_key": key}
        out["verify_name_on_connect"] = verify_name
    return out


def secure_config(
    layout: Layout,
    swarm: str,
    uav_ids: Sequence[int],
    identity: str,
    keys_dir: str | Path,
    *,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    interface: str = "auto",
) -> dict[str, Any]:
    """A whole Zenoh configuration for ``identity`` in ``layout`` (a dict to write as JSON5).

    - ``mesh``: a peer on a radio mesh, finding the others by multicast scouting on
      ``interface``, listening on ``tls/0.0.0.0:7447`` unless ``listen`` says otherwise;
    - ``loopback``: a peer with exactly the ``listen`` and ``connect`` endpoints given (SITL,
      tests), connecting as the peers it names come up;
    - ``client``: a client of the router at ``connect`` (its name is checked against its
      certificate);
    - ``router``: the router, listening on ``listen`` (``tls/0.0.0.0:7447``).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    identity = parse_identity(identity)
    if (identity == ROUTER) != (layout == "router"):
        raise ValueError(f"a {layout} configuration is not for identity {identity!r}")
    listen_list = list(listen)
    connect_list = list(connect)
    for e in (*listen_list, *connect_list):
        if not e.startswith("tls/"):
            raise ValueError(f"endpoint {e!r}: a secure configuration takes tls/ endpoints only")
    if layout in ("mesh", "router") and not listen_list:
        listen_list = [f"tls/0.0.0.0:{DEFAULT_PORT}"]
    if layout == "client" and not connect_list:
        raise ValueError("a client configuration needs the router's --connect endpoint")
    conf: dict[str, Any] = {
        "mode": {"mesh": "peer", "loopback": "peer", "client": "client", "router": "router"}[
            layout
        ],
        "listen": {"endpoints": listen_list},
        "connect": {"endpoints": connect_list},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": layout == "mesh"}},
    }
    if layout == "mesh":
        conf["scouting"]["multicast"] = {
            "enabled": True,
            "interface": interface,
            "address": "224.0.0.224:7446",
            "autoconnect": {"peer": ["router", "peer"]},
            "ttl": 1,
        }
        conf["listen"]["exit_on_failure"] = True
    conf["transport"] = {
        "link": {
            "tls": tls_section(
                keys_dir,
                identity,
                listen=bool(listen_list) or layout == "mesh",
                connect=layout != "router",
                verify_name=layout == "client",
            ),
            "tx": {"lease": 3000, "keep_alive": 4},
        }
    }
    if layout == "router":
        conf["access_control"] = router_acl(swarm, uav_ids)
    elif layout != "client":
        conf["access_control"] = member_acl(swarm, uav_ids, identity)
    return conf
