"""The companion daemon: one loop joining the autopilot link, the swarm bus and the decision core.

Per vehicle: the own autopilot's state is read over MAVLink (`link.AutopilotLink`) and published
to the swarm at the autopilot's stream rate; neighbours' states arrive over Zenoh
(`bus.SwarmBus`); `companion.CompanionCore` decides; setpoints go back as SET_ATTITUDE_TARGET.

Timing. The loop runs on the autopilot's clock (so it keeps its rate at any simulator
speed-up): it wakes when its frontal UAV's state arrives (`SwarmBus.wake_on`: the other
neighbours' states are taken in at the next wake-up, with their own receive times), at its
setpoint deadline, and at least every `poll_s` wall seconds. The own state is published from
the link's reader thread as each position report arrives, so it needs no wake-up of the loop.
A follower computes a setpoint as soon as its frontal UAV's state arrives (that is what bounds
the latency from a neighbour's put to the setpoint it causes) and, when the frontal UAV's
states stop, on a deadline every 1/rate autopilot seconds, so the stream never lapses into the
autopilot's GUIDED timeout. While the core wants GUIDED (an engaged follower) a setpoint is due
every period: a gap of more than 1.5 periods misses deadlines, one per period beyond (the
frontal UAV's silence included, `swarm_companion.clock.DeadlineMeter`), and they are counted.

Mode changes (arm, GUIDED, AUTO, LOITER, RTL) block on COMMAND_ACK, so a small worker thread
applies the core's wish; the loop never waits on it.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from swarm_companion.bus import SwarmBus
from swarm_companion.clock import DeadlineMeter
from swarm_companion.companion import CompanionCore, Decision, OwnSample
from swarm_companion.escape import GuidedEscape, escape_point
from swarm_companion.fault_layer import FaultLayer, LossSpec
from swarm_companion.formation import Formation, FormationError, from_bytes, load
from swarm_companion.link import AutopilotLink
from swarm_companion.link_types import CommandResult, LinkConfig, OwnState
from swarm_companion.mav import mavlink
from swarm_companion.modes import (
    WISH_TO_MODE,
    AutopilotKind,
    FlightMode,
    ModeWish,
    SwarmCommand,
    wire_mode_number,
)
from swarm_companion.sdnotify import Notifier
from swarm_companion.state import HealthFlags, Role, StatusMessage, encode_state_values
from swarm_companion.zenoh_config import ConfigSource

log = logging.getLogger("swarm_companion.daemon")

STATUS_PERIOD_S = 0.5  # autopilot seconds between status messages (2 Hz)
MODE_RETRY_S = 1.0  # wall seconds between attempts to reach a wished mode


# What the loop needs from the autopilot: attitude and position (with its velocity, 1 cm/s
# resolution) at the control rate, air data slower (airspeed changes slowly; it feeds the speed
# loop). LOCAL_POSITION_NED is turned off (rate 0 = interval -1): ArduPilot's position stream
# group and sim-autopilot send it beside GLOBAL_POSITION_INT, and parsing it would cost a
# quarter of the link's CPU for nothing the loop uses.
def quiet_collector() -> None:
    """Move everything allocated so far (the imported modules, the sessions) out of the cyclic
    garbage collector's reach (`gc.freeze`), so that a full collection in flight walks only
    what the loop itself made. A full collection over the imports of numpy, pymavlink and
    Zenoh takes tens of milliseconds, at a point fixed by the count of allocations; at a
    simulator speed-up of 3 that is a tenth of a second of states not sent."""
    gc.collect()
    gc.freeze()


DAEMON_STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.0,
}


@dataclass(frozen=True)
class DaemonConfig:
    uav_id: int
    swarm: str
    mavlink: str
    baud: int = 115200
    system_id: int | None = None  # default: the UAV id
    zenoh: ConfigSource = None
    formation_file: Path | None = None
    rate_hz: float = 50.0
    state_timeout_s: float = 0.5
    autostart: bool = False
    new_leader_auto: bool = False  # a promoted leader flies the mission instead of holding course
    poll_s: float = 0.1  # wall s: the longest the loop sleeps when nothing arrives
    formation_wait_s: float = 30.0  # wall s to wait for a formation over Zenoh
    guidance: Mapping[str, Any] | None = None  # [guidance] laid over the formation's
    event_log: Path | None = None  # JSON lines: every peer transition and re-assignment
    zenoh_loss: LossSpec | None = None  # the fault layer's loss on the Zenoh side, both ways
    mavlink_loss: LossSpec | None = None  # ... and on the MAVLink side, both ways
    loss_seed: int = 0
    # MAVLink 2 signing with the autopilot (`LinkConfig.signing_key`); kept out of the repr
    signing_key: bytes | None = field(default=None, repr=False)
    # ArduPlane's fallback when the setpoints stop: the guided waypoint, kept safe (`escape`)
    guided_escape: GuidedEscape = field(default_factory=GuidedEscape)


@dataclass
class DaemonCounters:
    loops: int = 0
    states_received: int = 0  # neighbours' states the bus accepted (set when the loop ends)
    states_published: int = 0
    setpoints_sent: int = 0
    setpoints_not_sent: int = 0
    deadline_misses: int = 0
    setpoint_gap_max_s: float = 0.0  # longest gap while setpoints were due, autopilot s
    bad_commands: int = 0
    bad_formations: int = 0
    events_logged: int = 0
    event_log_failed: bool = False  # a write failed (a full disk): the log stopped there
    setpoints_lost: int = 0  # setpoints the fault layer dropped on their way out
    stalls: int = 0  # times the loop had not run for half a state timeout (stopped, suspended)
    faults: dict[str, int] = field(default_factory=dict)  # the fault layer's counters, at the end
    bus_drops: dict[str, int] = field(default_factory=dict)  # neighbour states refused, by reason
    seq_resyncs: int = 0  # peers whose state sequence restarted
    mode_requests: dict[str, int] = field(default_factory=dict)
    mavlink_signing_refused: int = 0  # frames from the autopilot signing refused (at the end)
    escape_points: dict[str, int] = field(default_factory=dict)  # DO_REPOSITION answers


class EventLog:
    """The daemon's event log: one JSON object per line (`CompanionCore.take_events`), each
    line written and flushed as it comes. A failed write ends the log with an error in the
    daemon's log, not the daemon."""

    def __init__(self, path: Path, counters: DaemonCounters) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[str] | None = path.open("a", buffering=1)
        self._path = path
        self._counters = counters

    def write(self, events: list[dict[str, Any]]) -> None:
        if self._f is None:
            return
        try:
            for e in events:
                self._f.write(json.dumps(e, separators=(",", ":")) + "\n")
                self._counters.events_logged += 1
        except OSError as e:
            log.error("event log %s stopped: %s", self._path, e.strerror or e)
            self._counters.event_log_failed = True
            self.close()

    def close(self) -> None:
        if self._f is not None:
            with contextlib.suppress(OSError):
                self._f.close()
            self._f = None


