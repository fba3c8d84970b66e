"""The `sim-autopilot` console script: serve one simulated Aerosonde over MAVLink, or run tools.

    sim-autopilot [--instance I] [--sysid N] [--mavlink udpin:HOST:PORT] [--out udp:HOST:PORT ...]
                  [--home LAT,LON,ALT_M] [--start EAST_M,NORTH_M,ALT_M] [--heading-deg H]
                  [--airspeed-mps V] [--speedup K] [--seed S] [--wind-ned-mps N,E,D]
                  [--turbulence none|light|moderate|severe] [--gusts field|streams]
                  [--turbulence-ref-alt-m H] [--params FILE]
    sim-autopilot trim --airspeed-mps V [--turn-radius-m R] [--climb-angle-deg G] [--json]
    sim-autopilot bench [--json] [--quick]

`--instance I` stands for system id I+1 on udpin:127.0.0.1:(14560 + 10·I), as ArduPilot's
multi-instance SITL numbers its instances; an explicit --sysid or --mavlink wins. `--start`
is East, North and altitude above home in metres (the order of the paper's Table 4); inside
the simulation that is NED (north, east, -altitude) at the home position. Bad arguments give
one message and exit status 2; SIGINT/SIGTERM end the server with status 0.

Turbulence: `--gusts field` (the default) samples one frozen Dryden field that is a function
of (--seed, position relative to --home, time) only, so separate processes given the same
--seed, --home and --turbulence-ref-alt-m fly through the same air; `--gusts streams` gives
this aircraft its own Dryden filters, independent of the others only if every aircraft has
its own --seed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .extras import missing_extra

BASE_PORT = 14560
PORT_STRIDE = 10
TURBULENCE_LEVELS = ("none", "light", "moderate", "severe")
GUST_MODELS = ("field", "streams")  # = vehicle.GUST_MODELS (not imported: --help stays light)

log = logging.getLogger("sim_autopilot")


def number_list_arg(n: int, what: str) -> Callable[[str], tuple[float, ...]]:
    """An argparse type: `n` comma-separated finite numbers."""

    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            values = ()
        if len(values) != n or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return values

    return parse


def endpoint_arg(schemes: tuple[str, ...]) -> Callable[[str], tuple[str, int]]:
    """An argparse type: SCHEME:HOST:PORT with SCHEME in `schemes`, port 1..65535."""

    def parse(text: str) -> tuple[str, int]:
        parts = text.split(":")
        if len(parts) != 3 or parts[0] not in schemes or not parts[1]:
            raise argparse.ArgumentTypeError(f"expected {schemes[0]}:HOST:PORT, got {text!r}")
        try:
            port = int(parts[2])
        except ValueError:
            port = -1
        if not 1 <= port <= 65535:
            raise argparse.ArgumentTypeError(f"port in {text!r} must be 1..65535")
        return parts[1], port

    return parse


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def seed_arg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"seed must be an integer >= 0, got {text!r}")
    return v


def _height(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a height >= 0 m, got {text!r}")
    return v


DEFAULT_N_MODES = 1024
"""`turbulence_field.DEFAULT_N_MODES` (restated: this module loads without the simulator)."""
MIN_N_MODES = 32
"""`turbulence_field.MIN_N_MODES`."""


def field_modes_arg(text: str) -> int:
    """A field's Fourier mode count: an integer >= `MIN_N_MODES`."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < MIN_N_MODES:
        raise argparse.ArgumentTypeError(
            f"field modes must be an integer >= {MIN_N_MODES}, got {text!r}"
        )
    return v


def _sysid(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"system id must be 1..255, got {text!r}")
    return v


