"""The ground station's swarm commands over Zenoh: formation push, start/hold/rtl, live status.

    swarm-gcs formation FILE --swarm NAME [--duration-s S]   serve the plan (late joiners too)
    swarm-gcs start|hold|rtl --swarm NAME [--timeout-s T]     command every companion, confirm
    swarm-gcs status --swarm NAME [--once] [--json]           live table of the swarm

Zenoh options as for every command (`swarm_companion.zenoh_config`): --zenoh-config FILE, or
--zenoh-connect/--zenoh-listen LOCATOR (explicit endpoints, multicast scouting off). The functions below take an open
observer `SwarmBus`, so the SITL harness drives the swarm through the same code.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarm_companion.bus import SwarmBus
from swarm_companion.formation import Formation, FormationError, load
from swarm_companion.modes import SwarmCommand, command_target_modes, mode_name
from swarm_companion.state import Role
from swarm_companion.zenoh_config import add_zenoh_arguments, zenoh_config_from_args


class GcsError(RuntimeError):
    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    """``--swarm`` and the Zenoh flags every swarm command takes (`swarm_companion.zenoh_config`)."""
    p.add_argument("--swarm", required=True, help="swarm name (Zenoh key chunk)")
    add_zenoh_arguments(p)


def _open_bus(args: argparse.Namespace) -> SwarmBus:
    try:
        return SwarmBus(args.swarm, None, zenoh_config_from_args(args))
    except ValueError as e:
        raise GcsError(str(e), 2) from None


# --- library functions (used by the CLI and by swarm-sim) ----------------------------------------
def publish_formation(bus: SwarmBus, formation: Formation) -> None:
    """Serve the plan on swarm/<swarm>/formation (a put now, a queryable for late joiners)."""
    if formation.swarm != bus.swarm:
        raise GcsError(f"formation is for swarm {formation.swarm!r}, not {bus.swarm!r}", 2)
    bus.serve_formation(formation.to_bytes())


def wait_for_swarm(bus: SwarmBus, count: int | None, timeout_s: float) -> frozenset[int]:
    """Wait until `count` companions (or any, if None) report status; the ids seen."""
    end = time.monotonic() + timeout_s
    while True:
        seen = frozenset(bus.latest_status())
        if (count is None and seen) or (count is not None and len(seen) >= count):
            return seen
        if time.monotonic() >= end:
            return seen
        bus.wait_for_update(0.1)


def send_command(
    bus: SwarmBus,
    cmd: SwarmCommand,
    timeout_s: float,
    expect: frozenset[int] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> dict[int, str]:
    """Send a swarm command and wait until every companion's autopilot is in the mode it implies.

    Returns uav id -> mode name of those that did not get there (empty when all did). The
    command is put again every second of ``clock`` until confirmed or ``timeout_s`` passes.
    """
    ids = expect if expect is not None else wait_for_swarm(bus, None, min(timeout_s, 5.0))
    if not ids:
        raise GcsError(f"no companion of swarm {bus.swarm!r} reports: check the Zenoh endpoints", 3)
    end = clock() + timeout_s
    next_send = -math.inf
    while True:
        now = clock()
        if now >= next_send:  # repeat until confirmed: a put is lost if routes are still forming
            bus.publish_cmd(cmd.value.encode())
            next_send = now + 1.0
        pending = {}
        st = bus.latest_status()
        for uid in ids:
            entry = st.get(uid)
            if entry is None:
                pending[uid] = "no status"
                continue
            m = entry[0]
            if m.role not in (Role.LEADER, Role.FOLLOWER):
                pending[uid] = f"role {m.role.name.lower()}"
            elif m.mode not in command_target_modes(cmd, is_leader=m.role is Role.LEADER):
                pending[uid] = mode_name(m.mode)
        if not pending or now >= end:
            return pending
        bus.wait_for_update(0.1)


def status_rows(bus: SwarmBus, now_s: float | None = None) -> list[dict[str, Any]]:
    """One row per UAV: id, role, frontal, mode, slot error, link age (s since its last state)."""
    now = time.monotonic() if now_s is None else now_s
    states = bus.latest()
    rows = []
    for uid, (m, rx) in sorted(bus.latest_status().items()):
        st = states.get(uid)
        rows.append(
            {
                "id": uid,
                "role": m.role.name.lower(),
                "frontal_id": m.frontal_id,
                "mode": mode_name(m.mode),
                "slot_error_m": None if m.slot_error_m is None else round(m.slot_error_m, 2),
                "link_age_s": round(now - (st[1] if st is not None else rx), 3),
                "setpoints_tx": m.setpoints_tx,
                "peers_alive": m.peers_alive,
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    head = f"{'id':>4}  {'role':<9}{'frontal':>8}  {'mode':<8}{'slot err m':>11}{'link age s':>11}"
    lines = [head]
    for r in rows:
        err = "-" if r["slot_error_m"] is None else f"{r['slot_error_m']:.2f}"
        fr = "-" if r["frontal_id"] is None else str(r["frontal_id"])
        lines.append(
            f"{r['id']:>4}  {r['role']:<9}{fr:>8}  {r['mode']:<8}{err:>11}{r['link_age_s']:>11.2f}"
        )
    return "\n".join(lines)


# --- CLI -----------------------------------------------------------------------------------------
def configure_formation(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="formation TOML")
    add_zenoh_args(p)
    p.add_argument(
        "--duration-s", type=float, default=None, help="serve this long (default: until Ctrl-C)"
    )


def run_formation(args: argparse.Namespace) -> int:
    try:
        formation = load(args.file)
    except FormationError as e:
        raise GcsError(str(e), 2) from None
    with _open_bus(args) as bus:
        publish_formation(bus, formation)
        print(
            f"serving formation {args.file} ({len(formation.priority)} UAVs) on swarm/{bus.swarm}/formation"
        )
        sys.stdout.flush()
        end = math.inf if args.duration_s is None else time.monotonic() + args.duration_s
        while time.monotonic() < end:
            time.sleep(min(0.5, max(0.0, end - time.monotonic())))
    return 0


def configure_command(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p)
    p.add_argument(
        "--timeout-s", type=float, default=15.0, help="wait this long for every UAV's mode"
    )


def _run_command(cmd: SwarmCommand, args: argparse.Namespace) -> int:
    with _open_bus(args) as bus:
        pending = send_command(bus, cmd, args.timeout_s)
    if pending:
        detail = ", ".join(f"uav {u}: {m}" for u, m in sorted(pending.items()))
        raise GcsError(f"{cmd.value}: not confirmed within {args.timeout_s:g} s ({detail})", 1)
    print(f"{cmd.value}: confirmed by every companion")
    return 0


def run_start(args: argparse.Namespace) -> int:
    return _run_command(SwarmCommand.START, args)


def run_hold(args: argparse.Namespace) -> int:
    return _run_command(SwarmCommand.HOLD, args)


def run_rtl(args: argparse.Namespace) -> int:
    return _run_command(SwarmCommand.RTL, args)


def configure_status(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p)
    p.add_argument("--once", action="store_true", help="print one table (after --wait-s) and exit")
    p.add_argument("--json", action="store_true", help="JSON rows instead of a table")
    p.add_argument(
        "--wait-s", type=float, default=2.0, help="how long to gather statuses first, at most"
    )
    p.add_argument(
        "--count",
        type=int,
        default=None,
        metavar="N",
        help="gather until N companions report (within --wait-s; default: until the first)",
    )


def run_status(args: argparse.Namespace) -> int:
    with _open_bus(args) as bus:
        wait_for_swarm(bus, args.count, args.wait_s)
        while True:
            rows = status_rows(bus)
            if args.json:
                print(json.dumps(rows))
            else:
                if not args.once:
                    print("\x1b[2J\x1b[H", end="")
                print(format_table(rows))
            sys.stdout.flush()
            if args.once:
                return 0 if rows else 1
            time.sleep(1.0)