class _ModeWorker(threading.Thread):
    """Applies the latest mode wish to the autopilot (arm first when needed), off the loop;
    and, while the UAV follows in GUIDED on ArduPilot, moves the guided waypoint to its
    escape point (`swarm_companion.escape`) every ``escape.period_s``."""

    def __init__(
        self,
        link: AutopilotLink,
        counters: DaemonCounters,
        escape: GuidedEscape | None = None,
        layer_m: float = 20.0,
    ) -> None:
        super().__init__(name="mode-worker", daemon=True)
        self._link = link
        self._counters = counters
        self._cond = threading.Condition()
        self._wish = ModeWish.NONE
        self._halt = False
        self.auto_refused = False
        self._escape = escape if escape is not None else GuidedEscape(enabled=False)
        self._layer_m = layer_m
        self._rank: int | None = None
        self._escape_off = not self._escape.enabled
        self._escape_warned: set[str] = set()
        self._last_try = -math.inf  # wall s of the last mode request (MODE_RETRY_S apart)

    def set_escape_rank(self, rank: int | None) -> None:
        """The priority rank to escape by while following (None: not following)."""
        self._rank = rank  # (read by the worker on its next round: a plain attribute swap)

    def set_wish(self, wish: ModeWish) -> None:
        if wish is self._wish:  # the per-cycle case: no change, nothing to wake
            return
        with self._cond:
            if wish is not self._wish:
                self._wish = wish
                self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._halt = True
            self._cond.notify()

    def run(self) -> None:
        last_escape = -math.inf
        while True:
            with self._cond:
                self._cond.wait(timeout=0.2)
                if self._halt:
                    return
                wish = self._wish
            self._mode_round(wish)  # (first: in each round the mode comes before the point)
            rank = self._rank
            if rank is not None and time.monotonic() - last_escape >= self._escape.period_s:
                last_escape = time.monotonic()
                try:
                    self._send_escape(rank)
                except Exception:  # an unanswered command must not kill the daemon
                    log.exception("escape point not sent")

    def _mode_round(self, wish: ModeWish) -> None:
        target = WISH_TO_MODE.get(wish)
        if target is None or (self._link.mode() is target and not self._adopt(target)):
            return
        if time.monotonic() - self._last_try < MODE_RETRY_S:
            return
        self._last_try = time.monotonic()
        try:
            self._apply(wish, target)
        except Exception:  # a refused or failed command must not kill the daemon
            log.exception("mode change to %s failed", target.name)

    def _adopt(self, target: FlightMode) -> bool:
        """Ask for GUIDED although the autopilot is in it already? Yes once, for a companion
        (re)started beside an autopilot left in GUIDED (ArduPlane stays in it when the
        setpoints stop): the request, which the autopilot accepts without a mode change, arms
        the link's engagement and its take-over watch."""
        link = self._link
        return target is FlightMode.GUIDED and not link.engaged and not link.taken_over

    def _send_escape(self, rank: int) -> None:
        link = self._link
        if self._escape_off or not link.engaged or link.mode() is not FlightMode.GUIDED:
            return
        if link.autopilot_kind is not AutopilotKind.ARDUPILOT:  # PX4 keeps no such point
            return
        own = link.own_state()
        if own is None:
            return
        point = escape_point(
            own.lat_deg,
            own.lon_deg,
            own.alt_amsl_m,
            own.vel_ned_mps,
            rank,
            self._layer_m,
            self._escape,
        )
        if point is None:
            return
        r = link.reposition(*point)
        got = self._counters.escape_points
        got[r.name] = got.get(r.name, 0) + 1
        if r is CommandResult.ACCEPTED or r.name in self._escape_warned:
            return
        self._escape_warned.add(r.name)
        if r is CommandResult.UNSUPPORTED:
            self._escape_off = True
            log.warning("the autopilot does not take DO_REPOSITION: no escape point is kept")
        else:
            log.warning("escape point (DO_REPOSITION) -> %s (logged once)", r.name)

    def _apply(self, wish: ModeWish, target: FlightMode) -> None:
        own = self._link.own_state()
        if target in (FlightMode.GUIDED, FlightMode.AUTO) and own is not None and not own.armed:
            r = self._link.arm(True)
            log.info("arm -> %s", r.name)
        key = target.name
        self._counters.mode_requests[key] = self._counters.mode_requests.get(key, 0) + 1
        if target is FlightMode.GUIDED:
            r = self._link.request_guided()
        else:
            r = self._link.set_mode(target)
        log.info("mode %s -> %s", target.name, r.name)
        if target is FlightMode.AUTO and r.name in ("DENIED", "FAILED", "UNSUPPORTED"):
            self.auto_refused = True  # no mission on this autopilot: hold course instead


