"""Injected faults: what `swarm-sim sitl` does to a vehicle's processes (and `swarm-sim run` to
its in-process vehicles and companion cores), and when.

A fault names a UAV, a simulated time after START and, for a freeze or a partition, how long
it lasts:

- ``kill``: the UAV is lost: its autopilot and its companion are SIGKILLed at once (an
  aircraft that crashed or whose power failed). From then on the UAV is dead in the tracks and
  the metrics: not an obstacle, not a missing follower.
- ``kill_companion``: the companion process alone is SIGKILLed (a crashed daemon); the
  autopilot flies on and falls back by itself when its setpoints stop.
- ``restart_companion``: a new companion process is started for the UAV (after a kill).
- ``freeze``: the companion is stopped (SIGSTOP) for ``duration_s`` and then continued
  (SIGCONT): a hung computer, alive to its peers' transports but sending nothing.
- ``partition``: the companion's Zenoh links are cut for ``duration_s`` by its own fault layer
  (SIGUSR1, then SIGUSR2: `swarm_companion.fault_layer`): nothing in or out, the session open.

They come from a scenario's ``[[fault]]`` tables::

    [[fault]]
    kind = "kill"          # kill | kill_companion | restart_companion | freeze | partition
    uav = 3
    at_s = 40.0            # simulated s after START
    # duration_s = 10.0    # freeze and partition only

or from `swarm-sim sitl`'s flags (``--kill 3@40``, ``--freeze 2@30:10``, ``--partition
4@60:10``), which add to them.
Errors name where they are and why (`FaultError`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

FAULT_KINDS = ("kill", "kill_companion", "restart_companion", "freeze", "partition")
_LASTING = {"freeze": "thaw", "partition": "heal"}  # the kinds with a duration: their end
_ARG = re.compile(r"^\s*(\d+)\s*@\s*([^:]+?)\s*(?::\s*(.+?)\s*)?$")


class FaultError(ValueError):
    """A fault that cannot be injected; the message names where and why."""


@dataclass(frozen=True, order=True)
class Fault:
    at_s: float  # simulated s after START
    kind: str  # one of FAULT_KINDS
    uav: int
    duration_s: float = 0.0  # freeze and partition: how long it lasts

    def actions(self) -> list[tuple[float, str, int]]:
        """The harness's timed actions for this fault: (t_s, action, uav)."""
        if self.kind in _LASTING:
            return [
                (self.at_s, self.kind, self.uav),
                (self.at_s + self.duration_s, _LASTING[self.kind], self.uav),
            ]
        if self.kind == "restart_companion":
            return [(self.at_s, "start_companion", self.uav)]
        return [(self.at_s, self.kind, self.uav)]


