"""`swarm-sim sitl`: a formation flight with real processes, one sim-autopilot and one companion per UAV.

What it does, in order:
1. picks free loopback ports (a MAVLink UDP port per autopilot, a Zenoh TCP port per companion);
2. starts every `sim-autopilot` (Table 4 initial conditions from the scenario, the scenario's
   environment and parameters) and connects a recorder to each over MAVLink (the autopilots
   serve several clients on one port), writing a tlog per vehicle when asked;
3. uploads the leader's mission to every autopilot with the ground station's mission client
   (so that a promoted leader can fly it too), downloads it back and compares;
4. starts every `swarm-companion` (Zenoh peers, a full mesh of explicit endpoints, no
   multicast) without a formation file, and publishes the formation to them over Zenoh as the
   ground station does (a queryable, so late joiners get it too);
5. waits until every companion reports, then sends the swarm START command and records every
   vehicle's state until `duration_s` of simulated time have passed, injecting the scenario's
   and the options' faults (`faults.py`) on the way; simulated time is the furthest any
   autopilot still flying has got since START (no one vehicle's clock), and a wall-clock
   deadline (twice the flight's wall time at the speed-up, plus a minute) ends a run whose
   simulators fall behind or stop;
6. stops every process it started (SIGTERM, then SIGKILL) on every path, Ctrl-C included,
   aligns the tracks on a common time base, and writes the report, plots and tlogs.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from swarm_companion import signing
from swarm_companion.bus import SwarmBus
from swarm_companion.companion import IsolationFallback
from swarm_companion.fault_layer import parse_loss
from swarm_companion.gcs.mission_client import LinkIds, MissionClient
from swarm_companion.gcs.mission_file import mission_differences
from swarm_companion.gcs.swarm import publish_formation, send_command
from swarm_companion.hierarchy import assignment
from swarm_companion.modes import SwarmCommand
from swarm_companion.zenoh_config import make_config
from swarm_companion.zenoh_security import secure_config

from ..mav import mavutil
from ..setpoint_log import read_setpoint_log
from .faults import Fault, check_faults, core_event
from .files import replaced
from .metrics import CONVERGE_RADIUS_BY_TURBULENCE_M, Tracks, build_report
from .recorder import Recorder, align_tracks
from .scenario import Scenario, top_speed_mps

log = logging.getLogger("swarm_sim.sitl")

# Default stream rates for SITL autopilots: only what the companions and the recorder ask for
# is streamed (they raise their streams with SET_MESSAGE_INTERVAL), to spare the two cores.
COMPANION_RATE_HZ = 50.0
"""The companions' setpoint rate (`swarm-companion --rate-hz`'s default)."""
SITL_STREAM_PARAMS = {"SR_ATTITUDE_HZ": 0.0, "SR_POSITION_HZ": 0.0, "SR_EXTRA_HZ": 2.0}


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# the fault actions carried out by a signal to the companion (its fault layer: SIGUSR1 cuts
# its Zenoh links, SIGUSR2 restores them)
_SIGNALS = {
    "freeze": signal.SIGSTOP,
    "thaw": signal.SIGCONT,
    "partition": signal.SIGUSR1,
    "heal": signal.SIGUSR2,
}


@dataclass(frozen=True)
class SitlOptions:
    speedup: float | None = None  # default: the scenario's
    duration_s: float | None = None  # default: the scenario's
    report: Path | None = None
    plot_dir: Path | None = None
    tlog_dir: Path | None = None
    log_dir: Path | None = None  # process logs; default a temp dir removed at the end
    progress: bool = True
    startup_timeout_s: float = 60.0
    # scripted actions at simulated times after START: (t_s, action, uav id), action one of
    # "kill_companion" (SIGKILL, as a crash), "start_companion", "kill_autopilot"
    actions: tuple[tuple[float, str, int], ...] = ()
    # faults injected besides the scenario's own (`faults.py`)
    faults: tuple[Fault, ...] = ()
    # wall-clock limit of the flight after START, s (None: 2 x duration / speed-up + 60 s)
    wall_deadline_s: float | None = None
    # every companion's fault layer: packet loss "P" or "P:BURST" on its Zenoh side (as
    # states arrive, per link) and its MAVLink side (both ways) (`swarm_companion.fault_layer`),
    # seeded by the UAV id
    zenoh_loss: str | None = None
    mavlink_loss: str | None = None
    # every companion's --state-timeout-s (None: the daemon's default, 0.5 s)
    state_timeout_s: float | None = None
    # ground stations (host, UDP port) that every autopilot also streams to and hears from,
    # as ArduPilot SITL's --out: QGroundControl or MAVProxy sees the whole swarm live
    gcs: tuple[tuple[str, int], ...] = ()
    # MAVLink 2 signing: a key per vehicle, made in the log directory; each autopilot requires
    # signing, and its companion and the harness's own links sign with its key
    signing: bool = False
    # Zenoh with mutual TLS and access control: a CA and a certificate per UAV and for the
    # harness (as the ground station) in the log directory (deploy/zenoh/make-certs.sh), and
    # each companion's configuration from `zenoh_security.secure_config` (loopback layout)
    zenoh_tls: bool = False


MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "make-certs.sh"


@dataclass
class _Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path


class SitlRun:
    """One SITL formation flight of a scenario; `run()` returns the report dict."""

    def __init__(self, scenario: Scenario, options: SitlOptions) -> None:
        self.sc = scenario
        self.opt = options
        self.speedup = options.speedup or scenario.speedup
        self.duration_s = options.duration_s or scenario.duration_s
        self._procs: list[_Proc] = []
        self._recorders: dict[int, Recorder] = {}
        # after `run`: each companion's counters at its stop, and each autopilot's setpoint
        # arrivals (s on the common time base, START at 0)
        self.daemon_counters: dict[int, dict[str, Any]] = {}
        self.arrivals: dict[int, np.ndarray] = {}
        self._expected_dead: set[str] = set()
        self._keys: dict[int, bytes] = {}  # each vehicle's signing key (with opt.signing)
        self.faults = check_faults(
            "swarm-sim sitl", (*scenario.faults, *options.faults), scenario.ids, self.duration_s
        )
        for flag, text in (
            ("--zenoh-loss", options.zenoh_loss),
            ("--mavlink-loss", options.mavlink_loss),
        ):
            if text is not None:  # (the companions parse it again; refused here, before them)
                try:
                    parse_loss(text)
                except ValueError as e:
                    raise ValueError(f"{flag}: {e}") from None
        self.lost: dict[int, float] = {}  # UAVs killed: when, s after START
        self.action_log: list[dict[str, Any]] = []
        self._log_dir = Path(".")
        self.mav_ports = {u.uav_id: free_port(socket.SOCK_DGRAM) for u in scenario.uavs}
        self.zenoh_ports = {u.uav_id: free_port(socket.SOCK_STREAM) for u in scenario.uavs}

    # --- processes ----------------------------------------------------------------------------
    def _spawn(
        self, name: str, argv: list[str], log_dir: Path, log_name: str | None = None
    ) -> _Proc:
        path = log_dir / f"{log_name or name}.log"
        f = path.open("wb")
        try:
            p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        finally:
            f.close()
        proc = _Proc(name, p, path)
        self._procs.append(proc)
        return proc

    def _stop_all(self) -> None:
        for r in self._recorders.values():
            r.stop()
        for proc in self._procs:  # a frozen process would not act on SIGTERM until continued
            if proc.popen.poll() is None:
                proc.popen.send_signal(signal.SIGCONT)
        # companions first (their autopilots would fall back to LOITER), then autopilots
        for proc in sorted(self._procs, key=lambda p: not p.name.startswith("companion")):
            if proc.popen.poll() is None:
                proc.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        for proc in self._procs:
            try:
                proc.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.popen.kill()
                proc.popen.wait()
        for r in self._recorders.values():
            r.join(timeout=5.0)

    def _companion(self, uid: int) -> _Proc | None:
        return next((p for p in reversed(self._procs) if p.name == f"companion-{uid}"), None)

    def _do(self, action: str, uid: int, t_s: float) -> None:
        log.info("t = %.1f s: %s %d", t_s, action, uid)
        self.action_log.append({"t_s": round(t_s, 2), "kind": action, "uav": uid, "detail": ""})
        if action == "kill_companion":
            self._kill(f"companion-{uid}")
        elif action == "start_companion":
            n = sum(1 for p in self._procs if p.name.startswith(f"companion-{uid}"))
            self._spawn(
                f"companion-{uid}",
                self._companion_argv(uid),
                self._log_dir,
                log_name=f"companion-{uid}.{n}",
            )
        elif action == "kill_autopilot":
            self._kill(f"autopilot-{uid}")
        elif action == "kill":  # the UAV is lost: both its processes at once
            self._kill(f"autopilot-{uid}", f"companion-{uid}")
            self.lost[uid] = t_s
        elif action in _SIGNALS:
            proc = self._companion(uid)
            if proc is not None and proc.popen.poll() is None:
                proc.popen.send_signal(_SIGNALS[action])
        else:
            raise ValueError(f"unknown action {action!r}")

    def _kill(self, *names: str) -> None:
        self._expected_dead.update(names)
        procs = [p for p in self._procs if p.name in names and p.popen.poll() is None]
        for proc in procs:
            proc.popen.kill()
        for proc in procs:
            proc.popen.wait()

    def _check_alive(self) -> None:
        for proc in self._procs:
            if proc.name in self._expected_dead:
                continue
            rc = proc.popen.poll()
            if rc is not None:
                tail = proc.log_path.read_text(errors="replace").splitlines()[-5:]
                raise RuntimeError(f"{proc.name} exited with code {rc}: " + " | ".join(tail))

    def params_of(self, uid: int) -> dict[str, float]:
        """The parameters UAV ``uid``'s sim-autopilot process is started with: the stream
        rates, the SITL failsafe settings, the scenario's and the UAV's own."""
        return {**SITL_STREAM_PARAMS, **failsafe_params(self.sc, uid), **self.sc.params_for(uid)}

    def _sim_argv(self, uid: int, params_file: Path) -> list[str]:
        u = self.sc.start_of(uid)
        h = self.sc.home
        argv = [
            sys.executable, "-m", "sim_autopilot.cli",
            "--sysid", str(uid),
            "--mavlink", f"udpin:127.0.0.1:{self.mav_ports[uid]}",
            f"--home={h[0]},{h[1]},{h[2]}",
            f"--start={u.start_enu_m[0]},{u.start_enu_m[1]},{u.start_enu_m[2]}",
            "--heading-deg", str(u.heading_deg),
            "--airspeed-mps", str(u.airspeed_mps),
            "--speedup", str(self.speedup),
            f"--wind-ned-mps={','.join(str(w) for w in self.sc.wind_ned_mps)}",
            "--turbulence", self.sc.turbulence,
            "--gusts", self.sc.gusts,
            "--log-level", "WARNING",
            "--params", str(params_file),
            "--setpoint-log", str(self._setpoint_log(uid)),
        ]  # fmt: skip
        argv += ["--seed", str(self.sc.turbulence_seed(uid))]
        for host, port in self.opt.gcs:
            argv += ["--out", f"udp:{host}:{port}"]
        if self.opt.signing:
            argv += ["--signing-key", str(self._key_path(uid)), "--require-signing"]
        if self.sc.gusts == "field":  # one field for the run: L from one reference height
            argv += ["--turbulence-ref-alt-m", str(self.sc.field_ref_alt_m)]
            argv += ["--field-modes", str(self.sc.field_modes)]
        return argv

    def _companion_argv(self, uid: int) -> list[str]:
        ids = list(self.sc.ids)
        earlier = ids[: ids.index(uid)]
        argv = [
            sys.executable, "-m", "swarm_companion.cli",
            "--uav-id", str(uid),
            "--swarm", self.sc.formation.swarm,
            "--mavlink", f"udpout:127.0.0.1:{self.mav_ports[uid]}",
            "--log-level", "INFO",
            "--event-log", str(self._event_log(uid)),
        ]  # fmt: skip
        if self.opt.zenoh_tls:
            argv += ["--zenoh-config", str(self._zenoh_config_path(uid))]
        else:
            argv += ["--zenoh-listen", f"tcp/127.0.0.1:{self.zenoh_ports[uid]}"]
            for e in earlier:
                argv += ["--zenoh-connect", f"tcp/127.0.0.1:{self.zenoh_ports[e]}"]
        if self.opt.zenoh_loss is not None:
            argv += ["--zenoh-loss", self.opt.zenoh_loss]
        if self.opt.mavlink_loss is not None:
            argv += ["--mavlink-loss", self.opt.mavlink_loss]
        if self.opt.zenoh_loss is not None or self.opt.mavlink_loss is not None:
            argv += ["--loss-seed", str(self.sc.seed * 1000 + uid)]
        if self.opt.state_timeout_s is not None:
            argv += ["--state-timeout-s", repr(float(self.opt.state_timeout_s))]
        if self.opt.signing:
            argv += ["--signing-key", str(self._key_path(uid))]
        return argv

    def _zenoh_config_path(self, uid: int) -> Path:
        return self._log_dir / f"zenoh-uav{uid}.json5"

    def _secure_zenoh(self, identity: str, uid: int | None) -> dict[str, Any]:
        ids = list(self.sc.ids)
        keys = self._log_dir / "zenoh-keys"
        if uid is None:  # the harness, as the ground station: a link to every companion
            listen, connect = [], [f"tls/127.0.0.1:{self.zenoh_ports[u]}" for u in ids]
        else:
            listen = [f"tls/127.0.0.1:{self.zenoh_ports[uid]}"]
            connect = [f"tls/127.0.0.1:{self.zenoh_ports[e]}" for e in ids[: ids.index(uid)]]
        return secure_config(
            "loopback", self.sc.formation.swarm, ids, identity, keys, listen=listen,
            connect=connect,
        )  # fmt: skip

    def _make_zenoh_tls(self) -> None:
        """The CA, a certificate per UAV and the harness's, and each companion's config."""
        if not MAKE_CERTS.is_file():
            raise RuntimeError(f"--zenoh-tls needs {MAKE_CERTS} (a checkout of the project)")
        names = [f"uav-{u}" for u in self.sc.ids] + ["gcs"]
        res = subprocess.run(
            ["bash", str(MAKE_CERTS), str(self._log_dir / "zenoh-keys"), *names],
            capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        if res.returncode != 0:
            raise RuntimeError(f"making the Zenoh certificates failed: {res.stderr.strip()}")
        for uid in self.sc.ids:
            conf = self._secure_zenoh(f"uav-{uid}", uid)
            self._zenoh_config_path(uid).write_text(json.dumps(conf, indent=1))

    def _key_path(self, uid: int) -> Path:
        return self._log_dir / f"uav{uid}.key"

    def _key(self, uid: int) -> bytes | None:
        return self._keys.get(uid)

    # --- steps --------------------------------------------------------------------------------
    def _upload_missions(self) -> None:
        for uid in self.sc.ids:
            conn = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{self.mav_ports[uid]}", source_system=255, source_component=190
            )
            try:
                key = self._key(uid)
                if key is not None:
                    signing.install(conn.mav, key, accept_unsigned=lambda _msg_id: False)
                client = MissionClient(conn, LinkIds(target_system=uid))
                if not client.wait_vehicle(self.opt.startup_timeout_s):
                    raise RuntimeError(
                        f"autopilot {uid} did not answer on port {self.mav_ports[uid]}"
                    )
                out = client.upload(self.sc.mission, timeout_s=30.0)
                if not out.ok:
                    raise RuntimeError(f"mission upload to {uid} failed: {out.reason}")
                back = client.download(timeout_s=30.0)
                if not back.ok or back.items is None:
                    raise RuntimeError(f"mission download from {uid} failed: {back.reason}")
                diffs = mission_differences(self.sc.mission.items, back.items, include_home=False)
                if diffs:
                    raise RuntimeError(f"mission on {uid} differs: {diffs[:3]}")
            finally:
                conn.close()
        log.info(
            "mission %s uploaded to %d autopilots", self.sc.mission_path.name, len(self.sc.ids)
        )

    def _wait_companions(self, bus: SwarmBus) -> None:
        want = set(self.sc.ids)
        deadline = time.monotonic() + self.opt.startup_timeout_s
        while time.monotonic() < deadline:
            self._check_alive()
            seen = set(bus.latest_status())
            if want <= seen:
                return
            bus.wait_for_update(0.2)
        raise RuntimeError(f"companions {sorted(want - set(bus.latest_status()))} did not report")

    def run(self) -> dict[str, Any]:
        with contextlib.ExitStack() as stack:
            if self.opt.log_dir is not None:
                log_dir = self.opt.log_dir
                log_dir.mkdir(parents=True, exist_ok=True)
            else:
                log_dir = Path(
                    stack.enter_context(tempfile.TemporaryDirectory(prefix="swarm-sitl-"))
                )
            self._log_dir = log_dir
            stack.callback(self._stop_all)
            wall0 = time.monotonic()
            if self.opt.signing:
                self._keys = {
                    uid: signing.write_key(self._key_path(uid), force=True) for uid in self.sc.ids
                }
            if self.opt.zenoh_tls:
                self._make_zenoh_tls()
            for uid in self.sc.ids:
                params_file = log_dir / f"params-{uid}.toml"
                params = self.params_of(uid)
                params_file.write_text("".join(f"{k} = {v}\n" for k, v in params.items()))
                self._spawn(f"autopilot-{uid}", self._sim_argv(uid, params_file), log_dir)
            self._upload_missions()
            for uid in self.sc.ids:
                tlog = self.opt.tlog_dir / f"uav{uid}.tlog" if self.opt.tlog_dir else None
                rec = Recorder(uid, self.mav_ports[uid], tlog, signing_key=self._key(uid))
                self._recorders[uid] = rec
                rec.start()
            for uid in self.sc.ids:
                self._spawn(f"companion-{uid}", self._companion_argv(uid), log_dir)
            if self.opt.zenoh_tls:
                zconf = zenoh.Config.from_json5(json.dumps(self._secure_zenoh("gcs", None)))
            else:
                zconf = make_config(
                    connect=[f"tcp/127.0.0.1:{p}" for p in self.zenoh_ports.values()]
                )
            bus = stack.enter_context(SwarmBus(self.sc.formation.swarm, None, zconf))
            publish_formation(bus, self.sc.formation)  # the ground station's code path
            self._wait_companions(bus)
            statuses: dict[int, list[tuple[float, int, float | None]]] = {
                u: [] for u in self.sc.ids
            }
            t_start_wall = time.monotonic()
            start_unix_s = time.time()  # the tlogs' clock (their records' receive stamps)
            boot0 = {uid: rec.last_boot_s for uid, rec in self._recorders.items()}
            pending = send_command(bus, SwarmCommand.START, 20.0, expect=frozenset(self.sc.ids))
            if pending:
                raise RuntimeError(f"START not confirmed: {pending}")
            self._fly(bus, boot0, statuses)
            wall_time = time.monotonic() - t_start_wall
            self._stop_all()
            for uid, rec in self._recorders.items():
                if rec.tlog_error is not None:  # in the report, and an error of the run
                    t_s = (rec.tlog_error_wall_s - t_start_wall) * self.speedup
                    self.action_log.append(
                        {"t_s": round(t_s, 2), "kind": "tlog_failed", "uav": uid,
                         "detail": rec.tlog_error}
                    )  # fmt: skip
            counters = self._daemon_counters()
            self.daemon_counters = counters
            report = self._report(t_start_wall, wall_time, counters)
            report["setup_wall_s"] = round(t_start_wall - wall0, 2)
            report["start_unix_s"] = round(start_unix_s, 6)
        if self.opt.report is not None:
            if self._full_tracks is not None:  # for swarm-sim plot REPORT
                from .trackfile import save_tracks, tracks_path

                where = tracks_path(self.opt.report)
                save_tracks(where, self._full_tracks, self.sc.formation)
                report["tracks_file"] = where.name
            atomic_write(self.opt.report, json.dumps(report, indent=2))
        if self.opt.plot_dir is not None and self._full_tracks is not None:
            from .plots import plot_run

            plot_run(self._full_tracks, self.sc.formation, report, self.opt.plot_dir, self.sc.name)
        return report

    def _elapsed_s(self, boot0: dict[int, float]) -> float:
        """Simulated s since START: the furthest any autopilot still flying has got."""
        return max(
            (rec.last_boot_s - boot0[uid] for uid, rec in self._recorders.items()
             if uid not in self.lost and math.isfinite(boot0[uid])),
            default=0.0,
        )  # fmt: skip

    def _fly(
        self,
        bus: SwarmBus,
        boot0: dict[int, float],
        statuses: dict[int, list[tuple[float, int, float | None]]],
    ) -> None:
        bar = progress_bar(self.duration_s, self.opt.progress)
        seen_seq: dict[int, int] = {}
        last_shown = 0.0
        actions = sorted([*self.opt.actions, *(a for f in self.faults for a in f.actions())])
        limit = self.opt.wall_deadline_s
        if limit is None:
            limit = 2.0 * self.duration_s / self.speedup + 60.0
        deadline = time.monotonic() + limit
        try:
            while True:
                self._check_alive()
                elapsed = self._elapsed_s(boot0)
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"the simulators fell behind: {elapsed:.1f} of {self.duration_s:g} "
                        f"simulated s after {limit:.0f} s of wall time"
                    )
                while actions and elapsed >= actions[0][0]:
                    _, action, uid = actions.pop(0)
                    self._do(action, uid, elapsed)
                if elapsed >= self.duration_s:
                    break
                # wake in time for the next action (to within a few ms of wall time)
                due = min(actions[0][0] if actions else math.inf, self.duration_s)
                bus.wait_for_update(min(0.1, max(0.002, (due - elapsed) / self.speedup)))
                for uid, (m, _rx) in bus.latest_status().items():
                    if seen_seq.get(uid) != m.seq and uid in statuses:
                        seen_seq[uid] = m.seq
                        statuses[uid].append((m.time_s, m.setpoints_tx, m.slot_error_m))
                step = 1.0 if bar is not None else max(10.0, self.duration_s / 10.0)
                if self.opt.progress and elapsed - last_shown >= step:
                    errs = [s[-1][2] for s in statuses.values() if s and s[-1][2] is not None]
                    note = f"max slot err {max(errs):.1f} m" if errs else "gathering"
                    if bar is not None:
                        bar.set_postfix_str(note)
                        bar.update(elapsed - last_shown)
                    else:
                        log.info("t = %.0f / %.0f sim s, %s", elapsed, self.duration_s, note)
                    last_shown = elapsed
        finally:
            if bar is not None:
                bar.close()

    def _daemon_counters(self) -> dict[int, dict[str, Any]]:
        out: dict[int, dict[str, Any]] = {}
        for proc in self._procs:
            m = re.match(r"companion-(\d+)$", proc.name)
            if not m:
                continue
            text = proc.log_path.read_text(errors="replace")
            found = re.findall(r"stopped: (\{.*\})", text)
            if found:
                with contextlib.suppress(json.JSONDecodeError):
                    out[int(m.group(1))] = json.loads(found[-1])
        return out

    _tracks: Tracks | None = None
    _full_tracks: Tracks | None = None

    @property
    def tracks(self) -> Tracks | None:
        """The aligned tracks of the last run (None before it ends)."""
        return self._tracks

    def _report(
        self,
        t_start_wall: float,
        wall_time: float,
        counters: dict[int, dict[str, Any]],
    ) -> dict[str, Any]:
        full, clocks = align_tracks(
            self._recorders, self.sc, t_start_wall, self.speedup, self.duration_s, self.lost
        )
        self._full_tracks = full
        tracks = full.since(0.0)  # the metrics start at START
        self._tracks = tracks
        if self.opt.log_dir is not None:
            arrays = {
                "ids": np.array(tracks.ids),
                "t_s": tracks.t_s,
                "pos_ned_m": tracks.pos_ned_m,
                "vel_ned_mps": tracks.vel_ned_mps,
                "roll_rad": tracks.roll_rad,
                "pitch_rad": tracks.pitch_rad,
                "yaw_rad": tracks.yaw_rad,
                "airspeed_mps": tracks.airspeed_mps,
                "mode": tracks.mode,
            }
            kept: dict[str, Any] = {k: v for k, v in arrays.items() if v is not None}
            np.savez_compressed(self.opt.log_dir / "tracks.npz", **kept)
        # the setpoint stream as each autopilot received it, on the common time base
        arrivals = {
            uid: clocks[uid].common_s(read_setpoint_log(self._setpoint_log(uid)))
            for uid in self.sc.ids
        }
        self.arrivals = arrivals
        per: dict[int, dict[str, Any]] = {}
        for uid in self.sc.ids:
            c = counters.get(uid, {})
            entry: dict[str, Any] = {}
            if c:  # what the companion says of its own stream (its last run, if restarted)
                entry["companion_setpoints_sent"] = int(c.get("setpoints_sent", 0))
                entry["companion_deadline_misses"] = int(c.get("deadline_misses", 0))
                entry["companion_setpoint_gap_max_s"] = c.get("setpoint_gap_max_s")
                if "guidance" in c:
                    entry["guidance"] = c["guidance"]
            per[uid] = entry
        top = top_speed_mps(self.sc)
        spec = self.sc.formation.guidance
        daemon_events = self._daemon_events(clocks)
        report = build_report(
            tracks,
            self.sc.formation,
            scenario=self.sc.name,
            mode="sitl",
            seed=self.sc.seed,
            wall_time_s=wall_time,
            top_speed_mps=top,
            slot_frame=spec.slot_frame,
            setpoint_arrivals_s=arrivals,
            setpoint_period_s=1.0 / COMPANION_RATE_HZ,
            guidance=spec.describe(),
            per_vehicle=per,
            events=list(self.action_log) + daemon_events,
            guided_until_s=promoted_at(daemon_events),
            converge_radius_m=CONVERGE_RADIUS_BY_TURBULENCE_M[self.sc.turbulence],
        )
        report["speedup"] = self.speedup
        report["guard"] = guard_summary(
            daemon_events, spec.config().guard.enabled, float(report["sim_time_s"])
        )
        return report

    def _setpoint_log(self, uid: int) -> Path:
        return self._log_dir / f"setpoints-{uid}.log"

    def _event_log(self, uid: int) -> Path:
        return self._log_dir / f"companion-{uid}.events.jsonl"

    def _daemon_events(self, clocks: dict[int, Any]) -> list[dict[str, Any]]:
        """Every companion's event log as report events on the common time base (a peer's
        transition: ``peer_alive`` or ``peer_lost``, ``uav`` the one that saw it; a new place
        in the hierarchy: ``reassigned``; the separation guard's ``guard_yield`` and
        ``guard_clear``; a follower that hears no one: ``isolated``, ``fallback``,
        ``rejoined``; a UAV back from a loss taken to be in its slot again: ``settled``). A line
        that is not an event is skipped."""
        out: list[dict[str, Any]] = []
        for uid in self.sc.ids:
            path = self._event_log(uid)
            if not path.is_file():
                continue
            for line in path.read_text(errors="replace").splitlines():
                try:
                    e = json.loads(line)
                    t = float(clocks[uid].common_s(np.array([float(e["t_s"])]))[0])
                    converted = core_event(e)
                    if converted is None:
                        continue
                    kind, detail = converted
                except (ValueError, KeyError, TypeError):
                    continue  # a torn last line of a killed daemon
                out.append({"t_s": round(t, 3), "kind": kind, "uav": uid, "detail": detail})
        return out


def failsafe_params(sc: Scenario, uid: int) -> dict[str, float]:
    """Each autopilot's failsafe setting as an operator would give it, by the UAV's planned
    priority rank: FS_GUIDED_ALT_M, the height its GUIDED-loss LOITER climbs by, 20 m per rank
    (the layer of `swarm_companion.companion.IsolationFallback`), so that a follower whose
    companion dies circles above the formation at a height of its own; 0 for the leader. A
    scenario's own ``FS_GUIDED_ALT_M`` wins."""
    order = list(assignment(sc.formation, sc.ids).uavs)
    rank = order.index(uid) if uid in order else 0
    return {"FS_GUIDED_ALT_M": IsolationFallback().layer_m * rank}


