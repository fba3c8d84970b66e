"""A command that needs an extra that is not installed stops at once with one line naming it."""

from __future__ import annotations

from pathlib import Path

from blocked_imports import run_blocked

from sim_autopilot.extras import EXTRAS, missing_extra

SCENARIO = Path(__file__).resolve().parent.parent / "mission_files" / "scenarios" / "v2_join.toml"


def test_missing_extra_is_none_when_installed_and_names_the_extra_otherwise() -> None:
    assert missing_extra("plot", "--plot") is None  # the test venv has every extra
    EXTRAS["_test"] = ("json", "no_such_module_here")
    try:
        assert missing_extra("_test", "--thing") == (
            "--thing needs the '_test' extra (no_such_module_here not installed):"
            " pip install 'uav-swarm-companion[_test]'"
        )
    finally:
        del EXTRAS["_test"]


def test_sitl_with_plot_but_no_matplotlib_stops_before_anything_starts(tmp_path: Path) -> None:
    code = (
        "import sys\nfrom sim_autopilot.swarm.cli import main\n"
        f"sys.exit(main(['sitl', {str(SCENARIO)!r}, '--plot', {str(tmp_path / 'plots')!r},"
        f" '--report', {str(tmp_path / 'r.json')!r}, '--no-progress']))\n"
    )
    r = run_blocked(code, {"matplotlib"})
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        "swarm-sim: error: --plot needs the 'plot' extra (matplotlib not installed):"
        " pip install 'uav-swarm-companion[plot]'"
    ]
    assert list(tmp_path.iterdir()) == []  # no report, no plot: nothing was flown


def test_simulator_commands_without_the_sim_extra_name_it() -> None:
    for code, prefix in (
        ("from sim_autopilot.cli import main\nsys.exit(main(['--speedup', '1']))", "sim-autopilot"),
        (
            "from sim_autopilot.cli import main\nsys.exit(main(['trim', '--airspeed-mps', '25']))",
            "sim-autopilot trim",
        ),
        (
            f"from sim_autopilot.swarm.cli import main\nsys.exit(main(['sitl', {str(SCENARIO)!r}]))",
            "swarm-sim sitl",
        ),
    ):
        r = run_blocked("import sys\n" + code + "\n", {"numba"})
        assert r.returncode == 2, r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert line.endswith(
            f"{prefix} needs the 'sim' extra (numba not installed):"
            " pip install 'uav-swarm-companion[sim]'"
        ), line
