"""`swarm-companion echo`: print the swarm's live vehicle states, one line each.

Like ``ros2 topic echo``: it joins the swarm as an observer (no liveliness token, publishes
nothing) and prints a line per received state::

    uav=2 seq=1532 t=30.640 lat=47.3977420 lon=8.5455940 alt=500.12 spd=20.01 crs=090.0

``t`` is the source autopilot's time [s], ``alt`` metres AMSL, ``spd`` horizontal ground speed
[m/s], ``crs`` course over ground [deg from true north]. Presence changes print as comment
lines (``# uav 2 alive`` / ``# uav 2 gone``). The bus keeps only each vehicle's newest state,
so if several states of one vehicle arrive before the printer wakes, it prints the newest and
appends ``skipped=N`` for the ones it never saw.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping
from typing import TextIO

from swarm_companion.bus import SwarmBus
from swarm_companion.state import SEQ_MODULUS, VehicleState, seq_newer
from swarm_companion.zenoh_config import ConfigSource


def format_state_line(s: VehicleState, skipped: int = 0) -> str:
    """One echo line for a state; ``skipped`` states of that vehicle were never printed."""
    line = (
        f"uav={s.uav_id} seq={s.seq} t={s.time_s:.3f} lat={s.lat_deg:.7f} "
        f"lon={s.lon_deg:.7f} alt={s.alt_m:.2f} spd={s.ground_speed_mps:.2f} "
        f"crs={s.course_deg:05.1f}"
    )
    return f"{line} skipped={skipped}" if skipped > 0 else line


class EchoCursor:
    """Remembers the last printed sequence number per vehicle; pure, no I/O."""

    def __init__(self) -> None:
        self._last_seq: dict[int, int] = {}

    def new_states(
        self, snapshot: Mapping[int, tuple[VehicleState, float]]
    ) -> list[tuple[VehicleState, int]]:
        """States in ``snapshot`` not printed yet, by uav id, each with its skipped count."""
        out: list[tuple[VehicleState, int]] = []
        for uid in sorted(snapshot):
            s = snapshot[uid][0]
            last = self._last_seq.get(uid)
            if last is not None and s.seq == last:
                continue
            skipped = 0
            if last is not None and seq_newer(s.seq, last):
                skipped = (s.seq - last) % SEQ_MODULUS - 1
            self._last_seq[uid] = s.seq
            out.append((s, skipped))
        return out


def run_echo(
    swarm: str,
    config: ConfigSource = None,
    out: TextIO = sys.stdout,
    count: int | None = None,
    timeout_s: float | None = None,
    *,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Print swarm states to ``out`` until ``count`` lines, ``timeout_s`` seconds, or Ctrl-C.

    Returns the number of state lines printed. ``config`` is a Zenoh config, a JSON5 file
    path, or None for Zenoh's defaults (peer mode, multicast scouting).
    """
    if count is not None and count < 1:
        raise ValueError(f"count must be ≥ 1, got {count}")
    if timeout_s is not None and not timeout_s > 0.0:
        raise ValueError(f"timeout_s must be positive, got {timeout_s}")
    deadline = None if timeout_s is None else clock() + timeout_s
    printed = 0
    cursor = EchoCursor()
    with SwarmBus(swarm, None, config, clock=clock) as bus:
        try:
            while count is None or printed < count:
                wait_s = 0.25
                if deadline is not None:
                    wait_s = min(wait_s, deadline - clock())
                    if wait_s <= 0.0:
                        break
                bus.wait_for_update(wait_s)
                for uid, alive in bus.drain_presence():
                    out.write(f"# uav {uid} {'alive' if alive else 'gone'}\n")
                for s, skipped in cursor.new_states(bus.latest()):
                    out.write(format_state_line(s, skipped) + "\n")
                    printed += 1
                    if count is not None and printed >= count:
                        break
                out.flush()
        except (KeyboardInterrupt, BrokenPipeError):
            pass
    return printed