def own_sample(s: OwnState, t_s: float) -> OwnSample:
    """The core's view of the link's `OwnState` at autopilot time `t_s`."""
    return OwnSample(
        time_s=s.global_time_boot_s if math.isfinite(s.global_time_boot_s) else t_s,
        lat_deg=s.lat_deg,
        lon_deg=s.lon_deg,
        alt_m=s.alt_amsl_m,
        vel_ned_mps=s.vel_ned_mps,
        q_body_to_ned=s.q_body_to_ned,
        omega_body_radps=s.omega_body_radps,
        airspeed_mps=s.airspeed_mps if math.isfinite(s.airspeed_mps) else s.groundspeed_mps,
        armed=s.armed,
        mode=wire_mode_number(s.mode, s.custom_mode),
    )


class CompanionDaemon:
    """Run one companion until `stop()` (or a signal handler that calls it)."""

    def __init__(
        self,
        config: DaemonConfig,
        clock: Callable[[], float] = time.monotonic,
        notifier: Notifier | None = None,
    ) -> None:
        """``notifier``: systemd's notifications (READY once flying, the watchdog from the
        loop, STOPPING); default one from the environment, a no-op outside systemd."""
        if not config.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {config.rate_hz}")
        self.config = config
        self._clock = clock
        self._notifier = Notifier() if notifier is None else notifier
        self._stop = threading.Event()
        self.counters = DaemonCounters()
        self.core: CompanionCore | None = None
        self.last_decision: Decision | None = None
        self._seq = 0
        self._status_seq = 0
        self._seen: dict[int, int] = {}
        self._bus_version = -1
        self._bus: SwarmBus | None = None
        self._processing_s: deque[float] = deque(maxlen=20000)
        self.faults = FaultLayer(config.zenoh_loss, config.mavlink_loss, config.loss_seed)

    def stop(self) -> None:
        self._stop.set()

    # --- set-up -------------------------------------------------------------------------------
    def _formation(self, bus: SwarmBus) -> Formation:
        cfg = self.config
        if cfg.formation_file is not None:
            f = load(cfg.formation_file)
            log.info("formation %s from %s", f.swarm, cfg.formation_file)
            return f
        deadline = self._clock() + cfg.formation_wait_s
        while not self._stop.is_set() and self._clock() < deadline:
            data = bus.get_formation(timeout_s=1.0)
            if data is not None:
                try:
                    f = from_bytes(data, source=f"zenoh:swarm/{cfg.swarm}/formation")
                    log.info("formation %s from Zenoh", f.swarm)
                    return f
                except FormationError as e:
                    self.counters.bad_formations += 1
                    log.warning("dropped a bad formation: %s", e)
        raise TimeoutError(
            f"no formation: give --formation FILE or publish one with "
            f"'swarm-gcs formation FILE --swarm {cfg.swarm}' within {cfg.formation_wait_s:.0f} s"
        )

    # --- the loop -----------------------------------------------------------------------------
    def run(self) -> int:
        cfg = self.config
        sysid = cfg.system_id if cfg.system_id is not None else cfg.uav_id
        link_cfg = LinkConfig(
            connection=cfg.mavlink,
            baud=cfg.baud,
            system_id=sysid,
            streams_hz=dict(DAEMON_STREAMS_HZ),
            signing_key=cfg.signing_key,
        )
        faults = self.faults
        with SwarmBus(
            cfg.swarm,
            cfg.uav_id,
            cfg.zenoh,
            clock=self._clock,
            receive_drop=lambda uid: faults.drop("zenoh_in", uid),
        ) as bus:
            formation = self._formation(bus)
            pending_formation: list[bytes] = []
            bus.on_formation(pending_formation.append)
            self._bus = bus
            drop_in = None if cfg.mavlink_loss is None else lambda: self.faults.drop("mavlink_in")
            with AutopilotLink(
                link_cfg, clock=self._clock, on_position=self._on_position, drop=drop_in
            ) as link:
                self.core = CompanionCore(
                    cfg.uav_id,
                    formation,
                    state_timeout_s=cfg.state_timeout_s,
                    autostart=cfg.autostart,
                    new_leader_wish=ModeWish.AUTO if cfg.new_leader_auto else ModeWish.CRUISE,
                    guidance_overrides=cfg.guidance,
                )
                log.info("guidance %s", json.dumps(self.core.guidance_spec.describe()))
                log.info("MAVLink signing %s", "on" if cfg.signing_key is not None else "off")
                self._notifier.ready(f"UAV {cfg.uav_id}: flying with swarm {cfg.swarm}")
                worker = _ModeWorker(
                    link, self.counters, cfg.guided_escape, self.core.fallback.layer_m
                )
                worker.start()
                try:
                    self._loop(link, bus, worker, pending_formation)
                finally:
                    worker.stop()
                    worker.join(timeout=5.0)
                    bc = bus.counters()
                    self.counters.states_received = bc.states_accepted
                    self.counters.faults = self.faults.counters()
                    # the bus's refusals by reason (a sequence number that wrapped and was
                    # taken for an old one would show as old_seq)
                    self.counters.bus_drops = {str(k.value): v for k, v in bc.drops.items()}
                    self.counters.seq_resyncs = bc.seq_resyncs
                    self.counters.mavlink_signing_refused = link.counters().rx_signing_refused
        out = asdict(self.counters)
        if self.core is not None:
            out["guidance"] = self.core.guidance_spec.describe()
        if len(self._processing_s) >= 2:
            q = statistics.quantiles(self._processing_s, n=100, method="inclusive")
            out["processing_ms"] = {"p50": round(q[49] * 1e3, 4), "p99": round(q[98] * 1e3, 4)}
        log.info("stopped: %s", json.dumps(out))
        self._notifier.stopping()
        return 0

    def _loop(
        self,
        link: AutopilotLink,
        bus: SwarmBus,
        worker: _ModeWorker,
        pending_formation: list[bytes],
    ) -> None:
        cfg = self.config
        core = self.core
        assert core is not None
        events = EventLog(cfg.event_log, self.counters) if cfg.event_log is not None else None
        quiet_collector()
        try:
            self._cycles(link, bus, worker, pending_formation, core, events)
        finally:
            if events is not None:
                events.close()

    def _cycles(
        self,
        link: AutopilotLink,
        bus: SwarmBus,
        worker: _ModeWorker,
        pending_formation: list[bytes],
        core: CompanionCore,
        events: EventLog | None,
    ) -> None:
        cfg = self.config
        period = 1.0 / cfg.rate_hz
        last_own_rx = -1
        next_status = -math.inf
        deadlines = DeadlineMeter(period)
        next_deadline = -math.inf
        wake_id: int | None = -1  # (no UAV has id -1: the first step sets the wake-up filter)
        last_ap = math.nan
        while not self._stop.is_set():
            rate = max(link.clock_rate(), 1e-3)
            now_ap = link.autopilot_time_s()
            wait_wall = cfg.poll_s
            if math.isfinite(next_deadline) and math.isfinite(now_ap):
                wait_wall = min(wait_wall, max(0.0, (next_deadline - now_ap) / rate))
            bus.wait_for_update(wait_wall)  # wakes on the frontal's state or a deadline
            t_wake = time.perf_counter()
            self.counters.loops += 1
            self._notifier.watchdog()  # (a hung loop stops it: systemd restarts the daemon)
            now_mono = self._clock()
            now_ap = link.autopilot_time_at(now_mono)
            if not math.isfinite(now_ap):
                continue
            if now_ap - last_ap > 0.5 * cfg.state_timeout_s:  # (it runs every period at most)
                # this process was not running (SIGSTOP, a suspended computer): what it did not
                # hear in that time is no evidence against its peers
                self.counters.stalls += 1
                log.warning(
                    "the loop did not run for %.2f s: peers not judged until heard",
                    now_ap - last_ap,
                )
                core.resume(now_ap)
            last_ap = now_ap
            if link.position_count != last_own_rx:  # (the reader thread publishes it)
                own = link.own_state()
                if own is not None:
                    last_own_rx = link.position_count
                    core.on_own(own_sample(own, now_ap))
            for uid, alive in bus.drain_presence():
                core.on_presence(uid, alive, now_ap)
            frontal_updated = False
            if bus.state_version != self._bus_version:
                self._bus_version = bus.state_version
                frontal_updated = self._feed_peers(bus, link, core)
            for data in bus.drain_cmds():
                if self.faults.partitioned:  # cut off: it never arrived
                    continue
                cmd = SwarmCommand.parse(data)
                if cmd is None:
                    self.counters.bad_commands += 1
                else:
                    log.info("swarm command %s", cmd.value)
                    core.on_command(cmd)
            while pending_formation:
                self._take_formation(pending_formation.pop(0), core)
            for ev in link.drain_events():
                log.info("autopilot mode %s (%s)", ev.mode.name, ev.kind.value)
            due = now_ap >= next_deadline
            if not (frontal_updated or due):
                continue
            d = core.step(now_ap)
            if events is not None:
                new = core.take_events()
                if new:
                    events.write(new)
            self.last_decision = d
            if d.frontal_id != wake_id:  # wake for the UAV this one follows (none: a leader)
                wake_id = d.frontal_id
                bus.wake_on(() if wake_id is None else (wake_id,))
            wish = d.mode_wish
            if wish is ModeWish.AUTO and worker.auto_refused:
                wish = ModeWish.CRUISE
            worker.set_wish(wish)
            following = d.engaged and d.role is Role.FOLLOWER and wish is ModeWish.GUIDED
            worker.set_escape_rank(core.rank if following else None)
            if d.mode_wish is ModeWish.GUIDED:
                deadlines.due(now_ap)
            else:
                deadlines.not_due(now_ap)
            if d.setpoint is not None and self.faults.drop("mavlink_out"):
                self.counters.setpoints_lost += 1  # sent, as far as this UAV can know
                deadlines.sent(now_ap)
            elif d.setpoint is not None:
                sp = d.setpoint  # (thrust None: the autopilot holds its airspeed)
                if link.send_attitude_target(sp.q_body_to_ned, sp.thrust, sp.body_rates_radps):
                    self.counters.setpoints_sent += 1
                    if frontal_updated:  # wake -> setpoint out, for the latency figures
                        self._processing_s.append(time.perf_counter() - t_wake)
                    deadlines.sent(now_ap)
                else:
                    self.counters.setpoints_not_sent += 1
            next_deadline = now_ap + (1.5 if frontal_updated else 1.0) * period
            if now_ap >= next_status:
                next_status = now_ap + STATUS_PERIOD_S
                if not self.faults.partitioned:
                    self._publish_status(bus, link, d, now_ap)
        end_ap = link.autopilot_time_s()
        if math.isfinite(end_ap):
            deadlines.not_due(end_ap)  # a gap still open at the end counts too
        self.counters.deadline_misses = deadlines.misses
        self.counters.setpoint_gap_max_s = round(deadlines.gap_max_s, 4)

    def _feed_peers(self, bus: SwarmBus, link: AutopilotLink, core: CompanionCore) -> bool:
        frontal = core.monitor.own()
        frontal_id = frontal.frontal_id if frontal is not None else None
        updated = False
        for uid, (s, rx_mono) in bus.latest().items():
            if self._seen.get(uid) == s.seq:
                continue
            self._seen[uid] = s.seq
            core.on_peer_state(s, link.autopilot_time_at(rx_mono))
            updated = updated or uid == frontal_id
        return updated

    def _take_formation(self, data: bytes, core: CompanionCore) -> None:
        try:
            f = from_bytes(data, source=f"zenoh:swarm/{self.config.swarm}/formation")
        except FormationError as e:
            self.counters.bad_formations += 1
            log.warning("dropped a bad formation: %s", e)
            return
        if f.swarm != self.config.swarm:
            self.counters.bad_formations += 1
            log.warning("dropped a formation for swarm %r", f.swarm)
            return
        try:
            core.set_formation(f)
        except ValueError as e:  # its guidance and this companion's [guidance] do not fit
            self.counters.bad_formations += 1
            log.warning("dropped a formation: %s", e)
            return
        log.info("formation updated from Zenoh")

    def _on_position(self, own: OwnState) -> None:
        """On the link's reader thread: publish the new own state at once (non-blocking put)."""
        bus, core = self._bus, self.core
        if bus is not None and core is not None:
            self._publish_state(bus, own, core)

    def _publish_state(self, bus: SwarmBus, own: OwnState, core: CompanionCore) -> None:
        if self.faults.drop("zenoh_out"):
            return
        role = core.monitor.own()
        self._seq = seq = (self._seq + 1) % (1 << 32)
        airspeed = own.airspeed_mps

        def encode() -> bytes:  # the own state's payload, straight from the link's fields
            return encode_state_values(
                self.config.uav_id,
                seq,
                own.global_time_boot_s,
                own.lat_deg,
                own.lon_deg,
                own.alt_amsl_m,
                own.vel_ned_mps,
                own.q_body_to_ned,
                own.omega_body_radps,
                airspeed if math.isfinite(airspeed) else 0.0,
                own.armed,
                wire_mode_number(own.mode, own.custom_mode),
                role.role if role is not None else Role.UNKNOWN,
            )

        try:
            if bus.publish_state_payload(encode):
                self.counters.states_published += 1
        except ValueError as e:  # an incomplete own state (a vector of the wrong size): skip
            log.debug("own state not published: %s", e)

    def _publish_status(self, bus: SwarmBus, link: AutopilotLink, d: Decision, t_s: float) -> None:
        self._status_seq = (self._status_seq + 1) % (1 << 32)
        bc = bus.counters()
        health = HealthFlags.NONE
        own = link.own_state()
        if own is not None:
            health |= HealthFlags.MAVLINK_OK
            if own.age_s(self._clock()) < 0.5:
                health |= HealthFlags.OWN_STATE_FRESH
        if d.role is Role.FOLLOWER and d.setpoint is not None:
            health |= HealthFlags.FRONTAL_OK | HealthFlags.SETPOINTS_ACTIVE
        if link.taken_over:
            health |= HealthFlags.OPERATOR_OVERRIDE
        if d.slot_error_m is not None and d.slot_error_m < 5.0:
            health |= HealthFlags.IN_SLOT
        try:
            m = StatusMessage(
                uav_id=self.config.uav_id,
                seq=self._status_seq,
                time_s=t_s,
                role=d.role,
                frontal_id=d.frontal_id,
                slot_error_m=d.slot_error_m,
                mode=wire_mode_number(link.mode(), 0),
                health=health,
                states_rx=bc.states_accepted,
                states_dropped=bc.states_dropped,
                setpoints_tx=self.counters.setpoints_sent,
                peers_alive=len(bus.alive_peers()),
            )
            bus.publish_status(m)
        except (ValueError, TypeError) as e:
            log.debug("status not published: %s", e)
