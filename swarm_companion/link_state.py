"""What the companion knows of its autopilot, folded together from the messages it streams.

`LinkState` takes each decoded MAVLink message with its local receive time and keeps the own
state's fields, the autopilot-clock estimate (`swarm_companion.clock`), the rate of each stream,
the firmware family, the engagement (has the autopilot entered the GUIDED the companion asked
for, or left it: an operator's take-over), the queued mode events, the answer to the command in
flight and the receive counters. It does no I/O and takes no lock:
`swarm_companion.link.AutopilotLink` reads the connection and calls it under its own lock.
A peer's bad frame never raises here: it is counted.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

from swarm_companion.clock import ClockEstimator, RateMeter
from swarm_companion.link_types import (
    CommandResult,
    LinkConfig,
    ModeEvent,
    ModeEventKind,
    OwnState,
)
from swarm_companion.mav import mavlink
from swarm_companion.modes import AutopilotKind, FlightMode, autopilot_kind, decode_mode

log = logging.getLogger("swarm_companion.link")

_TIME_BOOT_WRAP_MS = 1 << 32


LOCAL_VELOCITY_MAX_AGE_S = 0.25
"""The newest LOCAL_POSITION_NED is used for the velocity only while its autopilot time stamp
is at most this far behind GLOBAL_POSITION_INT's; after that the latter's velocity is."""


class Engagement(enum.Enum):
    """Whether the autopilot flies the companion's setpoints."""

    IDLE = "idle"  # not asked for GUIDED (or asked to leave it): setpoints flow (PX4 wants
    # them before it enters OFFBOARD; ArduPlane ignores them outside GUIDED)
    REQUESTED = "requested"  # asked; waiting for a HEARTBEAT in GUIDED
    ENGAGED = "engaged"  # the autopilot flies our setpoints
    RELEASED = "released"  # it left GUIDED after ENGAGED: setpoints suppressed


@dataclass
class PendingCommand:
    """The one COMMAND_LONG in flight and its answer so far."""

    command: int
    result: CommandResult | None = None
    in_progress: bool = False


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


_NAN3 = (math.nan, math.nan, math.nan)


