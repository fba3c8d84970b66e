"""The setpoint stream as the simulated autopilot received it, for the swarm harness's report.

``sim-autopilot --setpoint-log FILE`` writes the simulated time (seconds since the autopilot's
boot, the clock of its ``time_boot_ms`` stamps) of every SET_ATTITUDE_TARGET it accepted, one
per line, line-buffered so a killed process loses nothing already received. The harness reads
it after the flight (`read_setpoint_log`) and measures the stream the autopilot saw: its
lowest rate over any second, its longest gap, its missed deadlines
(`sim_autopilot.swarm.metrics.setpoint_stats`), independently of what the companion says it sent.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import TextIO

import numpy as np


class SetpointLog:
    """An open setpoint log; `add` is the endpoint's ``on_setpoint`` hook. A context manager."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: TextIO | None = path.open("w", buffering=1, encoding="ascii")

    def add(self, t_s: float) -> None:
        if self._file is not None:
            self._file.write(f"{t_s:.3f}\n")

    def close(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.close()

    def __enter__(self) -> SetpointLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def read_setpoint_log(path: Path) -> np.ndarray:
    """The times of a setpoint log, s; ValueError naming the file and line of a bad entry.

    A last line cut short (the process killed mid-write) is left out.
    """
    text = path.read_text(encoding="ascii", errors="replace")
    lines = text.split("\n")
    if lines and not text.endswith("\n"):
        lines = lines[:-1]  # an unfinished last line
    out = np.empty(len(lines))
    n = 0
    for number, line in enumerate(lines, start=1):
        if not line:
            continue
        try:
            out[n] = float(line)
        except ValueError:
            raise ValueError(f"{path}:{number}: not a time in seconds: {line[:40]!r}") from None
        n += 1
    return out[:n]
