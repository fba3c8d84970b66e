"""Track files and swarm-sim plot: decimation by hand, the round trip, every bad file named."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.metrics import Tracks
from sim_autopilot.swarm.trackfile import (
    TrackFileError,
    decimate,
    load_tracks,
    save_tracks,
    tracks_path,
)
from swarm_companion.formation import v_formation

SCEN = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios"


def test_decimation_keeps_the_first_sample_of_every_period() -> None:
    t = np.arange(11) * 0.02  # 0 .. 0.2 s at 50 Hz
    assert decimate(t, 10.0).tolist() == [0, 5, 10]
    assert decimate(t, 25.0).tolist() == [0, 2, 4, 6, 8, 10]
    assert decimate(np.array([0.0, 0.05, 0.09, 0.11, 0.3]), 10.0).tolist() == [0, 3, 4]
    with pytest.raises(ValueError, match="max_rate_hz"):
        decimate(t, 0.0)


def _tracks(with_attitude: bool = True) -> Tracks:
    rng = np.random.default_rng(3)
    n, k = 2, 11
    return Tracks(
        ids=(1, 2),
        t_s=np.arange(k) * 0.02 - 0.04,
        pos_ned_m=rng.normal(size=(n, k, 3)),
        vel_ned_mps=rng.normal(size=(n, k, 3)),
        yaw_rad=rng.normal(size=(n, k)),
        airspeed_mps=rng.normal(20.0, 1.0, (n, k)),
        mode=np.full((n, k), 15),
        roll_rad=rng.normal(size=(n, k)) if with_attitude else None,
        pitch_rad=rng.normal(size=(n, k)) if with_attitude else None,
    )


@pytest.mark.parametrize("with_attitude", [True, False])
def test_a_track_file_gives_back_the_decimated_tracks_and_the_formation(
    tmp_path: Path, with_attitude: bool
) -> None:
    tr, formation = _tracks(with_attitude), v_formation(2, 30.0, 30.0, "alpha")
    path = tmp_path / "run.tracks.npz"
    save_tracks(path, tr, formation, max_rate_hz=10.0)
    back, f2 = load_tracks(path)
    keep = [0, 5, 10]
    assert back.ids == (1, 2)
    assert np.array_equal(back.t_s, tr.t_s[keep])
    for name in ("pos_ned_m", "vel_ned_mps", "yaw_rad", "airspeed_mps", "mode"):
        assert np.array_equal(getattr(back, name), getattr(tr, name)[:, keep]), name
    if with_attitude:
        assert tr.roll_rad is not None and back.roll_rad is not None
        assert np.array_equal(back.roll_rad, tr.roll_rad[:, keep])
    else:
        assert back.roll_rad is None and back.pitch_rad is None
    assert f2.priority == formation.priority and f2.slots == formation.slots
    assert list(tmp_path.iterdir()) == [path]  # no temp file left
    assert back.alive is None


def test_a_lost_vehicle_stays_lost_in_its_track_file(tmp_path: Path) -> None:
    alive = np.ones((2, 11), dtype=bool)
    alive[1, 7:] = False  # UAV 2 lost at t = 0.10 s
    tr = dataclasses.replace(_tracks(), alive=alive)
    path = tmp_path / "run.tracks.npz"
    save_tracks(path, tr, v_formation(2, 30.0, 30.0, "alpha"), max_rate_hz=10.0)
    back, _ = load_tracks(path)
    assert back.alive is not None
    assert back.alive.tolist() == [[True] * 3, [True, True, False]]  # samples 0, 5, 10
    assert back.lost_at_s() == {2: pytest.approx(0.16)}


def test_bad_track_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(TrackFileError, match="no such track file"):
        load_tracks(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_text("not an archive")
    with pytest.raises(TrackFileError, match=r"junk\.npz: not a track file"):
        load_tracks(junk)
    good = tmp_path / "good.npz"
    save_tracks(good, _tracks(), v_formation(2, 30.0, 30.0, "alpha"))
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    for what, change, match in (
        ("nomode", lambda d: d.pop("mode"), "missing mode"),
        ("shape", lambda d: d.update(pos_ned_m=np.zeros((2, 3))), "Tracks.pos_ned_m"),
        ("plan", lambda d: d.update(formation_toml=np.asarray("swarm = 1")), "formation_toml"),
    ):
        d = dict(arrays)
        change(d)
        bad = tmp_path / f"{what}.npz"
        np.savez(bad, **d)
        with pytest.raises(TrackFileError, match=match):
            load_tracks(bad)


def test_a_saved_run_is_plotted_again(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = tmp_path / "r.json"
    scen = str(SCEN / "v2_join.toml")
    assert main(["run", scen, "--duration-s", "5", "--report", str(report), "--no-progress"]) == 0
    doc = json.loads(report.read_text())
    assert doc["tracks_file"] == "r.tracks.npz" and tracks_path(report).is_file()
    tracks, _ = load_tracks(tracks_path(report))
    assert np.all(np.diff(tracks.t_s) >= 0.1 - 1e-9)  # 10 Hz at most
    out = tmp_path / "figs"
    assert main(["plot", str(report), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["v2_join_errors.png", "v2_join_tracks.png"]
    capsys.readouterr()
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({k: v for k, v in doc.items() if k != "tracks_file"}))
    assert main(["plot", str(bare)]) == 2
    assert "no tracks_file" in capsys.readouterr().err
    (tmp_path / "x.json").write_text("{")
    assert main(["plot", str(tmp_path / "x.json")]) == 2
    assert "not a JSON run report" in capsys.readouterr().err
    tracks_path(report).unlink()
    assert main(["plot", str(report)]) == 2
    assert "no such track file" in capsys.readouterr().err
