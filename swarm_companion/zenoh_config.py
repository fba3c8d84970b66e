"""One set of Zenoh options for every command, and the configuration they build.

Every command that joins the swarm (`swarm-companion`, its ``echo`` and ``bench``, and each
`swarm-gcs` swarm command) takes the same flags with the same rules:

``--zenoh-config FILE``
    A Zenoh JSON5 configuration file (mode, endpoints, scouting, TLS, access control), as
    ``zenohd`` reads it. The file is read and checked before anything starts; it cannot be
    combined with the flags below.
``--zenoh-listen LOCATOR`` and ``--zenoh-connect LOCATOR`` (each may repeat)
    Explicit endpoints such as ``tcp/127.0.0.1:7447``; multicast scouting is then off, so a
    session has exactly the links given.
``--zenoh-mode peer|client``
    With explicit endpoints: a peer (the default; companions on a radio mesh) or a client of a
    ``zenohd`` router.

With none of them, Zenoh's defaults apply: a peer that finds the others by multicast scouting.

The daemon's TOML configuration takes the same four as keys (``zenoh_config``,
``zenoh_listen``, ``zenoh_connect``, ``zenoh_mode``) and `zenoh_config_from_values` applies the
same rules to them.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal

import zenoh

ZenohMode = Literal["peer", "client"]
ConfigSource = zenoh.Config | str | os.PathLike[str] | None
"""What `SwarmBus` accepts: a config, a JSON5 file to read, or None for Zenoh's defaults."""

ZENOH_MODES: tuple[ZenohMode, ...] = ("peer", "client")


def make_config(
    mode: ZenohMode = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    scouting: bool = False,
) -> zenoh.Config:
    """Build a Zenoh config in code: mode, listen/connect endpoints, multicast scouting on/off.

    Endpoints are Zenoh locators such as ``"tcp/127.0.0.1:7447"``. Exactly the endpoints given
    are used: no ``listen`` means this session accepts no connections (Zenoh's own default
    would listen on every interface), so with scouting off two sessions have one link.
    Raises ValueError naming a bad mode or endpoint.
    """
    if mode not in ZENOH_MODES:
        raise ValueError(f"Zenoh mode must be 'peer' or 'client', got {mode!r}")
    listen_list = [str(e) for e in listen]
    connect_list = [str(e) for e in connect]
    for name, endpoints in (("listen", listen_list), ("connect", connect_list)):
        for e in endpoints:
            proto, sep, address = e.partition("/")
            if not sep or not proto or not address:
                raise ValueError(f"{name} endpoint {e!r} is not a locator like tcp/HOST:PORT")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if scouting else "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen_list))
    conf.insert_json5("connect/endpoints", json.dumps(connect_list))
    return conf


def load_config(path: str | os.PathLike[str]) -> zenoh.Config:
    """Read a Zenoh JSON5 config file; errors name the file and what is wrong."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"Zenoh config file {str(p)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise ValueError(f"Zenoh config file {str(p)!r} is not valid: {exc}") from exc


def resolve_config(source: ConfigSource) -> zenoh.Config:
    """The `zenoh.Config` of a `ConfigSource` (a file is read here)."""
    if source is None:
        return zenoh.Config()
    if isinstance(source, zenoh.Config):
        return source
    return load_config(source)


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-config``, ``--zenoh-listen``, ``--zenoh-connect`` and ``--zenoh-mode``."""
    g = parser.add_argument_group("Zenoh (default: a peer with multicast scouting)")
    g.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file (mode, endpoints, TLS, access control)",
    )
    g.add_argument(
        "--zenoh-listen",
        action="append",
        default=[],
        metavar="LOCATOR",
        help="listen on this endpoint, e.g. tcp/0.0.0.0:7447 (repeatable; scouting off)",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="LOCATOR",
        help="connect to this endpoint, e.g. tcp/192.168.1.2:7447 (repeatable; scouting off)",
    )
    g.add_argument(
        "--zenoh-mode",
        choices=ZENOH_MODES,
        default=None,
        help="with explicit endpoints: peer (default) or client of a zenohd router",
    )


def zenoh_config_from_values(
    config_file: str | os.PathLike[str] | None,
    listen: Sequence[str],
    connect: Sequence[str],
    mode: str | None,
    where: str = "--zenoh",
) -> zenoh.Config | None:
    """The config the four options describe (None: Zenoh's defaults); ValueError says why not.

    ``where`` prefixes the option names in messages (``--zenoh`` for the command line, a
    file name for a configuration file).
    """
    opt = "--zenoh-" if where == "--zenoh" else f"{where}: zenoh_"
    if config_file is not None:
        if listen or connect or mode is not None:
            raise ValueError(
                f"{opt}config cannot be combined with {opt}listen, {opt}connect or {opt}mode:"
                " put the endpoints and the mode in the file"
            )
        try:
            return load_config(config_file)
        except FileNotFoundError:
            raise ValueError(f"{opt}config {config_file}: no such file") from None
        except ValueError as e:
            raise ValueError(f"{opt}config: {e}") from None
    if mode is not None and mode not in ZENOH_MODES:
        raise ValueError(f"{opt}mode must be 'peer' or 'client', got {mode!r}")
    if not listen and not connect:
        if mode is not None:
            raise ValueError(f"{opt}mode needs {opt}listen or {opt}connect endpoints")
        return None
    try:
        zmode: ZenohMode = "client" if mode == "client" else "peer"
        return make_config(zmode, listen, connect, scouting=False)
    except ValueError as e:
        raise ValueError(f"{opt}listen/{opt}connect: {e}") from None


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config | None:
    """The config of the flags `add_zenoh_arguments` added; ValueError names the bad flag."""
    return zenoh_config_from_values(
        args.zenoh_config, args.zenoh_listen, args.zenoh_connect, args.zenoh_mode
    )


__all__ = [
    "ConfigSource",
    "ZenohMode",
    "add_zenoh_arguments",
    "load_config",
    "make_config",
    "resolve_config",
    "zenoh_config_from_args",
    "zenoh_config_from_values",
]
