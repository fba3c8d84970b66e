"""The soak's instruments on hand-made /proc files and series (`sim_autopilot.swarm.soak`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_autopilot.swarm.cli import main
from sim_autopilot.swarm.soak import Series, read_rss_mb, summarise, window_rates

STATUS = """Name:\tsim-autopilot
Umask:\t0022
State:\tS (sleeping)
VmPeak:\t  912340 kB
VmSize:\t  850112 kB
VmHWM:\t   99000 kB
VmRSS:\t   97280 kB
RssAnon:\t   60000 kB
Threads:\t4
"""


def test_resident_memory_is_the_vmrss_line_in_mib() -> None:
    assert read_rss_mb(STATUS) == 95.0  # 97280 kB / 1024
    assert read_rss_mb("Name:\tx\nVmSize:\t1 kB\n") is None  # a kernel thread has none
    assert read_rss_mb("VmRSS:\t lots kB\n") is None


def test_growth_and_cpu_share_after_the_warm_up() -> None:
    # samples every 60 simulated s (6 wall s at x10); the memory settles by 120 s, then
    # creeps 0.5 MiB; CPU 1.2 s per 6 s interval (20 %), 3 s in the last (50 %)
    s = Series(
        sim_s=[0.0, 60.0, 120.0, 180.0, 240.0],
        wall_s=[0.0, 6.0, 12.0, 18.0, 24.0],
        rss_mb=[40.0, 70.0, 80.0, 80.25, 80.5],
        cpu_s=[0.0, 1.2, 2.4, 3.6, 6.6],
    )
    out = summarise(s, warmup_s=100.0)  # the first sample at or after 100 s: 120 s
    assert out["samples"] == 5
    assert (out["rss_warm_mb"], out["rss_end_mb"], out["growth_mb"]) == (80.0, 80.5, 0.5)
    assert out["rss_max_mb"] == 80.5
    assert out["cpu_mean_pct"] == pytest.approx(100.0 * 4.2 / 12.0)  # 35 %
    assert out["cpu_max_pct"] == pytest.approx(50.0)
    # a warm-up beyond the last sample: nothing to say about growth
    late = summarise(s, warmup_s=300.0)
    assert late["growth_mb"] is None and late["cpu_mean_pct"] is None and late["rss_max_mb"] == 80.5


def test_setpoint_rate_per_whole_window() -> None:
    # 50 Hz for 2 s, nothing for 1 s, 25 Hz for 1 s; windows of 1 s over [0, 4.5): 4 whole
    arr = np.concatenate([np.arange(0.0, 2.0, 0.02), np.arange(3.0, 4.0, 0.04)])
    assert window_rates(arr, 0.0, 4.5, 1.0) == [50.0, 50.0, 0.0, 25.0]
    assert window_rates(arr, 0.0, 0.0, 1.0) == []


def test_bad_soak_arguments_are_refused_naming_the_option(capsys: pytest.CaptureFixture) -> None:
    scenario = str(
        Path(__file__).resolve().parent.parent / "mission_files/scenarios/v2_formed.toml"
    )
    for args, text in (
        (["--hours", "0"], "--hours must be within 0..48"),
        (["--hours", "1", "--sample-s", "2000"], "--sample-s must be within 1..1800"),
        (["--hours", "1", "--warmup-s", "3600"], "--warmup-s must be within 0..3600"),
    ):
        with pytest.raises(SystemExit) as e:
            main(["soak", scenario, *args])
        assert e.value.code == 2
        assert text in capsys.readouterr().err
