"""The `swarm-gcs` console script: the ground station's mission upload, download and clear.

    swarm-gcs upload FILE --mavlink CONN [--sysid N] [--timeout-s T] [--attempts K]
    swarm-gcs download [--out FILE] --mavlink CONN [--sysid N] [--timeout-s T]
    swarm-gcs clear --mavlink CONN [--sysid N] [--timeout-s T]
    swarm-gcs keygen FILE [--force] [--from-passphrase]
    swarm-gcs zenoh-config --swarm S --uavs 1-5 --identity uav-3 --layout mesh [--out FILE]

Each MAVLink command takes --signing-key FILE: MAVLink 2 signing with the vehicle's key.

CONN is any pymavlink connection string: udpout:HOST:PORT (we send first, e.g. to a
`sim-autopilot --mavlink udpin:HOST:PORT`), udpin:HOST:PORT (we listen), tcp:HOST:PORT, or a
serial device such as /dev/ttyUSB0 with --baud. The ground station speaks as system 255,
component 190. Each subcommand is one `Command` in `COMMANDS`; the swarm commands
(formation, start, hold, rtl, status) talk to the companions over Zenoh (`gcs_swarm`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm_companion import signing, zenoh_security
from swarm_companion.files import replaced
from swarm_companion.mav import mavlink

from . import swarm as gcs_swarm
from .mission_client import (
    FailureKind,
    LinkIds,
    MissionClient,
    TransferOutcome,
    TransferTimeouts,
    open_connection,
)
from .mission_file import (
    MavCmd,
    Mission,
    MissionFileError,
    MissionItem,
    is_wpl_path,
    items_summary,
    load_mission,
    mission_differences,
    save_mission,
)

PROG = "swarm-gcs"
EXIT_OK = 0
EXIT_FAILED = 1  # the vehicle refused, a transfer timed out, or the vehicle's mission differs
EXIT_USAGE = 2  # bad arguments, an invalid mission file, an unwritable output file: nothing sent
EXIT_NO_LINK = 3  # the connection could not be opened, or nothing heard from the vehicle
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = """exit status:
  0  success
  1  the vehicle refused the transfer, it timed out, or (upload) the mission read back differs
  2  bad arguments, an invalid mission file or output path (nothing was sent)
  3  no link: the connection could not be opened or nothing heard from --sysid in --timeout-s
  130 interrupted (Ctrl-C)
