"""Output files written whole or not at all: `swarm_companion.files.replaced`, which the
ground station's files use too."""

from __future__ import annotations

from swarm_companion.files import replaced

__all__ = ["replaced"]
