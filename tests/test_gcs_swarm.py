"""swarm-gcs swarm commands against a stand-in bus: confirmation by mode, status rows."""

from __future__ import annotations

import json

import pytest

from swarm_companion.gcs import swarm as gcs_swarm
from swarm_companion.modes import SwarmCommand
from swarm_companion.state import Role, StatusMessage


class FakeBus:
    """The part of SwarmBus the commands use; the 'companions' switch modes after N puts."""

    swarm = "alpha"

    def __init__(self, roles: dict[int, Role], mode_after: dict[int, tuple[int, int]]) -> None:
        self.roles = roles
        self.mode_after = mode_after  # uav -> (puts needed, mode then)
        self.puts: list[bytes] = []
        self.now = 100.0  # the fake clock: only waiting moves it

    def publish_cmd(self, data: bytes) -> None:
        self.puts.append(data)

    def latest_status(self) -> dict[int, tuple[StatusMessage, float]]:
        out = {}
        for uid, role in self.roles.items():
            need, mode = self.mode_after[uid]
            m = mode if len(self.puts) >= need else 7
            out[uid] = (
                StatusMessage(uid, 1, 10.0, role, 1 if role is Role.FOLLOWER else None, 0.5, m),
                self.now,
            )
        return out

    def latest(self) -> dict[int, tuple[object, float]]:
        return {uid: (None, self.now - 0.25) for uid in self.roles}

    def wait_for_update(self, timeout_s: float) -> bool:
        self.now += timeout_s  # nothing arrives: the whole wait passes
        return False

    def clock(self) -> float:
        return self.now

    def send(self, cmd: SwarmCommand, timeout_s: float) -> dict[int, str]:
        """`send_command` to UAVs 1 and 2 on this fake's clock."""
        return gcs_swarm.send_command(
            self,  # type: ignore[arg-type]
            cmd,
            timeout_s,
            expect=frozenset({1, 2}),
            clock=self.clock,
        )


def test_start_is_confirmed_when_leader_auto_and_followers_guided() -> None:
    bus = FakeBus({1: Role.LEADER, 2: Role.FOLLOWER}, {1: (1, 10), 2: (1, 15)})
    pending = bus.send(SwarmCommand.START, 2.0)
    assert pending == {}
    assert bus.puts == [b"start"]


def test_hold_reports_the_uav_that_did_not_get_there() -> None:
    bus = FakeBus({1: Role.LEADER, 2: Role.FOLLOWER}, {1: (1, 12), 2: (10**6, 12)})
    pending = bus.send(SwarmCommand.HOLD, 1.2)
    assert pending == {2: "CRUISE"}
    assert (
        set(bus.puts) == {b"hold"} and len(bus.puts) == 2
    )  # repeated once a second until confirmed


def test_no_companion_is_exit_3() -> None:
    bus = FakeBus({}, {})
    with pytest.raises(gcs_swarm.GcsError) as e:
        gcs_swarm.send_command(bus, SwarmCommand.RTL, 0.1, expect=frozenset())  # type: ignore[arg-type]
    assert e.value.status == 3


def test_status_rows_and_table() -> None:
    bus = FakeBus({1: Role.LEADER, 2: Role.FOLLOWER}, {1: (0, 10), 2: (0, 15)})
    rows = gcs_swarm.status_rows(bus, now_s=100.0)  # type: ignore[arg-type]
    assert rows == [
        {
            "id": 1,
            "role": "leader",
            "frontal_id": None,
            "mode": "AUTO",
            "slot_error_m": 0.5,
            "link_age_s": 0.25,
            "setpoints_tx": 0,
            "peers_alive": 0,
        },
        {
            "id": 2,
            "role": "follower",
            "frontal_id": 1,
            "mode": "GUIDED",
            "slot_error_m": 0.5,
            "link_age_s": 0.25,
            "setpoints_tx": 0,
            "peers_alive": 0,
        },
    ]
    json.dumps(rows)  # script-friendly
    table = gcs_swarm.format_table(rows).splitlines()
    assert table[0].split() == [
        "id",
        "role",
        "frontal",
        "mode",
        "slot",
        "err",
        "m",
        "link",
        "age",
        "s",
    ]
    assert table[2].split() == ["2", "follower", "1", "GUIDED", "0.50", "0.25"]
