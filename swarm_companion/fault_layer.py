"""The companion's own fault layer: packet loss with bursts, and a partition, injected where the
daemon takes in and sends out its traffic (Zenoh states, MAVLink frames), for tests and
studies of a swarm on a poor link. `tc netem` needs root and a kernel that has it; this needs
neither, and is seeded, so a run can be repeated.

Loss follows the two-state Gilbert-Elliott model with every packet lost in the bad state and
none in the good one. Given the mean loss rate ``p`` and the mean burst length ``b`` (packets
lost in a row, >= 1), a packet in the good state is followed by a bad one with probability
``p / (b (1 - p))`` and a packet in the bad state by a good one with probability ``1 / b``, so
that the stationary share of bad packets is ``p`` and bursts are geometric with mean ``b``.
``b = 1`` is independent loss at rate ``p``; ``b`` must be at least ``p / (1 - p)`` (one packet at
least gets through between two bursts).

Zenoh loss is drawn where states arrive, on each link (each sending peer) apart: a state from
A reaches B with the loss of the link A to B once, and B may get a state C does not, as each
receiver of a radio broadcast misses packets of its own. (Drawn at the sender as well, a
20 % loss would lose 1 - 0.8² = 36 % end to end.) MAVLink loss is drawn on each direction of
the one link to the autopilot: setpoints out, telemetry in.

A partition drops everything on the Zenoh side, both ways, while it lasts (the daemon turns it
on at SIGUSR1 and off at SIGUSR2): the UAV's links are cut, its Zenoh session stays open.
"""

from __future__ import annotations

import math
import random
import re
import threading
from dataclasses import dataclass

_SPEC = re.compile(r"^\s*([^:]+?)\s*(?::\s*(.+?)\s*)?$")


@dataclass(frozen=True)
class LossSpec:
    """A mean loss rate in [0, 1) and a mean burst length >= 1 (packets)."""

    rate: float
    burst: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0.0 <= self.rate < 1.0):
            raise ValueError(f"loss rate must be within [0, 1), got {self.rate!r}")
        if not (math.isfinite(self.burst) and self.burst >= 1.0):
            raise ValueError(f"mean burst length must be >= 1 packet, got {self.burst!r}")
        if self.rate > 0.0 and self.burst < self.rate / (1.0 - self.rate) - 1e-12:
            # between two bursts at least one packet gets through: b >= p / (1 - p)
            raise ValueError(
                f"a loss rate of {self.rate:g} needs bursts of at least "
                f"{self.rate / (1.0 - self.rate):.3g} packets on the mean, got {self.burst:g}"
            )


def parse_loss(text: str) -> LossSpec:
    """``P`` or ``P:BURST`` (``0.2:3``: 20 % of packets lost, in bursts of 3 on the mean)."""
    m = _SPEC.match(text)
    if m is None:
        raise ValueError(f"expected P or P:BURST (e.g. 0.2:3), got {text!r}")
    try:
        rate = float(m.group(1))
        burst = float(m.group(2)) if m.group(2) is not None else 1.0
    except ValueError:
        raise ValueError(f"expected P or P:BURST with numbers (e.g. 0.2:3), got {text!r}") from None
    return LossSpec(rate, burst)


class LossModel:
    """One direction of one link: `drop()` says whether the next packet is lost."""

    def __init__(self, spec: LossSpec, seed: int | str | None = None) -> None:
        self.spec = spec
        self._rng = random.Random(seed)
        p, b = spec.rate, spec.burst
        self._enter_bad = p / (b * (1.0 - p)) if p > 0.0 else 0.0
        self._leave_bad = 1.0 / b
        # start in the stationary distribution
        self._bad = self._rng.random() < p
        self.packets = 0
        self.dropped = 0

    def drop(self) -> bool:
        self.packets += 1
        if self._bad:
            lost = True
            if self._rng.random() < self._leave_bad:
                self._bad = False
        else:
            lost = False
            if self._rng.random() < self._enter_bad:
                self._bad = True
        if lost:
            self.dropped += 1
        return lost


class FaultLayer:
    """The daemon's four directions (Zenoh in and out, MAVLink in and out) and the partition.

    Each direction has its own stream of random numbers, from ``seed`` and the direction, so a
    run repeats; a direction without a `LossSpec` loses nothing. Thread-safe: the MAVLink
    reader, the loop and a signal handler call it.
    """

    DIRECTIONS = ("zenoh_in", "zenoh_out", "mavlink_in", "mavlink_out")

    def __init__(
        self,
        zenoh: LossSpec | None = None,
        mavlink: LossSpec | None = None,
        seed: int = 0,
    ) -> None:
        self._lock = threading.Lock()
        self._partitioned = threading.Event()
        self.partitions = 0  # how many times a partition began
        self.partition_dropped = 0  # Zenoh packets dropped by a partition
        self._seed = seed
        self._specs: dict[str, LossSpec | None] = {
            "zenoh_in": zenoh,
            "zenoh_out": None,  # Zenoh loss is drawn on arrival, per link (module docstring)
            "mavlink_in": mavlink,
            "mavlink_out": mavlink,
        }
        # a loss model per direction and link (None: the one MAVLink link), made when first used
        self._models: dict[tuple[str, int | None], LossModel] = {}
        self._dropped = dict.fromkeys(self.DIRECTIONS, 0)

    def partition(self, on: bool) -> None:
        """Cut (True) or restore (False) the Zenoh side, both ways. Safe in a signal handler."""
        if on and not self._partitioned.is_set():
            self.partitions += 1
        (self._partitioned.set if on else self._partitioned.clear)()

    @property
    def partitioned(self) -> bool:
        return self._partitioned.is_set()

    def drop(self, direction: str, link: int | None = None) -> bool:
        """Whether the next packet in ``direction`` is lost; ``link`` the sending peer's id
        for ``zenoh_in`` (each link its own loss stream, seeded by the layer's seed, the
        direction and the link, so that a link's losses do not depend on the others' traffic)."""
        if direction.startswith("zenoh") and self._partitioned.is_set():
            with self._lock:
                self.partition_dropped += 1
            return True
        spec = self._specs[direction]
        if spec is None or spec.rate == 0.0:
            return False
        with self._lock:
            model = self._models.get((direction, link))
            if model is None:
                key = f"{self._seed}:{direction}:{link}"
                model = self._models[direction, link] = LossModel(spec, key)
            lost = model.drop()
            if lost:
                self._dropped[direction] += 1
            return lost

    def counters(self) -> dict[str, int]:
        """Packets dropped by loss per direction (all links), and the partition's."""
        with self._lock:
            out = {"partitions": self.partitions, "partition_dropped": self.partition_dropped}
            for name in self.DIRECTIONS:
                out[f"{name}_dropped"] = self._dropped[name]
            return out
