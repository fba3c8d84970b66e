"""`swarm-companion`: the per-vehicle daemon, plus `echo` (live swarm states) and `bench` (latency)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from swarm_companion.zenoh_config import add_zenoh_arguments, zenoh_config_from_args

log = logging.getLogger("swarm_companion")


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(
            {
                "t": round(record.created, 3),
                "level": record.levelname,
                "logger": record.name,
                "msg": record.getMessage(),
            }
        )


def setup_logging(level: str, fmt: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if fmt == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


_CONFIG_KEYS = {
    "uav_id": int,
    "swarm": str,
    "mavlink": str,
    "baud": int,
    "sysid": int,
    "zenoh_config": str,
    "zenoh_listen": list,
    "zenoh_connect": list,
    "zenoh_mode": str,
    "formation": str,
    "rate_hz": float,
    "state_timeout_s": float,
    "autostart": bool,
    "new_leader_mode": str,
    "log_level": str,
    "log_format": str,
    "cpu": int,
    "guidance": dict,
    "event_log": str,
    "zenoh_loss": str,
    "mavlink_loss": str,
    "loss_seed": int,
    "signing_key": str,
    "guided_escape": bool,
}


def pin_to_cpu(cpu: int) -> None:
    """Keep this process, every thread it has and every thread it starts, on one CPU.

    A companion's threads (MAVLink reader, loop, Zenoh's runtime) wake each other several
    times per control cycle; on one CPU those wake-ups need no inter-processor interrupt, which
    is costly on small boards and on VMs. Raises ValueError naming the CPUs it may use.
    """
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ValueError(
            f"--cpu {cpu}: not a CPU this process may run on ({', '.join(map(str, allowed))})"
        )
    for tid in os.listdir("/proc/self/task"):  # threads already started (imports may start some)
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except ProcessLookupError:
            pass  # the thread ended meanwhile


def _apply_config_file(a: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Fill options from `--config FILE` (TOML, keys as the long options with _), CLI wins."""
    path: Path = a.config
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        parser.error(f"--config {path}: {e.strerror}")
    except tomllib.TOMLDecodeError as e:
        parser.error(f"--config {path}: {e}")
    table = data.get("companion", data)
    if table is not data and "guidance" in data:  # [companion] and [guidance] side by side
        table = {**table, "guidance": data["guidance"]}
    for key, value in table.items():
        typ = _CONFIG_KEYS.get(key)
        if typ is None:
            parser.error(
                f"--config {path}: unknown key {key!r} (known: {', '.join(sorted(_CONFIG_KEYS))})"
            )
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
            parser.error(f"--config {path}: {key} must be {typ.__name__}, got {value!r}")
        if isinstance(value, list) and not all(isinstance(v, str) for v in value):
            parser.error(f"--config {path}: {key} must be a list of strings, got {value!r}")
        if isinstance(value, dict):  # the [guidance] table
            from swarm_companion.guidance_config import GuidanceSpec, GuidanceSpecError

            try:
                GuidanceSpec.from_table(value, "[guidance]")
            except GuidanceSpecError as e:
                parser.error(f"--config {path}: {e}")
        attr = {"sysid": "sysid"}.get(key, key)
        cur = getattr(a, attr, None)
        if cur is None or cur is False or cur == []:  # (0 given on the command line wins)
            if key in ("zenoh_config", "formation", "event_log", "signing_key"):
                value = Path(str(value))
            setattr(a, attr, value)


