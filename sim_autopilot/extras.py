"""Which optional extras of the distribution are installed, checked before a command starts.

`pip install uav-swarm-companion` gives the companion and the ground station only; the
simulator and the harness need the ``sim`` extra, plots the ``plot`` extra and the JSBSim
reference of the benchmark the ``bench`` extra. A command that needs one calls
`missing_extra` first and stops with one line naming the extra, instead of failing with a
traceback (or, worse, after minutes of flight).
"""

from __future__ import annotations

import importlib.util

DISTRIBUTION = "uav-swarm-companion"

EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("numba", "scipy", "tqdm"),
    "plot": ("matplotlib",),
    "bench": ("jsbsim",),
    "cluster": ("distributed",),
}
"""Each extra and the modules it provides."""


def missing_extra(extra: str, what: str) -> str | None:
    """None if the extra's modules import; else the one-line message for `what` (an option or
    a command) naming the missing modules and the install command."""
    missing = [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]
    if not missing:
        return None
    return (
        f"{what} needs the {extra!r} extra ({', '.join(missing)} not installed):"
        f" pip install '{DISTRIBUTION}[{extra}]'"
    )