def _instance(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 254 or BASE_PORT + PORT_STRIDE * v > 65535:
        raise argparse.ArgumentTypeError(f"instance must be 0..254, got {text!r}")
    return v


def _radius(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if math.isnan(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"turn radius must be > 0 m (or inf), got {text!r}")
    return v


def serve_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim-autopilot",
        description="One simulated Aerosonde with its autopilot, served over MAVLink 2 (UDP). "
        "Subcommands: 'sim-autopilot trim ...', 'sim-autopilot bench ...'.",
    )
    p.add_argument("--instance", type=_instance, help="shortcut: sysid I+1, port 14560+10*I")
    p.add_argument("--sysid", type=_sysid, help="MAVLink system id (default 1, or instance+1)")
    p.add_argument(
        "--mavlink",
        type=endpoint_arg(("udpin",)),
        metavar="udpin:HOST:PORT",
        help="address to listen on (default udpin:127.0.0.1:14560+10*instance)",
    )
    p.add_argument(
        "--out",
        type=endpoint_arg(("udp", "udpout")),
        action="append",
        default=[],
        metavar="udp:HOST:PORT",
        help="also send all telemetry here (repeatable)",
    )
    p.add_argument(
        "--home",
        type=number_list_arg(3, "LAT,LON,ALT_M"),
        metavar="LAT,LON,ALT_M",
        help="home position: WGS-84 degrees and metres AMSL",
    )
    p.add_argument(
        "--start",
        type=number_list_arg(3, "EAST_M,NORTH_M,ALT_M"),
        default=(0.0, 0.0, 1000.0),
        metavar="EAST_M,NORTH_M,ALT_M",
        help="start position relative to home: east, north, altitude (m); default 0,0,1000",
    )
    p.add_argument("--heading-deg", type=_finite, default=90.0, help="start heading, deg")
    p.add_argument("--airspeed-mps", type=_positive, default=20.0, help="start airspeed, m/s")
    p.add_argument("--speedup", type=_positive, default=1.0, help="simulated s per wall s")
    p.add_argument(
        "--seed",
        type=seed_arg,
        default=0,
        help="seed of the turbulence (default 0); with --gusts field give every aircraft of a "
        "run the same seed so they share one field, with --gusts streams a different one each",
    )
    p.add_argument(
        "--wind-ned-mps",
        type=number_list_arg(3, "N,E,D"),
        default=(0.0, 0.0, 0.0),
        metavar="N,E,D",
        help="steady wind velocity, NED, m/s",
    )
    p.add_argument("--turbulence", choices=TURBULENCE_LEVELS, default="none")
    p.add_argument(
        "--gusts",
        choices=GUST_MODELS,
        default="field",
        help="field (default): one frozen Dryden field, shared by every aircraft of a run that "
        "gets the same --seed (and --home, --turbulence-ref-alt-m); streams: independent "
        "Dryden filters per aircraft, which need a different --seed per aircraft",
    )
    p.add_argument(
        "--turbulence-ref-alt-m",
        type=_height,
        metavar="H",
        help="with --gusts field: height above home (m) whose MIL-F-8785C scale length the "
        "field uses (default this aircraft's start altitude; give all aircraft the same, "
        "e.g. the leader's)",
    )
    p.add_argument(
        "--field-modes",
        type=field_modes_arg,
        default=DEFAULT_N_MODES,
        metavar="M",
        help=f"with --gusts field: Fourier modes of the field (default {DEFAULT_N_MODES}; every "
        "aircraft of a run needs the same)",
    )
    p.add_argument("--params", type=Path, metavar="FILE", help="TOML file of NAME = value")
    p.add_argument(
        "--setpoint-log",
        type=Path,
        metavar="FILE",
        help="write the simulated time of every accepted SET_ATTITUDE_TARGET here, one per line",
    )
    p.add_argument(
        "--signing-key",
        type=Path,
        metavar="FILE",
        help="MAVLink 2 signing: sign every frame with this key (64 hex digits, mode 0600; "
        "swarm-gcs keygen makes one) and drop signed frames that fail the check",
    )
    p.add_argument(
        "--require-signing",
        action="store_true",
        help="with --signing-key: also drop every unsigned frame that would change anything "
        "(setpoints, commands, modes, mission, parameters); unsigned reads are answered",
    )
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def trim_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-autopilot trim", description="Aerosonde trim point")
    p.add_argument("--airspeed-mps", type=_positive, required=True)
    p.add_argument("--turn-radius-m", type=_radius, default=math.inf, help="default inf")
    p.add_argument("--climb-angle-deg", type=_finite, default=0.0, help="flight-path angle")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def bench_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-autopilot bench", description="speed benchmark")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="short run (for tests)")
    return p


def _print_report(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    for k, v in report.items():
        print(f"{k}: {v}")


def _missing(extra: str, what: str) -> bool:
    """Print the one-line message and say True when an extra `what` needs is not installed."""
    message = missing_extra(extra, what)
    if message is not None:
        print(f"sim-autopilot: error: {message}", file=sys.stderr)
    return message is not None


def run_trim(argv: Sequence[str]) -> int:
    args = trim_parser().parse_args(argv)
    if _missing("sim", "sim-autopilot trim"):
        return 2
    from . import trim  # lazy: only this subcommand needs it

    report = trim.trim_report(args.airspeed_mps, args.turn_radius_m, args.climb_angle_deg)
    _print_report(dict(report), args.json)
    return 0


def run_bench(argv: Sequence[str]) -> int:
    args = bench_parser().parse_args(argv)
    if _missing("sim", "sim-autopilot bench") or _missing("bench", "sim-autopilot bench"):
        return 2
    from . import bench  # lazy: only this subcommand

    _print_report(dict(bench.run_bench(quick=args.quick)), args.json)
    return 0


def resolve_endpoint(
    instance: int | None, sysid: int | None, mavlink: tuple[str, int] | None
) -> tuple[int, tuple[str, int]]:
    """(system id, listen address) from --instance / --sysid / --mavlink (explicit wins)."""
    inst = 0 if instance is None else instance
    return (
        sysid if sysid is not None else inst + 1,
        mavlink if mavlink is not None else ("127.0.0.1", BASE_PORT + PORT_STRIDE * inst),
    )


def vehicle_config(args: argparse.Namespace) -> Any:
    """The VehicleConfig of parsed server arguments; ValueError names a bad one.

    --start is (east, north, altitude above home), the paper's Table 4 order; the vehicle
    takes NED at home, so it becomes start_ned_m = (north, east, -altitude).
    """
    from .vehicle import VehicleConfig

    east, north, alt = args.start
    home: dict[str, float] = {}
    if args.home is not None:
        lat, lon, home_alt = args.home
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise ValueError(f"--home: latitude/longitude out of range: {lat}, {lon}")
        home = {"home_lat_deg": lat, "home_lon_deg": lon, "home_alt_m": home_alt}
    return VehicleConfig(
        **home,  # type: ignore[arg-type]
        start_ned_m=(north, east, -alt),
        heading_deg=args.heading_deg,
        airspeed_mps=args.airspeed_mps,
        wind_ned_mps=args.wind_ned_mps,
        turbulence=args.turbulence,
        seed=args.seed,
        gusts=args.gusts,
        field_ref_alt_m=args.turbulence_ref_alt_m,
        field_modes=args.field_modes,
    )


def run_server(argv: Sequence[str]) -> int:
    parser = serve_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level,
        stream=sys.stderr,
        format="%(asctime)s sim-autopilot %(levelname)s %(message)s",
    )
    sysid, bind = resolve_endpoint(args.instance, args.sysid, args.mavlink)
    if args.require_signing and args.signing_key is None:
        parser.error("--require-signing needs --signing-key FILE")
    from swarm_companion.signing import key_argument

    key = key_argument(parser, args.signing_key)
    if _missing("sim", "sim-autopilot"):
        return 2

    # heavy imports after argument checks, so `--help` and bad arguments answer at once
    from .mavlink_vehicle import MavlinkServer, MavlinkVehicle
    from .params import ParamError, ParamStore
    from .setpoint_log import SetpointLog
    from .vehicle import SimVehicle

    params = ParamStore()
    if args.params is not None:
        try:
            params.load_file(args.params)
        except ParamError as e:
            parser.error(f"--params: {e}")
    try:
        vehicle = SimVehicle(vehicle_config(args), params)
    except ValueError as e:
        parser.error(str(e))
    core = MavlinkVehicle(
        vehicle,
        sysid,
        boot_unix_us=round(time.time() * 1e6),
        signing_key=key,
        require_signing=args.require_signing,
    )
    try:
        server = MavlinkServer(core, bind, args.out, speedup=args.speedup)
    except OSError as e:
        log.error("cannot listen on udp %s:%d: %s", bind[0], bind[1], e)
        return 1
    with contextlib.ExitStack() as stack:
        stack.enter_context(server)
        if args.setpoint_log is not None:
            try:
                setpoints = stack.enter_context(SetpointLog(args.setpoint_log))
            except OSError as e:
                parser.error(f"--setpoint-log {args.setpoint_log}: {e.strerror}")
            core.on_setpoint = setpoints.add
        server.install_signal_handlers()
        outs = ", ".join(f"{h}:{p}" for h, p in server.outs) or "none"
        log.info(
            "sysid %d listening on udp %s:%d, out: %s, speedup %g, signing %s",
            sysid,
            *server.address,
            outs,
            args.speedup,
            "required" if args.require_signing else "on" if key is not None else "off",
        )
        server.run()
        c = core.counters
        log.info(
            "stopped at t=%.2f s simulated: %d datagrams in (%d bad), %d frames refused by"
            " signing, %d messages out",
            vehicle.time_s,
            c.rx_datagrams,
            c.rx_bad_datagrams,
            core.signing_refused,
            c.tx_messages,
        )
    return 0


LIST_OPTIONS = frozenset({"--home", "--start", "--wind-ned-mps"})
_NUMBER_LIST = re.compile(r"^-[0-9.][0-9.eE+-]*(,[-+0-9.eE]*)*$")


def join_negative_lists(argv: Sequence[str]) -> list[str]:
    """`--home -35.3,149.1,0` -> `--home=-35.3,149.1,0`: argparse would read the value,
    which starts with '-', as an option (southern latitudes, western longitudes, descents)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a in LIST_OPTIONS and i + 1 < len(argv) and _NUMBER_LIST.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = join_negative_lists(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "trim":
        return run_trim(args[1:])
    if args and args[0] == "bench":
        return run_bench(args[1:])
    return run_server(args)


if __name__ == "__main__":
    sys.exit(main())
