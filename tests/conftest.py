"""Shared fixtures: free loopback ports, MAVLink 2 for every pymavlink import."""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterator

import pytest

os.environ.setdefault("MAVLINK20", "1")


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def free_udp_port() -> Callable[[], int]:
    """Call to get a UDP port on 127.0.0.1 that was free a moment ago."""
    return lambda: _free_port(socket.SOCK_DGRAM)


@pytest.fixture
def free_tcp_port() -> Callable[[], int]:
    """Call to get a TCP port on 127.0.0.1 that was free a moment ago."""
    return lambda: _free_port(socket.SOCK_STREAM)


@pytest.fixture
def dask_scheduler() -> Iterator[str]:
    """The address of a Dask LocalCluster on loopback (two single-thread worker processes,
    an OS-chosen port, no dashboard), closed after the test."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        scheduler_port=0,
        dashboard_address=None,
    ) as cluster:
        yield str(cluster.scheduler_address)
