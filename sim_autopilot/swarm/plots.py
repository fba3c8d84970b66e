"""Plots of a formation flight, after the paper's Figs. 9-14: tracks in 3D and from above,
slot error and separation over time, and the control surfaces (Fig. 12)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from swarm_companion.formation import Formation
from swarm_companion.guidance import SlotFrame

from .files import replaced
from .metrics import Tracks, pair_distances, slot_errors


def save_png(fig: Any, path: Path) -> None:
    """Write matplotlib figure ``fig`` to ``path`` whole or not at all (a temp file renamed
    over it) and close the figure."""
    import matplotlib.pyplot as plt

    try:
        with replaced(path, "wb") as f:
            fig.savefig(f, format="png", dpi=110)
    finally:
        plt.close(fig)


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(
    tracks: Tracks, formation: Formation, report: dict[str, Any], out_dir: Path, name: str
) -> list[Path]:
    """Write `<name>_tracks.png` and `<name>_errors.png` into out_dir; returns the paths."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    east = tracks.pos_ned_m[..., 1]
    north = tracks.pos_ned_m[..., 0]
    alt = -tracks.pos_ned_m[..., 2]
    fig = plt.figure(figsize=(13, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    for i, uid in enumerate(tracks.ids):
        label = f"UAV {uid}" + (" (leader)" if uid == formation.leader_id else "")
        ax3.plot(east[i], north[i], alt[i], lw=1.0, label=label)
        ax2.plot(east[i], north[i], lw=1.0, label=label)
        ax2.plot(east[i, 0], north[i, 0], "o", ms=4, color=ax2.lines[-1].get_color())
        k0 = int(np.searchsorted(tracks.t_s, 0.0))
        if 0 < k0 < len(tracks.t_s):
            ax2.plot(east[i, k0], north[i, k0], "x", ms=5, color=ax2.lines[-1].get_color())
    ax3.set_xlabel("East (m)")
    ax3.set_ylabel("North (m)")
    ax3.set_zlabel("Altitude (m)")
    span_e = float(np.ptp(east)) or 1.0
    span_n = float(np.ptp(north)) or 1.0
    ax3.set_box_aspect((span_e, span_n, 0.35 * max(span_e, span_n)))  # altitude exaggerated
    ax3.set_title("tracks (altitude exaggerated)")
    ax2.set_xlabel("East (m)")
    ax2.set_ylabel("North (m)")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_title("top view (o = launch, x = START, ^ = end)")
    # the V at the end, as an inset marker set
    ax2.plot(east[:, -1], north[:, -1], "k^", ms=5, label="final V")
    ax2.legend(fontsize=7, loc="best")
    fig.suptitle(f"{name}: {len(tracks.ids)} UAVs, SITL")
    fig.tight_layout()
    p = out_dir / f"{name}_tracks.png"
    save_png(fig, p)
    paths.append(p)

    tracks = tracks.since(0.0)
    frame = SlotFrame(report["formation"].get("slot_frame", SlotFrame.HEADING.value))
    errs = slot_errors(tracks, formation, frame)
    _pairs, dist = pair_distances(tracks)
    servo = tracks.extra.get("servo_pwm")
    rows = 3 if servo is not None and np.any(servo) else 2
    fig, axes = plt.subplots(rows, 1, figsize=(10, 3.0 * rows), sharex=True)
    t = tracks.t_s
    for fid, e in errs.items():
        axes[0].semilogy(t, np.maximum(e, 1e-2), lw=1.0, label=f"UAV {fid}")
    conv = report.get("formation", {}).get("convergence_time_s")
    if conv is not None:
        axes[0].axvline(conv, color="k", ls="--", lw=0.8, label="converged")
    axes[0].axhline(5.0, color="r", ls=":", lw=0.8)
    axes[0].set_ylabel("slot error (m)")
    axes[0].legend(fontsize=7, ncol=3)
    if dist.size:
        axes[1].plot(t, dist.min(axis=0), lw=1.0, label="closest pair")
    axes[1].axhline(
        report.get("collision_radius_m", 3.0), color="r", ls=":", lw=0.8, label="collision radius"
    )
    near = float(report.get("near_miss_m", 10.0))
    axes[1].axhline(near, color="orange", ls=":", lw=0.8, label="near miss")
    axes[1].set_ylabel("min separation (m)")
    axes[1].legend(fontsize=7)
    if rows == 3 and servo is not None:
        # recorded as (aileron, elevator, rudder, throttle) from SERVO_OUTPUT_RAW (paper Fig. 12)
        for i, uid in enumerate(tracks.ids):
            axes[2].plot(t, servo[i, :, 1], lw=0.8, label=f"elevator {uid}")
        axes[2].set_ylabel("elevator PWM (µs)")
        axes[2].legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("time since START (simulated s)")
    fig.tight_layout()
    p = out_dir / f"{name}_errors.png"
    save_png(fig, p)
    paths.append(p)
    return paths
