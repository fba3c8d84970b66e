"""`swarm-companion bench`: the result's arithmetic, small real runs, the bare hops, clean-up.

No timing thresholds here: the figures depend on the machine. `_result` is checked on
measurements worked out by hand (percentiles, CPU %, rate, the bounds' verdict, each bound
breaking it alone); the real runs are checked for what must hold whatever the machine: the
result's shape, the percentile order, exact counts (every put answered or lost, every latency
sample a setpoint), CPU figures that are whole /proc clock ticks over the window, the rate as
setpoints over the window, and the verdict as the bounds applied to the figures.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from numpy.testing import assert_allclose

from swarm_companion.bench import (
    BOUND_CPU_PERCENT,
    BOUND_DAEMON_ADDED_P50_MS,
    BOUND_DAEMON_ADDED_P99_MS,
    FOLLOWER_ID,
    HOME,
    BenchGeometry,
    FakeAutopilot,
    daemon_cpu_seconds,
    percentiles_ms,
    run_bench,
    run_codec_bench,
    thread_cpu_seconds,
)
from swarm_companion.bench import hop as hop_module
from swarm_companion.bench.hop import _percentiles, bare_hop, measure_bare_hop, measure_bus_hop
from swarm_companion.bench.procstat import _stat_cpu_seconds
from swarm_companion.bench.runner import _Measurement, _result
from swarm_companion.bus import BusError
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
    "guard",
    "cpu_ratio_to_bare_subscriber",
    "signing",
    "autopilot_signing_refused",
}


def _bench_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("fake-ap-")]


def _whole_ticks(percent: float, window_s: float) -> float:
    """Check that ``percent`` of one core over the reported ``window_s`` is a whole number of
    /proc clock ticks, to what the result's two roundings (2 decimals for the percentage, 3
    for the window) can move it; return the number of ticks."""
    tck = os.sysconf("SC_CLK_TCK")
    ticks = percent / 100.0 * window_s * tck
    allowance = tck / 100.0 * (0.005 * window_s + (percent + 0.005) * 0.0005) + 1e-9
    assert abs(ticks - round(ticks)) <= allowance, (percent, window_s, ticks)
    return ticks


def _check_result(r: dict[str, object], puts: int, warmup: int) -> None:
    assert set(r) == TOP_KEYS
    lat, hop, added = r["latency_ms"], r["zenoh_hop_ms"], r["daemon_added_ms"]
    hop_in = r["zenoh_hop_in_process_ms"]
    assert isinstance(lat, dict) and isinstance(hop, dict) and isinstance(added, dict)
    assert isinstance(hop_in, dict)
    for d in (lat, hop, hop_in):
        assert set(d) == {"p50", "p99"}
        assert 0.0 < d["p50"] <= d["p99"]
    # added = latency - hop, percentile by percentile, of two 4-decimal figures: exact
    assert set(added) == {"p50", "p99"}
    for k in ("p50", "p99"):
        assert abs(added[k] - (lat[k] - hop[k])) <= 1e-9
    samples = r["samples"]
    assert isinstance(samples, dict)
    assert (samples["puts"], samples["warmup"]) == (puts, warmup)
    # every measured put has a latency sample or is lost, never both
    assert samples["latency"] + samples["lost"] == puts
    assert samples["lost"] <= 2
    # each latency sample is a distinct setpoint that arrived in the window; beyond those, at
    # most a few deadline fallbacks (the daemon sends one only after 1.5 periods without a put)
    assert samples["latency"] <= samples["setpoints"] <= puts + 3
    # the puts are paced at 1/rate_hz (slightly stretched): the window holds puts - 1 periods,
    # less at most one period of lag at its start
    window_s = samples["window_s"]
    assert window_s >= (puts - 2) / 50.0
    # the rate is setpoints / window_s, rounded to 2 decimals (the window here to 3 decimals)
    rate = r["setpoint_rate_hz"]
    assert isinstance(rate, float)
    n_sp = samples["setpoints"]
    assert n_sp / (window_s + 5e-4) - 0.005 <= rate <= n_sp / (window_s - 5e-4) + 0.005
    assert r["rate_hz"] == 50.0
    # CPU: utime + stime from /proc, whole clock ticks over the window
    cpu = r["cpu_percent_at_50hz"]
    assert isinstance(cpu, float) and cpu >= 0.0
    _whole_ticks(cpu, window_s)
    by_thread = r["cpu_percent_by_thread"]
    assert isinstance(by_thread, dict) and set(by_thread) == {"main", "zenoh", "other"}
    for v in by_thread.values():
        assert v >= 0.0
        _whole_ticks(v, window_s)
    # the groups add up to the process's own figure, give or take a clock tick per thread
    tick_pct = 100.0 / os.sysconf("SC_CLK_TCK") / window_s
    assert sum(by_thread.values()) == pytest.approx(cpu, abs=16 * tick_pct)
    floor = r["bare_subscriber_cpu_percent"]
    assert isinstance(floor, float) and floor >= 0.0
    ratio = r["cpu_ratio_to_bare_subscriber"]
    if floor > 0.0:
        assert ratio == round(cpu / floor, 2)
    else:
        assert ratio is None
    assert r["bounds"] == {
        "daemon_added_p50_ms": BOUND_DAEMON_ADDED_P50_MS,
        "daemon_added_p99_ms": BOUND_DAEMON_ADDED_P99_MS,
        "cpu_percent": BOUND_CPU_PERCENT,
    }
    assert (BOUND_DAEMON_ADDED_P50_MS, BOUND_DAEMON_ADDED_P99_MS, BOUND_CPU_PERCENT) == (
        0.5,
        2.0,
        5.0,
    )
    # the verdict is the three bounds applied to this result's own figures
    assert r["within_bounds"] is (added["p50"] <= 0.5 and added["p99"] <= 2.0 and cpu <= 5.0)
    counters = r["daemon_counters"]
    assert isinstance(counters, dict)
    # the daemon sent every setpoint that arrived in the window and the first one, before it
    assert counters["setpoints_sent"] >= n_sp + 1
    assert counters["setpoints_not_sent"] == 0
    load = r["load_average"]
    assert isinstance(load, list) and len(load) == 3 and all(x >= 0.0 for x in load)
    assert r["cpu_count"] == os.cpu_count()


# --- the result's arithmetic, on measurements worked out by hand ------------------------------

# 101 latencies: 50 of 0.5 ms, one of 1.0, 48 of 1.5, one of 2.5 and one of 3.0, shuffled.
# Inclusive percentiles of 101 sorted values are the values at index 50 and 99: 1.0 and 2.5 ms.
_LATENCY_S = [0.5e-3] * 50 + [1.0e-3] + [1.5e-3] * 48 + [2.5e-3] + [3.0e-3]
random.Random(7).shuffle(_LATENCY_S)


def _measurement(**kw: object) -> _Measurement:
    fields: dict[str, object] = dict(
        latency_s=list(_LATENCY_S),
        puts=103,
        lost=2,
        setpoints=100,
        window_s=2.0,
        cpu_s=0.1,
        cpu_by_thread_s={"main": 0.04, "zenoh": 0.03, "other": 0.03},
    )
    fields.update(kw)
    return _Measurement(**fields)  # type: ignore[arg-type]


_HOP = {"p50": 0.6, "p99": 1.0}


def test_result_arithmetic_on_a_measurement_worked_out_by_hand() -> None:
    counters = {"loops": 7}
    r = _result(_measurement(), _HOP, counters, 50.0, 10)
    assert r["latency_ms"] == {"p50": 1.0, "p99": 2.5}
    assert r["zenoh_hop_ms"] == _HOP
    assert r["daemon_added_ms"] == {"p50": 0.4, "p99": 1.5}  # 1.0 - 0.6, 2.5 - 1.0
    assert r["cpu_percent_at_50hz"] == 5.0  # 0.1 s of CPU over 2 s
    assert r["cpu_percent_by_thread"] == {"main": 2.0, "zenoh": 1.5, "other": 1.5}
    assert r["setpoint_rate_hz"] == 50.0  # 100 setpoints over 2 s
    assert r["rate_hz"] == 50.0
    assert r["samples"] == {
        "puts": 103,
        "latency": 101,
        "lost": 2,
        "setpoints": 100,
        "warmup": 10,
        "window_s": 2.0,
    }
    assert r["bounds"] == {
        "daemon_added_p50_ms": 0.5,
        "daemon_added_p99_ms": 2.0,
        "cpu_percent": 5.0,
    }
    assert r["within_bounds"] is True  # 0.4 <= 0.5, 1.5 <= 2.0, 5.0 <= 5.0
    assert r["daemon_counters"] is counters
    assert r["cpu_count"] == os.cpu_count()
    assert len(r["load_average"]) == 3


def test_result_rounds_rate_cpu_and_window() -> None:
    r = _result(
        _measurement(setpoints=99, window_s=2.0004, cpu_s=0.0333, cpu_by_thread_s=None),
        _HOP,
        None,
        50.0,
        0,
    )
    assert r["setpoint_rate_hz"] == 49.49  # 99 / 2.0004 = 49.4901
    assert r["cpu_percent_at_50hz"] == 1.66  # 100 * 0.0333 / 2.0004 = 1.6647
    assert r["samples"]["window_s"] == 2.0
    assert r["cpu_percent_by_thread"] is None
    assert r["daemon_counters"] is None


@pytest.mark.parametrize(
    ("hop", "cpu_s", "within"),
    [
        ({"p50": 0.6, "p99": 1.0}, 0.1, True),  # added 0.4 / 1.5 ms, 5.0 %
        ({"p50": 0.5, "p99": 1.0}, 0.1, True),  # added 0.5 at p50: on the bound is within
        ({"p50": 0.4999, "p99": 1.0}, 0.1, False),  # added 0.5001 at p50
        ({"p50": 0.6, "p99": 0.5}, 0.1, True),  # added 2.0 at p99: on the bound
        ({"p50": 0.6, "p99": 0.4999}, 0.1, False),  # added 2.0001 at p99
        ({"p50": 0.6, "p99": 1.0}, 0.1002, False),  # 5.01 % CPU
        ({"p50": 0.6, "p99": 1.0}, None, True),  # no /proc: the latency bounds alone
        ({"p50": 0.4, "p99": 1.0}, None, False),
    ],
)
def test_result_within_bounds_fires_on_each_bound_alone(
    hop: dict[str, float], cpu_s: float | None, within: bool
) -> None:
    r = _result(_measurement(cpu_s=cpu_s), hop, None, 50.0, 0)
    assert r["within_bounds"] is within
    assert r["cpu_percent_at_50hz"] == (None if cpu_s is None else round(50.0 * cpu_s, 2))


def test_result_needs_two_latency_samples() -> None:
    m = _measurement(latency_s=[0.001], puts=5, lost=4)
    with pytest.raises(RuntimeError, match=r"only 1 of 5 puts got a setpoint \(4 lost\)"):
        _result(m, _HOP, None, 50.0, 0)


def test_stat_file_reader_takes_utime_and_stime_after_the_command_name(tmp_path: Path) -> None:
    tck = os.sysconf("SC_CLK_TCK")
    # fields 14 and 15 (utime, stime) = 250 and 50 ticks; the name holds ") (" and spaces
    rest = ["S", "1", "2", "3", "4", "5", "6", "7", "8", "9", "10", "250", "50", "11", "12"]
    stat = tmp_path / "stat"
    stat.write_text(f"4242 (rx-0) (x y) {' '.join(rest)} 20 1 0\n")
    assert _stat_cpu_seconds(stat) == ("rx-0) (x y", 300 / tck)
    assert _stat_cpu_seconds(tmp_path / "absent") is None


def test_process_cpu_seconds_agree_with_os_times() -> None:
    # /proc/<pid>/stat and times(2) count the same clock ticks of this process: read between
    # two times(2) calls, the /proc figure lies between them (a tick of leeway each side)
    before = os.times()
    own = daemon_cpu_seconds(os.getpid())
    after = os.times()
    assert own is not None
    tick = 1.0 / os.sysconf("SC_CLK_TCK")
    assert before.user + before.system - tick <= own <= after.user + after.system + tick
    threads = thread_cpu_seconds(os.getpid())
    assert threads is not None and set(threads) == {"main", "zenoh", "other"}
    # the live threads' ticks add up to at most the process's (ended threads count there only)
    total = daemon_cpu_seconds(os.getpid())
    assert total is not None and sum(threads.values()) <= total + 2 * tick
    assert daemon_cpu_seconds(2**22 + 12345) is None  # above Linux's PID_MAX_LIMIT: no such pid
    assert thread_cpu_seconds(2**22 + 12345) is None


# --- small real runs ------------------------------------------------------------------------


@pytest.mark.sitl  # a real daemon, timed: alone on the machine
def test_run_bench_small_run_structure_counts_and_clean_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    r = run_bench(samples=30, warmup=10)
    _check_result(r, puts=30, warmup=10)
    assert r["signing"] is False and r["autopilot_signing_refused"] is None
    assert r["daemon_cpus"] == [max(os.sched_getaffinity(0))]  # pinned, as deployed
    assert list(tmp_path.iterdir()) == []  # the formation file and the daemon log are gone
    assert _bench_threads() == []


@pytest.mark.sitl  # a real daemon, timed: alone on the machine
def test_run_bench_signed_refuses_nothing_either_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`swarm-companion bench --signing`'s signed half: the daemon and the fake autopilot
    share a key; every frame each way is signed and taken (the setpoints counted as usual)."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    r = run_bench(samples=30, warmup=10, signing_on=True)
    _check_result(r, puts=30, warmup=10)
    assert r["signing"] is True and r["autopilot_signing_refused"] == 0
    counters = r["daemon_counters"]
    assert isinstance(counters, dict) and counters["mavlink_signing_refused"] == 0
    assert list(tmp_path.iterdir()) == []  # the key went with the temporary directory
    assert _bench_threads() == []


@pytest.mark.sitl  # a real daemon, timed: alone on the machine
def test_run_bench_with_a_swarm_of_five_wakes_for_the_frontal_uav_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    puts, warmup = 150, 10
    r = run_bench(samples=puts, warmup=warmup, neighbours=4)
    # one setpoint per frontal put: the others cause none
    _check_result(r, puts=puts, warmup=warmup)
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
    # --guard: the same plan with the separation guard on
    plain = load_formation(g.formation_toml("b", 4), source="bench")
    guarded = load_formation(g.formation_toml("b", 4, guard=True), source="bench")
    assert guarded.guidance.config().guard.enabled and not plain.guidance.config().guard.enabled
    assert (guarded.priority, guarded.slots) == (plain.priority, plain.slots)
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


@pytest.mark.sitl  # a real daemon, timed: alone on the machine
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
    _check_result(json.loads(lines[0]), puts=20, warmup=100)  # the CLI's warm-up


@pytest.mark.sitl  # a real daemon, timed: alone on the machine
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
    _check_result(r, puts=10, warmup=100)
    assert r["daemon_cpus"] == sorted(os.sched_getaffinity(0))


@pytest.mark.sitl  # a real daemon, timed: alone on the machine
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


def test_percentiles_worked_out_by_hand() -> None:
    values_s = [i * 1e-3 for i in range(1, 101)]  # 1..100 ms
    p = percentiles_ms(values_s)
    assert_allclose(p["p50"], 50.5)
    assert_allclose(p["p99"], 99.01)
    # 1, 2, 3 ms, in any order: the middle one, and 2 + 0.98 of the step to 3 at p99
    assert percentiles_ms([3e-3, 1e-3, 2e-3]) == {"p50": 2.0, "p99": 2.98}
    with pytest.raises(ValueError, match="at least 2 samples for percentiles, got 1"):
        percentiles_ms([0.001])
    hop = _percentiles(values_s[::-1])  # the hop benchmarks' own (unrounded) percentiles
    assert (hop.n, hop.p50_ms, hop.p99_ms) == (100, pytest.approx(50.5), pytest.approx(99.01))


# --- the bare hops the daemon's latency is measured against -------------------------------


@pytest.mark.parametrize("measure", [measure_bare_hop, measure_bus_hop])
def test_hop_benchmark_takes_exactly_the_samples_asked_for(
    measure: object, free_tcp_port: Callable[[], int]
) -> None:
    result = measure(free_tcp_port(), 50)  # type: ignore[operator]
    assert result.n == 50
    assert 0.0 < result.p50_ms <= result.p99_ms
    two = measure(free_tcp_port(), 2)  # type: ignore[operator]
    assert two.n == 2
    assert 0.0 < two.p50_ms <= two.p99_ms


@pytest.mark.parametrize("measure", [measure_bare_hop, measure_bus_hop])
@pytest.mark.parametrize("n", [1, 0, -3])
def test_hop_benchmark_refuses_fewer_than_two_samples(measure: object, n: int) -> None:
    # refused before any session is opened: the port is never used
    with pytest.raises(ValueError, match=f"need at least 2 samples, got {n}$"):
        measure(1, n)  # type: ignore[operator]


def test_bare_hop_reports_rounded_ordered_percentiles() -> None:
    hop = bare_hop(20)
    assert set(hop) == {"p50", "p99"}
    assert 0.0 < hop["p50"] <= hop["p99"]
    assert all(v == round(v, 4) for v in hop.values())
    with pytest.raises(ValueError, match="at least 2 samples"):
        bare_hop(1, attempts=2)  # a bad argument is not retried


def test_bare_hop_retries_a_lost_sample_then_gives_up(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []

    def lossy(port: int, n: int) -> None:
        calls.append(n)
        raise BusError("bare hop benchmark: a sample was lost")

    monkeypatch.setattr(hop_module, "measure_bare_hop", lossy)
    with pytest.raises(RuntimeError, match="failed 2 times: bare hop benchmark: a sample was lost"):
        bare_hop(10, attempts=2)
    assert calls == [10, 10]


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


@pytest.mark.parametrize(
    "extra", [["--samples", "20"], ["--no-pin"], ["--neighbours", "2"], ["--guard"], ["--signing"]]
)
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


def test_compare_signing_runs_both_and_divides_side_by_side(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from swarm_companion.bench import runner

    calls: list[bool] = []

    def fake(**kwargs: object) -> dict[str, object]:
        on = bool(kwargs["signing_on"])
        calls.append(on)
        lat = {"p50": 0.9, "p99": 1.8} if on else {"p50": 0.75, "p99": 2.0}
        return {"latency_ms": lat, "cpu_percent_at_50hz": 6.0 if on else 5.0, "signing": on}

    monkeypatch.setattr(runner, "run_bench", fake)
    r = runner.compare_signing(samples=30, neighbours=4)
    assert calls == [False, True]  # unsigned first, then signed
    # 0.9 / 0.75 = 1.2, 1.8 / 2.0 = 0.9, 6.0 / 5.0 = 1.2
    assert r["signed_over_unsigned"] == {"latency_p50": 1.2, "latency_p99": 0.9, "cpu": 1.2}
    assert r["unsigned"]["signing"] is False and r["signed"]["signing"] is True