def run_daemon(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-companion",
        description="Per-vehicle formation companion: neighbours over Zenoh, setpoints over MAVLink. "
        "Subcommands: 'swarm-companion echo ...', 'swarm-companion bench ...'.",
    )
    p.add_argument("--config", type=Path, help="TOML file with any of the options below")
    p.add_argument("--uav-id", type=int, dest="uav_id")
    p.add_argument("--swarm")
    p.add_argument(
        "--mavlink", help="pymavlink connection: udpout:HOST:PORT, udpin:..., tcp:..., /dev/ttyACM0"
    )
    p.add_argument("--baud", type=int, default=None, help="serial baud rate (default 115200)")
    p.add_argument(
        "--sysid", type=int, default=None, help="autopilot system id (default: the UAV id)"
    )
    add_zenoh_arguments(p)
    p.add_argument("--formation", type=Path, help="formation TOML (default: take it from Zenoh)")
    p.add_argument("--rate-hz", type=float, dest="rate_hz", default=None)
    p.add_argument("--state-timeout-s", type=float, dest="state_timeout_s", default=None)
    p.add_argument(
        "--autostart", action="store_true", help="engage without waiting for 'swarm-gcs start'"
    )
    p.add_argument(
        "--new-leader-mode",
        choices=("cruise", "auto"),
        default=None,
        help="when a follower takes the lead: hold course and altitude (default) or fly the mission",
    )
    p.add_argument(
        "--cpu",
        type=int,
        default=None,
        help="run on this one CPU only (as systemd's CPUAffinity=): fewer cross-CPU wake-ups",
    )
    p.add_argument("--log-level", default=None, choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--log-format", default=None, choices=("text", "json"))
    p.add_argument(
        "--event-log",
        type=Path,
        dest="event_log",
        default=None,
        metavar="FILE",
        help="append every peer transition and re-assignment to FILE as JSON lines",
    )
    for side, name in (("zenoh", "Zenoh"), ("mavlink", "MAVLink")):
        p.add_argument(
            f"--{side}-loss",
            dest=f"{side}_loss",
            default=None,
            metavar="P[:BURST]",
            help=f"fault injection: lose a share P of the {name} packets in and out, in bursts "
            "of BURST on the mean (default 1: independent)",
        )
    p.add_argument(
        "--loss-seed", type=int, dest="loss_seed", default=None, help="seed of the losses (0)"
    )
    p.add_argument(
        "--signing-key",
        type=Path,
        dest="signing_key",
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing with the autopilot: the shared key (64 hex digits, mode 0600; "
        "swarm-gcs keygen makes one). Every frame sent is signed; unsigned, wrongly signed or "
        "replayed frames from the autopilot are dropped and counted",
    )
    p.add_argument(
        "--guided-escape",
        choices=("on", "off"),
        dest="guided_escape",
        default=None,
        help="on ArduPilot, keep the guided waypoint at this UAV's escape point while it "
        "follows (DO_REPOSITION once a second), where ArduPlane flies if the setpoints stop "
        "(default on; never sent to PX4)",
    )
    a = p.parse_args(argv)
    if a.config is not None:
        _apply_config_file(a, p)
    for name in ("uav_id", "swarm", "mavlink"):
        if getattr(a, name) is None:
            p.error(f"--{name.replace('_', '-')} is required (or give it in --config)")
    if not 1 <= a.uav_id <= 65535:
        p.error(f"--uav-id must be 1..65535, got {a.uav_id}")
    if a.formation is not None and not a.formation.is_file():
        p.error(f"--formation {a.formation}: no such file")
    from .fault_layer import parse_loss

    losses = {}
    for side in ("zenoh", "mavlink"):
        text = getattr(a, f"{side}_loss")
        try:
            losses[side] = None if text is None else parse_loss(text)
        except ValueError as e:
            p.error(f"--{side}-loss: {e}")
    from .signing import key_argument

    key = key_argument(p, a.signing_key)
    rate = 50.0 if a.rate_hz is None else a.rate_hz
    if not 1.0 <= rate <= 400.0:
        p.error(f"--rate-hz must be within 1..400, got {rate}")
    try:
        zenoh_cfg = zenoh_config_from_args(a)
    except ValueError as e:
        p.error(str(e))
    if a.cpu is not None:
        try:
            pin_to_cpu(a.cpu)  # before Zenoh's and the link's threads start: they inherit it
        except ValueError as e:
            p.error(str(e))
    setup_logging(a.log_level or "INFO", a.log_format or "text")

    from swarm_companion.guidance_config import GuidanceSpecError

    from .bus import BusError
    from .daemon import CompanionDaemon, DaemonConfig
    from .escape import GuidedEscape
    from .formation import FormationError
    from .link_types import LinkError

    daemon = CompanionDaemon(
        DaemonConfig(
            uav_id=a.uav_id,
            swarm=a.swarm,
            mavlink=a.mavlink,
            baud=a.baud or 115200,
            system_id=a.sysid,
            zenoh=zenoh_cfg,
            formation_file=a.formation,
            rate_hz=rate,
            state_timeout_s=a.state_timeout_s or 0.5,
            autostart=a.autostart,
            new_leader_auto=a.new_leader_mode == "auto",
            guidance=getattr(a, "guidance", None),
            event_log=a.event_log,
            zenoh_loss=losses["zenoh"],
            mavlink_loss=losses["mavlink"],
            loss_seed=a.loss_seed or 0,
            signing_key=key,
            guided_escape=GuidedEscape(enabled=a.guided_escape not in (False, "off")),
        )
    )

    def _stop(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        daemon.stop()

    def _partition(signum: int, _frame: FrameType | None) -> None:  # fault injection
        daemon.faults.partition(signum == signal.SIGUSR1)
        log.warning(
            "Zenoh links %s (signal %d)", "cut" if signum == signal.SIGUSR1 else "restored", signum
        )

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGUSR1, _partition)  # cut every Zenoh link (SIGUSR2 restores them)
    signal.signal(signal.SIGUSR2, _partition)
    try:
        return daemon.run()
    except (FormationError, GuidanceSpecError) as e:  # (the formation's and our [guidance])
        print(f"swarm-companion: error: {e}", file=sys.stderr)
        return 2  # a configuration error: systemd does not restart it (RestartPreventExitStatus)
    except (TimeoutError, OSError, LinkError, BusError) as e:
        # the autopilot or the network is not there yet: worth a restart
        print(f"swarm-companion: error: {e}", file=sys.stderr)
        return 1


def run_echo_cmd(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-companion echo", description="Print the live swarm states."
    )
    p.add_argument("--swarm", required=True)
    add_zenoh_arguments(p)
    p.add_argument("--count", type=int, default=None, help="stop after N lines")
    p.add_argument("--timeout-s", type=float, default=None, help="stop after S seconds")
    a = p.parse_args(argv)
    from .echo import run_echo

    try:
        zenoh_cfg = zenoh_config_from_args(a)
        run_echo(a.swarm, zenoh_cfg, count=a.count, timeout_s=a.timeout_s)
    except ValueError as e:
        p.error(str(e))
    return 0


def run_bench_cmd(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="swarm-companion bench", description="Latency and CPU benchmark."
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--samples", type=int, default=None, help="measured puts (default 1500)")
    p.add_argument(
        "--no-pin",
        action="store_true",
        help="let the daemon and the bare subscriber run on any CPU (default: both on the last one)",
    )
    p.add_argument(
        "--neighbours",
        type=int,
        default=None,
        help="UAVs putting states at 50 Hz: the frontal one, and more behind the follower"
        " (default 1; 4 is a swarm of five)",
    )
    p.add_argument(
        "--codec",
        action="store_true",
        help="time the state codec instead, warm and after 20 ms idle (no daemon, no Zenoh)",
    )
    p.add_argument(
        "--guard",
        action="store_true",
        help="the daemon flies with the separation guard on ([guidance.guard])",
    )
    p.add_argument(
        "--signing",
        action="store_true",
        help="run the bench twice, one after the other: without MAVLink 2 signing and with it "
        "(both results, and the signed figures over the unsigned ones)",
    )
    a = p.parse_args(argv)
    from .bench import MAX_NEIGHBOURS, compare_signing, run_bench, run_codec_bench

    if a.codec and (
        a.samples is not None or a.no_pin or a.neighbours is not None or a.guard or a.signing
    ):
        p.error(
            "--codec runs no daemon: --samples, --no-pin, --neighbours, --guard and --signing"
            " do not apply"
        )
    samples = 1500 if a.samples is None else a.samples
    if samples < 10:
        p.error(f"--samples must be at least 10, got {samples}")
    neighbours = 1 if a.neighbours is None else a.neighbours
    if not 1 <= neighbours <= MAX_NEIGHBOURS:
        p.error(f"--neighbours must be within 1..{MAX_NEIGHBOURS}, got {neighbours}")
    try:
        if a.codec:
            result = run_codec_bench()
        else:
            bench = compare_signing if a.signing else run_bench
            result = bench(samples=samples, pin=not a.no_pin, neighbours=neighbours, guard=a.guard)
    except (ValueError, RuntimeError, TimeoutError, OSError) as e:
        print(f"swarm-companion bench: error: {e}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "echo":
        return run_echo_cmd(args[1:])
    if args and args[0] == "bench":
        return run_bench_cmd(args[1:])
    return run_daemon(args)


if __name__ == "__main__":
    sys.exit(main())
