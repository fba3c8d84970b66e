"""The guidance chosen by configuration: the [guidance] table of formations, scenarios and the
companion's config file, what it builds, what it refuses, and what the core then flies."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from sim_autopilot.swarm.scenario import ScenarioError, load_scenario
from swarm_companion import cli
from swarm_companion.companion import CompanionCore, OwnSample
from swarm_companion.control import SetpointController, ThrottleGains
from swarm_companion.formation import FormationError, from_bytes, loads, v_formation
from swarm_companion.frames import GeoOrigin, euler_to_unit_quat
from swarm_companion.guidance import AttitudeCoordination, SlotFrame, SpeedLoop
from swarm_companion.guidance_config import DEFAULT_GUIDANCE, GuidanceSpec, GuidanceSpecError
from swarm_companion.laws import NonlinearGuidance, ProportionalNavigation, PurePursuit, SlotPid
from swarm_companion.link_types import IGNORE_BODY_RATES, IGNORE_THRUST, attitude_type_mask
from swarm_companion.modes import SwarmCommand
from swarm_companion.state import VehicleState

ROOT = Path(__file__).resolve().parent.parent
PAIR = """swarm = "a"
priority = [1, 2]
[[slot]]
uav = 2
frontal = 1
offset_frd_m = [-30.0, 30.0, 0.0]
"""


def test_defaults_are_pure_pursuit_at_a_2_s_carrot_in_the_formation_frame() -> None:
    cfg = DEFAULT_GUIDANCE.config()
    assert cfg.law == PurePursuit(gain_per_s=1.5)
    assert (cfg.lead_time_s, cfg.slot_frame) == (2.0, SlotFrame.FORMATION)
    assert cfg.speed_loop == SpeedLoop()
    assert cfg.coordination == AttitudeCoordination() and not cfg.coordination.enabled
    assert GuidanceSpec.from_table({}) == DEFAULT_GUIDANCE


@pytest.mark.parametrize(
    ("table", "law"),
    [
        ({"law": "pp", "pp": {"gain_per_s": 0.8}}, PurePursuit(gain_per_s=0.8)),
        ({"law": "pn"}, ProportionalNavigation(nav_gain=3.0, pursuit_gain_per_s=0.5)),
        ({"law": "pn", "pn": {"pursuit_gain_per_s": 0}}, ProportionalNavigation(3.0, 0.0)),
        ({"law": "ngl", "ngl": {"l1_min_m": 35}}, NonlinearGuidance(l1_min_m=35.0)),
        ({"law": "pid", "pid": {"kp_per_s2": 0.2}}, SlotPid(kp_per_s2=0.2)),
    ],
)
def test_each_law_is_built_from_its_name_and_its_table(table: dict, law: object) -> None:
    spec = GuidanceSpec.from_table(table)
    assert spec.config().law == law
    assert GuidanceSpec.from_table(spec.to_table()) == spec  # the table reads back to it


def test_the_other_laws_tables_are_kept_so_one_key_switches_the_law() -> None:
    spec = GuidanceSpec.from_table({"pn": {"nav_gain": 4}, "pid": {"kd_per_s": 0.5}})
    assert spec.config().law == PurePursuit()
    switched = spec.merged({"law": "pn"})
    assert switched.config().law == ProportionalNavigation(nav_gain=4.0)
    assert switched.merged({"law": "pid"}).config().law == SlotPid(kd_per_s=0.5)


def test_merging_lays_keys_over_keys_and_sub_tables_over_sub_tables() -> None:
    base = GuidanceSpec.from_table({"law": "pn", "lead_time_s": 1.5, "pn": {"nav_gain": 4}})
    over = base.merged({"slot_frame": "heading", "pn": {"pursuit_gain_per_s": 0.25}})
    cfg = over.config()
    assert (over.law, cfg.lead_time_s, cfg.slot_frame) == ("pn", 1.5, SlotFrame.HEADING)
    assert cfg.law == ProportionalNavigation(nav_gain=4.0, pursuit_gain_per_s=0.25)
    assert base.config().slot_frame is SlotFrame.FORMATION  # the base is unchanged


def test_describe_gives_every_parameter_flown_defaults_included() -> None:
    d = GuidanceSpec.from_table({"law": "pn", "coordination": {"enabled": True}}).describe()
    assert d["law"] == "pn"
    assert d["law_params"] == {"nav_gain": 3.0, "pursuit_gain_per_s": 0.5}
    assert (d["lead_time_s"], d["slot_frame"]) == (2.0, "formation")
    assert d["speed"]["max_airspeed_mps"] == 36.0
    assert d["coordination"]["enabled"] is True and d["coordination"]["tau_roll_s"] == 1.0


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"law": "bang"}, "[guidance]: law must be one of pp, pn, ngl, pid, got 'bang'"),
        ({"gain": 1}, "[guidance]: unknown key 'gain'"),
        ({"lead_time_s": -1}, "[guidance]: lead_time_s must be >= 0, got -1"),
        ({"lead_time_s": math.inf}, "[guidance]: lead_time_s must be a finite number"),
        (
            {"slot_frame": "nose"},
            "slot_frame must be one of body, heading, course, formation, got 'nose'",
        ),
        ({"pn": {"navgain": 3}}, "[guidance].pn: unknown key 'navgain' (known: nav_gain,"),
        ({"pn": {"nav_gain": "3"}}, "[guidance].pn: nav_gain must be a finite number, got '3'"),
        ({"pp": {"gain_per_s": True}}, "[guidance].pp: gain_per_s must be a finite number"),
        ({"pp": 1.5}, "[guidance].pp: must be a table, got float"),
        ({"coordination": {"enabled": 1}}, "enabled must be true or false, got 1"),
        ({"coordination": {"tau_yaw_s": 0}}, "[guidance].coordination: AttitudeCoordination:"),
        ({"speed": {"min_airspeed_mps": 40}}, "[guidance].speed: SpeedLoop: need 0 <"),
        ({"throttle": {"kp": 1}}, "[guidance].throttle: unknown key 'kp' (known: kp_per_mps,"),
        ({"throttle": {"g_mps2": 9.8}}, "[guidance].throttle: unknown key 'g_mps2'"),
        ({"throttle": {"ki_per_m": -0.1}}, "[guidance].throttle: ki_per_m must be >= 0"),
        (
            {"throttle": {"speed_priority_tau_s": 0}},
            "[guidance].throttle: ThrottleGains.speed_priority_tau_s must be finite and > 0",
        ),
    ],
)
def test_bad_tables_are_refused_naming_the_key(table: dict, message: str) -> None:
    with pytest.raises(GuidanceSpecError) as e:
        GuidanceSpec.from_table(table)
    assert message in str(e.value)


def test_a_formation_carries_its_guidance_in_toml_and_on_the_wire() -> None:
    f = loads(PAIR + '[guidance]\nlaw = "ngl"\nlead_time_s = 3.0\n[guidance.ngl]\nl1_min_m = 40\n')
    assert f.guidance.config().law == NonlinearGuidance(l1_min_m=40.0)
    assert f.guidance.config().lead_time_s == 3.0
    assert loads(f.to_toml()) == f
    assert from_bytes(f.to_bytes()) == f
    assert hash(from_bytes(f.to_bytes())) == hash(f)
    plain = loads(PAIR)
    assert plain.guidance == DEFAULT_GUIDANCE and b"guidance" not in plain.to_bytes()
    assert "[guidance]" not in plain.to_toml()


def test_a_bad_guidance_table_in_a_formation_names_the_file_and_the_key() -> None:
    with pytest.raises(FormationError) as e:
        loads(PAIR + "[guidance.pn]\nnav = 1\n", "v.toml")
    assert (e.value.source, e.value.location) == ("v.toml", "guidance.pn")
    assert e.value.reason.startswith("unknown key 'nav'")


def test_a_scenario_lays_its_guidance_over_its_formations(tmp_path: Path) -> None:
    text = (ROOT / "mission_files/scenarios/v2_join.toml").read_text()
    text = text.replace('mission = "../', f'mission = "{ROOT}/mission_files/')
    sc_file = tmp_path / "pn.toml"
    sc_file.write_text(text + '\n[guidance]\nlaw = "pn"\nslot_frame = "course"\n')
    sc = load_scenario(sc_file)
    assert sc.formation.guidance.law == "pn"
    assert sc.formation.guidance.config().slot_frame is SlotFrame.COURSE
    sc_file.write_text(text + '\n[guidance]\nlaw = "lqr"\n')
    with pytest.raises(ScenarioError, match=r"pn\.toml: guidance: law must be one of"):
        load_scenario(sc_file)


def test_the_companion_config_refuses_a_bad_guidance_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "c.toml"
    p.write_text('uav_id = 2\nswarm = "a"\n[guidance]\nlaw = "pn"\n[guidance.pn]\ngain = 2\n')
    with pytest.raises(SystemExit) as e:
        cli.main(["--config", str(p), "--mavlink", "udpout:127.0.0.1:9"])
    assert e.value.code == 2
    assert f"--config {p}: [guidance].pn: unknown key 'gain'" in capsys.readouterr().err


# --------------------------------------------------------------------------- what the core flies

ORIGIN = GeoOrigin(-35.363262, 149.165237, 0.0)
Q_EAST = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))


def _geo(n: float, e: float) -> tuple[float, float, float]:
    lat, lon, h = ORIGIN.to_geodetic(np.array([n, e, -1000.0]))
    return float(lat), float(lon), float(h)


def _fly_one_step(
    core: CompanionCore, t: float = 0.02, q_own: tuple[float, float, float, float] = Q_EAST
) -> object:
    lat, lon, h = _geo(10.0, -60.0)  # the follower off its slot, so every law has work to do
    core.on_own(OwnSample(0.0, lat, lon, h, (0.0, 20.0, 0.0), q_own, (0, 0, 0), 20.0, True, 15))
    lat, lon, h = _geo(0.0, 0.0)
    front = VehicleState(1, 1, 0.0, lat, lon, h, (0.0, 20.0, 0.0), Q_EAST, (0, 0, 0.05), 20.0)
    core.on_peer_state(front, 0.0)
    return core.step(t)


def test_the_core_flies_the_formations_law_and_follows_a_new_formations() -> None:
    pp = v_formation(2, 30.0, 30.0, "a")
    pn = dataclasses.replace(pp, guidance=GuidanceSpec.from_table({"law": "pn"}))
    core = CompanionCore(2, pn, autostart=True)
    assert core.guidance.law == ProportionalNavigation()
    a = _fly_one_step(core)
    core_pp = CompanionCore(2, pp, autostart=True)
    b = _fly_one_step(core_pp)
    assert a.setpoint is not None and b.setpoint is not None  # type: ignore[attr-defined]
    # (the first bank command is rate-limited alike; the pitch channel differs)
    qa, qb = a.setpoint.q_body_to_ned, b.setpoint.q_body_to_ned  # type: ignore[attr-defined]
    assert max(abs(x - y) for x, y in zip(qa, qb, strict=True)) > 1e-6
    core.set_formation(pp)
    assert core.guidance.law == PurePursuit() and core.guidance_spec == DEFAULT_GUIDANCE


def test_the_companions_overrides_win_over_the_formation() -> None:
    f = v_formation(2, 30.0, 30.0, "a")
    core = CompanionCore(2, f, guidance_overrides={"law": "ngl", "lead_time_s": 1.0})
    assert core.guidance.law == NonlinearGuidance() and core.guidance.lead_time_s == 1.0
    with pytest.raises(GuidanceSpecError, match=r"\[guidance\]: law must be one of"):
        CompanionCore(2, f, guidance_overrides={"law": "none"})


def test_coordination_reaches_the_autopilot_as_body_rates_only_when_on() -> None:
    f = v_formation(2, 30.0, 30.0, "a")
    # the follower rolled 0.1 rad, its frontal level: the coordination has a roll error to null
    # (its rate feed-forward is the frontal's course rate, 0 here)
    rolled = euler_to_unit_quat(0.1, 0.0, math.pi / 2)
    off = _fly_one_step(CompanionCore(2, f, autostart=True), q_own=rolled)
    on = _fly_one_step(
        CompanionCore(2, f, autostart=True, guidance_overrides={"coordination": {"enabled": True}}),
        q_own=rolled,
    )
    assert off.setpoint.body_rates_radps is None  # type: ignore[attr-defined]
    rates = on.setpoint.body_rates_radps  # type: ignore[attr-defined]
    assert rates is not None and any(abs(r) > 1e-6 for r in rates)
    # and the link sets the type_mask from what is there
    assert attitude_type_mask(False) == IGNORE_BODY_RATES
    assert attitude_type_mask(True) == 0
    assert attitude_type_mask(True, has_thrust=False) == IGNORE_THRUST == 64
    assert attitude_type_mask(False, has_thrust=False) == IGNORE_BODY_RATES | IGNORE_THRUST


def test_start_is_what_engages_a_follower_whatever_the_law() -> None:
    f = v_formation(2, 30.0, 30.0, "a")
    core = CompanionCore(2, f, guidance_overrides={"law": "pid", "lead_time_s": 0})
    assert _fly_one_step(core).setpoint is None  # type: ignore[attr-defined]
    core.on_command(SwarmCommand.START)
    assert _fly_one_step(core, 0.04).setpoint is not None  # type: ignore[attr-defined]


def test_the_throttle_table_builds_the_controller_the_core_flies() -> None:
    """``[guidance.throttle]`` gives the stock controller its gains (the keys left out keep
    `ThrottleGains`' defaults); the report's guidance lists them all; a companion flies its
    formation's table and a new formation's, and a fixed controller (studies) wins."""
    spec = GuidanceSpec.from_table({"throttle": {"kp_per_mps": 0.4, "energy_trade_max_rad": 0.1}})
    want = ThrottleGains(kp_per_mps=0.4, energy_trade_max_rad=0.1)
    assert spec.controller() == SetpointController(gains=want)
    assert DEFAULT_GUIDANCE.controller() == SetpointController()
    d = spec.describe()["throttle"]
    assert (d["kp_per_mps"], d["energy_trade_max_rad"], d["ki_per_m"]) == (0.4, 0.1, 0.3)
    assert "g_mps2" not in d and len(d) == 11
    plain = v_formation(2, 30.0, 30.0, "a")
    soft = dataclasses.replace(plain, guidance=spec)
    assert loads(soft.to_toml()).guidance == spec  # through a formation file and back
    core = CompanionCore(2, soft, autostart=True)
    assert core.controller.gains == want
    assert _fly_one_step(core).setpoint is not None  # type: ignore[attr-defined]
    core.set_formation(plain)
    assert core.controller == SetpointController()
    fixed = SetpointController(gains=ThrottleGains(kp_per_mps=0.1))
    studied = CompanionCore(2, soft, controller=fixed)
    studied.set_formation(plain)
    assert studied.controller is fixed
