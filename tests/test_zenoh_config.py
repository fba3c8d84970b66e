"""One set of Zenoh options, with one set of rules, for every command that joins the swarm."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from swarm_companion import cli
from swarm_companion.gcs import cli as gcs_cli
from swarm_companion.zenoh_config import (
    add_zenoh_arguments,
    zenoh_config_from_args,
    zenoh_config_from_values,
)

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return p.parse_args(argv)


def test_no_option_means_zenohs_defaults() -> None:
    assert zenoh_config_from_args(_parse([])) is None


def test_explicit_endpoints_turn_scouting_off_and_take_the_mode() -> None:
    conf = zenoh_config_from_args(
        _parse(["--zenoh-listen", "tcp/127.0.0.1:7447", "--zenoh-connect", "tcp/10.0.0.2:7447",
                "--zenoh-connect", "udp/10.0.0.3:7447", "--zenoh-mode", "client"])
    )  # fmt: skip
    assert conf is not None
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("connect/endpoints")) == [
        "tcp/10.0.0.2:7447",
        "udp/10.0.0.3:7447",
    ]
    peer = zenoh_config_from_args(_parse(["--zenoh-connect", "tcp/10.0.0.2:7447"]))
    assert peer is not None and json.loads(peer.get_json("mode")) == "peer"


def test_a_config_file_is_read_and_checked_before_anything_starts(tmp_path: Path) -> None:
    conf = zenoh_config_from_args(_parse(["--zenoh-config", str(DEPLOY / "peer-loopback.json5")]))
    assert conf is not None
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(
        ValueError, match=r"--zenoh-config: Zenoh config file .*bad\.json5.* not valid"
    ):
        zenoh_config_from_args(_parse(["--zenoh-config", str(bad)]))
    with pytest.raises(ValueError, match=r"--zenoh-config .*none\.json5: no such file"):
        zenoh_config_from_args(_parse(["--zenoh-config", str(tmp_path / "none.json5")]))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--zenoh-config", "x.json5", "--zenoh-connect", "tcp/a:1"], "cannot be combined"),
        (["--zenoh-config", "x.json5", "--zenoh-mode", "peer"], "cannot be combined"),
        (["--zenoh-mode", "client"], "--zenoh-mode needs --zenoh-listen or --zenoh-connect"),
        (["--zenoh-connect", "127.0.0.1:7447"], "is not a locator like tcp/HOST:PORT"),
        (["--zenoh-listen", "tcp/"], "is not a locator like tcp/HOST:PORT"),
    ],
)
def test_the_rules_name_the_option(argv: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        zenoh_config_from_args(_parse(argv))


def test_a_config_files_keys_follow_the_same_rules() -> None:
    with pytest.raises(ValueError, match=r"c\.toml: zenoh_config cannot be combined"):
        zenoh_config_from_values("x.json5", [], ["tcp/a:1"], None, where="c.toml")
    with pytest.raises(ValueError, match=r"c\.toml: zenoh_mode must be 'peer' or 'client'"):
        zenoh_config_from_values(None, ["tcp/a:1"], [], "router", where="c.toml")


@pytest.mark.parametrize(
    ("main", "argv"),
    [
        (cli.main, ["--uav-id", "2", "--swarm", "a", "--mavlink", "udpout:127.0.0.1:9"]),
        (cli.main, ["echo", "--swarm", "a"]),
        (gcs_cli.main, ["status", "--swarm", "a", "--once"]),
        (gcs_cli.main, ["start", "--swarm", "a"]),
    ],
)
def test_every_command_refuses_the_same_bad_combination_with_exit_2(
    main: object, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    bad = ["--zenoh-mode", "client"]  # a mode without endpoints
    try:
        code = main(argv + bad)  # type: ignore[operator]
    except SystemExit as e:
        code = e.code
    assert code == 2
    assert "--zenoh-mode needs --zenoh-listen or --zenoh-connect" in capsys.readouterr().err
