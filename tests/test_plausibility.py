"""The bus's sanity gate on neighbour states (`swarm_companion.plausibility`), case by case
at the edges of its envelope, worked out by hand from the defaults:

- sequence: 50 + 2000 per receive second; over 0.01 s that is 70;
- clock: back never; ahead 5 s + 50 per receive second;
- position: 30 m + 100 m/s; altitude 15 m + 25 m/s; velocity 5 m/s + 30 m/s² (over 1 s:
  130 m, 40 m and 35 m/s).

One degree of latitude is taken as 111 320 m, and a degree of longitude as that times the
cosine of the mean latitude.
"""

from __future__ import annotations

import dataclasses

import pytest

from swarm_companion.plausibility import Verdict, judge
from swarm_companion.state import VehicleState

M_PER_DEG = 111_320.0
PREV = VehicleState(
    uav_id=4,
    seq=100,
    time_s=10.0,
    lat_deg=60.0,
    lon_deg=10.0,
    alt_m=600.0,
    vel_ned_mps=(20.0, 0.0, 0.0),
    q_body_to_ned=(1.0, 0.0, 0.0, 0.0),
    omega_body_radps=(0.0, 0.0, 0.0),
    airspeed_mps=20.0,
)


def _after(rx_dt_s: float = 1.0, **changes: object) -> Verdict | None:
    fields: dict[str, object] = {"seq": 101, "time_s": 11.0, **changes}
    return judge(PREV, 0.0, dataclasses.replace(PREV, **fields), rx_dt_s)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("changes", "rx_dt_s", "expected"),
    [
        ({}, 1.0, None),
        ({"seq": 170, "time_s": 10.01}, 0.01, None),
        ({"seq": 171, "time_s": 10.01}, 0.01, Verdict.SEQ_JUMP),
        ({"seq": 100 + 2**31}, 1.0, Verdict.SEQ_JUMP),  # (as far ahead as serial order goes)
        ({"time_s": 9.99}, 1.0, Verdict.TIME_JUMP),
        ({"time_s": 20.0}, 0.1, None),  # 10 s ahead over 0.1 s: 5 + 50 x 0.1
        ({"time_s": 20.1}, 0.1, Verdict.TIME_JUMP),
        ({"lat_deg": 60.0 + 129.0 / M_PER_DEG}, 1.0, None),
        ({"lat_deg": 60.0 + 131.0 / M_PER_DEG}, 1.0, Verdict.POSITION_JUMP),
        ({"lon_deg": 10.0 + 129.0 / (M_PER_DEG * 0.5)}, 1.0, None),  # cos 60° = 0.5
        ({"lon_deg": 10.0 + 131.0 / (M_PER_DEG * 0.5)}, 1.0, Verdict.POSITION_JUMP),
        ({"alt_m": 639.0}, 1.0, None),
        ({"alt_m": 559.0}, 1.0, Verdict.ALTITUDE_JUMP),
        ({"vel_ned_mps": (20.0, 34.0, 0.0)}, 1.0, None),
        ({"vel_ned_mps": (20.0, 0.0, 36.0)}, 1.0, Verdict.VELOCITY_JUMP),
        ({"time_s": 40.0, "lat_deg": 60.0 + 3000.0 / M_PER_DEG}, 30.0, None),  # after 30 s
    ],
)
def test_the_envelope_edges(
    changes: dict[str, object], rx_dt_s: float, expected: Verdict | None
) -> None:
    assert _after(rx_dt_s, **changes) is expected


def test_across_the_date_line_is_a_short_step() -> None:
    prev = dataclasses.replace(PREV, lat_deg=0.0, lon_deg=179.9995)
    new = dataclasses.replace(prev, seq=101, time_s=11.0, lon_deg=-179.9995)  # 111 m east
    assert judge(prev, 0.0, new, 1.0) is None
    far = dataclasses.replace(new, lon_deg=-179.998)  # 278 m east
    assert judge(prev, 0.0, far, 1.0) is Verdict.POSITION_JUMP
