"""A run's tracks beside its report, for `swarm-sim plot REPORT`.

`swarm-sim sitl` and `swarm-sim run` with ``--report FILE`` also write ``FILE``'s stem +
``.tracks.npz`` (numpy's compressed archive) and name it in the report (``tracks_file``):

- ``ids`` (N,) int; ``t_s`` (T,) s since START; ``pos_ned_m``, ``vel_ned_mps`` (N, T, 3);
  ``yaw_rad``, ``airspeed_mps``, ``mode`` (N, T); ``roll_rad``, ``pitch_rad`` (N, T) and
  ``alive`` (N, T) bool when the tracks have them (as `metrics.Tracks`);
- ``formation_toml``: the formation flown, as `Formation.to_toml` writes it;
- ``max_rate_hz``: the decimation: samples are kept at most this often (the first sample of
  every 1/max_rate_hz; default 10 Hz, enough for the plots, a tenth of a 50 Hz run's size).

`load_tracks` checks what it reads and raises `TrackFileError` naming the file and the field.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from swarm_companion.formation import Formation, FormationError, loads

from .files import replaced
from .metrics import Tracks

DEFAULT_MAX_RATE_HZ = 10.0
_REQUIRED = ("ids", "t_s", "pos_ned_m", "vel_ned_mps", "yaw_rad", "airspeed_mps", "mode")


class TrackFileError(ValueError):
    """A track file that cannot be read, or whose contents are not a run's tracks."""


def tracks_path(report_path: Path) -> Path:
    """Where the tracks of the report at ``report_path`` go: ``<stem>.tracks.npz`` beside it."""
    return report_path.with_name(report_path.stem + ".tracks.npz")


def decimate(t_s: np.ndarray, max_rate_hz: float) -> np.ndarray:
    """Indices of the samples kept: the first, then each first one at least 1/max_rate_hz after
    the last one kept."""
    if not (np.isfinite(max_rate_hz) and max_rate_hz > 0.0):
        raise ValueError(f"max_rate_hz must be > 0, got {max_rate_hz!r}")
    period = 1.0 / max_rate_hz
    keep = []
    last = -np.inf
    for i, t in enumerate(np.asarray(t_s, dtype=float)):
        if t - last >= period - 1e-9:
            keep.append(i)
            last = t
    return np.asarray(keep, dtype=int)


def save_tracks(
    path: Path, tracks: Tracks, formation: Formation, max_rate_hz: float = DEFAULT_MAX_RATE_HZ
) -> None:
    """Write ``tracks`` (decimated) and ``formation`` to ``path``, whole or not at all."""
    k = decimate(tracks.t_s, max_rate_hz)
    arrays: dict[str, np.ndarray] = {
        "ids": np.asarray(tracks.ids, dtype=np.int64),
        "t_s": np.asarray(tracks.t_s)[k],
        "pos_ned_m": np.asarray(tracks.pos_ned_m)[:, k],
        "vel_ned_mps": np.asarray(tracks.vel_ned_mps)[:, k],
        "yaw_rad": np.asarray(tracks.yaw_rad)[:, k],
        "airspeed_mps": np.asarray(tracks.airspeed_mps)[:, k],
        "mode": np.asarray(tracks.mode)[:, k],
        "formation_toml": np.asarray(formation.to_toml()),
        "max_rate_hz": np.asarray(float(max_rate_hz)),
    }
    if tracks.roll_rad is not None and tracks.pitch_rad is not None:
        arrays["roll_rad"] = np.asarray(tracks.roll_rad)[:, k]
        arrays["pitch_rad"] = np.asarray(tracks.pitch_rad)[:, k]
    if tracks.alive is not None:
        arrays["alive"] = np.asarray(tracks.alive)[:, k]
    with replaced(path, "wb") as f:
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]


def load_tracks(path: Path) -> tuple[Tracks, Formation]:
    """The tracks and the formation of a track file (`TrackFileError` naming what is wrong)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
    except FileNotFoundError:
        raise TrackFileError(f"{path}: no such track file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise TrackFileError(f"{path}: not a track file ({e})") from None
    missing = [n for n in (*_REQUIRED, "formation_toml") if n not in data]
    if missing:
        raise TrackFileError(f"{path}: missing {', '.join(missing)}")
    try:
        formation = loads(str(data["formation_toml"]), f"{path}:formation_toml")
    except FormationError as e:
        raise TrackFileError(str(e)) from None
    try:
        tracks = Tracks(
            ids=tuple(int(u) for u in data["ids"]),
            t_s=data["t_s"],
            pos_ned_m=data["pos_ned_m"],
            vel_ned_mps=data["vel_ned_mps"],
            yaw_rad=data["yaw_rad"],
            airspeed_mps=data["airspeed_mps"],
            mode=data["mode"],
            roll_rad=data.get("roll_rad"),
            pitch_rad=data.get("pitch_rad"),
            alive=data.get("alive"),
        )
    except (ValueError, TypeError) as e:
        raise TrackFileError(f"{path}: {e}") from None
    return tracks, formation