"""

# Retrying cannot help when the vehicle refused an item's content; it can when the transfer
# timed out, was cancelled (the vehicle's own item timeout) or denied (another GCS uploading).
_RETRYABLE_CODES = frozenset({mavlink.MAV_MISSION_DENIED, mavlink.MAV_MISSION_OPERATION_CANCELLED})


class CliError(Exception):
    """An error to report as `swarm-gcs: error: ...` with an exit status."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Command:
    """One subcommand: its one-line help, how to add its arguments, and what it runs."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    placeholder: bool = False  # takes any arguments and exits 2: not implemented yet


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


# --- argument types ------------------------------------------------------------------------


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def _int_range(lo: int, hi: int, what: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = lo - 1
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{what} must be {lo}..{hi}, got {text!r}")
        return v

    return parse


def _add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mavlink",
        required=True,
        metavar="CONN",
        help="pymavlink connection: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a "
        "serial device",
    )
    p.add_argument("--baud", type=_int_range(50, 10_000_000, "baud"), default=57600)
    p.add_argument(
        "--sysid", type=_int_range(1, 255, "system id"), default=1, help="vehicle system id"
    )
    p.add_argument(
        "--compid",
        type=_int_range(0, 255, "component id"),
        default=1,
        help="vehicle component id (1 = autopilot, 0 = any)",
    )
    p.add_argument(
        "--timeout-s",
        type=_positive_float,
        default=20.0,
        metavar="T",
        help="wall seconds to wait to hear the vehicle, and for each transfer (default 20)",
    )
    p.add_argument(
        "--signing-key",
        type=Path,
        metavar="FILE",
        help="MAVLink 2 signing: sign every frame with the vehicle's key, take only frames "
        "signed with it (swarm-gcs keygen makes one)",
    )


# --- the link ------------------------------------------------------------------------------


class _Link:
    """An open connection with a MissionClient on it; closed on exit, on every path."""

    def __init__(self, args: argparse.Namespace) -> None:
        key = None
        if args.signing_key is not None:
            try:
                key = signing.read_key(args.signing_key)
            except signing.SigningKeyError as e:
                raise CliError(f"--signing-key: {e}", EXIT_USAGE) from None
        try:
            self.conn: Any = open_connection(args.mavlink, baud=args.baud)
        except (OSError, ValueError) as e:
            raise CliError(f"cannot open {args.mavlink!r}: {e}", EXIT_NO_LINK) from None
        self.signing = None
        self._signed_seen = 0  # the vehicle's signed frames heard, kept at close()
        if key is not None:
            self.signing = signing.install(
                self.conn.mav, key, accept_unsigned=lambda _msg_id: False
            )
        ids = LinkIds(target_system=args.sysid, target_component=args.compid)
        self.client = MissionClient(self.conn, ids, TransferTimeouts())
        self.timeout_s: float = args.timeout_s
        self.sysid: int = args.sysid
        self.mavlink: str = args.mavlink

    def __enter__(self) -> _Link:
        try:
            if not self.client.wait_vehicle(self.timeout_s):
                hint = ""
                if self.signing is not None and self.signing.counters.refused:
                    hint = (
                        f" (signing refused {self.signing.counters.refused} frames:"
                        " is the vehicle signing with this key?)"
                    )
                raise CliError(
                    f"nothing heard from system {self.sysid} on {self.mavlink}"
                    f" in {self.timeout_s:g} s{hint}",
                    EXIT_NO_LINK,
                )
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            self._signed_seen = conn.mav.signing.sig_count
            conn.close()

    def signing_hint(self) -> str:
        """Why a transfer may have failed: the vehicle signs, and we have no key."""
        seen = self.conn.mav.signing.sig_count if self.conn is not None else self._signed_seen
        if self.signing is None and seen:
            return (
                " (the vehicle signs its frames, so it may refuse unsigned ones:"
                " give --signing-key FILE)"
            )
        return ""


def _check(outcome: TransferOutcome, what: str, link: _Link) -> None:
    if not outcome.ok:
        raise CliError(f"{what} failed: {outcome.reason}{link.signing_hint()}", EXIT_FAILED)


def _retryable(outcome: TransferOutcome) -> bool:
    if outcome.failure in (FailureKind.TIMEOUT, FailureKind.PROTOCOL):
        return True
    return outcome.failure is FailureKind.REJECTED and outcome.result_code in _RETRYABLE_CODES


# --- upload / download / clear ---------------------------------------------------------------


def _configure_upload(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="mission: QGroundControl .plan or .waypoints")
    _add_link_args(p)
    p.add_argument(
        "--attempts",
        type=_int_range(1, 20, "attempts"),
        default=3,
        help="upload attempts when a transfer times out or is cancelled (default 3)",
    )


def run_upload(args: argparse.Namespace) -> int:
    try:
        mission = load_mission(args.file)
    except MissionFileError as e:
        raise CliError(str(e), EXIT_USAGE) from None
    t0 = time.monotonic()
    with _Link(args) as link:
        outcome = link.client.upload(mission, link.timeout_s)
        attempt = 1
        while not outcome.ok and _retryable(outcome) and attempt < args.attempts:
            attempt += 1
            outcome = link.client.upload(mission, link.timeout_s)
        _check(outcome, f"upload of {args.file} (attempt {attempt} of {args.attempts})", link)
        readback = link.client.download(link.timeout_s)
        _check(readback, "download to verify the upload", link)
        assert readback.items is not None
        # ArduPilot replaces item 0 with the vehicle's own home, so home is not compared.
        diffs = mission_differences(mission, readback.items, include_home=False)
        if diffs:
            lines = "\n  ".join(diffs)
            raise CliError(
                f"the mission read back from system {link.sysid} differs from {args.file}:\n"
                f"  {lines}",
                EXIT_FAILED,
            )
        retries = outcome.retries + readback.retries
    print(
        f"uploaded {args.file} to system {args.sysid}: {items_summary(mission.items)}; "
        f"verified by download in {time.monotonic() - t0:.2f} s "
        f"({attempt} attempt{'s' if attempt > 1 else ''}, {retries} resends)"
    )
    return EXIT_OK


def _configure_download(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        metavar="FILE",
        help="write the mission here (.plan, or QGC WPL for .waypoints/.txt), atomically; "
        "without it, print a table",
    )
    _add_link_args(p)


def _table(items: Sequence[MissionItem]) -> str:
    rows = [
        f"{'seq':>3} {'command':<20} {'frame':>5} {'param1':>9} {'param2':>9} {'param3':>9} "
        f"{'param4':>9} {'lat_deg':>12} {'lon_deg':>13} {'alt_m':>8}"
    ]
    for it in items:
        try:
            name = "home" if it.seq == 0 else MavCmd(it.command).name
        except ValueError:
            name = str(it.command)
        rows.append(
            f"{it.seq:>3} {name:<20} {it.frame:>5} {it.param1:>9.6g} {it.param2:>9.6g} "
            f"{it.param3:>9.6g} {it.param4:>9.6g} {it.lat_deg:>12.7f} {it.lon_deg:>13.7f} "
            f"{it.alt_m:>8.6g}"
        )
    return "\n".join(rows)


def run_download(args: argparse.Namespace) -> int:
    out: Path | None = Path(args.out) if args.out else None
    if out is not None:
        try:
            is_wpl_path(out)
        except ValueError as e:
            raise CliError(f"--out: {e}", EXIT_USAGE) from None
        if not out.parent.is_dir():
            raise CliError(f"--out: directory {out.parent} does not exist", EXIT_USAGE)
    with _Link(args) as link:
        outcome = link.client.download(link.timeout_s)
    _check(outcome, f"download from system {args.sysid}", link)
    assert outcome.items is not None
    items = outcome.items
    if out is None:
        if not items:
            print(f"system {args.sysid} holds no mission (0 items)")
        else:
            print(_table(items))
        return EXIT_OK
    if not items:
        raise CliError(f"system {args.sysid} holds no mission; {out} not written", EXIT_FAILED)
    try:
        save_mission(Mission(items, source=f"system {args.sysid}"), out)
    except OSError as e:
        raise CliError(f"cannot write {out}: {e.strerror or e}", EXIT_USAGE) from None
    print(f"downloaded {items_summary(items)} from system {args.sysid} to {out}")
    return EXIT_OK


def _configure_clear(p: argparse.ArgumentParser) -> None:
    _add_link_args(p)


def run_clear(args: argparse.Namespace) -> int:
    with _Link(args) as link:
        outcome = link.client.clear(link.timeout_s)
    _check(outcome, f"clear on system {args.sysid}", link)
    print(f"cleared the mission on system {args.sysid}")
    return EXIT_OK


# --- keygen ------------------------------------------------------------------------------------


def _configure_keygen(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", type=Path, help="where to write the key (mode 0600)")
    p.add_argument("--force", action="store_true", help="replace FILE if it exists")
    p.add_argument(
        "--from-passphrase",
        action="store_true",
        help="derive the key from a passphrase read from standard input, as MAVProxy's "
        "'signing setup PASSPHRASE' does (SHA-256 of it), instead of drawing a random one",
    )


def run_keygen(args: argparse.Namespace) -> int:
    passphrase = None
    if args.from_passphrase:
        passphrase = sys.stdin.readline().rstrip("\r\n")
        if not passphrase:
            raise CliError("--from-passphrase: no passphrase on standard input", EXIT_USAGE)
    try:
        signing.write_key(args.file, force=args.force, passphrase=passphrase)
    except signing.SigningKeyError as e:
        raise CliError(str(e), EXIT_USAGE) from None
    except OSError as e:
        raise CliError(f"signing key {args.file}: {e.strerror or e}", EXIT_USAGE) from None
    f = args.file
    print(
        f"wrote a MAVLink 2 signing key to {f} (mode 0600). Give the same file to the\n"
        f"vehicle's autopilot, its companion and the ground station:\n"
        f"  sim-autopilot ... --signing-key {f} --require-signing\n"
        f'  swarm-companion ... --signing-key {f}   (or signing_key = "{f}" in --config)\n'
        f"  swarm-gcs upload|download|clear ... --signing-key {f}\n"
        f"On ArduPilot, install it over USB (SETUP_SIGNING): with --from-passphrase, MAVProxy's\n"
        f"'signing setup PASSPHRASE' installs this same key. Copy it to the companion\n"
        f"computer as /etc/swarm-companion/keys/ with mode 0600 (see deploy/README.md)."
    )
    return EXIT_OK


# --- zenoh-config -------------------------------------------------------------------------------


def _uav_list(text: str) -> list[int]:
    """``1-5`` or ``1,2,7`` (or both: ``1-3,7``) as a list of ids."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out += list(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected UAV ids such as 1-5 or 1,2,7, got {text!r}"
        ) from None
    return out


