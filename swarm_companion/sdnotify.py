"""systemd's notification protocol (sd_notify): READY, the watchdog, STOPPING, STATUS.

Under a unit with ``Type=notify`` systemd sets ``NOTIFY_SOCKET`` (a Unix datagram socket; a
name starting with ``@`` is in the abstract namespace) and, with ``WatchdogSec=``,
``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, the process it is meant for). A service writes lines
such as ``READY=1`` and ``WATCHDOG=1`` there; a watchdog that goes silent for
``WATCHDOG_USEC`` makes systemd kill and restart the service. The protocol is those few lines
(the sd_notify(3) manual page), so it is written here rather than taken from a library that
would need libsystemd's headers to build. Outside systemd every call does nothing.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

__all__ = ["Notifier"]

log = logging.getLogger("swarm_companion.sdnotify")


class Notifier:
    """Tells systemd how the service is doing; a no-op without ``NOTIFY_SOCKET``.

    `watchdog` may be called as often as one likes (each loop cycle): it writes at most every
    half watchdog interval, as sd_watchdog_enabled(3) advises. A failed write is logged once,
    never raised: the service's work goes on, and systemd's watchdog will tell.
    """

    def __init__(
        self,
        environ: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        env = os.environ if environ is None else environ
        self._clock = clock
        self._address: str | bytes | None = None
        self._failed = False
        target = env.get("NOTIFY_SOCKET", "")
        if target:
            self._address = b"\0" + target[1:].encode() if target.startswith("@") else target
        self.watchdog_s: float | None = None  # the interval systemd asked for (None: none)
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6
        self._next_ping = -float("inf")

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, *lines: str) -> None:
        """Send ``lines`` as one datagram, on a socket of its own (as sd_notify(3) does: a
        few a second at most, and nothing held open between them)."""
        if self._address is None:
            return
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
                sock.sendto("\n".join(lines).encode(), self._address)
        except OSError as e:
            if not self._failed:
                self._failed = True
                log.warning("systemd notification to %r failed: %s", self._address, e)

    def ready(self, status: str = "") -> None:
        self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def watchdog(self) -> None:
        if self.watchdog_s is None:
            return
        now = self._clock()
        if now >= self._next_ping:
            self._next_ping = now + 0.5 * self.watchdog_s
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")