def _time(where: str, name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise FaultError(f"{where}: {name} must be a number of seconds >= 0, got {v!r}")
    return float(v)


def make_fault(where: str, kind: str, uav: Any, at_s: Any, duration_s: Any = None) -> Fault:
    """One checked fault; ``where`` starts every error message."""
    if kind not in FAULT_KINDS:
        raise FaultError(f"{where}: kind must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    if isinstance(uav, bool) or not isinstance(uav, int) or not 1 <= uav <= 250:
        raise FaultError(f"{where}: uav must be a UAV id 1..250, got {uav!r}")
    t = _time(where, "at_s", at_s)
    if kind in _LASTING:
        if duration_s is None:
            raise FaultError(f"{where}: a {kind} needs duration_s (how long it lasts)")
        d = _time(where, "duration_s", duration_s)
        if d <= 0.0:
            raise FaultError(f"{where}: duration_s must be positive, got {duration_s!r}")
    elif duration_s is not None:
        raise FaultError(f"{where}: duration_s is for a freeze or a partition, not for {kind}")
    else:
        d = 0.0
    return Fault(t, kind, uav, d)


def fault_from_table(where: str, table: Any) -> Fault:
    """A scenario file's ``[[fault]]`` table."""
    if not isinstance(table, dict):
        raise FaultError(f"{where}: must be a table")
    for k in table:
        if k not in ("kind", "uav", "at_s", "duration_s"):
            raise FaultError(f"{where}: unknown key {k!r} (known: kind, uav, at_s, duration_s)")
    for k in ("kind", "uav", "at_s"):
        if k not in table:
            raise FaultError(f"{where}: {k} is missing")
    return make_fault(where, table["kind"], table["uav"], table["at_s"], table.get("duration_s"))


def parse_fault_arg(flag: str, kind: str, text: str) -> Fault:
    """A command-line fault: ``UAV@T`` (``UAV@T:DURATION`` for a freeze or a partition)."""
    m = _ARG.match(text)
    form = "UAV@T:DURATION" if kind in _LASTING else "UAV@T"
    if m is None:
        raise FaultError(
            f"{flag}: expected {form} (e.g. 3@40{':10' if kind in _LASTING else ''}), got {text!r}"
        )
    uav_s, t_s, d_s = m.groups()
    try:
        t = float(t_s)
        d = float(d_s) if d_s is not None else None
    except ValueError:
        raise FaultError(f"{flag}: expected {form} with numbers, got {text!r}") from None
    if kind not in _LASTING and d is not None:
        raise FaultError(
            f"{flag}: expected {form}, got {text!r} (a duration is for --freeze and --partition)"
        )
    return make_fault(flag, kind, int(uav_s), t, d)


def check_faults(
    where: str, faults: Iterable[Fault], ids: Iterable[int], duration_s: float | None = None
) -> tuple[Fault, ...]:
    """The faults in time order, each on a UAV of the scenario and (given the run's duration)
    within it; a UAV killed is not faulted again after, except for a restarted companion."""
    out = tuple(sorted(faults))
    known = set(ids)
    lost: dict[int, float] = {}
    for f in out:
        if f.uav not in known:
            raise FaultError(f"{where}: {f.kind} of UAV {f.uav}: no such UAV (ids {sorted(known)})")
        if duration_s is not None and f.at_s >= duration_s:
            raise FaultError(
                f"{where}: {f.kind} of UAV {f.uav} at {f.at_s:g} s: after the run's end ({duration_s:g} s)"
            )
        if f.uav in lost:
            raise FaultError(
                f"{where}: {f.kind} of UAV {f.uav} at {f.at_s:g} s: it was killed at {lost[f.uav]:g} s"
            )
        if f.kind == "kill":
            lost[f.uav] = f.at_s
    return out


def killed_at(faults: Iterable[Fault]) -> Mapping[int, float]:
    """When each killed UAV was lost, s after START."""
    return {f.uav: f.at_s for f in faults if f.kind == "kill"}


def core_event(e: Mapping[str, Any]) -> tuple[str, str] | None:
    """A companion core's event (`swarm_companion.companion.CompanionCore.take_events`, or a
    daemon's event log line) as the report's ``(kind, detail)``: a peer's transition
    ``peer_alive`` or ``peer_lost``; a new place in the hierarchy ``reassigned``; the separation
    guard's ``guard_yield`` and ``guard_clear``; a follower that hears no one ``isolated``,
    ``fallback``, ``rejoined``; a UAV back from a loss taken to be in its slot ``settled``.
    None for a kind the report does not carry. Raises KeyError, ValueError or TypeError for
    a malformed event."""
    if e["kind"] == "peer":
        kind = f"peer_{e['to']}"
        detail = f"UAV {e['uav']} ({e['cause']})"
    elif e["kind"] == "assignment":
        kind = "reassigned"
        detail = f"{e['role']}, frontal {e['frontal_id']}, leader {e['leader_id']}"
    elif e["kind"] == "guard" and e["action"] == "yield":
        kind = "guard_yield"
        detail = (
            f"to UAV {e['threat']}, {e['sense']}: {float(e['closest_m']):.1f} m"
            f" predicted in {float(e['in_s']):.1f} s"
        )
    elif e["kind"] == "guard":
        kind = "guard_clear"
        detail = f"UAV {e['threat']}"
    elif e["kind"] == "isolated":
        kind = "isolated"
        detail = f"dead-reckoning UAV {e['frontal_id']}"
    elif e["kind"] == "fallback":
        kind = "fallback"
        detail = f"slot raised {float(e['raise_m']):g} m"
    elif e["kind"] == "rejoined":
        kind, detail = "rejoined", ""
    elif e["kind"] == "settled":
        kind = "settled"
        far = e["slot_distance_m"]
        where = "unheard" if far is None else f"{float(far):.1f} m from its slot"
        detail = (
            f"UAV {e['peer']} ({e['by']}: {where}, {float(e['after_s']):.1f} s after it came back)"
        )
    else:
        return None
    return kind, detail