def _configure_zenoh_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--swarm", required=True, help="swarm name (Zenoh key chunk)")
    p.add_argument("--uavs", required=True, type=_uav_list, help="every UAV id: 1-5 or 1,2,7")
    p.add_argument("--identity", required=True, help="whose configuration: uav-N, gcs or router")
    p.add_argument(
        "--layout",
        required=True,
        choices=zenoh_security.LAYOUTS,
        help="mesh: peers on a radio mesh; loopback: peers on explicit endpoints; client: a "
        "client of the router; router: the router",
    )
    p.add_argument(
        "--keys",
        default="/etc/swarm-companion/keys",
        help="where ca.pem and IDENTITY.pem/.key are on that node (default %(default)s)",
    )
    p.add_argument("--listen", action="append", default=[], metavar="LOCATOR")
    p.add_argument("--connect", action="append", default=[], metavar="LOCATOR")
    p.add_argument(
        "--interface", default="auto", help="mesh: the mesh network interface (bat0, wlan0)"
    )
    p.add_argument("--out", type=Path, metavar="FILE", help="write here (default: print)")


def run_zenoh_config(args: argparse.Namespace) -> int:
    try:
        conf = zenoh_security.secure_config(
            args.layout,
            args.swarm,
            args.uavs,
            args.identity,
            args.keys,
            listen=args.listen,
            connect=args.connect,
            interface=args.interface,
        )
    except ValueError as e:
        raise CliError(str(e), EXIT_USAGE) from None
    uavs = ",".join(str(u) for u in args.uavs)
    text = (
        f"// Zenoh configuration of {args.identity} in swarm {args.swarm!r} (UAVs {uavs}),"
        f" {args.layout} layout: swarm-gcs zenoh-config\n" + json.dumps(conf, indent=2) + "\n"
    )
    if args.out is None:
        print(text, end="")
        return EXIT_OK
    try:
        with replaced(args.out) as f:
            f.write(text)
    except OSError as e:
        raise CliError(f"--out {args.out}: {e.strerror or e}", EXIT_USAGE) from None
    print(f"wrote {args.out}")
    return EXIT_OK


