"""`swarm-companion --config FILE`: the TOML keys, and clear errors for bad files and options."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from swarm_companion import cli

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "companion.toml"


def _parse(path: Path) -> argparse.Namespace:
    ns = argparse.Namespace(
        config=path, uav_id=None, swarm=None, mavlink=None, baud=None, sysid=None, zenoh_config=None,
        zenoh_listen=[], zenoh_connect=[], formation=None, rate_hz=None, state_timeout_s=None,
        autostart=False, new_leader_mode=None, log_level=None, log_format=None,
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
    assert ns.zenoh_config == Path("/etc/swarm-companion/peer-mesh.json5")
    assert (ns.rate_hz, ns.state_timeout_s, ns.new_leader_mode, ns.log_format) == (
        50.0,
        0.5,
        "cruise",
        "json",
    )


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
