"""The bare subscriber of `measure_cross_process_hop`: it answers each Zenoh sample with a datagram.

Run as ``python -m swarm_companion.bench.echo_subscriber ZENOH_PORT UDP_PORT CPU``: it connects
to the benchmark's Zenoh session on ``tcp/127.0.0.1:ZENOH_PORT``, subscribes to ``bench/xhop``
with its callback on Zenoh's receive thread (as the daemon takes its states), sends one UDP
datagram to ``127.0.0.1:UDP_PORT`` for each sample, prints ``ready`` once subscribed, and ends
when its standard input closes. ``CPU`` >= 0 pins it to that CPU, as ``swarm-companion --cpu``
pins the daemon, so the two are measured on the same terms; -1 leaves it free.
"""

from __future__ import annotations

import socket
import sys
from collections.abc import Sequence

import zenoh

from swarm_companion.bus import keep_thread_state
from swarm_companion.cli import pin_to_cpu
from swarm_companion.zenoh_config import make_config


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    zport, uport, cpu = (int(a) for a in args)
    if cpu >= 0:
        pin_to_cpu(cpu)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:

        def answer(_sample: zenoh.Sample) -> None:
            keep_thread_state()  # as the daemon's callbacks do
            sock.sendto(b"x", ("127.0.0.1", uport))

        with zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{zport}"])) as session:
            sub = session.declare_subscriber(
                "bench/xhop", zenoh.handlers.Callback(answer, indirect=False)
            )
            print("ready", flush=True)
            sys.stdin.read()
            sub.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
