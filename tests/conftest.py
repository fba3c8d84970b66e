"""Shared fixtures: free loopback ports, MAVLink 2 for every pymavlink import."""

from __future__ import annotations

import os
import socket
from collections.abc import Callable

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