def guard_summary(events: list[dict[str, Any]], enabled: bool, end_s: float) -> dict[str, Any]:
    """The report's ``guard`` block from the companions' ``guard_yield`` and ``guard_clear``
    events: yields begun, and the time spent yielding (each yield to its UAV's next clear, or
    to ``end_s``), summed over the UAVs, s."""
    began: dict[int, float] = {}
    yields, total = 0, 0.0
    for e in sorted(events, key=lambda e: e["t_s"]):
        if e["kind"] == "guard_yield":
            yields += 1
            began.setdefault(e["uav"], e["t_s"])
        elif e["kind"] == "guard_clear" and e["uav"] in began:
            total += e["t_s"] - began.pop(e["uav"])
    total += sum(end_s - t for t in began.values())
    return {"enabled": enabled, "yields": yields, "yield_s": round(total, 3)}


def promoted_at(events: list[dict[str, Any]]) -> dict[int, float]:
    """Each UAV whose companion's last place in the hierarchy was leader: when it took it
    (a follower promoted, whose setpoint stream then ends by design). A follower that heard
    no one was made leader on paper but flew on as a follower (``isolated`` at the same
    time): that is no promotion."""
    last: dict[int, dict[str, Any]] = {}
    isolated = [(e["uav"], e["t_s"]) for e in events if e["kind"] == "isolated"]
    for e in sorted(events, key=lambda e: e["t_s"]):
        if e["kind"] == "reassigned":
            last[e["uav"]] = e
    return {
        u: e["t_s"]
        for u, e in last.items()
        if e["detail"].startswith("leader,")
        and not any(v == u and 0.0 <= t - e["t_s"] <= 0.1 for v, t in isolated)
    }


def progress_bar(
    total_s: float, enabled: bool, desc: str = "formation flight", unit: str = "sim s"
) -> Any:
    """A tqdm bar in simulated seconds on a terminal's stderr; None when disabled, without
    tqdm, or when stderr is not a terminal (a log file gets plain lines instead)."""
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    if not sys.stderr.isatty():
        return None
    return tqdm(
        total=total_s,
        unit=unit,
        desc=desc,
        file=sys.stderr,
        mininterval=0.5,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} "
        + unit
        + " [{elapsed}<{remaining}{postfix}]",
    )


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all (`files.replaced`), mode 0644."""
    with replaced(path, "w") as f:
        f.write(text)
