"""`swarm-companion bench` plumbing with tiny sample counts: structure, counts, clean-up.

No timing thresholds here: the figures depend on the machine. The checks are the result's
shape, the percentile order, the arithmetic between its parts and the exact counts.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from numpy.testing import assert_allclose

from swarm_companion.bench import (
    FOLLOWER_ID,
    HOME,
    BenchGeometry,
    FakeAutopilot,
    daemon_cpu_seconds,
    percentiles_ms,
    run_bench,
    run_codec_bench,
)
from swarm_companion.formation import loads as load_formation
from swarm_companion.link import AutopilotLink
from swarm_companion.link_types import CommandResult, LinkConfig
from swarm_companion.modes import ArduPlaneMode, FlightMode
from swarm_companion.state import Role

TOP_KEYS = {
    "latency_ms",
    "zenoh_hop_ms",
    "zenoh_hop_in_process_ms",
    "daemon_added_ms",
    "cpu_percent_at_50hz",
    "bare_subscriber_cpu_percent",
    "cpu_percent_by_thread",
    "setpoint_rate_hz",
    "rate_hz",
    "samples",
    "bounds",
    "within_bounds",
    "daemon_counters",
    "load_average",
    "cpu_count",
    "daemon_cpus",
    "neighbours",
    "cpu_ratio_to_bare_subscriber",
}


def _bench_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("fake-ap-")]


def _check_result(r: dict[str, object], puts: int) -> None:
    assert set(r) == TOP_KEYS
    lat, hop, added = r["latency_ms"], r["zenoh_hop_ms"], r["daemon_added_ms"]
    assert isinstance(lat, dict) and isinstance(hop, dict) and isinstance(added, dict)
    for d in (lat, hop):
        assert set(d) == {"p50", "p99"}
        assert 0.0 < d["p50"] <= d["p99"]
    for k in ("p50", "p99"):
        assert_allclose(added[k], lat[k] - hop[k], atol=2e-4)
    samples = r["samples"]
    assert isinstance(samples, dict)
    assert samples["puts"] == puts
    assert samples["latency"] + samples["lost"] == puts
    assert samples["latency"] >= puts - 2
    # each put causes exactly one setpoint, give or take a deadline fallback
    assert abs(samples["setpoints"] - puts) <= 3
    assert samples["window_s"] > 0.0
    cpu = r["cpu_percent_at_50hz"]
    assert isinstance(cpu, float) and 0.0 <= cpu <= 100.0 * (os.cpu_count() or 1)
    by_thread = r["cpu_percent_by_thread"]
    assert isinstance(by_thread, dict) and set(by_thread) == {"main", "zenoh", "other"}
    # the groups add up to the process's own figure, give or take a clock tick per thread
    tick_pct = 100.0 / os.sysconf("SC_CLK_TCK") / samples["window_s"]
    assert sum(by_thread.values()) == pytest.approx(cpu, abs=16 * tick_pct)
    assert all(v >= 0.0 for v in by_thread.values())
    floor = r["bare_subscriber_cpu_percent"]
    assert isinstance(floor, float) and 0.0 <= floor <= 100.0 * (os.cpu_count() or 1)
    ratio = r["cpu_ratio_to_bare_subscriber"]
    if floor > 0.0:
        assert ratio == pytest.approx(cpu / floor, abs=0.01)
    else:
        assert ratio is None
    rate = r["setpoint_rate_hz"]
    assert isinstance(rate, float) and 25.0 <= rate <= 75.0
    assert r["rate_hz"] == 50.0
    counters = r["daemon_counters"]
    assert isinstance(counters, dict)
    assert counters["setpoints_sent"] >= puts
    assert counters["setpoints_not_sent"] == 0
    load = r["load_average"]
    assert isinstance(load, list) and len(load) == 3
    assert r["within_bounds"] in (True, False)


def test_run_bench_small_run_structure_counts_and_clean_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    r = run_bench(samples=30, warmup=10)
    _check_result(r, puts=30)
    assert r["daemon_cpus"] == [max(os.sched_getaffinity(0))]  # pinned, as deployed
    assert list(tmp_path.iterdir()) == []  # the formation file and the daemon log are gone
    assert _bench_threads() == []


def test_run_bench_with_a_swarm_of_five_wakes_for_the_frontal_uav_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    puts, warmup = 150, 10
    r = run_bench(samples=puts, warmup=warmup, neighbours=4)
    _check_result(r, puts=puts)  # one setpoint per frontal put: the others cause none
    assert r["neighbours"] == 4
    counters = r["daemon_counters"]
    assert isinstance(counters, dict)
    # every neighbour's states came in: four streams over the measured puts, at least
    assert counters["states_received"] >= 4 * (puts + warmup) - 8
    # ... and only the frontal UAV's woke the loop. Waking for every state, as it did before
    # `SwarmBus.wake_on`, made more loops than states (827 of 650 here); waking for the
    # frontal's makes one per frontal state (160) plus the deadline wake-ups of the phases
    # without a frontal stream (startup, the hop measurement: about 200 here), under the
    # threshold by about as many as the three other streams' 480 states.
    assert counters["loops"] < counters["states_received"] - (puts + warmup)
    assert list(tmp_path.iterdir()) == []
    assert _bench_threads() == []


def test_bench_formation_of_a_swarm_puts_each_uav_in_its_slot() -> None:
    g = BenchGeometry()
    f = load_formation(g.formation_toml("b", 4), source="bench")
    assert f.priority == (1, 2, 3, 4, 5)
    assert {u: (s.frontal_id, s.offset_frd_m) for u, s in f.slots.items()} == {
        u: (u - 1, (-30.0, 30.0, 0.0)) for u in (2, 3, 4, 5)
    }
    assert load_formation(g.formation_toml("b"), source="bench").priority == (1, 2)
    t = 3.0
    # heading east, the slot 30 m behind and 30 m right is 30 m west and 30 m south
    step = (-g.slot_side_m, -g.slot_back_m, 0.0)
    fn, fe, fd = g.frontal_ned_m(t)
    follower_slot = (fn + step[0], fe + step[1], fd)
    assert g.follower_ned_m(t) == pytest.approx(
        (follower_slot[0], follower_slot[1] - g.behind_m, fd)
    )
    for uav in (3, 4, 5):
        prev = follower_slot if uav == 3 else g.neighbour_ned_m(uav - 1, t)
        here = g.neighbour_ned_m(uav, t)
        assert [h - p for h, p in zip(here, prev, strict=True)] == pytest.approx(step, abs=1e-9)
        s = g.neighbour_state(uav, 7, t)
        assert (s.uav_id, s.seq, s.role, s.mode) == (uav, 7, Role.FOLLOWER, ArduPlaneMode.GUIDED)
    s = g.neighbour_state(1, 7, t)
    assert s == g.frontal_state(7, t) and s.role is Role.LEADER


def test_bench_cli_prints_one_json_object() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "swarm_companion.cli", "bench", "--json", "--samples", "20"],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    _check_result(json.loads(lines[0]), puts=20)


def test_bench_no_pin_leaves_the_daemon_every_cpu() -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "swarm_companion.cli",
            "bench",
            "--json",
            "--samples",
            "10",
            "--no-pin",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(proc.stdout)
    _check_result(r, puts=10)
    assert r["daemon_cpus"] == sorted(os.sched_getaffinity(0))


def test_bench_failing_daemon_raises_with_its_exit_code_and_cleans_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(RuntimeError, match="exited with code 1 before its first setpoint"):
        run_bench(samples=5, warmup=0, python="/bin/false", startup_timeout_s=20.0)
    assert list(tmp_path.iterdir()) == []
    assert _bench_threads() == []


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"samples": 1}, "samples must be an integer >= 2"),
        ({"samples": 10, "warmup": -1}, "warmup must be an integer >= 0"),
        ({"samples": 10, "rate_hz": 0.0}, "rate_hz must be within 1..400"),
        ({"samples": 10, "startup_timeout_s": math.nan}, "startup_timeout_s must be > 0"),
        ({"samples": 10, "neighbours": 0}, "neighbours must be within 1..8, got 0"),
        ({"samples": 10, "neighbours": 9}, "neighbours must be within 1..8, got 9"),
        ({"samples": 10, "neighbours": True}, "neighbours must be an integer within 1..8"),
    ],
)
def test_bench_rejects_bad_arguments(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        run_bench(**kwargs)  # type: ignore[arg-type]


def test_fake_autopilot_serves_the_companion_link() -> None:
    geometry = BenchGeometry()
    with (
        FakeAutopilot(FOLLOWER_ID, geometry) as ap,
        AutopilotLink(LinkConfig(f"udpout:127.0.0.1:{ap.port}", system_id=FOLLOWER_ID)) as link,
    ):
        own = link.own_state()
        assert own is not None
        # position: the geometry's follower track at the autopilot's time stamp
        t_s = own.global_time_boot_s
        lat, lon, _ = HOME.to_geodetic(geometry.follower_ned_m(t_s))
        assert_allclose([own.lat_deg, own.lon_deg], [float(lat), float(lon)], atol=2e-7)
        assert_allclose(own.vel_ned_mps, geometry.vel_ned_mps, atol=1e-6)
        assert_allclose(own.q_body_to_ned, geometry.q_body_to_ned, atol=1e-6)
        assert_allclose(own.airspeed_mps, 20.0)
        assert all(r is CommandResult.ACCEPTED for r in link.stream_results().values())
        assert len(link.stream_results()) == 4
        # arming and GUIDED are acknowledged and show in the next HEARTBEAT
        assert link.arm(True) is CommandResult.ACCEPTED
        assert link.request_guided() is CommandResult.ACCEPTED
        assert link.mode() is FlightMode.GUIDED
        assert ap.custom_mode == ArduPlaneMode.GUIDED and ap.armed
        # three setpoints: three arrival stamps, each after its send
        before = ap.setpoints_rx
        for _ in range(3):
            t0 = time.perf_counter()
            assert link.send_attitude_target(geometry.q_body_to_ned, 0.5)
            t1 = ap.next_setpoint_after(t0, timeout_s=5.0)
            assert t1 is not None and t1 >= t0
        assert ap.setpoints_rx - before == 3
        assert ap.drain_setpoints() == 0
        assert ap.bad_datagrams == 0
    assert _bench_threads() == []


def test_percentiles_and_cpu_helpers() -> None:
    values_s = [i * 1e-3 for i in range(1, 101)]  # 1..100 ms
    p = percentiles_ms(values_s)
    assert_allclose(p["p50"], 50.5)
    assert_allclose(p["p99"], 99.01)
    with pytest.raises(ValueError, match="at least 2 samples"):
        percentiles_ms([0.001])
    own = daemon_cpu_seconds(os.getpid())
    assert own is not None and own > 0.0
    assert daemon_cpu_seconds(2**22 + 12345) is None  # above Linux's PID_MAX_LIMIT: no such pid


def test_codec_bench_times_each_path_and_its_ratio() -> None:
    r = run_codec_bench(calls=5, rounds=3, gap_s=0.0)
    paths = ["decode_state", "encode_state(VehicleState(...))", "encode_state_values"]
    assert list(r["warm_us"]) == list(r["cold_us"]) == paths
    assert all(v > 0.0 for v in (*r["warm_us"].values(), *r["cold_us"].values()))
    for kind, digits in (("warm", 3), ("cold", 2)):
        t = r[f"{kind}_us"]
        ratio = t["encode_state_values"] / t["encode_state(VehicleState(...))"]
        assert_allclose(r["own_state_ratio"][kind], ratio, atol=10.0**-digits * 10)
    assert (r["calls"], r["rounds"], r["gap_s"]) == (5, 3, 0.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"calls": 0}, "calls must be an integer >= 1"),
        ({"rounds": True}, "rounds must be an integer >= 1"),
        ({"gap_s": math.inf}, "gap_s must be within 0..1 s"),
    ],
)
def test_codec_bench_rejects_bad_arguments(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        run_codec_bench(**kwargs)  # type: ignore[arg-type]


def test_bench_cli_codec_prints_one_json_object(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import functools

    import swarm_companion.bench as bench_mod
    from swarm_companion.cli import main

    small = functools.partial(bench_mod.run_codec_bench, calls=5, rounds=2, gap_s=0.0)
    monkeypatch.setattr(bench_mod, "run_codec_bench", small)
    assert main(["bench", "--codec", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    assert json.loads(lines[0])["rounds"] == 2


@pytest.mark.parametrize("extra", [["--samples", "20"], ["--no-pin"], ["--neighbours", "2"]])
def test_bench_cli_codec_refuses_daemon_options(
    extra: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    from swarm_companion.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "--codec", *extra])
    assert exc.value.code == 2
    assert "--codec runs no daemon" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0", "9"])
def test_bench_cli_rejects_a_neighbour_count_out_of_range(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from swarm_companion.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["bench", "--neighbours", value])
    assert exc.value.code == 2
    assert f"--neighbours must be within 1..8, got {value}" in capsys.readouterr().err
