"""The companion's fault layer: the Gilbert-Elliott loss against its theory (share, bursts), the
partition, the forms of the options, and the daemon refusing bad ones.

The statistical bounds are worked out from the model, not from runs of it: for the two-state
chain with entry rate e = p / (b (1 - p)) and exit rate x = 1 / b, the share of lost packets over
n packets has a standard deviation of sqrt(p (1 - p) / n · (1 + λ) / (1 - λ)), λ = 1 - e - x;
bursts are geometric with mean b and variance b (b - 1). Each test allows 4 standard deviations.
"""

from __future__ import annotations

import math

import pytest

from swarm_companion import cli
from swarm_companion.fault_layer import FaultLayer, LossModel, LossSpec, parse_loss

N = 100_000


def _draws(spec: LossSpec, seed: int, n: int = N) -> list[bool]:
    m = LossModel(spec, seed)
    out = [m.drop() for _ in range(n)]
    assert (m.packets, m.dropped) == (n, sum(out))
    return out


def _share_sd(p: float, b: float, n: int) -> float:
    e, x = p / (b * (1.0 - p)), 1.0 / b
    lam = 1.0 - e - x
    return math.sqrt(p * (1.0 - p) / n * (1.0 + lam) / (1.0 - lam))


def _bursts(lost: list[bool]) -> list[int]:
    runs, k = [], 0
    for d in lost:
        if d:
            k += 1
        elif k:
            runs.append(k)
            k = 0
    return runs


@pytest.mark.parametrize(("p", "b"), [(0.2, 1.0), (0.2, 3.0), (0.05, 8.0), (0.9, 12.0)])
def test_the_loss_share_and_the_bursts_are_the_models(p: float, b: float) -> None:
    lost = _draws(LossSpec(p, b), seed=11)
    share = sum(lost) / N
    assert abs(share - p) <= 4.0 * _share_sd(p, b, N), share
    runs = _bursts(lost)
    mean = sum(runs) / len(runs)
    sd = math.sqrt(b * (b - 1.0) / len(runs))
    assert abs(mean - b) <= 4.0 * sd + 1e-12, mean
    if b == 1.0:  # independent loss in this model: every burst is one packet
        assert set(runs) == {1}


def test_no_loss_means_nothing_dropped_and_seeds_repeat() -> None:
    assert not any(_draws(LossSpec(0.0, 4.0), seed=1, n=10_000))
    a, b = _draws(LossSpec(0.3, 2.0), 5, 5000), _draws(LossSpec(0.3, 2.0), 5, 5000)
    assert a == b and a != _draws(LossSpec(0.3, 2.0), 6, 5000)


def test_the_layer_keeps_its_directions_and_links_apart_and_counts_them() -> None:
    layer = FaultLayer(zenoh=LossSpec(0.5, 2.0), mavlink=LossSpec(0.2, 3.0), seed=3)
    # Zenoh loss is drawn on arrival only, per sending peer: nothing is lost going out
    zin2 = [layer.drop("zenoh_in", 2) for _ in range(4000)]
    zin3 = [layer.drop("zenoh_in", 3) for _ in range(4000)]
    assert not any(layer.drop("zenoh_out") for _ in range(4000))
    assert zin2 != zin3  # each link its own stream
    assert 0.45 < sum(zin2) / 4000 < 0.55 and 0.45 < sum(zin3) / 4000 < 0.55
    mout = [layer.drop("mavlink_out") for _ in range(4000)]
    min_ = [layer.drop("mavlink_in") for _ in range(4000)]
    assert mout != min_ and 0.17 < sum(mout) / 4000 < 0.23
    c = layer.counters()
    assert (c["zenoh_in_dropped"], c["zenoh_out_dropped"]) == (sum(zin2) + sum(zin3), 0)
    assert (c["mavlink_out_dropped"], c["mavlink_in_dropped"]) == (sum(mout), sum(min_))
    # a run repeats, and a link's losses do not depend on the other links' traffic
    again = FaultLayer(zenoh=LossSpec(0.5, 2.0), mavlink=None, seed=3)
    both = [(again.drop("zenoh_in", 3), again.drop("zenoh_in", 2)) for _ in range(4000)]
    assert [b for _, b in both] == zin2 and [a for a, _ in both] == zin3
    assert not any(again.drop("mavlink_in") for _ in range(1000))  # no MAVLink loss set


def test_a_partition_cuts_zenoh_both_ways_and_nothing_else() -> None:
    layer = FaultLayer()
    assert not layer.drop("zenoh_in") and not layer.partitioned
    layer.partition(True)
    layer.partition(True)  # still the one partition
    assert layer.partitioned
    assert all(layer.drop(d) for d in ("zenoh_in", "zenoh_out") for _ in range(5))
    assert not layer.drop("mavlink_in") and not layer.drop("mavlink_out")
    layer.partition(False)
    assert not layer.drop("zenoh_out")
    c = layer.counters()
    assert (c["partitions"], c["partition_dropped"]) == (1, 10)


def test_loss_forms_and_their_refusals() -> None:
    assert parse_loss("0.2") == LossSpec(0.2, 1.0)
    assert parse_loss(" 0.2 : 3 ") == LossSpec(0.2, 3.0)
    for text, message in [
        ("x", "expected P or P:BURST with numbers"),
        ("1.0", "loss rate must be within [0, 1), got 1.0"),
        ("-0.1", "loss rate must be within [0, 1)"),
        ("0.2:0.5", "mean burst length must be >= 1 packet, got 0.5"),
        ("nan", "loss rate must be within [0, 1), got nan"),
        ("0.9:2", "a loss rate of 0.9 needs bursts of at least 9 packets on the mean"),
    ]:
        with pytest.raises(ValueError) as e:
            parse_loss(text)
        assert message in str(e.value), text


def test_the_daemon_refuses_a_bad_loss_naming_the_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    base = ["--uav-id", "2", "--swarm", "a", "--mavlink", "udpout:127.0.0.1:9"]
    with pytest.raises(SystemExit) as e:
        cli.main([*base, "--zenoh-loss", "0.2:0"])
    assert e.value.code == 2
    assert "--zenoh-loss: mean burst length must be >= 1 packet, got 0.0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main([*base, "--mavlink-loss", "lots"])
    assert e.value.code == 2
    assert "--mavlink-loss: expected P or P:BURST" in capsys.readouterr().err