COMMANDS: dict[str, Command] = {
    "upload": Command(
        "upload a mission file, then read it back and compare", _configure_upload, run_upload
    ),
    "download": Command("read the vehicle's mission", _configure_download, run_download),
    "clear": Command("delete the vehicle's mission", _configure_clear, run_clear),
    "keygen": Command(
        "write a new MAVLink 2 signing key for a vehicle", _configure_keygen, run_keygen
    ),
    "zenoh-config": Command(
        "write a member's Zenoh configuration: mutual TLS and access control",
        _configure_zenoh_config,
        run_zenoh_config,
    ),
}
COMMANDS.update(
    {
        "formation": Command(
            "publish a formation plan to the swarm over Zenoh (late joiners too)",
            gcs_swarm.configure_formation,
            gcs_swarm.run_formation,
        ),
        "start": Command(
            "start the swarm's flight (leader AUTO, followers GUIDED)",
            gcs_swarm.configure_command,
            gcs_swarm.run_start,
        ),
        "hold": Command(
            "make the whole swarm hold (LOITER)", gcs_swarm.configure_command, gcs_swarm.run_hold
        ),
        "rtl": Command(
            "send the whole swarm home (RTL)", gcs_swarm.configure_command, gcs_swarm.run_rtl
        ),
        "status": Command(
            "live table of the swarm (--once --json for scripts)",
            gcs_swarm.configure_status,
            gcs_swarm.run_status,
        ),
    }
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Ground station of the swarm: missions over MAVLink; formation, start/hold/rtl and status over Zenoh.",
        epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, cmd in COMMANDS.items():
        p = sub.add_parser(
            name,
            help=cmd.help,
            description=cmd.help,
            epilog=EXIT_CODES_HELP,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        cmd.configure(p)
        p.set_defaults(run=cmd.run, placeholder=cmd.placeholder)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra and not args.placeholder:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        status: int = args.run(args)
        return status
    except (CliError, gcs_swarm.GcsError) as e:
        _error(str(e))
        return e.status
    except KeyboardInterrupt:
        _error("interrupted")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
