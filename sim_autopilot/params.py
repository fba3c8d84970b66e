"""The autopilot's parameter table: names, defaults, ranges and the store behind PARAM_* messages.

Names are at most 16 characters (MAVLink param_id). Every value is a float on the wire
(MAV_PARAM_TYPE_REAL32). Values are range-checked; a rejected set leaves the old value.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    min: float
    max: float
    doc: str


# Loop gains are `autopilot.design(20.0).gains`: pole placement on the trim model at the paper's
# 20 m/s (Beard & McLain ch. 6); tests/test_autopilot.py keeps the two in step. Users may retune.
PARAM_SPECS: tuple[ParamSpec, ...] = (
    # --- modes and failsafes
    ParamSpec("GUIDED_TIMEOUT_S", 1.0, 0.1, 30.0, "GUIDED setpoint loss -> LOITER after this, s"),
    ParamSpec(
        "FS_GUIDED_ALT_M",
        0.0,
        0.0,
        500.0,
        "GUIDED setpoint loss: the LOITER is flown this far above the height it began at, m",
    ),
    ParamSpec(
        "FS_GUIDED_ACT",
        0.0,
        0.0,
        1.0,
        "GUIDED setpoint loss: 0 LOITER (after the FS_GUIDED_ALT_M climb), 1 as ArduPlane:"
        " stay in GUIDED and fly to the guided waypoint (DO_REPOSITION), loitering there",
    ),
    # --- limits
    ParamSpec("LIM_ROLL_DEG", 45.0, 5.0, 60.0, "bank limit for every mode, deg"),
    ParamSpec("NAV_ROLL_DEG", 30.0, 5.0, 60.0, "bank limit of the navigation loops, deg"),
    ParamSpec("LIM_PITCH_MAX", 25.0, 5.0, 45.0, "pitch-up limit, deg"),
    ParamSpec("LIM_PITCH_MIN", -25.0, -45.0, -5.0, "pitch-down limit, deg"),
    ParamSpec("ROLL_RATE_MAX", 90.0, 10.0, 360.0, "commanded roll-rate limit, deg/s"),
    ParamSpec("ARSPD_MIN", 15.0, 12.0, 30.0, "minimum commanded airspeed, m/s"),
    ParamSpec("ARSPD_MAX", 36.0, 18.0, 40.0, "maximum commanded airspeed, m/s"),
    ParamSpec("ARSPD_CRUISE", 20.0, 12.0, 40.0, "cruise airspeed, m/s"),
    ParamSpec("THR_MIN", 0.0, 0.0, 1.0, "throttle floor, 0..1"),
    ParamSpec("THR_MAX", 1.0, 0.0, 1.0, "throttle ceiling, 0..1"),
    ParamSpec("CLIMB_RATE_MPS", 2.0, 0.1, 10.0, "rate at which altitude targets are ramped, m/s"),
    # --- navigation
    ParamSpec("WP_RADIUS_M", 50.0, 1.0, 1000.0, "waypoint acceptance radius, m"),
    ParamSpec("WP_LOITER_RAD", 100.0, 30.0, 10000.0, "default loiter/RTL radius, m"),
    ParamSpec("NAV_CHI_INF_DEG", 50.0, 5.0, 90.0, "line follower approach angle, deg"),
    ParamSpec("NAV_K_PATH", 0.02, 0.001, 1.0, "line follower gain, 1/m"),
    ParamSpec("NAV_K_ORBIT", 2.0, 0.1, 20.0, "orbit follower gain"),
    # --- inner-loop gains (attitude and airspeed)
    ParamSpec("RLL_KP", 1.1938, 0.0, 10.0, "roll -> aileron proportional, rad/rad"),
    ParamSpec("RLL_KD", 0.0, 0.0, 2.0, "roll rate damping, rad/(rad/s)"),
    ParamSpec("RLL_KI", 0.1194, 0.0, 5.0, "roll integral, rad/(rad s)"),
    ParamSpec("PTCH_KP", -6.9676, -50.0, 0.0, "pitch -> elevator proportional (negative), rad/rad"),
    ParamSpec("PTCH_KD", -0.7344, -10.0, 0.0, "pitch rate damping (negative), rad/(rad/s)"),
    ParamSpec("PTCH_KI", -3.4838, -20.0, 0.0, "pitch integral (negative), rad/(rad s)"),
    ParamSpec("YAW_DAMP", 0.2, 0.0, 5.0, "yaw damper washout gain"),
    ParamSpec("YAW_DAMP_P", 0.45, 0.01, 5.0, "yaw damper washout pole, rad/s"),
    ParamSpec("SLIP_KP", 2.0, 0.0, 10.0, "sideslip -> rudder proportional, rad/rad"),
    ParamSpec("THR_KP", 0.8562, 0.0, 5.0, "airspeed -> throttle proportional, 1/(m/s)"),
    ParamSpec("THR_KI", 0.3315, 0.0, 5.0, "airspeed -> throttle integral, 1/(m)"),
    ParamSpec("CRS_KP", 1.8349, 0.0, 10.0, "course -> bank proportional, rad/rad"),
    ParamSpec("CRS_KI", 0.051, 0.0, 5.0, "course -> bank integral"),
    ParamSpec("ALT_KP", 0.045, 0.0, 1.0, "altitude -> pitch proportional, rad/m"),
    ParamSpec("ALT_KI", 0.0031, 0.0, 1.0, "altitude -> pitch integral, rad/(m s)"),
    # --- telemetry defaults (Hz); SET_MESSAGE_INTERVAL overrides per message
    ParamSpec("SR_ATTITUDE_HZ", 50.0, 0.0, 200.0, "default ATTITUDE/ATTITUDE_QUATERNION rate"),
    ParamSpec("SR_POSITION_HZ", 50.0, 0.0, 200.0, "default GLOBAL_POSITION_INT/LOCAL_POS rate"),
    ParamSpec("SR_EXTRA_HZ", 10.0, 0.0, 200.0, "default VFR_HUD/SYS_STATUS/IMU rate"),
)

_SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in PARAM_SPECS}
for _s in PARAM_SPECS:
    assert len(_s.name) <= 16, _s.name
    assert _s.min <= _s.default <= _s.max, _s.name


class ParamError(ValueError):
    """A parameter name or value that the table does not accept; the message says which."""


class ParamStore:
    """Current values of every parameter in PARAM_SPECS, range-checked on every set."""

    def __init__(self) -> None:
        self._values: dict[str, float] = {s.name: float(s.default) for s in PARAM_SPECS}
        self.version = 0  # bumped on every accepted change, so readers can cache derived values

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __contains__(self, name: object) -> bool:
        return name in self._values

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    @staticmethod
    def spec(name: str) -> ParamSpec:
        try:
            return _SPEC_BY_NAME[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def index(self, name: str) -> int:
        return list(self._values).index(name)

    def name_at(self, index: int) -> str:
        names = list(self._values)
        if not 0 <= index < len(names):
            raise ParamError(f"parameter index {index} out of range 0..{len(names) - 1}")
        return names[index]

    def set(self, name: str, value: float) -> float:
        """Set `name` to `value` and return the stored value; raise ParamError if rejected."""
        spec = self.spec(name)
        v = float(value)
        if not math.isfinite(v):
            raise ParamError(f"{name}: value {value!r} is not finite")
        if not spec.min <= v <= spec.max:
            raise ParamError(f"{name}: {v:g} outside [{spec.min:g}, {spec.max:g}]")
        if self._values[name] != v:
            self._values[name] = v
            self.version += 1
        return v

    def update(self, values: Mapping[str, float]) -> None:
        """Set several values atomically: all are checked before any is stored."""
        for name, value in values.items():
            spec = self.spec(name)
            v = float(value)
            if not math.isfinite(v) or not spec.min <= v <= spec.max:
                raise ParamError(f"{name}: {value!r} outside [{spec.min:g}, {spec.max:g}]")
        for name, value in values.items():
            self.set(name, value)

    def load_file(self, path: str | Path) -> None:
        """Load a TOML file of NAME = value lines (a [params] table also accepted)."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ParamError(f"{p}: cannot read parameter file: {e}") from None
        table = data.get("params", data)
        if not isinstance(table, dict):
            raise ParamError(f"{p}: [params] must be a table")
        values: dict[str, float] = {}
        for k, v in table.items():
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ParamError(f"{p}: {k} = {v!r} is not a number")
            values[k] = float(v)
        try:
            self.update(values)
        except ParamError as e:
            raise ParamError(f"{p}: {e}") from None
