"""The autopilot's record of the setpoints it received: the endpoint's hook and the log file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mavlink_helpers import encode

from sim_autopilot.mav import mavlink
from sim_autopilot.mavlink_vehicle import MavlinkVehicle
from sim_autopilot.setpoint_log import SetpointLog, read_setpoint_log
from sim_autopilot.vehicle import SimVehicle, VehicleConfig

SYSID = 5


def _setpoint(thrust: float) -> bytes:
    q = (1.0, 0.0, 0.0, 0.0)
    return encode(
        mavlink.MAVLink_set_attitude_target_message(0, SYSID, 1, 7, q, 0, 0, 0, thrust),
        src=(SYSID, 191),
    )


def test_every_accepted_setpoint_is_stamped_with_its_arrival_time() -> None:
    core = MavlinkVehicle(SimVehicle(VehicleConfig()), SYSID)
    got: list[float] = []
    core.on_setpoint = got.append
    core.receive(_setpoint(0.5))  # no arrival time given: the vehicle's time
    for _ in range(3):
        core.step()
    core.receive(_setpoint(0.6), rx_time_s=0.0345)
    core.receive(_setpoint(1.5), rx_time_s=0.036)  # thrust out of range: rejected, not logged
    core.receive(b"\xfd\x00garbage", rx_time_s=0.037)
    assert got == [0.0, 0.0345]
    assert core.vehicle.counters.rejected_setpoints == 1


def test_the_log_reads_back_and_a_cut_last_line_is_left_out(tmp_path: Path) -> None:
    path = tmp_path / "sp.log"
    with SetpointLog(path) as log:
        for t in (0.0, 0.02, 0.0401, 12.5):
            log.add(t)
        log.add(math.pi)
    np.testing.assert_array_equal(read_setpoint_log(path), [0.0, 0.02, 0.04, 12.5, 3.142])
    path.write_text("0.020\n0.040\n0.0")  # the writer killed mid-line
    np.testing.assert_array_equal(read_setpoint_log(path), [0.02, 0.04])
    path.write_text("0.020\nbanana\n")
    with pytest.raises(ValueError, match=r"sp\.log:2: not a time in seconds: 'banana'"):
        read_setpoint_log(path)
    path.write_text("")
    assert read_setpoint_log(path).size == 0


def test_an_unwritable_setpoint_log_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_autopilot.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--mavlink", "udpin:127.0.0.1:0", "--setpoint-log", str(tmp_path / "no" / "x.log")])
    assert e.value.code == 2
    assert "--setpoint-log" in capsys.readouterr().err
