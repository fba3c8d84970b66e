"""Per-vehicle formation companion: Zenoh swarm bus, prioritized pure-pursuit guidance, MAVLink."""

__version__ = "0.1.0"
