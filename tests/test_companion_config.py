"""`swarm-companion --config FILE`: the TOML keys, and clear errors for bad files and options."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_companion import cli

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "companion.toml"


def _parse(path: Path) -> argparse.Namespace:
    ns = argparse.Namespace(
        config=path, uav_id=None, swarm=None, mavlink=None, baud=None, sysid=None, zenoh_config=None,
        zenoh_listen=[], zenoh_connect=[], formation=None, rate_hz=None, state_timeout_s=None,
        autostart=False, new_leader_mode=None, log_level=None, log_format=None, cpu=None,
        signing_key=None,
    )  # fmt: skip
    cli._apply_config_file(ns, argparse.ArgumentParser(prog="swarm-companion"))
    return ns


def test_deploy_example_config_loads() -> None:
    ns = _parse(DEPLOY)
    assert (ns.uav_id, ns.swarm, ns.mavlink, ns.baud, ns.sysid) == (
        3,
        "alpha",
        "/dev/ttyAMA0",
        921600,
        3,
    )
    assert ns.zenoh_config == Path("/etc/swarm-companion/uav3.json5")
    assert ns.signing_key == Path("/etc/swarm-companion/keys/uav3.key")
    assert (ns.rate_hz, ns.state_timeout_s, ns.new_leader_mode, ns.log_format, ns.cpu) == (
        50.0,
        0.5,
        "cruise",
        "json",
        3,
    )


def test_zero_on_the_command_line_wins_over_the_file(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("cpu = 1\nrate_hz = 20\n")
    ns = argparse.Namespace(config=p, cpu=0, rate_hz=None)
    cli._apply_config_file(ns, argparse.ArgumentParser(prog="swarm-companion"))
    assert (ns.cpu, ns.rate_hz) == (0, 20.0)


def test_a_cpu_it_may_not_use_is_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    cpu = max(os.sched_getaffinity(0)) + 1
    with pytest.raises(SystemExit) as e:
        cli.main(
            ["--uav-id", "2", "--swarm", "a", "--mavlink", "udpout:127.0.0.1:9", "--cpu", str(cpu)]
        )
    assert e.value.code == 2
    assert f"--cpu {cpu}: not a CPU this process may run on" in capsys.readouterr().err


_PIN_CHECK = """
import os, threading
from swarm_companion.cli import pin_to_cpu
go = threading.Event()
early = threading.Thread(target=go.wait)
early.start()
pin_to_cpu(CPU)
seen = {}
late = threading.Thread(target=lambda: seen.update(late=os.sched_getaffinity(0)))
late.start(); late.join()
seen["early"] = os.sched_getaffinity(early.native_id)
seen["main"] = os.sched_getaffinity(0)
go.set(); early.join()
print(sorted(sorted(v) for v in seen.values()))
"""


def test_pin_to_cpu_covers_running_and_later_threads() -> None:
    cpu = max(os.sched_getaffinity(0))
    out = subprocess.run(
        [sys.executable, "-c", _PIN_CHECK.replace("CPU", str(cpu))],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
        cwd=Path(__file__).resolve().parent.parent,
    ).stdout
    assert out.strip() == str([[cpu], [cpu], [cpu]])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("uav_id = 3\nspeed = 4\n", "unknown key 'speed'"),
        ('uav_id = "three"\n', "uav_id must be int"),
        ("uav_id = [", "c.toml:"),
    ],
)
def test_bad_config_file_is_exit_2_with_the_reason(
    tmp_path: Path, text: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(SystemExit) as e:
        cli.main(["--config", str(p)])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_missing_required_options_are_named(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["--uav-id", "2", "--swarm", "alpha"])
    assert e.value.code == 2
    assert "--mavlink is required" in capsys.readouterr().err


def test_bad_uav_id_and_missing_formation_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        cli.main(["--uav-id", "0", "--swarm", "a", "--mavlink", "udpout:127.0.0.1:9"])
    assert "--uav-id must be 1..65535" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(
            [
                "--uav-id",
                "2",
                "--swarm",
                "a",
                "--mavlink",
                "udpout:127.0.0.1:9",
                "--formation",
                str(tmp_path / "none.toml"),
            ]
        )
    assert "no such file" in capsys.readouterr().err
