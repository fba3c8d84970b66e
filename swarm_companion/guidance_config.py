"""The guidance a formation flies, chosen by configuration: law, parameters, carrot, slot frame.

A ``[guidance]`` table of a formation file (pushed to every companion with the formation), of a
scenario file (merged over its formation's), or of a companion's ``--config`` file (merged
over the formation's, for that vehicle only)::

    [guidance]
    law = "pp"               # pp (pure pursuit, paper Eq. 15) | pn | ngl | pid
    lead_time_s = 2.0        # the carrot: the slot moved this far ahead (0: the slot itself)
    slot_frame = "formation" # formation | course | heading | body (Eq. 12: the full attitude)

    [guidance.pp]            # the parameters of each law; only the chosen one is flown
    gain_per_s = 1.5
    [guidance.pn]
    nav_gain = 3.0
    pursuit_gain_per_s = 0.5 # PN's added pure-pursuit term (0: textbook PN)
    [guidance.ngl]
    l1_min_m = 20.0
    [guidance.pid]
    kp_per_s2 = 0.09
    ki_per_s3 = 0.005
    kd_per_s = 0.42
    integral_limit_m_s = 200.0
    [guidance.speed]         # the along-track speed loop (`swarm_companion.guidance.SpeedLoop`)
    kp_per_s = 0.3
    [guidance.throttle]      # airspeed -> throttle, energy trade, speed priority
    kp_per_mps = 0.8         # (`swarm_companion.control.ThrottleGains`)
    [guidance.coordination]  # attitude coordination, Eq. 20-22 (off by default)
    enabled = false
    [guidance.guard]         # the separation guard (`swarm_companion.guard`, off by default)
    enabled = true
    radius_m = 15.0

Every key is optional; what is left out keeps the default of the class it configures (the
docstrings of `swarm_companion.laws` and `swarm_companion.guidance` give them and why).
Unknown keys, wrong types and out-of-range values raise `GuidanceSpecError` naming the file,
the key and the reason. Pure: no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from swarm_companion.control import SetpointController, ThrottleGains
from swarm_companion.guard import SeparationGuard
from swarm_companion.guidance import (
    AttitudeCoordination,
    GuidanceConfig,
    JoinRules,
    SlotFrame,
    SpeedLoop,
)
from swarm_companion.laws import NonlinearGuidance, ProportionalNavigation, PurePursuit, SlotPid
from swarm_companion.reference import ReferenceFilter

LAWS: Mapping[str, type] = {
    "pp": PurePursuit,
    "pn": ProportionalNavigation,
    "ngl": NonlinearGuidance,
    "pid": SlotPid,
}
"""Law names as the ``law`` key takes them, and the classes they build."""

_COMPONENTS: Mapping[str, type] = {
    **LAWS,
    "speed": SpeedLoop,
    "coordination": AttitudeCoordination,
    "reference": ReferenceFilter,
    "join": JoinRules,
    "guard": SeparationGuard,
    "throttle": ThrottleGains,
}
_TOP_KEYS = ("law", "lead_time_s", "slot_frame", *_COMPONENTS)

Params = tuple[tuple[str, tuple[tuple[str, float | bool], ...]], ...]


class GuidanceSpecError(ValueError):
    """A ``[guidance]`` table that cannot be flown; the message names where, the key and why."""


_NOT_CONFIGURABLE = ("name", "g_mps2")  # a law's label; gravity (`ThrottleGains`)


def _fields(cls: type) -> dict[str, Any]:
    """The configurable fields of a component class and their defaults (not its label)."""
    return {f.name: f.default for f in dataclasses.fields(cls) if f.name not in _NOT_CONFIGURABLE}


def _fields_of(obj: Any) -> dict[str, Any]:
    return {k: getattr(obj, k) for k in _fields(type(obj))}


def _number(where: str, key: str, value: object, minimum: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise GuidanceSpecError(f"{where}: {key} must be a finite number, got {value!r}")
    if value < minimum:
        raise GuidanceSpecError(f"{where}: {key} must be >= {minimum:g}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class GuidanceSpec:
    """A validated guidance choice; `config` builds the `GuidanceConfig` the companion flies.

    ``params`` holds only the parameters a file gave, per component (a law name, ``speed``,
    ``coordination``, ``throttle``, ...), sorted, so that equal choices compare and hash equal.
    """

    law: str = "pp"
    lead_time_s: float = 2.0
    slot_frame: SlotFrame = SlotFrame.FORMATION
    params: Params = field(default=())

    @staticmethod
    def from_table(table: Mapping[str, Any], where: str = "[guidance]") -> GuidanceSpec:
        """Read and check a ``[guidance]`` table (a TOML/JSON mapping)."""
        return GuidanceSpec().merged(table, where)

    def merged(self, table: Mapping[str, Any], where: str = "[guidance]") -> GuidanceSpec:
        """This choice with the keys of ``table`` laid over it (sub-tables key by key)."""
        if not isinstance(table, Mapping):
            raise GuidanceSpecError(f"{where}: must be a table, got {type(table).__name__}")
        for key in table:
            if key not in _TOP_KEYS:
                raise GuidanceSpecError(
                    f"{where}: unknown key {key!r} (known: {', '.join(_TOP_KEYS)})"
                )
        law = table.get("law", self.law)
        if law not in LAWS:
            raise GuidanceSpecError(f"{where}: law must be one of {', '.join(LAWS)}, got {law!r}")
        lead = _number(where, "lead_time_s", table.get("lead_time_s", self.lead_time_s))
        frame_text = table.get("slot_frame", self.slot_frame.value)
        try:
            frame = SlotFrame(frame_text)
        except ValueError:
            choices = ", ".join(f.value for f in SlotFrame)
            raise GuidanceSpecError(
                f"{where}: slot_frame must be one of {choices}, got {frame_text!r}"
            ) from None
        params = {name: dict(values) for name, values in self.params}
        for name, cls in _COMPONENTS.items():
            if name not in table:
                continue
            sub = table[name]
            at = f"{where}.{name}"
            if not isinstance(sub, Mapping):
                raise GuidanceSpecError(f"{at}: must be a table, got {type(sub).__name__}")
            known = _fields(cls)
            merged = params.setdefault(name, {})
            for key, value in sub.items():
                if key not in known:
                    raise GuidanceSpecError(
                        f"{at}: unknown key {key!r} (known: {', '.join(known)})"
                    )
                if isinstance(known[key], bool):
                    if not isinstance(value, bool):
                        raise GuidanceSpecError(f"{at}: {key} must be true or false, got {value!r}")
                    merged[key] = value
                else:
                    merged[key] = _number(at, key, value)
            try:
                cls(**merged)  # the class's own checks (speed limits, time constants, ...)
            except ValueError as e:
                raise GuidanceSpecError(f"{at}: {e}") from None
        frozen: Params = tuple(
            (name, tuple(sorted(values.items())))
            for name, values in sorted(params.items())
            if values
        )
        return GuidanceSpec(law, lead, frame, frozen)

    def _component(self, name: str) -> Any:
        given = dict(dict(self.params).get(name, ()))
        return _COMPONENTS[name](**given)

    def config(self) -> GuidanceConfig:
        """The `GuidanceConfig` of this choice."""
        return GuidanceConfig(
            law=self._component(self.law),
            slot_frame=self.slot_frame,
            lead_time_s=self.lead_time_s,
            speed_loop=self._component("speed"),
            coordination=self._component("coordination"),
            reference=self._component("reference"),
            join=self._component("join"),
            guard=self._component("guard"),
        )

    def controller(self) -> SetpointController:
        """The setpoint controller of this choice: the stock one with its ``throttle`` gains."""
        return SetpointController(gains=self._component("throttle"))

    def to_table(self) -> dict[str, Any]:
        """The ``[guidance]`` table of this choice: what `from_table` reads back to it."""
        out: dict[str, Any] = {
            "law": self.law,
            "lead_time_s": self.lead_time_s,
            "slot_frame": self.slot_frame.value,
        }
        for name, values in self.params:
            out[name] = dict(values)
        return out

    def describe(self) -> dict[str, Any]:
        """Everything flown, defaults included: for logs and the run report."""
        law = self._component(self.law)
        return {
            "law": self.law,
            "law_params": {k: getattr(law, k) for k in _fields(type(law))},
            "lead_time_s": self.lead_time_s,
            "slot_frame": self.slot_frame.value,
            "speed": dataclasses.asdict(self._component("speed")),
            "coordination": dataclasses.asdict(self._component("coordination")),
            "reference": _fields_of(self._component("reference")),
            "join": _fields_of(self._component("join")),
            "guard": _fields_of(self._component("guard")),
            "throttle": _fields_of(self._component("throttle")),
        }

    def toml_lines(self) -> list[str]:
        """`to_table` as TOML lines (a ``[guidance]`` table and its sub-tables)."""
        t = self.to_table()
        lines = [
            "[guidance]",
            f'law = "{t["law"]}"',
            f"lead_time_s = {t['lead_time_s']!r}",
            f'slot_frame = "{t["slot_frame"]}"',
        ]
        for name, values in self.params:
            lines += ["", f"[guidance.{name}]"]
            for key, value in values:
                lines.append(
                    f"{key} = {'true' if value is True else 'false' if value is False else repr(value)}"
                )
        return lines


DEFAULT_GUIDANCE = GuidanceSpec()
"""Pure pursuit (N = 1.5 /s) at a 2 s carrot, the slot in the frontal UAV's heading frame."""