class LinkState:
    """The autopilot as its messages describe it (see the module docstring). Not thread-safe."""

    def __init__(self, config: LinkConfig) -> None:
        self.config = config
        self.position_count = 0  # GLOBAL_POSITION_INT reports folded in
        self.own_cache: OwnState | None = None  # OwnState of the current fields
        self.kind: AutopilotKind | None = None
        self.unsupported_autopilot: int | None = None
        self.clock = ClockEstimator(window_s=config.clock_window_s)
        self.meters: dict[str, RateMeter] = {}
        self.engagement = Engagement.IDLE
        self.events: deque[ModeEvent] = deque()
        self.pending: PendingCommand | None = None
        self.f: dict[str, Any] = {
            "time_boot_s": math.nan,
            "lat_deg": math.nan,
            "lon_deg": math.nan,
            "alt_amsl_m": math.nan,
            "alt_rel_m": math.nan,
            "pos_ned_m": _NAN3,
            "vel_ned_mps": _NAN3,
            "q_body_to_ned": (math.nan,) * 4,
            "omega_body_radps": _NAN3,
            "airspeed_mps": math.nan,
            "groundspeed_mps": math.nan,
            "climb_mps": math.nan,
            "throttle_pct": math.nan,
            "armed": False,
            "mode": FlightMode.OTHER,
            "custom_mode": 0,
            "attitude_time_boot_s": math.nan,
            "global_time_boot_s": math.nan,
            "local_time_boot_s": math.nan,
            "attitude_rx_s": math.nan,
            "global_rx_s": math.nan,
            "local_rx_s": math.nan,
            "vfr_rx_s": math.nan,
            "heartbeat_rx_s": math.nan,
            "received_s": math.nan,
        }
        self._last_time_boot_ms: int | None = None
        self._time_boot_wraps = 0
        self.rx_by_type: Counter[str] = Counter()
        self.rx_bad_frames = 0
        self.rx_unknown = 0
        self.rx_other_source = 0
        self.rx_bad_values = 0
        self.events_dropped = 0

    def own_state(self) -> OwnState | None:
        """The latest state; None until HEARTBEAT, attitude and position have all arrived."""
        f = self.f
        if math.isnan(f["heartbeat_rx_s"]) or math.isnan(f["attitude_rx_s"]):
            return None
        if math.isnan(f["global_rx_s"]):
            return None
        if self.own_cache is None:  # built once per message: the reader and the loop share it
            self.own_cache = OwnState(**f)
        return self.own_cache

    def handle(self, msg: Any, rx_s: float) -> None:
        """Fold in one message received at local time ``rx_s`` (bad ones are counted)."""
        mtype: str = msg.get_type()
        if mtype == "BAD_DATA":
            if getattr(msg, "reason", "") != "Invalid signature":  # (signing counted those)
                self.rx_bad_frames += 1
            return
        if mtype.startswith("UNKNOWN"):
            self.rx_unknown += 1
            return
        cfg = self.config
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (
            cfg.system_id,
            cfg.autopilot_component_id,
        ):
            self.rx_other_source += 1
            return
        self.rx_by_type[mtype] += 1
        self.own_cache = None  # fields may change from here on
        stamp_ms = getattr(msg, "time_boot_ms", None)
        stamp_s = math.nan
        if isinstance(stamp_ms, int):
            stamp_s = self._unwrap_time_boot(stamp_ms)
            jumped = self.clock.add(rx_s, stamp_s)
            if jumped:
                log.warning("autopilot time jumped to %.3f s: clock estimate restarted", stamp_s)
            newest = self.f["time_boot_s"]
            if jumped or math.isnan(newest) or stamp_s > newest:
                self.f["time_boot_s"] = stamp_s
        handler = self._HANDLERS.get(mtype)
        if handler is not None and not handler(self, msg, rx_s, stamp_s):
            self.rx_bad_values += 1
            return
        # messages without a stamp (VFR_HUD) are built in the same autopilot step as the
        # stamped ones, so the newest stamp seen is their time to within one step
        t_msg = stamp_s if not math.isnan(stamp_s) else self.f["time_boot_s"]
        if not math.isnan(t_msg):
            meter = self.meters.get(mtype)
            if meter is None:
                meter = self.meters[mtype] = RateMeter()
            meter.add(t_msg)
        self.f["received_s"] = rx_s

    def _unwrap_time_boot(self, ms: int) -> float:
        last = self._last_time_boot_ms
        if last is not None and ms < last - (_TIME_BOOT_WRAP_MS >> 1):
            self._time_boot_wraps += 1  # uint32 milliseconds wrapped (after 49.7 days)
        elif last is not None and ms > last + (_TIME_BOOT_WRAP_MS >> 1) and self._time_boot_wraps:
            self._time_boot_wraps -= 1  # a late message from before the wrap
        self._last_time_boot_ms = ms
        return (ms + self._time_boot_wraps * _TIME_BOOT_WRAP_MS) * 1e-3

    def _on_heartbeat(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        if msg.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return True  # a component-1 heartbeat that is not an autopilot's: ignore it
        if self.kind is None:
            kind = autopilot_kind(int(msg.autopilot))
            if kind is None:
                self.unsupported_autopilot = int(msg.autopilot)
                return False
            self.kind = kind
            self.f["mode"] = decode_mode(kind, int(msg.custom_mode))
            self.f["custom_mode"] = int(msg.custom_mode)
        kind = self.kind
        custom = int(msg.custom_mode)
        mode = decode_mode(kind, custom)
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        previous = self.f["mode"]
        previous_custom = self.f["custom_mode"]
        self.f.update(armed=armed, mode=mode, custom_mode=custom, heartbeat_rx_s=rx_s)
        event_kind: ModeEventKind | None = None
        if self.engagement is Engagement.REQUESTED and mode is FlightMode.GUIDED:
            self.engagement = Engagement.ENGAGED
            event_kind = ModeEventKind.ENGAGED
        elif self.engagement is Engagement.ENGAGED and mode is not FlightMode.GUIDED:
            self.engagement = Engagement.RELEASED
            event_kind = ModeEventKind.TAKEOVER
            log.warning("autopilot left GUIDED for %s: setpoints suppressed", mode.name)
        elif custom != previous_custom:
            event_kind = ModeEventKind.CHANGED
        if event_kind is not None:
            self._queue_event(
                ModeEvent(
                    event_kind,
                    mode,
                    previous,
                    custom,
                    armed,
                    self.clock.estimate(rx_s),
                    self.f["time_boot_s"],
                    rx_s,
                )
            )
        return True

    def _queue_event(self, event: ModeEvent) -> None:
        if len(self.events) >= self.config.event_queue_size:
            self.events.popleft()
            self.events_dropped += 1
        self.events.append(event)

    def _on_attitude_quaternion(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
        w = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
        q1, q2, q3, q4 = q
        if not _finite(*q, *w) or not 0.5 < math.sqrt(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4) < 1.5:
            return False
        self.f.update(
            q_body_to_ned=q, omega_body_radps=w, attitude_time_boot_s=stamp_s, attitude_rx_s=rx_s
        )
        return True

    def _on_global_position_int(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return False
        self.f.update(
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=msg.alt * 1e-3,
            alt_rel_m=msg.relative_alt * 1e-3,
            global_time_boot_s=stamp_s,
            global_rx_s=rx_s,
        )
        # LOCAL_POSITION_NED's float velocity while it is fresh; else this one's, in cm/s. (An
        # autopilot whose default streams sent a few LOCAL_POSITION_NED before the daemon turned
        # them off would otherwise leave the velocity frozen at their value.)
        local_age_s = stamp_s - self.f["local_time_boot_s"]
        if not local_age_s <= LOCAL_VELOCITY_MAX_AGE_S:  # (NaN: none came)
            self.f["vel_ned_mps"] = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
        self.position_count += 1
        return True

    def _on_local_position_ned(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        pos = (float(msg.x), float(msg.y), float(msg.z))
        vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not _finite(*pos, *vel):
            return False
        self.f.update(pos_ned_m=pos, vel_ned_mps=vel, local_time_boot_s=stamp_s, local_rx_s=rx_s)
        return True

    def _on_vfr_hud(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        vals = (float(msg.airspeed), float(msg.groundspeed), float(msg.climb))
        if not _finite(*vals):
            return False
        self.f.update(
            airspeed_mps=vals[0],
            groundspeed_mps=vals[1],
            climb_mps=vals[2],
            throttle_pct=float(msg.throttle),
            vfr_rx_s=rx_s,
        )
        return True

    def _on_command_ack(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        cfg = self.config
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (
            0,
            cfg.component_id,
        ):
            return True  # an answer to another component (a ground station): not ours
        p = self.pending
        if p is not None and p.command == int(msg.command) and p.result is None:
            result = CommandResult.from_ack(int(msg.result))
            if result is CommandResult.IN_PROGRESS:
                p.in_progress = True
            else:
                p.result = result
        return True

    def _on_statustext(self, msg: Any, rx_s: float, stamp_s: float) -> bool:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        log.info("autopilot: %s", text.rstrip("\x00"))
        return True

    _HANDLERS: ClassVar[dict[str, Callable[[LinkState, Any, float, float], bool]]] = {
        "HEARTBEAT": _on_heartbeat,
        "ATTITUDE_QUATERNION": _on_attitude_quaternion,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "VFR_HUD": _on_vfr_hud,
        "COMMAND_ACK": _on_command_ack,
        "STATUSTEXT": _on_statustext,
    }
